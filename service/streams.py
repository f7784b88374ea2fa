"""Ask the autopilot for the telemetry the service reads, and read its parameters.

Why: an autopilot streams what its port is configured for, not what this
service needs. Measured on ArduPlane SITL (4.7.0-dev) with no request, on
SERIAL1: every stream at 1 Hz (RAW_IMU, ATTITUDE, GPS_RAW_INT,
GLOBAL_POSITION_INT). At 1 Hz the EKF integrated one IMU sample per second
(gps_glitch and resets of 23-49 m), GPS_LOST_S (1 s) fired between any two
fixes, and every scan fell a second ahead of the newest pose (scan:no_pose
for 87 of 87 scans: the map stayed empty).

How: MAV_CMD_SET_MESSAGE_INTERVAL per message. ArduPlane denies an interval
shorter than its loop allows (seen: 50 Hz DENIED, 40 Hz ACCEPTED with
SCHED_LOOP_RATE 50), so a denied rate is asked again lower. An autopilot that
answers nothing (or UNSUPPORTED) gets REQUEST_DATA_STREAM for the ArduPilot
stream groups that carry the same messages. PX4 sends no HIGHRES_IMU on its
links unless asked.

Parameters travel as floats; PX4 puts an integer's raw bits into the float
(bytewise), ArduPilot casts it. :func:`get_param` / :func:`set_param` do
either.
"""

from __future__ import annotations

import asyncio
import logging
import math
import struct

from service.conventions import MAV_CMD_SET_MESSAGE_INTERVAL

__all__ = ["request_streams", "keep_streams", "prepare_telemetry", "wanted_streams", "get_param",
           "get_params", "set_param", "gps_latency",
           "RATE_LADDER_HZ"]

log = logging.getLogger(__name__)

MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED, MAV_RESULT_UNSUPPORTED, MAV_RESULT_FAILED = 0, 2, 3, 4
#: MAVLink message ids of what is asked for
MSG_IDS = {"HEARTBEAT": 0, "SYSTEM_TIME": 2, "GPS_RAW_INT": 24, "RAW_IMU": 27, "ATTITUDE": 30,
           "GLOBAL_POSITION_INT": 33, "MISSION_CURRENT": 42, "VFR_HUD": 74, "HIGHRES_IMU": 105,
           "SCALED_IMU2": 116}
#: a denied rate is asked again at the next lower of these (Hz)
RATE_LADDER_HZ = (50.0, 40.0, 25.0, 20.0, 10.0, 5.0, 2.0, 1.0)
#: wall s to wait for one COMMAND_ACK / PARAM_VALUE
ACK_TIMEOUT_S = 1.0
#: the component our stream requests come from, so that their COMMAND_ACKs
#: are told from MAVSDK's (which shares our system and component id)
REQUEST_COMPONENT = 193
#: ArduPilot stream groups (MAV_DATA_STREAM) for REQUEST_DATA_STREAM: the
#: fallback when SET_MESSAGE_INTERVAL gets no answer
STREAM_OF = {"RAW_IMU": 1, "SCALED_IMU2": 1, "GPS_RAW_INT": 2, "SYSTEM_TIME": 2, "MISSION_CURRENT": 2,
             "GLOBAL_POSITION_INT": 6, "ATTITUDE": 10, "VFR_HUD": 11}
#: GPS position latency behind GPS_RAW_INT.time_usec when the autopilot does not
#: say (s): ArduPilot's u-blox driver default
DEFAULT_GPS_LATENCY_S = 0.12


def wanted_streams(family: str) -> dict[str, float]:
    """Message -> rate (Hz of the autopilot's clock) the service needs.

    The IMU and ATTITUDE drive the EKF's prediction (one ATTITUDE levels each
    IMU sample); GLOBAL_POSITION_INT at the same rate gives a laser proxy its
    pose; GPS_RAW_INT at twice the usual 5 Hz receiver rate so that a fix is
    never sent more than half a fix late (duplicates are dropped).
    MISSION_CURRENT at the autopilot's own rate: asked at 10 Hz on the stub,
    the world suite kept the margin on 22 of 36 worlds against 29 (PX4
    refuses an interval for it). VFR_HUD's airspeed, against the EKF's
    ground velocity, is the wind estimate (service.navigation.wind).
    """
    if family == "px4":
        # PX4 SIH at 5x real time granted 50 Hz but sent 15-17 Hz, in bursts
        # after stalls of up to 0.5 s (sim) in which fixes arrived ahead of the
        # IMU; 25 Hz is asked instead
        return {"HIGHRES_IMU": 25.0, "ATTITUDE": 25.0, "GLOBAL_POSITION_INT": 25.0, "GPS_RAW_INT": 10.0,
                "SYSTEM_TIME": 1.0, "VFR_HUD": 4.0}
    return {"RAW_IMU": 50.0, "ATTITUDE": 50.0, "GLOBAL_POSITION_INT": 50.0, "GPS_RAW_INT": 10.0,
            "SYSTEM_TIME": 1.0, "VFR_HUD": 4.0}


