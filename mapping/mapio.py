"""map.json and map.geojson (docs/architecture.md, "Map JSON"), and a strict reader.

Coordinates in map.json are ENU metres from ``origin``; map.geojson carries the
same obstacles in WGS84 (lon, lat), converted with pymap3d. Writers go through
:func:`atomic_write_text`, so a reader never sees a half-written file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pymap3d

from mapping.splinegon import Splinegon

__all__ = ["SCHEMA", "POLYLINE_SPACING_M", "map_document", "MapRenderer", "finite_json", "write_map_json", "write_map_geojson",
           "read_map_json", "validate_map_document", "splinegons_from_document", "atomic_write_text"]

SCHEMA = "splinegon.map/1"
#: the map JSON's rule: "polyline is the splinegon densified (spacing at most 1 m)"
POLYLINE_SPACING_M = 1.0


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same directory,
    fsync, then rename over the target (atomic on POSIX)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _r(x, nd=4):
    return [round(float(v), nd) for v in x]


def map_document(obstacles, origin, vehicle: str = "uav1", t: float = 0.0) -> dict:
    """The map JSON dict for ``obstacles`` (list of :class:`mapping.Obstacle`).

    ``origin`` (lat deg, lon deg, alt m AMSL); ``t`` s. Obstacles without a
    splinegon yet are left out. Extra keys (``coverage``, ``center``) extend
    the contract; ENU metres rounded to 0.1 mm.
    """
    lat, lon, alt = (float(v) for v in origin)
    obs = []
    for o in obstacles:
        sg = o.splinegon
        if sg is None:
            continue
        obs.append({
            "id": int(o.id),
            "closed": bool(o.closed),
            **_geometry(sg),
            "bound_m": round(float(o.bound_m), 4),
            "n_measurements": int(o.n_measurements),
            "coverage": round(float(o.coverage), 4),
            "center": _r(o.center),
        })
    return {"schema": SCHEMA, "vehicle": str(vehicle), "t": float(t),
            "origin": {"lat": lat, "lon": lon, "alt": alt}, "obstacles": obs}


def _json(v) -> str:
    """Compact JSON of ``v``; NaN and infinities as null (as service.bus.dumps does)."""
    try:
        return json.dumps(v, allow_nan=False, separators=(",", ":"))
    except ValueError:
        return json.dumps(finite_json(v), separators=(",", ":"))


def finite_json(o):
    """``o`` (JSON-able) with NaN and infinities replaced by None: JSON has neither."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: finite_json(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [finite_json(v) for v in o]
    return o


def _geometry(sg: Splinegon) -> dict:
    """The splinegon's part of an obstacle's map JSON (rounded as map_document rounds it)."""
    return {"vertices": [_r(v) for v in sg.vertices],
            "tangents": _r(sg.tangents, 9),
            "segments": [{"junction": _r(s.junction), "curvatures": _r(s.curvatures, 9)} for s in sg.segments],
            "polyline": [_r(p) for p in sg.polyline(POLYLINE_SPACING_M)]}


