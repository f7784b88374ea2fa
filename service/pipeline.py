"""Samples -> EKF -> world-frame laser returns -> obstacle map. Pure.

The one place where navigation meets mapping, shared by ``splinegon
replay`` and the live service: feed it telemetry samples (from
``service.telemetry``) in the order they arrived; it runs the GPS/INS EKF,
turns every scan into ENU returns with the pose interpolated at the scan's
own time, gives each return its 1-sigma horizontal uncertainty, and adds
them to ``mapping.ObstacleMap``. No clock, no I/O: times are the samples'.

Per-return uncertainty (first-order, ENU): a return at range r and absolute
bearing a = psi + b lies at p + r u(a), u = (cos a, sin a), n = (-sin a, cos a):

    C = P_pp + r^2 var(psi) n n' + sigma_r^2 u u' + r (P_p,psi n' + n P_p,psi')   (P1)
    sigma = sqrt(lambda_max(C))                                                  (P2)

The largest eigenvalue is taken so that the scalar sigma never understates
the error in any direction.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from service.geodesy import enu_to_latlon, geodetic_to_enu
from service.navigation.ekf import EkfConfig, GpsEkf
from service.navigation.wind import WindEstimator
from mapping.freespace import FreeSpace
from service.navigation.samples import (
    AirspeedSample,
    AttitudeSample,
    GlobalPositionSample,
    GpsSample,
    ImuSample,
    ScanSample,
)

__all__ = ["Pipeline", "TRAJECTORY_HEADER", "DEFAULT_RANGE_SIGMA_M"]

#: trajectory.csv header (docs/architecture.md, Command line)
TRAJECTORY_HEADER = ("t", "lat", "lon", "x", "y", "heading", "sigma_x", "sigma_y")
#: laser range noise when the message does not give one, m (the world files' default, docs/architecture.md)
DEFAULT_RANGE_SIGMA_M = 0.1
#: OBSTACLE_DISTANCE reports whole centimetres: quantisation sigma, m
RANGE_QUANT_SIGMA_M = 0.01 / math.sqrt(12.0)
#: the first fix taken as the origin must be at least this good (m)
ORIGIN_MAX_H_ACC_M = 10.0
#: returns are not mapped while the position is this uncertain (1-sigma, m)
MAX_SCAN_POS_SIGMA_M = 20.0
#: returns less certain than this are not mapped (1-sigma, m). Returns taken
#: before the heading was observable (the yaw offset's prior: ~3.5 m across the ray at 100 m) pulled the
#: first obstacle's boundary and bound. Measured (mapping_flight seed 7, ellipse
#: first, after 20 s of straight flight): no limit: mean error 0.16 m, bound
#: 4.3 m, found at 41.3 s; 3 m: 0.15 m, 3.5 m, 43.5 s; 2 m: 0.11 m, 2.0 m, 45.9 s.
#: 3 m keeps the first sighting early (avoidance needs it).
MAX_RETURN_SIGMA_M = 3.0
#: shared empty result of the hot path (never mutated)
_NO_EVENTS: list = []
#: one trajectory row per this much time, s
TRAJECTORY_INTERVAL_S = 0.1
#: slack on the row grid, s (IMU stamps are not exact multiples of the interval)
ROW_TIME_TOL_S = 1e-3


def service_map_config():
    """The obstacle map's tuning behind the service: ``MapConfig`` with scan
    registration off. Registration (mapping.registration) removes a slowly
    varying, translation-like navigation error; the EKF's error here is small
    and fast (GPS-aided at 5 Hz: 0.1-0.3 m), and on the replay logs
    (tests/loggen.py, seeds 5-8) registration's own drift along weakly seen
    directions during a first lap cost more than it removed on the ellipse
    (mean error 0.07-0.21 m without, 0.16-0.23 m with) while it helped the
    superellipse (0.07-0.19 -> 0.06-0.09) and the bean (3 of 4 flights):
    off until it closes loops."""
    from mapping import MapConfig

    return MapConfig(register=False)


class Pipeline:
    """Estimation and mapping over telemetry samples (see the module docstring).

    ``origin``: (lat deg, lon deg, alt m AMSL) of the map frame, or None to
    take the first good GPS fix. ``map_config``: a ``mapping.MapConfig`` or
    None for its defaults. ``mapping=False`` runs the navigation only (no
    obstacle map; scans are counted and dropped). ``max_innovations`` bounds
    the EKF's innovation log for a long-running service (None: keep all).
    """

    def __init__(self, origin=None, map_config=None, *, ekf_config: EkfConfig | None = None,
                 mapping: bool = True, range_sigma: float = DEFAULT_RANGE_SIGMA_M,
                 trajectory_interval: float = TRAJECTORY_INTERVAL_S,
                 max_innovations: int | None = None) -> None:
        self.origin = None if origin is None else tuple(float(v) for v in origin)
        self.ekf = GpsEkf(ekf_config, max_innovations=max_innovations)
        self.range_sigma = float(range_sigma)
        self.trajectory_interval = float(trajectory_interval)
        self.map = None
        if mapping:
            from mapping import ObstacleMap

            self.map = ObstacleMap(config=map_config if map_config is not None else service_map_config())
        self.counters: Counter = Counter()
        self._n_imu = 0
        self.all_events: list[dict] = []
        self._ekf_events_seen = 0
        self._rows: list[tuple] = []
        self._next_row_t = -math.inf
        self._last_scan_t: dict[str, float] = {}
        self.autopilot_position: GlobalPositionSample | None = None
        self.wind = WindEstimator()
        #: what the laser has swept and found empty (guidance clips unseen sides by it)
        self.free = FreeSpace()
        self._dispatch = {
            AirspeedSample: self._airspeed,
            ImuSample: self._imu,
            AttitudeSample: self._attitude,
            GpsSample: self._gps,
            ScanSample: self._scan,
            GlobalPositionSample: self._global_position,
        }

    def set_map(self, om) -> None:
        """Replace the obstacle map (e.g. one restored with ``ObstacleMap.from_dict``)."""
        self.map = om

    # -- input ------------------------------------------------------------
    def feed(self, sample) -> list[dict]:
        """Take one sample; return the events it caused (dicts ``{t, kind, ...}``)."""
        handler = self._dispatch.get(type(sample))
        if handler is None:
            raise TypeError(f"Pipeline.feed: not a telemetry sample: {type(sample).__name__}")
        out = handler(sample)
        ev = self.ekf.events
        if len(ev) == self._ekf_events_seen and not out:
            return []
        if len(ev) > self._ekf_events_seen:
            new = ev[self._ekf_events_seen:]
            self._ekf_events_seen = len(ev)
            out = out + new if out else list(new)
        if out:
            self.all_events.extend(out)
        return out

    def _imu(self, s: ImuSample) -> list:
        # the hot path (100 Hz and up): no Counter here, see ``stats``
        self._n_imu += 1
        ekf = self.ekf
        ekf.imu(s)
        if ekf._t >= self._next_row_t and ekf.initialized:
            self._row()
        return _NO_EVENTS

    def _attitude(self, s: AttitudeSample) -> list:
        self.counters["attitude"] += 1
        self.ekf.attitude(s)
        return []

    def _global_position(self, s: GlobalPositionSample) -> list:
        self.counters["global_position"] += 1
        self.autopilot_position = s
        return []

    def _airspeed(self, s: AirspeedSample) -> list:
        self.counters["airspeed"] += 1
        p = self.ekf.pose()
        if p is None:
            self.counters["airspeed:no_pose"] += 1
            return []
        self.wind.update(s.t, s.airspeed, (p.vx, p.vy), p.heading, pose_t=p.t)
        return []

    def _gps(self, s: GpsSample) -> list:
        self.counters["gps"] += 1
        out = []
        fix_ok = s.fix_type >= 3
        if not fix_ok:
            self.ekf.gps(s.t, (math.nan, math.nan), None, s.h_acc, s.v_acc, False, s.satellites)
            return out
        if self.origin is None:
            if s.h_acc > ORIGIN_MAX_H_ACC_M:
                self.counters["gps:origin_wait"] += 1
                return out
            self.origin = (s.lat, s.lon, s.alt)
            out.append({"t": s.t, "kind": "origin_set", "lat": s.lat, "lon": s.lon, "alt": s.alt})
        e, n, _ = geodetic_to_enu(s.lat, s.lon, s.alt, self.origin)
        vel = None
        if math.isfinite(s.speed) and math.isfinite(s.course):
            vel = (s.speed * math.cos(s.course), s.speed * math.sin(s.course))
        self.ekf.gps(s.t, (float(e), float(n)), vel, s.h_acc, s.v_acc, True, s.satellites)
        return out

    def _scan(self, s: ScanSample) -> list:
        self.counters["scan"] += 1
        if self.map is None:
            self.counters["scan:no_map"] += 1
            return []
        last = self._last_scan_t.get(s.source)
        if last is not None and s.t <= last:
            self.counters["scan:late"] += 1
            return []
        pose = self.ekf.pose_at(s.t)
        if pose is None:
            self.counters["scan:no_pose"] += 1
            return []
        if math.sqrt(max(pose.cov[0, 0], pose.cov[1, 1])) > MAX_SCAN_POS_SIGMA_M:
            self.counters["scan:pose_too_uncertain"] += 1
            return []
        self._last_scan_t[s.source] = s.t
        self.free.add_scan((pose.x, pose.y), s.bearings if s.absolute else s.bearings + pose.heading,
                           s.ranges, s.max_range)
        pts, sigma = self.returns(pose, s)
        keep = sigma <= MAX_RETURN_SIGMA_M
        if not keep.all():
            self.counters["returns:too_uncertain"] += int(len(keep) - keep.sum())
            pts, sigma = pts[keep], sigma[keep]
        if len(pts) == 0:
            self.counters["scan:empty"] += 1
            return []
        self.counters["returns"] += len(pts)
        events = self.map.add_scan(s.t, np.array([pose.x, pose.y]), pts, sigma)
        return [{"t": ev.t, "kind": ev.kind, "obstacle_id": ev.obstacle_id} for ev in events]

    def returns(self, pose, s: ScanSample) -> tuple[np.ndarray, np.ndarray]:
        """ENU returns (K, 2) m of scan ``s`` seen from ``pose``, and their 1-sigma (K,) m (P1, P2)."""
        r = s.ranges
        ok = np.isfinite(r)
        if not ok.any():
            return np.empty((0, 2)), np.empty(0)
        r = r[ok]
        a = s.bearings[ok] if s.absolute else s.bearings[ok] + pose.heading
        ca, sa = np.cos(a), np.sin(a)
        pts = np.empty((len(r), 2))
        pts[:, 0] = pose.x + r * ca
        pts[:, 1] = pose.y + r * sa
        sr = s.range_sigma if math.isfinite(s.range_sigma) else self.range_sigma
        sr2 = sr * sr + RANGE_QUANT_SIGMA_M ** 2
        P = pose.cov
        hv = 0.0 if s.absolute else pose.heading_var
        cph = pose.cov_pos_heading if not s.absolute else np.zeros(2)
        # n = (-sin a, cos a), u = (cos a, sin a)                               (P1)
        r2h = r * r * hv
        cxx = P[0, 0] + r2h * sa * sa + sr2 * ca * ca - 2.0 * r * cph[0] * sa
        cyy = P[1, 1] + r2h * ca * ca + sr2 * sa * sa + 2.0 * r * cph[1] * ca
        cxy = P[0, 1] - r2h * sa * ca + sr2 * sa * ca + r * (cph[0] * ca - cph[1] * sa)
        lmax = 0.5 * (cxx + cyy) + np.sqrt(np.maximum(0.25 * (cxx - cyy) ** 2 + cxy * cxy, 0.0))
        return pts, np.sqrt(lmax)                                              # (P2)

    # -- output ----------------------------------------------------------
    def _row(self) -> None:
        p = self.ekf.pose()
        # rows on a fixed grid of the log's clock (tolerant of float steps)
        nxt = self._next_row_t + self.trajectory_interval
        self._next_row_t = nxt if nxt > p.t else p.t + self.trajectory_interval - ROW_TIME_TOL_S
        self._rows.append((p.t, p.x, p.y, p.heading, math.sqrt(p.cov[0, 0]), math.sqrt(p.cov[1, 1]),
                           p.cov[0, 1], p.vx, p.vy))

    def pose(self):
        """(x m, y m, heading rad, cov (2, 2) m^2) ENU at the newest time, or None."""
        p = self.ekf.pose()
        if p is None:
            return None
        return p.x, p.y, p.heading, p.cov

    def state(self) -> dict:
        """The ``splinegon/<v>/state`` payload (docs/architecture.md, Zenoh keys, plus estimator extras)."""
        p = self.ekf.pose()
        if p is None or self.origin is None:
            return {"t": None, "lat": None, "lon": None, "x": None, "y": None, "heading": None,
                    "vx": None, "vy": None, "sigma_x": None, "sigma_y": None, "bound_m": None,
                    "initialized": False}
        (lat, lon), = enu_to_latlon([[p.x, p.y]], self.origin)
        st = self.ekf.status()
        return {
            "t": p.t, "lat": float(lat), "lon": float(lon), "x": p.x, "y": p.y,
            "heading": p.heading, "vx": p.vx, "vy": p.vy,
            "sigma_x": math.sqrt(p.cov[0, 0]), "sigma_y": math.sqrt(p.cov[1, 1]),
            "bound_m": p.bound_m, "initialized": True,
            "dead_reckoning": st["dead_reckoning"], "gps_glitching": st["gps_glitching"],
            "gps_quality": st["gps_quality"],
            "test_ratio": {k: v["test_ratio"] for k, v in st["sensors"].items()},
            "wind": None if self.wind.wind is None else list(self.wind.wind),
            "airspeed": self.wind.airspeed,
        }

    @property
    def trajectory_arrays(self) -> dict:
        """Trajectory columns as arrays: t, x, y, heading, sigma_x, sigma_y, cov_xy, vx, vy."""
        names = ("t", "x", "y", "heading", "sigma_x", "sigma_y", "cov_xy", "vx", "vy")
        if not self._rows:
            return {k: np.empty(0) for k in names}
        a = np.asarray(self._rows, float)
        return {k: a[:, i] for i, k in enumerate(names)}

    @property
    def trajectory_rows(self) -> list[tuple]:
        """Rows for trajectory.csv, ``TRAJECTORY_HEADER`` order (lat/lon degrees, ENU m, rad)."""
        if not self._rows or self.origin is None:
            return []
        a = self.trajectory_arrays
        ll = enu_to_latlon(np.column_stack([a["x"], a["y"]]), self.origin)
        return [tuple(r) for r in zip(a["t"].tolist(), ll[:, 0].tolist(), ll[:, 1].tolist(), a["x"].tolist(), a["y"].tolist(),
                                      a["heading"].tolist(), a["sigma_x"].tolist(),
                                      a["sigma_y"].tolist())]

    @property
    def stats(self) -> dict:
        """Counters: samples per kind, fused/rejected per sensor, dropped, returns mapped."""
        out = dict(self.counters)
        out["imu"] = self._n_imu
        out.update({"ekf:" + k: v for k, v in self.ekf.counters.items()})
        out.update({"wind:" + k: v for k, v in self.wind.counters.items()})
        return out

    @property
    def events(self) -> list[dict]:
        """Every event so far, in order."""
        return list(self.all_events)
