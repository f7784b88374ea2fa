"""The GPS/INS extended Kalman filter (paper section III), 2D at constant altitude.

State (ENU, SI units), index in brackets::

    [0] x, [1] y        position, m (east, north of the map origin)
    [2] vx, [3] vy      ground velocity, m/s
    [4] psi             heading, rad counter-clockwise from east
    [5] bgy, [6] bgz    gyro biases, body FRD y and z, rad/s
    [7] bax, [8] bay, [9] baz   accelerometer biases, body FRD, m/s^2
    [10] bpsi           offset of the autopilot's yaw (ATTITUDE) from the true
                        heading, rad: a magnetometer's error, slowly varying

The biases live in the body frame, where the sensor has them: levelled in a
bank, the z accelerometer bias leaks into the horizontal and the y gyro bias
into the yaw rate. A model with horizontal-only biases (tried first) was
over-confident by a factor of ~2 in position after a 30 s GPS outage in
turns, for exactly that reason.

The paper describes its EKF in prose and a block diagram only (section III,
fig. 5: GPS aiding an INS, explicit bounds on the position); the equations
below are numbered (E1)-(E4) here for want of paper numbers.

Prediction (the paper's INS mechanisation in the plane): each IMU sample's
body FRD specific force is levelled with the autopilot's roll and pitch
(ATTITUDE, extrapolated between messages with the body rates), so that in a
banked, coordinated turn gravity and the centripetal acceleration separate
as they do in a real IMU:

    (u_x, u_y, .) = Ry(theta) Rx(phi) (f_frd - b_a)                    (E1)
    a_E = cos(psi) u_x + sin(psi) u_y
    a_N = sin(psi) u_x - cos(psi) u_y                                  (E2)
    psi' = -((q - bgy) sin(phi) + (r - bgz) cos(phi)) / cos(theta)     (E3)
    p' = v,  v' = a,  biases: random walks                             (E4)

The mean is integrated at the IMU rate in scalar Python; the covariance is
propagated by filterpy's ``ExtendedKalmanFilter.predict`` every
``COV_STEPS`` IMU samples with the Jacobian of (E2)-(E4) over the batch
(PX4's EKF2 likewise predicts the covariance below the IMU rate). Why,
measured by ``bench/bench_replay.py`` on this machine: with the covariance
propagated at every IMU sample (building F and Q, filterpy's predict of
F P F' + Q with its two copies, the history record) one IMU step costs
~35 us; with ``COV_STEPS`` = 10 it costs ~3-5 us, which is what lets the
live service run at 20-50x real time on a 100 Hz IMU and replay stay
within reach of pymavlink's own decoding.

Updates, through filterpy's ``ExtendedKalmanFilter.update`` (Joseph form):
GPS position (with the fix's own time: h(x) = p - v dt), GPS velocity
(ground speed and course), and the autopilot's yaw (ATTITUDE) at most every
``YAW_FUSE_INTERVAL_S`` (its errors are correlated in time). Each innovation
y with covariance S = H P H' + R is gated before fusion on its normalised
innovation squared NIS = y' S^-1 y < ``GATE_SIGMA``^2 (5 sigma, as EKF2 and
EKF3 gate GPS); a run of position rejections longer than
``GPS_RESET_AFTER_S`` resets the position to GPS (EKF3's behaviour) and says
so as an event. Without GPS it dead-reckons and the covariance grows.

The 99 % position region is the circle of radius
``bound_m = sqrt(chi2_2(0.99) * lambda_max(P_xy))``, which contains the
99 % confidence ellipse.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from service.navigation.samples import AttitudeSample, ImuSample

__all__ = ["EkfConfig", "GpsEkf", "Pose", "CHI2_2DOF_99", "GATE_SIGMA"]

NX = 11
IX, IY, IVX, IVY, IPSI, IBGY, IBGZ, IBAX, IBAY, IBAZ, IBPSI = range(NX)
#: chi-square quantile, 2 degrees of freedom, p = 0.99
CHI2_2DOF_99 = 9.21034037197618
#: innovation gate in standard deviations (NIS < GATE_SIGMA^2)
GATE_SIGMA = 5.0
#: IMU samples per covariance propagation (10 Hz at a 100 Hz IMU; the heading
#: turns by at most ~0.05 rad in a batch, so a first-order F over it is enough)
COV_STEPS = 10
#: an IMU step longer than this is a gap (counted), s
IMU_GAP_S = 0.1
#: an IMU step longer than this is an outage (a link cut, a stalled autopilot):
#: the motion over it is unknown, so it is not integrated from one sample, s
IMU_OUTAGE_S = 1.0
#: ... or this many of the IMU's own intervals, whichever is longer (a log
#: streamed at a low rate, e.g. 1-2 Hz RAW_IMU over telemetry, has gaps of
#: its own that are not outages)
OUTAGE_INTERVALS = 5.0
#: smoothing of the IMU interval behind OUTAGE_INTERVALS (per sample)
IMU_INTERVAL_ALPHA = 0.05
#: the fastest heading change a fixed wing makes while the IMU is silent,
#: rad/s; it sets how far the covariance grows over the silence. Measured
#: before: a 10 s cut in the e2e world integrated one gyro sample over 10 s,
#: the EKF claimed 9 m while 100 m off, rejected the GPS as a glitch for 5 s
#: and the scans of those 5 s made a phantom obstacle. Measured against
#: ArduPlane at 5x (2026-12-17): ArduPlane slows its streams while it receives
#: a mission and once went silent for 0.62 s on a roll-in to 56 deg of bank,
#: turning 0.57 rad meanwhile (0.92 rad/s); the state coasted straight with an
#: unwidened covariance, GPS position, velocity and yaw all failed their gates
#: and the position ran 13.5 m off (EKF within its bound 95 % of that flight)
OUTAGE_TURN_RATE = 1.0
#: an IMU silence longer than this, or this many of the IMU's own intervals,
#: widens the covariance by what a turn may have done over it (s): the
#: 0.1 s steps of a stream slowed to 10 Hz are integrated as they are
GAP_WIDEN_S = 0.15
GAP_WIDEN_INTERVALS = 2.5
#: over a silence shorter than an outage the last rates stand (integrated, or
#: coasted with the turn under way counted as unknown); what is unknown is how
#: the turn rate changed meanwhile: up to this, rad/s^2 (ArduPlane's roll-in
#: above: 0.12 to about 0.9 rad/s in 0.6 s, 1.3 rad/s^2). Spread as the whole
#: w dt, the stub's own 0.1-0.3 s gaps at 10x (57 in one flight) each widened
#: the heading to 0.1 rad and cost the long-range returns that followed: three
#: world-suite worlds fell inside the margin
TURN_RATE_CHANGE = 3.0
#: no IMU sample this long before a GPS fix: the state coasts to it at constant velocity, s
IMU_STALE_S = 0.25
#: ATTITUDE older than this is not used to level the IMU, s
ATTITUDE_STALE_S = 1.0
#: GPS older than the state by more than this is dropped as late, s
GPS_MAX_AGE_S = 0.5
#: a run of position rejections this long resets the position to GPS, s (EKF3)
GPS_RESET_AFTER_S = 5.0
#: the GPS's reported accuracy is floored at ArduPilot EKF3's defaults
#: (EK3_POSNE_M_NSE 0.5 m, EK3_VELNE_M_NSE 0.3 m/s): ArduPlane SITL reports
#: h_acc 0.3 m, and its own position (the reference the figures use) then sat
#: 0.4-0.6 m from ours for seconds with our bound under 0.45 m
GPS_POS_NOISE_FLOOR_M = 0.5
GPS_VEL_NOISE_FLOOR_MS = 0.3
#: GPS position and Doppler velocity both rejected for this long: it is the
#: state, not the GPS, that is wrong (a glitch moves the position, not the
#: Doppler velocity with it), and both are reset to GPS, s. Seen against
#: ArduPlane at 5x: a hard turn coasted through an IMU gap put the velocity
#: 6 m/s off; with both gates failing, the position ran 29 m from the truth
#: before the 5 s reset.
GPS_JOINT_RESET_AFTER_S = 1.0
#: no GPS fused for this long: dead reckoning (event), s ...
GPS_LOST_S = 1.0
#: ... or this many of the GPS's own intervals, whichever is longer: a 1 Hz
#: GPS_RAW_INT (ArduPilot's default stream rate) is not lost between fixes
#: (measured before: gps_lost and gps_recovered alternated every second)
GPS_LOST_INTERVALS = 2.5
#: fuse the autopilot's yaw at most this often, s
YAW_FUSE_INTERVAL_S = 0.5
#: an ATTITUDE this close to the state time may ride along a GPS update, s
ATTITUDE_FRESH_S = 0.1
#: GPS course is meaningless below this ground speed, m/s
MIN_COURSE_SPEED = 1.0
#: pose history kept for pose_at, s
HISTORY_S = 20.0
#: pose_at may extrapolate this far beyond the newest state, s, or two of the
#: IMU's intervals when that is longer: a scan may arrive just before the IMU
#: sample of its own instant (ArduPilot sends ATTITUDE, then the proxy's scan,
#: then RAW_IMU), one IMU interval ahead of the state
MAX_EXTRAPOLATE_S = 0.25
MAX_EXTRAPOLATE_INTERVALS = 2.0
#: GPS quality thresholds for the flags (m, count)
GOOD_H_ACC_M = 5.0
GOOD_SATELLITES = 6


def _wrap(a: float) -> float:
    return math.remainder(a, 2.0 * math.pi)


def _wrap_residual(a, b):
    return np.array([_wrap(float(a[0]) - float(b[0]))])


def _s2(P, ix, iy, c: float):
    """H P H' for the 2 rows h_x = e_ix[0] + c e_ix[1], h_y = e_iy[0] + c e_iy[1]
    (a selection, or position minus ``c``-scaled velocity): (Sxx, Sxy, Syy)."""
    def h(i, j):
        v = P[i[0]][j[0]]
        if len(i) > 1:
            v += c * (P[i[1]][j[0]] + P[i[0]][j[1]]) + c * c * P[i[1]][j[1]]
        return v
    return h(ix, ix), h(ix, iy), h(iy, iy)


def _wrap_last(a, b):
    """Residual of a stacked measurement whose last row is an angle."""
    d = a - b
    d[-1] = _wrap(float(d[-1]))
    return d


@dataclass(frozen=True)
class EkfConfig:
    """Sensor noise model (1-sigma). Densities are per sqrt(Hz).

    Defaults: a MEMS IMU on a small fixed-wing (vibration included) and an
    autopilot attitude estimate good to a few tenths of a degree in roll and
    pitch and a degree or two in yaw.
    """

    #: accelerometer white noise density, m/s^2/sqrt(Hz)
    accel_noise: float = 0.006
    #: gyro white noise density, rad/s/sqrt(Hz)
    gyro_noise: float = 3e-4
    #: roll/pitch error of ATTITUDE, rad, and its correlation time, s: it tilts
    #: the levelled specific force by |f| * error (E1)
    level_error: float = 0.004
    level_error_tau: float = 0.04
    #: bias random walks: gyro rad/s/sqrt(s), accel m/s^2/sqrt(s). The accel
    #: walk also carries the slow part of ATTITUDE's tilt error, which levels
    #: the IMU and so reads as a body accel bias of g times the error: on
    #: ArduPlane SITL its pitch is off by 0.003 rad (sd) with a correlation of
    #: seconds (0.6 at 1-2 s against SIMSTATE), and a filter that took the bias
    #: as near constant (2e-4) ran 0.45 m from the GPS along track on a straight
    #: with its bound at 0.42 m (bench/RESULTS.md, EKF against ArduPlane)
    gyro_bias_walk: float = 2e-5
    accel_bias_walk: float = 3e-3
    #: initial bias uncertainty: gyro rad/s, accel m/s^2
    gyro_bias_init: float = 0.01
    accel_bias_init: float = 0.2
    #: yaw of ATTITUDE as a measurement: white noise, rad (None: never fuse it) ...
    yaw_sigma: float | None = 0.03
    #: ... plus an offset (state IBPSI): initial 1-sigma rad (2 deg, a calibrated
    #: compass) and random walk rad/sqrt(s). Without it a 3.4 deg magnetometer error
    #: rotated the map about the vehicle and the bean's bound covered 76 % of its
    #: boundary (loggen yaw_offset=0.06; with it: 100 %, offset learnt to 0.003 rad)
    yaw_offset_init: float = 0.035
    yaw_offset_walk: float = 1e-3
    #: heading uncertainty when initialised from GPS course, rad
    course_init_sigma: float = 0.3
    #: accel noise density when no ATTITUDE levels the IMU, m/s^2/sqrt(Hz)
    unlevelled_accel_noise: float = 1.0


@dataclass(frozen=True)
class Pose:
    """Estimated pose at time ``t`` (s): ENU position m, velocity m/s, heading rad.

    ``cov`` (2, 2) m^2 position covariance; ``heading_var`` rad^2;
    ``cov_pos_heading`` (2,) m rad cross-covariance of position and heading.
    """

    t: float
    x: float
    y: float
    heading: float
    vx: float
    vy: float
    cov: np.ndarray
    heading_var: float
    cov_pos_heading: np.ndarray

    @property
    def bound_m(self) -> float:
        """Radius (m) of the circle holding the 99 % position region."""
        return region_radius(self.cov)


def region_radius(cov: np.ndarray) -> float:
    """99 % position region radius (m) of a (2, 2) ENU covariance (m^2)."""
    a, b, c = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
    lmax = 0.5 * (a + c) + math.sqrt(max(0.25 * (a - c) ** 2 + b * b, 0.0))
    return math.sqrt(CHI2_2DOF_99 * max(lmax, 0.0))


class _Filter(ExtendedKalmanFilter):
    """filterpy's EKF with the mean integrated outside (at the IMU rate)."""

    def predict_x(self, u=0):
        pass


