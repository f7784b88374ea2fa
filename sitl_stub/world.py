"""World files (TOML, the schema in docs/architecture.md, World files, plus extensions): load and validate.

Every error names the field and the problem, e.g.
``worlds/x.toml: obstacle[2].radius: must be > 0, got -5.0``.

Extensions to that schema (docs/sitl-stub.md) (all optional):

- top level ``seed`` (int): seeds every random draw of the stub (noise, biases).
- ``[vehicle] roll_rate_deg`` (deg/s, default 60), ``wp_radius`` (m, default 30),
  ``loiter_radius`` (m, default 60).
- obstacle shapes ``bean`` (center, radius, dent, width, rotation_deg) and
  ``peanut`` (center, radius, separation, rotation_deg, fillet).
- ``[sensors.imu]`` accel_noise, gyro_noise (1-sigma per sample), accel_bias,
  gyro_bias (1-sigma of the constant bias drawn at start);
  ``[sensors.gps]`` vel_noise, satellites, correlation_s;
  ``[sensors.laser]`` min_range, angle_offset_deg, dropout;
  ``[sensors.attitude]`` rate_hz, noise_deg.
- ``[mission] preload`` (default true): the route is on the autopilot at start.
- ``[faults]`` (see :class:`Faults`).
- a fleet: ``[[vehicle]]`` tables instead of ``[vehicle]`` + ``[mission]``, each
  with ``name``, ``start``, ``heading_deg``, ``altitude`` and ``route`` (ENU m),
  optionally the ``[vehicle]`` fields; an optional ``[fleet]`` table gives the
  fleet's shared defaults (airspeed, max_bank_deg, roll_rate_deg, wp_radius,
  loiter_radius) and ``altitude_separation_m`` (default 20): the vehicles share
  the 2D map, not the air, so two vehicles closer in altitude are refused
  (:func:`fleet_copies` makes N copies of a one-vehicle world, spread round it).

All positions ENU metres about ``origin``; ``*_deg`` angles as docs/architecture.md says.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sitl_stub import shapes as _shapes

__all__ = [
    "WorldError", "World", "VehicleParams", "ImuParams", "GpsParams", "LaserParams",
    "AttitudeParams", "Sensors", "Window", "Faults", "FleetVehicle", "load_world", "parse_world",
    "fleet_copies", "default_world_path", "GRAVITY", "ALTITUDE_SEPARATION_M", "FLEET_COPY_ALT_STEP_M",
]

GRAVITY = 9.80665
#: IMU messages the stub can send (``[sensors.imu] messages``)
IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "RAW_IMU")
#: the start must be at least this far from every obstacle (m)
START_CLEARANCE = 5.0
#: default least altitude difference between two vehicles of a fleet (m): the
#: 2D map is shared, the air is not (``[fleet] altitude_separation_m``)
ALTITUDE_SEPARATION_M = 20.0
#: altitude step between the copies of :func:`fleet_copies` (m)
FLEET_COPY_ALT_STEP_M = 25.0
#: a fleet copy's start is pushed out until this far from every obstacle (m)
FLEET_COPY_START_CLEARANCE_M = 100.0
#: vehicle names: zenoh key chunks and directory names
_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
#: names a vehicle may not take: ``splinegon/fleet/map`` is the fused fleet map
RESERVED_NAMES = frozenset({"fleet"})


class WorldError(ValueError):
    """A world file that cannot be used; the message names the field."""


@dataclass(frozen=True)
class VehicleParams:
    """Fixed-wing parameters. ``start`` ENU m, ``heading`` rad ENU (CCW from east)."""

    start: tuple[float, float]
    heading: float
    airspeed: float = 18.0
    altitude: float = 100.0
    max_bank: float = math.radians(35.0)
    roll_rate: float = math.radians(60.0)
    wp_radius: float = 30.0
    loiter_radius: float = 60.0

    @property
    def min_turn_radius(self) -> float:
        """Air-relative minimum turn radius (m): V^2 / (g tan(max_bank))."""
        return self.airspeed**2 / (GRAVITY * math.tan(self.max_bank))


@dataclass(frozen=True)
class ImuParams:
    """IMU: rate (Hz), white noise per sample and constant-bias 1-sigma (m/s^2, rad/s), messages."""
    rate_hz: float = 100.0
    accel_noise: float = 0.05      # m/s^2, 1-sigma per sample
    gyro_noise: float = 0.002      # rad/s, 1-sigma per sample
    accel_bias: float = 0.1        # m/s^2, 1-sigma of the constant bias
    gyro_bias: float = 0.005       # rad/s, 1-sigma of the constant bias
    #: which IMU messages carry the samples (ArduPilot SITL sends RAW_IMU and SCALED_IMU2/3)
    messages: tuple = ("HIGHRES_IMU",)


@dataclass(frozen=True)
class GpsParams:
    """GPS: rate (Hz), horizontal 1-sigma (m), velocity 1-sigma (m/s), satellites, correlation (s)."""
    rate_hz: float = 5.0
    noise: float = 1.5             # m, 1-sigma horizontal
    vel_noise: float = 0.1         # m/s, 1-sigma per axis
    satellites: int = 12
    correlation_s: float = 0.0     # 0: white; > 0: first-order Gauss-Markov time constant


@dataclass(frozen=True)
class LaserParams:
    """2D laser: rate (Hz), sectors, increment and offset (deg, FRD clockwise), ranges (m), noise (m)."""
    rate_hz: float = 10.0
    sectors: int = 72
    increment_deg: float = 5.0
    max_range: float = 120.0       # m
    min_range: float = 0.2         # m
    noise: float = 0.1             # m, 1-sigma
    angle_offset_deg: float = 0.0  # FRD, clockwise from the nose, of sector 0
    dropout: float = 0.0           # probability that one sector reads "unknown"


@dataclass(frozen=True)
class AttitudeParams:
    """ATTITUDE stream: rate (Hz) and 1-sigma noise (deg) on roll, pitch, yaw."""
    rate_hz: float = 25.0
    noise_deg: float = 0.1


@dataclass(frozen=True)
class Sensors:
    """All sensor parameters of a world."""
    imu: ImuParams = field(default_factory=ImuParams)
    gps: GpsParams = field(default_factory=GpsParams)
    laser: LaserParams = field(default_factory=LaserParams)
    attitude: AttitudeParams = field(default_factory=AttitudeParams)


@dataclass(frozen=True)
class Window:
    """A fault active over sim time [start, start + duration) s."""

    start: float
    duration: float
    offset: tuple[float, float] = (0.0, 0.0)   # ENU m (GPS glitch only)

    def active(self, t: float) -> bool:
        """True at sim time ``t`` (s) inside the window."""
        return self.start <= t < self.start + self.duration


@dataclass(frozen=True)
class Faults:
    """Faults; times are sim seconds, percentages 0..100.

    ``packet_loss``/``corruption`` apply to every endpoint (each message in
    each direction); ``endpoint`` overrides them per endpoint URL with
    ``{"packet_loss": p, "corruption": c}``.
    """

    gps_glitch: Window | None = None
    gps_outage: Window | None = None
    link_cut: Window | None = None
    reboot_at: float | None = None
    reboot_duration: float = 3.0
    packet_loss: float = 0.0
    corruption: float = 0.0
    endpoint: dict = field(default_factory=dict)

    def for_endpoint(self, url: str) -> tuple[float, float]:
        """(packet_loss %, corruption %) for one endpoint URL."""
        e = self.endpoint.get(url, {})
        return float(e.get("packet_loss", self.packet_loss)), float(e.get("corruption", self.corruption))


@dataclass(frozen=True, eq=False)
class FleetVehicle:
    """One vehicle of a fleet world: its ``name`` (the ``<v>`` of its zenoh keys),
    its parameters and its ``route`` (N, 2) ENU m."""

    name: str
    vehicle: VehicleParams
    route: np.ndarray


@dataclass(frozen=True)
class World:
    """A loaded world. ``origin`` (lat deg, lon deg, alt m AMSL); ENU metres elsewhere."""

    name: str
    origin: tuple[float, float, float]
    vehicle: VehicleParams
    wind: tuple[float, float]             # ENU m/s: the velocity of the air
    sensors: Sensors
    route: np.ndarray                     # (N, 2) ENU m
    preload_mission: bool
    shapes: list
    shape_specs: list                     # the obstacle tables as given
    faults: Faults
    seed: int = 1
    source: str = "<world>"
    #: ``[autopilot] ardupilot_strict``: behave as the measured ArduPlane (the default;
    #: false: the lenient stub of docs/ardupilot-vs-stub.md)
    ardupilot_strict: bool = True
    #: a fleet world's vehicles (``[[vehicle]]``), in file order; empty for a
    #: one-vehicle world. ``vehicle`` and ``route`` are then the first one's
    vehicles: tuple = ()
    altitude_separation_m: float = ALTITUDE_SEPARATION_M

    @property
    def is_fleet(self) -> bool:
        """True for a world of ``[[vehicle]]`` tables (even one)."""
        return bool(self.vehicles)

    @property
    def vehicle_names(self) -> list[str]:
        return [v.name for v in self.vehicles]

    def for_vehicle(self, name: str) -> "World":
        """The one-vehicle world one simulator flies: this world with vehicle
        ``name``'s parameters and route, and the seed offset by its index (so
        that no two vehicles draw the same noise). KeyError for an unknown name."""
        for i, fv in enumerate(self.vehicles):
            if fv.name == name:
                return dataclasses.replace(self, vehicle=fv.vehicle, route=fv.route, vehicles=(),
                                           seed=self.seed + i)
        raise KeyError(f"{self.source}: no vehicle named {name!r} (vehicles: {', '.join(self.vehicle_names)})")


def fleet_copies(world: World, n: int, alt_step: float = FLEET_COPY_ALT_STEP_M) -> World:
    """A fleet of ``n`` copies of a one-vehicle ``world``, spread round it.

    Copy k (names ``uav1`` .. ``uavN``) is the vehicle's start, heading and
    route turned by 360 k / n degrees about the centre of the world's
    obstacles (of its route when it has none), so that the copies come at the
    obstacles from different sides; its altitude is the world's plus
    ``k * alt_step`` m. A turned start nearer an obstacle than
    ``FLEET_COPY_START_CLEARANCE_M`` is pushed out from the centre until it is
    not. Deterministic: the same world and ``n`` give the same fleet.
    Raises :class:`WorldError` for a fleet world or ``n`` < 1.
    """
    if world.is_fleet:
        raise WorldError(f"{world.source}: already a fleet world ([[vehicle]]): copies need a one-vehicle world")
    if int(n) != n or n < 1:
        raise WorldError(f"{world.source}: the number of vehicles must be an integer >= 1, got {n!r}")
    if alt_step < world.altitude_separation_m:
        raise WorldError(f"copies' altitude step {alt_step} m is below the separation "
                         f"{world.altitude_separation_m} m")
    from shapely.geometry import Point
    from shapely.ops import unary_union

    polys = [sh.polygon() for sh in world.shapes]
    if polys:
        c = np.asarray(unary_union(polys).centroid.coords[0], float)
    elif len(world.route):
        c = np.asarray(world.route, float).mean(axis=0)
    else:
        c = np.asarray(world.vehicle.start, float)
    v0 = world.vehicle
    out = []
    for k in range(int(n)):
        a = 2.0 * math.pi * k / n
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        start = c + rot @ (np.asarray(v0.start, float) - c)
        route = (np.asarray(world.route, float).reshape(-1, 2) - c) @ rot.T + c
        radial = start - c
        norm = float(np.hypot(*radial))
        u = radial / norm if norm > 1e-9 else np.array([math.cos(a - math.pi / 2), math.sin(a - math.pi / 2)])
        for _ in range(200):
            if all(pg.distance(Point(*start)) >= FLEET_COPY_START_CLEARANCE_M for pg in polys):
                break
            start = start + 10.0 * u
        vp = dataclasses.replace(v0, start=(float(start[0]), float(start[1])), heading=v0.heading + a,
                                 altitude=v0.altitude + k * alt_step)
        out.append(FleetVehicle(f"uav{k + 1}", vp, route))
    return dataclasses.replace(world, vehicle=out[0].vehicle, route=out[0].route, vehicles=tuple(out))


def default_world_path() -> Path:
    """The bundled default world (``sitl_stub/worlds/default.toml``)."""
    return Path(__file__).with_name("worlds") / "default.toml"


def load_world(path) -> World:
    """Read and validate a world TOML file; raises :class:`WorldError`."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise WorldError(f"{p}: cannot read: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise WorldError(f"{p}: not valid TOML: {exc}") from None
    return parse_world(doc, source=str(p))