class MapRenderer:
    """:func:`map_document` as JSON bytes, each splinegon's geometry rendered once.

    A map that changes on every scan changes one obstacle's splinegon at a
    time (most scans change none: refits are lazy), yet the whole document is
    published up to 10 times a second; rounding and encoding every polyline
    each time was most of the service's map cost. A splinegon is immutable,
    so its encoded vertices, tangents, segments and polyline are kept per
    obstacle id until that obstacle's splinegon is replaced. The bytes are
    those of ``service.bus.dumps(map_document(...))`` with ``extra`` keys
    (e.g. ``stamp``) appended, in the same key order.
    """

    def __init__(self):
        #: obstacle id -> (its splinegon, the encoded geometry members)
        self._geom: dict = {}

    def _geometry_json(self, oid: int, sg: Splinegon) -> str:
        hit = self._geom.get(oid)
        if hit is not None and hit[0] is sg:
            return hit[1]
        text = _json(_geometry(sg))[1:-1]      # the members, without the braces
        self._geom[oid] = (sg, text)
        return text

    def payload(self, obstacles, origin, vehicle: str = "uav1", t: float = 0.0, extra: dict | None = None) -> bytes:
        """The map JSON bytes (see :func:`map_document`), ``extra`` keys appended."""
        lat, lon, alt = (float(v) for v in origin)
        head = _json({"schema": SCHEMA, "vehicle": str(vehicle), "t": float(t),
                      "origin": {"lat": lat, "lon": lon, "alt": alt}})
        parts, live = [], set()
        for o in obstacles:
            sg = o.splinegon
            if sg is None:
                continue
            oid = int(o.id)
            live.add(oid)
            parts.append(
                f'{{"id":{oid},"closed":{"true" if o.closed else "false"},{self._geometry_json(oid, sg)},'
                f'"bound_m":{_json(round(float(o.bound_m), 4))},"n_measurements":{int(o.n_measurements)},'
                f'"coverage":{_json(round(float(o.coverage), 4))},"center":{_json(_r(o.center))}}}')
        for oid in [k for k in self._geom if k not in live]:
            del self._geom[oid]
        tail = "".join(f",{_json(k)}:{_json(v)}" for k, v in (extra or {}).items())
        return (head[:-1] + ',"obstacles":[' + ",".join(parts) + "]" + tail + "}").encode()


def write_map_json(path, doc: dict) -> None:
    """Write a map document as map.json (validated first; strict JSON, no NaN)."""
    validate_map_document(doc, where=str(path))
    atomic_write_text(path, json.dumps(doc, allow_nan=False, separators=(",", ":")) + "\n")


def write_map_geojson(path, doc: dict) -> None:
    """Write the map as a GeoJSON FeatureCollection: one Polygon (lon, lat, WGS84)
    per obstacle from its polyline, properties id, closed, bound_m, n_measurements."""

    validate_map_document(doc, where=str(path))
    o = doc["origin"]
    feats = []
    for ob in doc["obstacles"]:
        ring = np.asarray(ob["polyline"], float)
        ring = np.vstack([ring, ring[:1]])
        la, lo, _ = pymap3d.enu2geodetic(ring[:, 0], ring[:, 1], np.zeros(len(ring)),
                                         o["lat"], o["lon"], o["alt"])
        coords = [[round(float(x), 9), round(float(y), 9)] for x, y in zip(lo, la)]
        # RFC 7946: exterior rings counter-clockwise
        xy = np.asarray(coords)
        a2 = np.dot(xy[:-1, 0], xy[1:, 1]) - np.dot(xy[1:, 0], xy[:-1, 1])
        if a2 < 0:
            coords = coords[::-1]
        feats.append({
            "type": "Feature",
            "id": ob["id"],
            "geometry": {"type": "Polygon", "coordinates": [coords]},
            "properties": {"id": ob["id"], "closed": ob["closed"], "bound_m": ob["bound_m"],
                           "n_measurements": ob["n_measurements"]},
        })
    fc = {"type": "FeatureCollection", "features": feats,
          "properties": {"schema": doc["schema"], "vehicle": doc["vehicle"], "t": doc["t"]}}
    atomic_write_text(path, json.dumps(fc, allow_nan=False, separators=(",", ":")) + "\n")