async def _ack(q: asyncio.Queue, command: int, timeout: float):
    """The result of the next COMMAND_ACK for ``command`` addressed to
    REQUEST_COMPONENT, or None after ``timeout``."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        left = end - loop.time()
        if left <= 0:
            return None
        try:
            m = await asyncio.wait_for(q.get(), left)
        except asyncio.TimeoutError:
            return None
        if int(m.command) == command and int(getattr(m, "target_component", 0)) == REQUEST_COMPONENT:
            return int(m.result)


async def request_streams(link, family: str, wanted: dict[str, float] | None = None,
                          timeout: float = ACK_TIMEOUT_S) -> dict:
    """Ask for each stream in ``wanted`` (default :func:`wanted_streams`).

    Returns ``{"method": ..., "granted": {name: Hz}, "refused": [names]}``:
    the rates the autopilot accepted (the stream arrives at that rate, or at
    what the sensor gives when slower, e.g. a 5 Hz GPS).
    """
    wanted = dict(wanted or wanted_streams(family))
    sysid, compid = link.target()
    q = link.watch("COMMAND_ACK")
    granted: dict[str, float] = {}
    refused: list[str] = []
    unanswered: list[tuple[str, float]] = []
    silent = 0
    try:
        for name, hz in wanted.items():
            ladder = [hz] + [r for r in RATE_LADDER_HZ if r < hz]
            for rate in ladder:
                link.send("command_long", sysid, compid, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                          float(MSG_IDS[name]), 1e6 / rate, 0, 0, 0, 0, 0, src_component=REQUEST_COMPONENT)
                res = await _ack(q, MAV_CMD_SET_MESSAGE_INTERVAL, timeout)
                if res == MAV_RESULT_ACCEPTED:
                    granted[name] = rate
                    break
                if res is None or res == MAV_RESULT_UNSUPPORTED:
                    silent += 1
                    if res is None:
                        unanswered.append((name, rate))
                    break
            else:
                refused.append(name)
            if silent >= 2 and not granted:
                break  # no SET_MESSAGE_INTERVAL here: do not wait on every stream
        # a request lost at start-up (PX4 left HIGHRES_IMU unanswered once in
        # five runs, and the EKF ran on its default rate) is asked once more
        # where the autopilot answered others
        for name, rate in unanswered if granted else []:
            link.send("command_long", sysid, compid, MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                      float(MSG_IDS[name]), 1e6 / rate, 0, 0, 0, 0, 0, src_component=REQUEST_COMPONENT)
            res = await _ack(q, MAV_CMD_SET_MESSAGE_INTERVAL, timeout)
            if res == MAV_RESULT_ACCEPTED:
                granted[name] = rate
    finally:
        link.unwatch(q)
    method = "SET_MESSAGE_INTERVAL"
    if not granted:
        # an older autopilot (or a stub) without SET_MESSAGE_INTERVAL: the
        # ArduPilot stream groups, each at the fastest rate any member needs
        method = "REQUEST_DATA_STREAM"
        groups: dict[int, float] = {}
        for name, hz in wanted.items():
            sid = STREAM_OF.get(name)
            if sid is not None:
                groups[sid] = max(groups.get(sid, 0.0), hz)
        for sid, hz in groups.items():
            link.send("request_data_stream", sysid, compid, sid, int(round(hz)), 1)
        granted = {n: hz for n, hz in wanted.items() if n in STREAM_OF}
        refused = []
    report = {"method": method, "granted": granted, "refused": refused}
    log.info("streams asked: %s", report)
    return report


#: a receiver gives no more fixes than this, Hz (a faster GPS_RAW_INT repeats them)
GPS_FIX_HZ = 5.0
#: wall s between two checks of the measured rates
KEEP_PERIOD_S = 5.0
#: the streams whose rate the decoder measures (SYSTEM_TIME carries no sample)
MEASURED = frozenset({"RAW_IMU", "SCALED_IMU2", "HIGHRES_IMU", "ATTITUDE", "GLOBAL_POSITION_INT",
                      "GPS_RAW_INT"})


def _floor(name: str, granted: float) -> float:
    """The measured rate (Hz) below which a granted stream counts as not arriving."""
    if name == "GPS_RAW_INT":
        return 0.5 * min(granted, GPS_FIX_HZ)
    return 0.5 * granted


async def keep_streams(link, family: str, rates, report: dict, period: float = KEEP_PERIOD_S,
                       max_asks: int = 5) -> None:
    """Check the streams as they arrive and ask again for any that does not.

    ``rates()``: message -> measured Hz (``TelemetryDecoder.rates``);
    ``report``: what :func:`request_streams` returned, kept up to date in
    place (``measured_hz``, ``asked_again``), so the service can publish it.
    An autopilot forgets its rates on reboot, and an ACK can be lost: what
    arrives is what counts. Runs until cancelled.
    """
    asks: dict[str, int] = {}
    while True:
        await asyncio.sleep(period)
        measured = rates()
        report["measured_hz"] = measured
        if not measured or not link.connected:
            continue
        low = {n: hz for n, hz in report.get("granted", {}).items()
               if n in MEASURED and measured.get(n, 0.0) < _floor(n, hz) and asks.get(n, 0) < max_asks}
        if not low:
            continue
        for n in low:
            asks[n] = asks.get(n, 0) + 1
        again = await request_streams(link, family, wanted=low)
        report["granted"].update(again["granted"])
        report["asked_again"] = dict(asks)
        log.info("streams below their rate %s: asked again", {n: measured.get(n, 0.0) for n in low})


def _decode_param(value: float, ptype: int, family: str):
    """PARAM_VALUE's float -> the parameter's value (PX4: integer bits in the float)."""
    if family == "px4" and 1 <= ptype <= 6:
        return struct.unpack("<i", struct.pack("<f", value))[0]
    if 1 <= ptype <= 8:
        return int(value) if math.isfinite(value) else value
    return float(value)


def _encode_param(value, ptype: int, family: str) -> float:
    if family == "px4" and 1 <= ptype <= 6:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


async def get_params(link, names, family: str, timeout: float = ACK_TIMEOUT_S, tries: int = 2,
                     enough=None) -> dict:
    """{name: (value, MAV_PARAM_TYPE)} of those of ``names`` the autopilot has.

    All are asked at once and the missing ones once more: an autopilot that
    has none of them costs ``tries * timeout`` wall seconds, not that per name.
    ``enough(got)``: stop waiting as soon as it is true.
    """
    sysid, compid = link.target()
    want = [str(n) for n in names]
    got: dict = {}
    q = link.watch("PARAM_VALUE")
    loop = asyncio.get_running_loop()
    try:
        for _ in range(tries):
            missing = [n for n in want if n not in got]
            if not missing or (enough is not None and enough(got)):
                break
            for n in missing:
                link.send("param_request_read", sysid, compid, n.encode(), -1)
            end = loop.time() + timeout
            while ((left := end - loop.time()) > 0 and any(n not in got for n in want)
                   and not (enough is not None and enough(got))):
                try:
                    m = await asyncio.wait_for(q.get(), left)
                except asyncio.TimeoutError:
                    break
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
                pid = pid.rstrip("\x00")
                if pid in want:
                    got[pid] = (_decode_param(float(m.param_value), int(m.param_type), family), int(m.param_type))
    finally:
        link.unwatch(q)
    return got


async def get_param(link, name: str, family: str, timeout: float = ACK_TIMEOUT_S, tries: int = 2):
    """(value, MAV_PARAM_TYPE) of parameter ``name``, or (None, None) if it has none."""
    return (await get_params(link, [name], family, timeout, tries)).get(name, (None, None))


async def set_param(link, name: str, value, family: str, timeout: float = ACK_TIMEOUT_S,
                    tries: int = 3) -> bool:
    """PARAM_SET ``name`` = ``value`` (type read back first); True once the autopilot echoes it."""
    cur, ptype = await get_param(link, name, family, timeout, tries)
    if ptype is None:
        return False
    if cur == value:
        return True
    sysid, compid = link.target()
    q = link.watch("PARAM_VALUE")
    try:
        for _ in range(tries):
            link.send("param_set", sysid, compid, name.encode(), _encode_param(value, ptype, family), ptype)
            loop = asyncio.get_running_loop()
            end = loop.time() + timeout
            while (left := end - loop.time()) > 0:
                try:
                    m = await asyncio.wait_for(q.get(), left)
                except asyncio.TimeoutError:
                    break
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode(errors="replace")
                if pid.rstrip("\x00") == name:
                    got = _decode_param(float(m.param_value), int(m.param_type), family)
                    if got == value:
                        return True
    finally:
        link.unwatch(q)
    return False


async def gps_latency(link, family: str) -> float:
    """How much older (s) a GPS_RAW_INT position is than its ``time_usec``.

    ArduPilot stamps the fix with the time its driver parsed it, and the
    position is older by the receiver's latency. Measured on ArduPlane SITL:
    the fixes match GLOBAL_POSITION_INT (whose EKF corrects for the delay)
    0.11 s earlier (mean 0.22 m off, against 2.47 m taken at the stamp, at
    22 m/s), i.e. SIM_GPS1_LAG_MS (100 ms) plus half a 50 Hz loop. So:
    SITL: SIM_GPS1_LAG_MS + half a loop; else GPS1_DELAY_MS (GPS_DELAY_MS)
    when set, the driver's default when 0. PX4: EKF2_GPS_DELAY (0 on the SIH
    build; its untimed fixes, stamped on arrival, matched GLOBAL_POSITION_INT
    best at 0 s). An autopilot that has none of these parameters (the
    in-repo stub) stamps its fixes with their own time: 0.
    """
    if family == "ardupilot":
        # SITL answers the first two at once; only older or real autopilots
        # make this wait for the names they lack
        p = await get_params(link, ["SIM_GPS1_LAG_MS", "SCHED_LOOP_RATE", "SIM_GPS_LAG_MS",
                                    "GPS1_DELAY_MS", "GPS_DELAY_MS"], family,
                             enough=lambda got: "SIM_GPS1_LAG_MS" in got and "SCHED_LOOP_RATE" in got)
        lag = p.get("SIM_GPS1_LAG_MS", p.get("SIM_GPS_LAG_MS", (None, None)))[0]
        if lag is not None:
            loop_hz = p.get("SCHED_LOOP_RATE", (0, None))[0]
            return float(lag) * 1e-3 + (0.5 / loop_hz if loop_hz else 0.0)
        d = p.get("GPS1_DELAY_MS", p.get("GPS_DELAY_MS", (None, None)))[0]
        if d is None:
            return 0.0
        return float(d) * 1e-3 if d else DEFAULT_GPS_LATENCY_S
    if family == "px4":
        d, _ = await get_param(link, "EKF2_GPS_DELAY", family)
        return float(d) * 1e-3 if d else 0.0
    return 0.0


async def prepare_telemetry(link, family: str, decoder, report: dict) -> None:
    """In the background, so that the service starts at once: ask for the
    streams (``report`` is filled in place), read the GPS latency into
    ``decoder.gps_latency_s``, then :func:`keep_streams` until cancelled."""
    # both at once: an autopilot without some of the latency parameters makes
    # their lookup wait ``tries * timeout`` wall seconds (20 sim s at 10x),
    # and streams asked for only after it left the filter on ArduPilot's 1 Hz
    # port defaults that long (a strict stub world: yaw rejected 140 times,
    # 4 position resets, a kidney mapped at 1.7 m mean error). Fixes fused
    # before the latency is known are stamped as if it were 0.
    async def latency():
        decoder.gps_latency_s = await gps_latency(link, family)
        report["gps_latency_s"] = decoder.gps_latency_s
        log.info("GPS latency %.3f s", decoder.gps_latency_s)

    lat = asyncio.ensure_future(latency())
    try:
        report.update(await request_streams(link, family))
        await lat
    finally:
        lat.cancel()
    await keep_streams(link, family, decoder.rates, report)