# -- validation helpers -------------------------------------------------------
class _Ctx:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, problem: str):
        raise WorldError(f"{self.source}: {where}: {problem}")


def _table(ctx, doc, key, where, required=False):
    v = doc.get(key)
    if v is None:
        if required:
            ctx.fail(where, "missing section")
        return {}
    if not isinstance(v, dict):
        ctx.fail(where, f"must be a table, got {type(v).__name__}")
    return v


def _check_keys(ctx, tbl, allowed, where):
    for k in tbl:
        if k not in allowed:
            ctx.fail(f"{where}.{k}" if where else k,
                     f"unknown key (expected one of: {', '.join(sorted(allowed))})")


def _num(ctx, tbl, key, where, default=None, *, positive=False, nonneg=False, lo=None, hi=None):
    if key not in tbl:
        if default is None:
            ctx.fail(f"{where}.{key}", "missing")
        return float(default)
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        ctx.fail(f"{where}.{key}", f"must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        ctx.fail(f"{where}.{key}", f"must be finite, got {v!r}")
    if positive and not v > 0:
        ctx.fail(f"{where}.{key}", f"must be > 0, got {v!r}")
    if nonneg and v < 0:
        ctx.fail(f"{where}.{key}", f"must be >= 0, got {v!r}")
    if lo is not None and v < lo:
        ctx.fail(f"{where}.{key}", f"must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        ctx.fail(f"{where}.{key}", f"must be <= {hi}, got {v!r}")
    return v


def _vec2(ctx, tbl, key, where, default=None):
    if key not in tbl:
        if default is None:
            ctx.fail(f"{where}.{key}", "missing")
        return tuple(default)
    v = tbl[key]
    if (not isinstance(v, list) or len(v) != 2
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v)
            or not all(math.isfinite(a) for a in v)):
        ctx.fail(f"{where}.{key}", f"must be [x, y] (two finite numbers), got {v!r}")
    return (float(v[0]), float(v[1]))


def _points(ctx, v, where, min_len):
    if not isinstance(v, list) or len(v) < min_len:
        ctx.fail(where, f"must be a list of at least {min_len} [x, y] points")
    out = []
    for i, p in enumerate(v):
        if (not isinstance(p, list) or len(p) != 2
                or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in p)
                or not all(math.isfinite(a) for a in p)):
            ctx.fail(f"{where}[{i}]", f"must be [x, y] (two finite numbers), got {p!r}")
        out.append((float(p[0]), float(p[1])))
    return np.asarray(out, float).reshape(-1, 2)