def read_map_json(path) -> dict:
    """Read and validate a map.json; ValueError naming the file and the problem."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from exc
    validate_map_document(doc, where=str(path))
    return doc


def _num(x, what, where):
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        raise ValueError(f"{where}: {what} must be a finite number, got {x!r}")
    return float(x)


def _pts(x, what, where, min_n=1):
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {what} must be a list of [x, y] numbers") from None
    if a.ndim != 2 or a.shape[1] != 2 or len(a) < min_n:
        raise ValueError(f"{where}: {what} must be a list of at least {min_n} [x, y] pairs")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: {what} contains NaN or inf")
    return a


def validate_map_document(doc, where: str = "map") -> None:
    """Raise ValueError (naming ``where`` and the field) unless ``doc`` is a valid map."""
    if not isinstance(doc, dict):
        raise ValueError(f"{where}: the map must be a JSON object")
    if doc.get("schema") != SCHEMA:
        raise ValueError(f"{where}: schema must be {SCHEMA!r}, got {doc.get('schema')!r}")
    for k in ("vehicle", "t", "origin", "obstacles"):
        if k not in doc:
            raise ValueError(f"{where}: missing key {k!r}")
    if not isinstance(doc["vehicle"], str):
        raise ValueError(f"{where}: vehicle must be a string")
    _num(doc["t"], "t", where)
    o = doc["origin"]
    if not isinstance(o, dict):
        raise ValueError(f"{where}: origin must be an object with lat, lon, alt")
    for k in ("lat", "lon", "alt"):
        if k not in o:
            raise ValueError(f"{where}: origin is missing {k!r}")
        _num(o[k], f"origin.{k}", where)
    if not -90 <= o["lat"] <= 90 or not -180 <= o["lon"] <= 180:
        raise ValueError(f"{where}: origin lat/lon out of range ({o['lat']}, {o['lon']})")
    if not isinstance(doc["obstacles"], list):
        raise ValueError(f"{where}: obstacles must be a list")
    seen = set()
    for i, ob in enumerate(doc["obstacles"]):
        w = f"{where}: obstacles[{i}]"
        if not isinstance(ob, dict):
            raise ValueError(f"{w} must be an object")
        for k in ("id", "closed", "vertices", "tangents", "segments", "polyline", "bound_m",
                  "n_measurements"):
            if k not in ob:
                raise ValueError(f"{w}: missing key {k!r}")
        if isinstance(ob["id"], bool) or not isinstance(ob["id"], int):
            raise ValueError(f"{w}: id must be an integer")
        if ob["id"] in seen:
            raise ValueError(f"{w}: duplicate id {ob['id']}")
        seen.add(ob["id"])
        if not isinstance(ob["closed"], bool):
            raise ValueError(f"{w}: closed must be true or false")
        v = _pts(ob["vertices"], "vertices", w, 3)
        tg = np.asarray(ob["tangents"], dtype=float) if isinstance(ob["tangents"], list) else None
        if tg is None or tg.shape != (len(v),) or not np.all(np.isfinite(tg)):
            raise ValueError(f"{w}: tangents must be {len(v)} finite numbers (one per vertex)")
        segs = ob["segments"]
        if not isinstance(segs, list) or len(segs) != len(v):
            raise ValueError(f"{w}: segments must be a list of {len(v)} (one per edge)")
        for j, s in enumerate(segs):
            if not isinstance(s, dict) or "junction" not in s or "curvatures" not in s:
                raise ValueError(f"{w}: segments[{j}] needs 'junction' and 'curvatures'")
            _pts([s["junction"]], f"segments[{j}].junction", w)
            c = s["curvatures"]
            if not isinstance(c, list) or len(c) != 2:
                raise ValueError(f"{w}: segments[{j}].curvatures must be [k1, k2]")
            for x in c:
                _num(x, f"segments[{j}].curvatures", w)
        _pts(ob["polyline"], "polyline", w, 3)
        b = _num(ob["bound_m"], "bound_m", w)
        if b < 0:
            raise ValueError(f"{w}: bound_m must be >= 0, got {b}")
        n = ob["n_measurements"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"{w}: n_measurements must be a non-negative integer")


def splinegons_from_document(doc: dict) -> dict:
    """{id: Splinegon} rebuilt from a map document's vertices and tangents."""
    return {ob["id"]: Splinegon.from_vertices(ob["vertices"], ob["tangents"]) for ob in doc["obstacles"]}
