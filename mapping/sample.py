"""``python -m mapping.sample OUT_DIR``: map the bundled sample scans and draw them.

The sample (mapping/data/sample_scan.npz) is one lap of simulated 72-sector
laser scans round an 80 m x 40 m ellipse (tests/synth.py made it: range noise
0.1 m, position error 0.5 m). The scans go through the incremental
ObstacleMap one at a time, as in flight; OUT_DIR gets map.json and
map.geojson. Drawing is the shell's: ``splinegon plot OUT_DIR/map.json``
(mapping imports nothing of service/).
"""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path

import numpy as np

from mapping import ObstacleMap, map_document, write_map_geojson, write_map_json

#: map origin of the sample (the world example's)
ORIGIN = (51.6044, -1.6375, 100.0)


def load_sample():
    """(scans, truth) of the bundled sample: scans as (t, sensor_xy, points, sigma)."""
    with resources.files("mapping").joinpath("data/sample_scan.npz").open("rb") as f:
        d = np.load(f)
        t, sensor, pts, sig, idx, truth = (d[k] for k in ("t", "sensor_xy", "points", "sigma",
                                                          "scan_index", "truth"))
    scans = []
    bounds = np.searchsorted(idx, np.arange(len(t) + 1))
    for i in range(len(t)):
        a, b = bounds[i], bounds[i + 1]
        scans.append((float(t[i]), sensor[i], pts[a:b], sig[a:b]))
    return scans, truth


def run(out_dir) -> dict:
    """Map the sample into ``out_dir``; returns the map document."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scans, truth = load_sample()
    om = ObstacleMap()
    for t, s, p, sg in scans:
        om.add_scan(t, s, p, sg)
    om.refit()
    doc = map_document(om.obstacles, ORIGIN, t=scans[-1][0])
    write_map_json(out / "map.json", doc)
    write_map_geojson(out / "map.geojson", doc)
    return doc


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m mapping.sample OUT_DIR", file=sys.stderr)
        return 2
    doc = run(argv[0])
    for ob in doc["obstacles"]:
        print(f"obstacle {ob['id']}: {len(ob['vertices'])} vertices, closed={ob['closed']}, "
              f"bound {ob['bound_m']:.2f} m, {ob['n_measurements']} returns")
    print(f"wrote {Path(argv[0]) / 'map.json'} and map.geojson; draw it with: splinegon plot {Path(argv[0]) / 'map.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