def _window(ctx, tbl, where, with_offset=False):
    allowed = {"start", "duration"} | ({"offset"} if with_offset else set())
    _check_keys(ctx, tbl, allowed, where)
    return Window(_num(ctx, tbl, "start", where, nonneg=True),
                  _num(ctx, tbl, "duration", where, positive=True),
                  _vec2(ctx, tbl, "offset", where, (0.0, 0.0)) if with_offset else (0.0, 0.0))


_SHAPE_KEYS = {
    "circle": {"center", "radius"},
    "ellipse": {"center", "semi_axes", "rotation_deg"},
    "superellipse": {"center", "semi_axes", "exponent", "rotation_deg"},
    "polygon": {"points"},
    "bean": {"center", "radius", "dent", "width", "rotation_deg"},
    "peanut": {"center", "radius", "separation", "rotation_deg", "fillet"},
}


def _shape(ctx, ob, where):
    if not isinstance(ob, dict):
        ctx.fail(where, "must be a table")
    kind = ob.get("shape")
    if kind not in _SHAPE_KEYS:
        ctx.fail(f"{where}.shape", f"unknown shape {kind!r} (expected one of: {', '.join(_SHAPE_KEYS)})")
    _check_keys(ctx, ob, _SHAPE_KEYS[kind] | {"shape", "name"}, where)
    rot = math.radians(_num(ctx, ob, "rotation_deg", where, 0.0)) if "rotation_deg" in _SHAPE_KEYS[kind] else 0.0
    try:
        if kind == "circle":
            return _shapes.make_circle(_vec2(ctx, ob, "center", where),
                                       _num(ctx, ob, "radius", where, positive=True))
        if kind == "ellipse":
            a, b = _vec2(ctx, ob, "semi_axes", where)
            if not (a > 0 and b > 0):
                ctx.fail(f"{where}.semi_axes", f"must both be > 0, got {[a, b]!r}")
            return _shapes.make_ellipse(_vec2(ctx, ob, "center", where), (a, b), rot)
        if kind == "superellipse":
            a, b = _vec2(ctx, ob, "semi_axes", where)
            if not (a > 0 and b > 0):
                ctx.fail(f"{where}.semi_axes", f"must both be > 0, got {[a, b]!r}")
            n = _num(ctx, ob, "exponent", where, positive=True)
            return _shapes.make_superellipse(_vec2(ctx, ob, "center", where), (a, b), n, rot)
        if kind == "bean":
            return _shapes.make_bean(_vec2(ctx, ob, "center", where),
                                     _num(ctx, ob, "radius", where, positive=True),
                                     _num(ctx, ob, "dent", where, 0.35, nonneg=True, hi=0.9),
                                     _num(ctx, ob, "width", where, 0.6, positive=True), rot)
        if kind == "peanut":
            r = _num(ctx, ob, "radius", where, positive=True)
            sep = _num(ctx, ob, "separation", where, positive=True)
            if not sep < 2 * r:
                ctx.fail(f"{where}.separation", f"must be < 2 radius = {2 * r!r} so the circles merge, got {sep!r}")
            fil = _num(ctx, ob, "fillet", where, r / 2, positive=True)
            return _shapes.make_peanut(_vec2(ctx, ob, "center", where), r, sep, rot, fil)
        pts = _points(ctx, ob.get("points"), f"{where}.points", 3)
        return _shapes.make_polygon(pts)
    except WorldError:
        raise
    except ValueError as exc:
        ctx.fail(where, str(exc))