class GpsEkf:
    """The GPS/INS EKF. Pure: samples in (their own times), estimates out.

    Feed ``imu(ImuSample)``, ``attitude(AttitudeSample)`` and
    ``gps(t, pos_enu, vel_enu, h_acc, v_acc, fix_ok, satellites)`` in any
    order; it is initialised by the first good GPS fix. ``events`` collects
    dicts ``{t, kind, ...}``; ``counters`` the fused / rejected / dropped
    counts per sensor; ``status()`` the estimator_status-like view.
    """

    def __init__(self, config: EkfConfig | None = None, max_innovations: int | None = None) -> None:
        """``max_innovations``: keep only the newest this many innovation records
        (a long-running service); None keeps all (replay writes them)."""
        self.cfg = config or EkfConfig()
        c = self.cfg
        self._q_acc = c.accel_noise ** 2
        self._q_gyro = c.gyro_noise ** 2
        self._q_bg = c.gyro_bias_walk ** 2
        self._q_ba = c.accel_bias_walk ** 2
        self._q_bpsi = c.yaw_offset_walk ** 2
        self._q_level_per_g2 = c.level_error ** 2 * c.level_error_tau
        self.f = _Filter(dim_x=NX, dim_z=2)
        self.f.x = np.zeros(NX)
        self.initialized = False
        self.counters: Counter = Counter()
        self.events: list[dict] = []
        #: (t, sensor, nis, test_ratio, fused) for every gated innovation
        self.innovations = deque(maxlen=max_innovations)
        self._nis_sum: Counter = Counter()
        self.last_innovation: dict[str, list[float]] = {}
        self.last_test_ratio: dict[str, float] = {}
        self._t = -math.inf          # time of the mean
        self._imu_t = -math.inf      # time of the last IMU sample
        self._imu_dt = 0.0           # the IMU's typical interval (smoothed), s
        self._s = [0.0] * NX         # the mean, as floats
        self._att: AttitudeSample | None = None
        #: batch sums for the covariance step: dt, u_x dt, u_y dt, levelling terms dt
        self._acc = [0.0] * 10
        self._acc_n = 0
        self._acc_unlevelled = 0.0
        #: integration error of the batch: heading rad^2, velocity (m/s)^2 per axis
        self._acc_int_psi = 0.0
        self._acc_int_v = 0.0
        #: (heading rate, levelled u_x, u_y) of the last IMU sample integrated
        self._prev_imu = None
        #: the newest ENU acceleration (m/s^2), to carry a late GPS velocity to now
        self._a_enu = (0.0, 0.0)
        #: the newest heading rate (rad/s), to carry ATTITUDE's yaw to the state time
        self._rate = 0.0
        self._hist_t: list[float] = []
        self._hist: list[tuple] = []
        self._last_gps_t = -math.inf
        self._gps_dt = 0.0           # the GPS's typical interval (smoothed), s
        self._last_pos_fused_t = -math.inf
        self._reject_since: float | None = None
        self._vel_reject_since: float | None = None
        self._last_yaw_fused_t = -math.inf
        self._dead_reckoning = False
        self._gps_quality = {"fix_ok": False, "h_acc_ok": False, "sats_ok": False}
        self._last_h_acc = math.nan
        #: a silence widened the heading: the next ATTITUDE's yaw is fused at once
        self._yaw_due = False

    # ------------------------------------------------------------------
    # prediction
    # ------------------------------------------------------------------
    def attitude(self, s: AttitudeSample) -> None:
        """Take the autopilot's roll/pitch (to level the IMU) and yaw (a measurement)."""
        a = self._att
        if a is not None and s.t <= a.t:
            self.counters["attitude:late"] += 1
            return
        self._att = s
        yaw_sigma = self.cfg.yaw_sigma
        # with GPS, the yaw rides along in the GPS fix's update (one filterpy call);
        # dead reckoning, it is fused on its own; after a widened silence at
        # once (the heading's widened spread would otherwise drop every return
        # beyond a few tens of metres until the next GPS fix carries the yaw)
        if (self.initialized and yaw_sigma is not None and abs(s.t - self._t) <= GPS_MAX_AGE_S
                and (self._yaw_due or (self._dead_reckoning
                                       and s.t - self._last_yaw_fused_t >= YAW_FUSE_INTERVAL_S))):
            self._yaw_due = False
            self._fuse_yaw(s.t, s.yaw, yaw_sigma)

    def imu(self, s: ImuSample) -> None:
        """Propagate the mean with one IMU sample (body FRD, m/s^2 and rad/s)."""
        t = s.t
        last = self._imu_t
        if t <= last:
            self.counters["imu:late" if t < last else "imu:duplicate"] += 1
            return
        ax, ay, az = s.accel_frd.tolist()
        gx, gy, gz = s.gyro_frd.tolist()
        self._imu_t = t
        step = t - last          # inf for the first sample
        d = self._imu_dt
        if d == 0.0:
            if step != math.inf:
                self._imu_dt = step
        elif step <= IMU_OUTAGE_S or step <= OUTAGE_INTERVALS * d:
            self._imu_dt = d + IMU_INTERVAL_ALPHA * (step - d)
        if not self.initialized:
            return
        dt = t - self._t
        if dt <= 0.0:
            return
        if dt > IMU_GAP_S:
            self.counters["imu:gap"] += 1
            if dt > self._outage_s():
                self._outage(t)
                return
            if dt > self._gap_widen_s():
                # this sample's rates stand for the whole silence: how the
                # turn rate changed meanwhile is unknown
                self._flush()
                self._widen(dt, self._silence_turn(dt, coasted=False))
        st = self._s
        psi = st[4]
        att = self._att
        if att is None or t - att.t > ATTITUDE_STALE_S:
            # no attitude to level with: the specific force is unusable (its
            # horizontal part hides in the unknown bank; large noise instead), the
            # yaw rate is taken as if level
            self.counters["imu:unlevelled"] += 1
            self._acc_unlevelled += dt
            ux = uy = 0.0
            rate = -(gz - st[6])
            cphi, sphi, cth, sth = 1.0, 0.0, 1.0, 0.0
        else:
            phi, th = att.roll, att.pitch
            da = t - att.t
            if da != 0.0:
                # Euler-angle rates from body rates, to extrapolate between ATTITUDEs
                sp, cp = math.sin(phi), math.cos(phi)
                phi += (gx + (gy * sp + gz * cp) * math.tan(th)) * da
                th += (gy * cp - gz * sp) * da
            cphi, sphi, cth, sth = math.cos(phi), math.sin(phi), math.cos(th), math.sin(th)
            ax -= st[7]
            ay -= st[8]
            az -= st[9]
            uy = cphi * ay - sphi * az                                   # (E1)
            ux = cth * ax + sth * (sphi * ay + cphi * az)
            rate = -((gy - st[5]) * sphi + (gz - st[6]) * cphi) / cth    # (E3)
        prev = self._prev_imu
        self._prev_imu = (rate, ux, uy)
        rate_now = rate
        if prev is not None and dt <= IMU_GAP_S * 2.5:
            # the trapezoid over the step: at a 10-40 Hz IMU (ArduPilot's streams)
            # the rates change within one interval. Measured on ArduPlane SITL:
            # streams thinned to 10 Hz in a roll reversal, one sample's rate held
            # over 0.1 s turned the heading 3 deg off while P claimed 0.13 deg.
            # What the trapezoid may still miss goes into the covariance (a
            # uniform spread over the change within the step).
            r0, ux0, uy0 = prev
            self._acc_int_psi += (rate - r0) ** 2 * dt * dt / 2.0
            self._acc_int_v += ((ux - ux0) ** 2 + (uy - uy0) ** 2) * dt * dt / 4.0
            rate = 0.5 * (r0 + rate)
            ux = 0.5 * (ux0 + ux)
            uy = 0.5 * (uy0 + uy)
        pm = psi + 0.5 * rate * dt
        c, sn = math.cos(pm), math.sin(pm)
        aE = c * ux + sn * uy                                            # (E2)
        aN = sn * ux - c * uy
        vx, vy = st[2], st[3]
        h = 0.5 * dt * dt
        st[0] += vx * dt + aE * h                                        # (E4)
        st[1] += vy * dt + aN * h
        st[2] = vx + aE * dt
        st[3] = vy + aN * dt
        psi += rate * dt
        if psi > math.pi:
            psi -= 2.0 * math.pi
        elif psi < -math.pi:
            psi += 2.0 * math.pi
        st[4] = psi
        self._t = t
        self._a_enu = (aE, aN)
        self._rate = rate_now
        acc = self._acc
        acc[0] += dt
        acc[1] += ux * dt
        acc[2] += uy * dt
        acc[3] += sphi * dt
        acc[4] += cphi * dt
        acc[5] += cth * dt
        acc[6] += sth * sphi * dt
        acc[7] += sth * cphi * dt
        acc[8] += sphi / cth * dt
        acc[9] += cphi / cth * dt
        self._acc_n += 1
        if self._acc_n >= COV_STEPS:
            self._flush()

    def _coast_to(self, t: float) -> None:
        """Propagate at constant velocity to ``t`` (no IMU): mean and covariance."""
        dt = t - self._t
        if dt <= 0.0:
            return
        self._flush()
        st = self._s
        st[0] += st[2] * dt
        st[1] += st[3] * dt
        self._t = t
        self._acc = [dt, 0.0, 0.0, 0.0, dt, dt, 0.0, 0.0, 0.0, dt]
        self._acc_unlevelled = dt
        self._prev_imu = None
        self._acc_n = 1
        self._flush()
        self.counters["imu:coast"] += 1

    def _gps_lost_s(self) -> float:
        return max(GPS_LOST_S, GPS_LOST_INTERVALS * self._gps_dt)

    def _gap_widen_s(self) -> float:
        """The IMU silence (s) beyond which the covariance is widened for it."""
        return max(GAP_WIDEN_S, GAP_WIDEN_INTERVALS * self._imu_dt)

    def _widen(self, dt: float, turn: float) -> None:
        """Grow the covariance by what the vehicle may have done in ``dt`` s
        unobserved by the IMU, its heading turned by up to ``turn`` rad from
        what the state assumed.

        That turn moves the vehicle up to d = v dt min(1, turn / 2) off the
        assumed track and turns its velocity by up to v min(1, turn). Each is
        added as the variance of a uniform spread (x^2 / 3), so the next GPS
        fix passes its gate and re-anchors the state.
        """
        st = self._s
        v = math.hypot(st[2], st[3])
        d = v * dt * min(1.0, 0.5 * turn)
        dv = v * min(1.0, turn)
        P = self.f.P
        P[IX, IX] += d * d / 3.0
        P[IY, IY] += d * d / 3.0
        P[IVX, IVX] += dv * dv / 3.0
        P[IVY, IVY] += dv * dv / 3.0
        P[IPSI, IPSI] = min(P[IPSI, IPSI] + turn * turn / 3.0, math.pi ** 2 / 3.0)
        self.counters["imu:widened"] += 1
        self._yaw_due = True

    def _silence_turn(self, dt: float, coasted: bool) -> float:
        """rad the heading may have turned over an IMU silence of ``dt`` s beyond
        what the state assumed: the turn rate may change by up to
        TURN_RATE_CHANGE rad/s^2 meanwhile, and a coast at constant velocity
        (``coasted``) also misses the turn that was under way."""
        change = 0.5 * TURN_RATE_CHANGE * dt * dt
        known = abs(self._rate) * dt if coasted else 0.0
        return min(OUTAGE_TURN_RATE * dt, known + change)

    def _outage_s(self) -> float:
        """The IMU gap (s) beyond which the motion over it counts as unknown."""
        return max(IMU_OUTAGE_S, OUTAGE_INTERVALS * self._imu_dt)

    def _outage(self, t: float) -> None:
        """No IMU from the state time to ``t``: coast there at constant velocity and
        widen the covariance by what the vehicle may have done meanwhile
        (:meth:`_widen`); no scan is mapped until a GPS fix has re-anchored it."""
        dt = t - self._t
        self._coast_to(t)
        self._prev_imu = None
        self._widen(dt, OUTAGE_TURN_RATE * dt)
        self._reject_since = None
        self.counters["imu:outage"] += 1
        self.events.append({"t": t, "kind": "imu_outage", "gap_s": dt})
        self._record()

    def _flush(self) -> None:
        """Propagate the covariance over the accumulated IMU batch (filterpy predict).

        The Jacobian of (E1)-(E4) uses the batch means of the levelled
        specific force and of the levelling terms.
        """
        acc = self._acc
        dt = acc[0]
        if dt <= 0.0:
            self._record()
            return
        k = 1.0 / dt
        ux, uy, sphi, cphi, cth, ssp, scp, kgy, kgz = (v * k for v in acc[1:10])
        st = self._s
        psi = st[4]
        c, s = math.cos(psi), math.sin(psi)
        jE = -s * ux + c * uy       # d a_E / d psi
        jN = c * ux + s * uy        # d a_N / d psi
        h = 0.5 * dt * dt
        F = np.eye(NX)
        F[0, 2] = F[1, 3] = dt
        F[2, 4] = jE * dt
        F[3, 4] = jN * dt
        F[0, 4] = jE * h
        F[1, 4] = jN * h
        # gyro biases: d psi' / d bgy = sin(phi)/cos(theta), d psi' / d bgz = cos(phi)/cos(theta)
        F[4, 5] = kgy * dt
        F[4, 6] = kgz * dt
        F[2, 5] = jE * kgy * h
        F[3, 5] = jN * kgy * h
        F[2, 6] = jE * kgz * h
        F[3, 6] = jN * kgz * h
        # accel biases: d u / d b_a = -(levelling rows), then rotated to ENU (E2)
        lx = (cth, ssp, scp)
        ly = (0.0, cphi, -sphi)
        for j in range(3):
            dE = -(c * lx[j] + s * ly[j])
            dN = -(s * lx[j] - c * ly[j])
            F[2, 7 + j] = dE * dt
            F[3, 7 + j] = dN * dt
            F[0, 7 + j] = dE * h
            F[1, 7 + j] = dN * h
        fh2 = ux * ux + uy * uy + 96.17  # |f|^2 incl. gravity, for the levelling error
        qa = self._q_acc + self._q_level_per_g2 * fh2
        if self._acc_unlevelled > 0.0:
            qa += self.cfg.unlevelled_accel_noise ** 2 * self._acc_unlevelled / dt
        Q = np.zeros((NX, NX))
        qv = qa * dt
        qp = qa * dt ** 3 / 3.0
        qpv = qa * h
        Q[0, 0] = Q[1, 1] = qp
        Q[2, 2] = Q[3, 3] = qv
        Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = qpv
        Q[4, 4] = self._q_gyro * dt + self._acc_int_psi
        Q[2, 2] += self._acc_int_v
        Q[3, 3] += self._acc_int_v
        Q[5, 5] = Q[6, 6] = self._q_bg * dt
        Q[7, 7] = Q[8, 8] = Q[9, 9] = self._q_ba * dt
        Q[10, 10] = self._q_bpsi * dt
        f = self.f
        f.F = F
        f.Q = Q
        f.predict()
        self._acc = [0.0] * 10
        self._acc_unlevelled = 0.0
        self._acc_int_psi = 0.0
        self._acc_int_v = 0.0
        self._acc_n = 0
        self._record()
        if not self._dead_reckoning and self._t - self._last_pos_fused_t > self._gps_lost_s():
            self._dead_reckoning = True
            self.events.append({"t": self._t, "kind": "gps_lost",
                                "since": self._last_pos_fused_t})

    def _record(self) -> None:
        st = self._s
        P = self.f.P
        t = self._t
        if self._hist_t and t <= self._hist_t[-1]:
            self._hist_t.pop()
            self._hist.pop()
        self._hist_t.append(t)
        self._hist.append((st[0], st[1], st[4], st[2], st[3], P[0, 0], P[0, 1], P[1, 1],
                           P[4, 4], P[0, 4], P[1, 4]))
        if t - self._hist_t[0] > 2 * HISTORY_S:
            k = bisect_left(self._hist_t, t - HISTORY_S)
            del self._hist_t[:k]
            del self._hist[:k]

    # ------------------------------------------------------------------
    # updates
    # ------------------------------------------------------------------
    def _sync_in(self) -> None:
        self.f.x = np.array(self._s)

    def _sync_out(self) -> None:
        s = self.f.x.tolist()
        s[4] = _wrap(s[4])
        self._s = s

    def _record_gate(self, sensor: str, t: float, y: list, nis: float) -> bool:
        """Record an innovation and its NIS; True if it passes the gate."""
        ratio = nis / GATE_SIGMA ** 2
        ok = math.isfinite(nis) and ratio < 1.0
        self.last_innovation[sensor] = y
        self.last_test_ratio[sensor] = ratio
        self.innovations.append((t, sensor, nis, ratio, ok))
        self.counters[sensor + (":fused" if ok else ":rejected")] += 1
        if ok:
            self._nis_sum[sensor] += nis
        return ok

    def _gate2(self, sensor: str, t: float, y, S, r2: float) -> bool:
        """Gate a 2-D innovation ``y`` with prior covariance ``S`` (a, b, d) plus r2 I."""
        a, b, d = S[0] + r2, S[1], S[2] + r2
        det = a * d - b * b
        y0, y1 = y
        nis = (d * y0 * y0 - 2.0 * b * y0 * y1 + a * y1 * y1) / det if det > 0 else math.inf
        return self._record_gate(sensor, t, [y0, y1], nis)

    def _gate(self, sensor: str, t: float, y: np.ndarray, H: np.ndarray, R: np.ndarray):
        """NIS and test ratio of an innovation; records them. Returns (nis, ok)."""
        P = self.f.P
        S = H @ P @ H.T + R
        if len(y) == 2:
            # closed-form 2x2: np.linalg.solve costs ~10 us of overhead at this size
            (a, b), (c, d) = S.tolist()
            y0, y1 = y.tolist()
            det = a * d - b * c
            nis = (d * y0 * y0 - (b + c) * y0 * y1 + a * y1 * y1) / det if det > 0 else math.inf
        else:
            nis = float(y @ np.linalg.solve(S, y))
        ratio = nis / GATE_SIGMA ** 2
        ok = math.isfinite(nis) and ratio < 1.0
        self.last_innovation[sensor] = y.tolist()
        self.last_test_ratio[sensor] = ratio
        self.innovations.append((t, sensor, nis, ratio, ok))
        self.counters[sensor + (":fused" if ok else ":rejected")] += 1
        if ok:
            self._nis_sum[sensor] += nis
        return nis, ok

    def _fuse_yaw(self, t: float, yaw: float, sigma: float) -> None:
        self._flush()
        H = np.zeros((1, NX))
        H[0, IPSI] = H[0, IBPSI] = 1.0          # ATTITUDE yaw = psi + offset + noise
        R = np.array([[sigma * sigma]])
        y = np.array([_wrap(yaw - self._s[IPSI] - self._s[IBPSI])])
        _, ok = self._gate("yaw", t, y, H, R)
        if not ok:
            return
        self._sync_in()
        self.f.update(np.array([yaw]), lambda x: H, lambda x: H @ x, R=R,
                      residual=_wrap_residual)
        self._sync_out()
        self._last_yaw_fused_t = t
        self._record()

    def gps(self, t: float, pos, vel, h_acc: float, v_acc: float,
            fix_ok: bool = True, satellites: int = -1) -> None:
        """Fuse one GPS fix at its own time ``t`` (s).

        ``pos`` (2,) ENU m; ``vel`` (2,) ENU m/s or None when the course is
        unknown; ``h_acc`` m and ``v_acc`` m/s 1-sigma per axis.
        """
        self._gps_quality = {"fix_ok": bool(fix_ok), "h_acc_ok": h_acc <= GOOD_H_ACC_M,
                             "sats_ok": satellites < 0 or satellites >= GOOD_SATELLITES}
        self._last_h_acc = h_acc
        if not fix_ok:
            self.counters["gps:no_fix"] += 1
            return
        if not (math.isfinite(pos[0]) and math.isfinite(pos[1]) and h_acc > 0 and math.isfinite(h_acc)):
            self.counters["gps:bad"] += 1
            return
        # a receiver's own accuracy is taken no better than EKF3's noise floor
        h_acc = max(h_acc, GPS_POS_NOISE_FLOOR_M)
        v_acc = max(v_acc, GPS_VEL_NOISE_FLOOR_MS) if v_acc > 0 else v_acc
        if t <= self._last_gps_t:
            self.counters["gps:late" if t < self._last_gps_t else "gps:duplicate"] += 1
            return
        if not self.initialized:
            self._initialise(t, pos, vel, h_acc, v_acc)
            self._last_gps_t = t
            return
        if t < self._t - GPS_MAX_AGE_S:
            self.counters["gps:late"] += 1
            return
        step = t - self._last_gps_t
        if step < 10.0:
            g = self._gps_dt
            self._gps_dt = step if g == 0.0 else g + IMU_INTERVAL_ALPHA * 4 * (step - g)
        self._last_gps_t = t
        if t > self._t and self._imu_t < t - IMU_STALE_S:
            # an IMU that stopped (not a GPS-only log) and stayed away: an outage
            gap = t - self._t
            if math.isfinite(self._imu_t) and gap > self._outage_s():
                self._outage(t)
            else:
                self._coast_to(t)
                if math.isfinite(self._imu_t) and t - self._imu_t > self._gap_widen_s():
                    self._widen(gap, self._silence_turn(gap, coasted=True))
        self._flush()
        lag = self._t - t          # the fix is this much older than the state
        st = self._s
        P = self.f.P.tolist()
        # position, at the fix's time: h(x) = p - v * lag. Gates in scalars (the
        # rows of H are selections): numpy costs more than the arithmetic here.
        r2 = h_acc * h_acc
        zx, zy = float(pos[0]), float(pos[1])
        y = (zx - (st[0] - st[2] * lag), zy - (st[1] - st[3] * lag))
        ok = self._gate2("gps_pos", t, y, _s2(P, (IX, IVX), (IY, IVY), -lag), r2)
        okv = False
        zvx = zvy = None
        if vel is not None and math.isfinite(vel[0]) and math.isfinite(vel[1]) and v_acc > 0:
            rv2 = v_acc * v_acc
            # velocity at the fix's time: h(x) = v - a lag, a from the IMU (an input)
            ae, an = self._a_enu
            zvx, zvy = float(vel[0]) + ae * lag, float(vel[1]) + an * lag
            yv = (zvx - st[2], zvy - st[3])
            okv = self._gate2("gps_vel", t, yv, _s2(P, (IVX,), (IVY,), 0.0), rv2)
            if okv:
                self._vel_reject_since = None
            elif self._vel_reject_since is None:
                self._vel_reject_since = t
            elif t - self._vel_reject_since >= GPS_RESET_AFTER_S:
                self._reset_velocity(t, np.asarray(vel, float), v_acc)
        # the autopilot's yaw, carried to the state time with the IMU's heading rate
        yaw_z = None
        att = self._att
        ys = self.cfg.yaw_sigma
        if (ys is not None and att is not None and abs(att.t - self._t) <= ATTITUDE_FRESH_S
                and self._t - self._last_yaw_fused_t >= YAW_FUSE_INTERVAL_S):
            yaw_z = _wrap(att.yaw + self._rate * (self._t - att.t))
            yy = _wrap(yaw_z - st[IPSI] - st[IBPSI])
            nis = yy * yy / (P[IPSI][IPSI] + 2.0 * P[IPSI][IBPSI] + P[IBPSI][IBPSI] + ys * ys)
            if not self._record_gate("yaw", att.t, [yy], nis):
                yaw_z = None
        # one filterpy update (Joseph form) for whatever passed its own gate: each
        # call costs ~45 us, half of it scipy's inv, so one instead of three
        m = 2 * ok + 2 * okv + (yaw_z is not None)
        if m:
            Hs = np.zeros((m, NX))
            zs = []
            rs = []
            k = 0
            if ok:
                Hs[0, IX] = Hs[1, IY] = 1.0
                Hs[0, IVX] = Hs[1, IVY] = -lag
                zs += [zx, zy]
                rs += [r2, r2]
                k = 2
            if okv:
                Hs[k, IVX] = Hs[k + 1, IVY] = 1.0
                zs += [zvx, zvy]
                rs += [rv2, rv2]
                k += 2
            if yaw_z is not None:
                Hs[k, IPSI] = Hs[k, IBPSI] = 1.0
                zs.append(yaw_z)
                rs.append(ys * ys)
            self._sync_in()
            self.f.update(np.array(zs), lambda x: Hs, lambda x: Hs @ x, R=np.diag(rs),
                          residual=_wrap_last if yaw_z is not None else np.subtract)
            self._sync_out()
            if yaw_z is not None:
                self._last_yaw_fused_t = self._t
        z = (zx, zy)
        if ok:
            self._reject_since = None
            self._last_pos_fused_t = t
            if self._dead_reckoning:
                self._dead_reckoning = False
                self.events.append({"t": t, "kind": "gps_recovered"})
        else:
            if self._reject_since is None:
                self._reject_since = t
                self.events.append({"t": t, "kind": "gps_glitch",
                                    "test_ratio": self.last_test_ratio["gps_pos"]})
            elif t - self._reject_since >= GPS_RESET_AFTER_S:
                self._reset_position(t, z, h_acc, lag)
            elif (zvx is not None and not okv and self._vel_reject_since is not None
                  and t - max(self._reject_since, self._vel_reject_since) >= GPS_JOINT_RESET_AFTER_S):
                self._reset_velocity(t, (zvx, zvy), v_acc)
                self._reset_position(t, z, h_acc, lag)
        self._record()

    def _reset_position(self, t, z, h_acc, lag) -> None:
        """EKF3-style: after a long run of rejections, trust GPS again."""
        st = self._s
        old = (st[0], st[1])
        st[0] = float(z[0]) + st[2] * lag
        st[1] = float(z[1]) + st[3] * lag
        P = self.f.P
        P[0:2, :] = 0.0
        P[:, 0:2] = 0.0
        P[0, 0] = P[1, 1] = h_acc * h_acc
        self._reject_since = None
        self._last_pos_fused_t = t
        self._dead_reckoning = False
        self.counters["gps_pos:reset"] += 1
        self.events.append({"t": t, "kind": "gps_reset",
                            "jump_m": math.hypot(st[0] - old[0], st[1] - old[1])})

    def _reset_velocity(self, t, zv, v_acc) -> None:
        st = self._s
        st[2], st[3] = float(zv[0]), float(zv[1])
        P = self.f.P
        P[2:4, :] = 0.0
        P[:, 2:4] = 0.0
        P[2, 2] = P[3, 3] = v_acc * v_acc
        self._vel_reject_since = None
        self.counters["gps_vel:reset"] += 1
        self.events.append({"t": t, "kind": "gps_velocity_reset"})

    def _initialise(self, t, pos, vel, h_acc, v_acc) -> None:
        c = self.cfg
        P = np.zeros((NX, NX))
        st = [float(pos[0]), float(pos[1])] + [0.0] * (NX - 2)
        P[0, 0] = P[1, 1] = h_acc * h_acc
        if vel is not None and math.isfinite(vel[0]) and math.isfinite(vel[1]):
            st[2], st[3] = float(vel[0]), float(vel[1])
            P[2, 2] = P[3, 3] = v_acc * v_acc
        else:
            P[2, 2] = P[3, 3] = 100.0
        a = self._att
        if a is not None and abs(a.t - t) < ATTITUDE_STALE_S and c.yaw_sigma is not None:
            # psi = yaw - offset: the offset's prior uncertainty is the heading's too
            st[4] = a.yaw
            P[4, 4] = c.yaw_sigma ** 2 + c.yaw_offset_init ** 2
            P[4, IBPSI] = P[IBPSI, 4] = -c.yaw_offset_init ** 2
        elif vel is not None and math.hypot(vel[0], vel[1]) > MIN_COURSE_SPEED:
            st[4] = math.atan2(vel[1], vel[0])
            P[4, 4] = c.course_init_sigma ** 2
        else:
            P[4, 4] = math.pi ** 2
        P[5, 5] = P[6, 6] = c.gyro_bias_init ** 2
        P[7, 7] = P[8, 8] = P[9, 9] = c.accel_bias_init ** 2
        P[IBPSI, IBPSI] = c.yaw_offset_init ** 2
        self._s = st
        self.f.x = np.array(st)
        self.f.P = P
        self._t = t
        self.initialized = True
        self._last_pos_fused_t = t
        self.counters["gps_pos:init"] += 1
        self.events.append({"t": t, "kind": "ekf_initialised"})
        self._record()

    # ------------------------------------------------------------------
    # outputs
    # ------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Time (s) of the newest estimate."""
        return self._t

    def pose(self) -> Pose | None:
        """The newest pose (covariance propagated to it), or None before initialisation."""
        if not self.initialized:
            return None
        self._flush()
        return self._pose_from(self._t, self._hist[-1])

    @staticmethod
    def _pose_from(t, h) -> Pose:
        x, y, psi, vx, vy, pxx, pxy, pyy, pss, pxs, pys = h
        return Pose(t, x, y, psi, vx, vy, np.array([[pxx, pxy], [pxy, pyy]]), pss,
                    np.array([pxs, pys]))

    def pose_at(self, t: float) -> Pose | None:
        """Pose at time ``t`` (s) inside the history window, interpolated; None outside.

        A ``t`` up to ``MAX_EXTRAPOLATE_S`` past the newest state is
        extrapolated at constant velocity.
        """
        if not self.initialized:
            return None
        ht = self._hist_t
        if t > ht[-1] and self._acc_n:
            self._flush()
        if t >= ht[-1]:
            dt = t - ht[-1]
            if dt > max(MAX_EXTRAPOLATE_S, MAX_EXTRAPOLATE_INTERVALS * self._imu_dt):
                return None
            h = self._hist[-1]
            if dt == 0.0:
                return self._pose_from(t, h)
            x, y, psi, vx, vy, *rest = h
            return self._pose_from(t, (x + vx * dt, y + vy * dt, psi, vx, vy, *rest))
        k = bisect_left(ht, t)
        if k == 0:
            return None
        t0, t1 = ht[k - 1], ht[k]
        a = (t - t0) / (t1 - t0)
        h0, h1 = self._hist[k - 1], self._hist[k]
        dpsi = _wrap(h1[2] - h0[2])
        vals = [u + a * (v - u) for u, v in zip(h0, h1)]
        vals[2] = _wrap(h0[2] + a * dpsi)
        return self._pose_from(t, tuple(vals))

    @property
    def bound_m(self) -> float:
        """99 % position region radius (m) at the newest time; inf before initialisation."""
        p = self.pose()
        return math.inf if p is None else p.bound_m

    @property
    def dead_reckoning(self) -> bool:
        """True while no GPS position has been fused for ``GPS_LOST_S``."""
        return self._dead_reckoning

    def state_vector(self) -> np.ndarray:
        """(NX,) the mean [x, y, vx, vy, psi, bgy, bgz, bax, bay, baz, bpsi] (ENU / body FRD, SI)."""
        return np.array(self._s)

    def covariance(self) -> np.ndarray:
        """(NX, NX) covariance at the newest time."""
        self._flush()
        return self.f.P.copy()

    def status(self) -> dict:
        """Observability, as PX4's estimator_status: JSON-able dict."""
        fused = {}
        for sensor in ("gps_pos", "gps_vel", "yaw"):
            n_f = self.counters[sensor + ":fused"]
            fused[sensor] = {
                "fused": n_f,
                "rejected": self.counters[sensor + ":rejected"],
                "mean_nis": (self._nis_sum[sensor] / n_f) if n_f else None,
                "innovation": self.last_innovation.get(sensor),
                "test_ratio": self.last_test_ratio.get(sensor),
            }
        st = self._s
        return {
            "t": self._t if self.initialized else None,
            "initialized": self.initialized,
            "dead_reckoning": self._dead_reckoning,
            "gps_glitching": self._reject_since is not None,
            "gps_quality": dict(self._gps_quality, h_acc=self._last_h_acc),
            "bound_m": self.bound_m if self.initialized else None,
            "gyro_bias_frd": [None, st[IBGY], st[IBGZ]],
            "accel_bias_frd": [st[IBAX], st[IBAY], st[IBAZ]],
            "yaw_offset": st[IBPSI],
            "sensors": fused,
            "counters": dict(self.counters),
        }