def parse_world(doc: dict, source: str = "<world>") -> World:
    """Validate a parsed TOML document into a :class:`World`; raises :class:`WorldError`."""
    ctx = _Ctx(source)
    _check_keys(ctx, doc, {"name", "seed", "origin", "vehicle", "fleet", "wind", "sensors", "mission",
                           "obstacle", "faults", "autopilot"}, "")
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str):
        ctx.fail("name", f"must be a string, got {name!r}")
    seed = doc.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int):
        ctx.fail("seed", f"must be an integer, got {seed!r}")

    o = _table(ctx, doc, "origin", "origin", required=True)
    _check_keys(ctx, o, {"lat", "lon", "alt"}, "origin")
    origin = (_num(ctx, o, "lat", "origin", lo=-89.0, hi=89.0), _num(ctx, o, "lon", "origin", lo=-180.0, hi=180.0),
              _num(ctx, o, "alt", "origin", 0.0))

    fleet_doc = doc.get("fleet")
    if isinstance(doc.get("vehicle"), list):
        vehicles, separation = _fleet(ctx, doc)
        vehicle = vehicles[0].vehicle
    else:
        if fleet_doc is not None:
            ctx.fail("fleet", "only with [[vehicle]] tables (a fleet world); this file has one [vehicle]")
        v = _table(ctx, doc, "vehicle", "vehicle", required=True)
        _check_keys(ctx, v, _VEHICLE_KEYS, "vehicle")
        vehicle = _vehicle(ctx, v, "vehicle", {})
        vehicles, separation = (), ALTITUDE_SEPARATION_M

    w = _table(ctx, doc, "wind", "wind")
    _check_keys(ctx, w, {"speed", "from_deg"}, "wind")
    ws = _num(ctx, w, "speed", "wind", 0.0, nonneg=True)
    slowest = min([vehicle.airspeed] + [fv.vehicle.airspeed for fv in vehicles])
    if ws >= 0.8 * slowest:
        ctx.fail("wind.speed", f"must be < 0.8 airspeed = {0.8 * slowest:.1f} m/s, got {ws!r}")
    wfrom = math.radians(_num(ctx, w, "from_deg", "wind", 0.0))
    # wind blowing FROM compass bearing b moves air towards b + 180
    wind = (-ws * math.sin(wfrom), -ws * math.cos(wfrom))

    s = _table(ctx, doc, "sensors", "sensors")
    _check_keys(ctx, s, {"imu", "gps", "laser", "attitude"}, "sensors")
    si = _table(ctx, s, "imu", "sensors.imu")
    _check_keys(ctx, si, {"rate_hz", "accel_noise", "gyro_noise", "accel_bias", "gyro_bias", "messages"},
                "sensors.imu")
    msgs = si.get("messages", ["HIGHRES_IMU"])
    if (not isinstance(msgs, list) or not msgs
            or any(not isinstance(x, str) or x not in IMU_MESSAGES for x in msgs)):
        ctx.fail("sensors.imu.messages", f"must be a non-empty list of {', '.join(IMU_MESSAGES)}, got {msgs!r}")
    imu = ImuParams(_num(ctx, si, "rate_hz", "sensors.imu", 100.0, positive=True, hi=1000.0),
                    _num(ctx, si, "accel_noise", "sensors.imu", 0.05, nonneg=True),
                    _num(ctx, si, "gyro_noise", "sensors.imu", 0.002, nonneg=True),
                    _num(ctx, si, "accel_bias", "sensors.imu", 0.1, nonneg=True),
                    _num(ctx, si, "gyro_bias", "sensors.imu", 0.005, nonneg=True),
                    tuple(dict.fromkeys(msgs)))
    sg = _table(ctx, s, "gps", "sensors.gps")
    _check_keys(ctx, sg, {"rate_hz", "noise", "vel_noise", "satellites", "correlation_s"}, "sensors.gps")
    gps = GpsParams(_num(ctx, sg, "rate_hz", "sensors.gps", 5.0, positive=True, hi=imu.rate_hz),
                    _num(ctx, sg, "noise", "sensors.gps", 1.5, nonneg=True),
                    _num(ctx, sg, "vel_noise", "sensors.gps", 0.1, nonneg=True),
                    int(_num(ctx, sg, "satellites", "sensors.gps", 12, lo=0, hi=60)),
                    _num(ctx, sg, "correlation_s", "sensors.gps", 0.0, nonneg=True))
    sl = _table(ctx, s, "laser", "sensors.laser")
    _check_keys(ctx, sl, {"rate_hz", "sectors", "increment_deg", "max_range", "min_range", "noise",
                          "angle_offset_deg", "dropout"}, "sensors.laser")
    sectors = _num(ctx, sl, "sectors", "sensors.laser", 72, lo=1, hi=72)
    if sectors != int(sectors):
        ctx.fail("sensors.laser.sectors", f"must be an integer, got {sectors!r}")
    inc = _num(ctx, sl, "increment_deg", "sensors.laser", 5.0, positive=True)
    if inc * int(sectors) > 360.0 + 1e-9:
        ctx.fail("sensors.laser.increment_deg", f"sectors * increment_deg must be <= 360, got {inc * sectors!r}")
    max_range = _num(ctx, sl, "max_range", "sensors.laser", 120.0, positive=True)
    if max_range * 100 + 1 > 65534:
        ctx.fail("sensors.laser.max_range", f"must be < 655 m (uint16 cm), got {max_range!r}")
    full = abs(inc * sectors - 360.0) < 1e-9
    laser = LaserParams(
        _num(ctx, sl, "rate_hz", "sensors.laser", 10.0, positive=True, hi=imu.rate_hz), int(sectors), inc,
        max_range, _num(ctx, sl, "min_range", "sensors.laser", 0.2, nonneg=True),
        _num(ctx, sl, "noise", "sensors.laser", 0.1, nonneg=True),
        _num(ctx, sl, "angle_offset_deg", "sensors.laser", 0.0 if full else -inc * (sectors - 1) / 2),
        _num(ctx, sl, "dropout", "sensors.laser", 0.0, nonneg=True, hi=1.0))
    sa = _table(ctx, s, "attitude", "sensors.attitude")
    _check_keys(ctx, sa, {"rate_hz", "noise_deg"}, "sensors.attitude")
    att = AttitudeParams(_num(ctx, sa, "rate_hz", "sensors.attitude", 25.0, positive=True, hi=imu.rate_hz),
                         _num(ctx, sa, "noise_deg", "sensors.attitude", 0.1, nonneg=True))

    m = _table(ctx, doc, "mission", "mission")
    _check_keys(ctx, m, {"waypoints", "preload"}, "mission")
    if vehicles and "waypoints" in m:
        ctx.fail("mission.waypoints", "a fleet world gives each [[vehicle]] its own route (vehicle[i].route)")
    route = _points(ctx, m["waypoints"], "mission.waypoints", 1) if "waypoints" in m else np.zeros((0, 2))
    if vehicles:
        route = vehicles[0].route
    preload = m.get("preload", True)
    if not isinstance(preload, bool):
        ctx.fail("mission.preload", f"must be true or false, got {preload!r}")

    obs = doc.get("obstacle", [])
    if not isinstance(obs, list):
        ctx.fail("obstacle", "must be an array of tables ([[obstacle]])")
    shapes = [_shape(ctx, ob, f"obstacle[{i}]") for i, ob in enumerate(obs)]
    polys = [sh.polygon() for sh in shapes]
    from shapely.geometry import Point
    starts = ([(f" of vehicle[{k}] ({fv.name})", fv.vehicle.start) for k, fv in enumerate(vehicles)]
              if vehicles else [("", vehicle.start)])
    for i, pg in enumerate(polys):
        for who, xy in starts:
            if pg.distance(Point(*xy)) < START_CLEARANCE:
                ctx.fail(f"obstacle[{i}]", f"lies under the start position{who} {list(xy)} "
                         f"(closer than {START_CLEARANCE} m)")
        for j in range(i):
            if pg.intersects(polys[j]):
                ctx.fail(f"obstacle[{i}]", f"overlaps obstacle[{j}]")

    faults = _faults(ctx, _table(ctx, doc, "faults", "faults"))
    ap = _table(ctx, doc, "autopilot", "autopilot")
    _check_keys(ctx, ap, {"ardupilot_strict"}, "autopilot")
    strict = ap.get("ardupilot_strict", True)
    if not isinstance(strict, bool):
        ctx.fail("autopilot.ardupilot_strict", f"must be true or false, got {strict!r}")
    return World(name=name, origin=origin, vehicle=vehicle, wind=wind,
                 sensors=Sensors(imu, gps, laser, att), route=route, preload_mission=preload,
                 shapes=shapes, shape_specs=list(obs), faults=faults, seed=seed, source=source,
                 ardupilot_strict=strict, vehicles=tuple(vehicles), altitude_separation_m=separation)


#: the keys of a ``[vehicle]`` table (and of a ``[[vehicle]]`` one, with name and route)
_VEHICLE_KEYS = {"start", "heading_deg", "airspeed", "altitude", "max_bank_deg", "roll_rate_deg",
                 "wp_radius", "loiter_radius"}
#: the ``[vehicle]`` keys a ``[fleet]`` table may give every vehicle
_SHARED_KEYS = {"airspeed", "max_bank_deg", "roll_rate_deg", "wp_radius", "loiter_radius"}


def _vehicle(ctx, v, where, shared) -> VehicleParams:
    """A :class:`VehicleParams` from a vehicle table; a key it lacks comes from
    ``shared`` (a ``[fleet]`` table), then from the defaults."""
    def num(key, default, **kw):
        if key not in v and key in shared:
            return _num(ctx, shared, key, "fleet", default, **kw)
        return _num(ctx, v, key, where, default, **kw)

    bank = num("max_bank_deg", 35.0, positive=True)
    if bank >= 80:
        ctx.fail(f"{where}.max_bank_deg" if "max_bank_deg" in v or "max_bank_deg" not in shared
                 else "fleet.max_bank_deg", f"must be < 80, got {bank!r}")
    vehicle = VehicleParams(
        start=_vec2(ctx, v, "start", where),
        heading=math.radians(90.0 - _num(ctx, v, "heading_deg", where, 0.0)),
        airspeed=num("airspeed", 18.0, positive=True),
        altitude=_num(ctx, v, "altitude", where, 100.0),
        max_bank=math.radians(bank),
        roll_rate=math.radians(num("roll_rate_deg", 60.0, positive=True)),
        wp_radius=num("wp_radius", 30.0, positive=True),
        loiter_radius=num("loiter_radius", 60.0, positive=True),
    )
    if vehicle.loiter_radius < vehicle.min_turn_radius:
        ctx.fail(f"{where}.loiter_radius", f"must be >= the minimum turn radius "
                 f"{vehicle.min_turn_radius:.1f} m, got {vehicle.loiter_radius!r}")
    return vehicle


def _fleet(ctx, doc) -> tuple[list, float]:
    """The ``[[vehicle]]`` tables of a fleet world and its altitude separation (m)."""
    f = _table(ctx, doc, "fleet", "fleet")
    _check_keys(ctx, f, _SHARED_KEYS | {"altitude_separation_m"}, "fleet")
    separation = _num(ctx, f, "altitude_separation_m", "fleet", ALTITUDE_SEPARATION_M, nonneg=True)
    tables = doc["vehicle"]
    if not tables:
        ctx.fail("vehicle", "an empty [[vehicle]] array: give at least one vehicle")
    out: list[FleetVehicle] = []
    for k, v in enumerate(tables):
        where = f"vehicle[{k}]"
        if not isinstance(v, dict):
            ctx.fail(where, "must be a table")
        _check_keys(ctx, v, _VEHICLE_KEYS | {"name", "route"}, where)
        for key in ("name", "start", "altitude", "route"):
            if key not in v:
                ctx.fail(f"{where}.{key}", "missing (every [[vehicle]] has a name, a start, an altitude "
                         "and a route)")
        name = v["name"]
        if not isinstance(name, str) or not _NAME_RE.match(name):
            ctx.fail(f"{where}.name", f"must be 1-32 letters, digits, '_' or '-' (a zenoh key chunk), "
                     f"got {name!r}")
        if name in RESERVED_NAMES:
            ctx.fail(f"{where}.name", f"{name!r} is reserved (splinegon/{name}/map is the fused fleet map)")
        for j, other in enumerate(out):
            if other.name == name:
                ctx.fail(f"{where}.name", f"{name!r} is already the name of vehicle[{j}]: names must differ")
        params = _vehicle(ctx, v, where, f)
        for j, other in enumerate(out):
            if abs(other.vehicle.altitude - params.altitude) < separation:
                ctx.fail(f"{where}.altitude", f"{params.altitude:g} m is within {separation:g} m of "
                         f"vehicle[{j}] ({other.name}) at {other.vehicle.altitude:g} m: vehicles are "
                         f"separated by altitude (fleet.altitude_separation_m)")
        route = _points(ctx, v["route"], f"{where}.route", 1)
        out.append(FleetVehicle(name, params, route))
    return out, separation


def _faults(ctx, f) -> Faults:
    _check_keys(ctx, f, {"gps_glitch", "gps_outage", "link_cut", "reboot", "packet_loss", "corruption",
                         "endpoint"}, "faults")
    kw = {}
    for key, off in (("gps_glitch", True), ("gps_outage", False), ("link_cut", False)):
        if key in f:
            kw[key] = _window(ctx, _table(ctx, f, key, f"faults.{key}"), f"faults.{key}", off)
    if "reboot" in f:
        r = _table(ctx, f, "reboot", "faults.reboot")
        _check_keys(ctx, r, {"at", "duration"}, "faults.reboot")
        kw["reboot_at"] = _num(ctx, r, "at", "faults.reboot", nonneg=True)
        kw["reboot_duration"] = _num(ctx, r, "duration", "faults.reboot", 3.0, positive=True)
    kw["packet_loss"] = _num(ctx, f, "packet_loss", "faults", 0.0, nonneg=True, hi=100.0)
    kw["corruption"] = _num(ctx, f, "corruption", "faults", 0.0, nonneg=True, hi=100.0)
    eps = _table(ctx, f, "endpoint", "faults.endpoint")
    out = {}
    for url, e in eps.items():
        where = f"faults.endpoint.{url!r}"
        if not isinstance(e, dict):
            ctx.fail(where, "must be a table")
        _check_keys(ctx, e, {"packet_loss", "corruption"}, where)
        out[url] = {k: _num(ctx, e, k, where, nonneg=True, hi=100.0) for k in ("packet_loss", "corruption")
                    if k in e}
    kw["endpoint"] = out
    return Faults(**kw)
