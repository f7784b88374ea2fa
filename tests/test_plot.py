"""``splinegon plot`` and the bundled sample (the README's first command).

Why: the plot is how a person checks a map by eye, and the sample is the
first thing a new user runs. Both go through the real console-script entry
(service.cli.main): a good map gives a PNG and exit 0; a bad file gives a
one-line error, exit 2, and no output file.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mapping import sample
from service.cli import main as cli_main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: mean boundary error of the sample's map against its truth (m)
SAMPLE_MEAN_MAX_M = 1.0


@pytest.fixture(scope="module")
def sample_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample")
    doc = sample.run(out)
    return out, doc


def test_sample_maps_the_bundled_scans(sample_dir):
    out, doc = sample_dir
    for name in ("map.json", "map.geojson"):
        assert (out / name).stat().st_size > 0
    (ob,) = doc["obstacles"]
    assert ob["closed"] and 16 <= len(ob["vertices"]) <= 20
    # the sample is an 80 x 40 m ellipse: the map must be one (its scans carry
    # a 0.5 m position error, so ~0.6 m mean error is the data's own floor)
    _, truth = sample.load_sample()
    from mapping.mapio import splinegons_from_document

    sg = splinegons_from_document(doc)[ob["id"]]
    assert sg.distance(truth).mean() < SAMPLE_MEAN_MAX_M


def test_plot_command_writes_a_png(sample_dir, tmp_path, capsys):
    out, _ = sample_dir
    traj = tmp_path / "trajectory.csv"
    rows = ["t,lat,lon,x,y,heading,sigma_x,sigma_y"] + [
        f"{i * 0.1},0,0,{100 * np.cos(a)},{60 * np.sin(a)},0,0.5,0.5"
        for i, a in enumerate(np.linspace(0, 6, 50))]
    traj.write_text("\n".join(rows) + "\n")
    png = tmp_path / "m.png"
    assert cli_main(["plot", str(out / "map.json"), "-o", str(png), "--trajectory", str(traj)]) == 0
    assert png.read_bytes()[:8] == PNG_MAGIC
    # default output name: MAP.png beside the map
    m2 = tmp_path / "copy.json"
    m2.write_text((out / "map.json").read_text())
    assert cli_main(["plot", str(m2)]) == 0
    assert (tmp_path / "copy.png").exists()


@pytest.mark.parametrize("content, message", [
    ("{oops", "not JSON"),
    (json.dumps({"schema": "splinegon.map/1"}), "missing key"),
])
def test_plot_rejects_a_bad_map_with_exit_2_and_writes_nothing(tmp_path, capsys, content, message):
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    png = tmp_path / "bad.png"
    assert cli_main(["plot", str(bad), "-o", str(png)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("splinegon plot: error:") and message in err and err.count("\n") == 1
    assert not png.exists()


def test_plot_rejects_a_bad_trajectory(sample_dir, tmp_path, capsys):
    out, _ = sample_dir
    t = tmp_path / "t.csv"
    t.write_text("a,b\n1,2\n")
    assert cli_main(["plot", str(out / "map.json"), "-o", str(tmp_path / "p.png"),
                     "--trajectory", str(t)]) == 2
    assert "'x' and 'y'" in capsys.readouterr().err
    assert not (tmp_path / "p.png").exists()


def test_sample_module_runs_as_a_command(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mapping.sample", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120, cwd=Path(__file__).parents[1])
    assert r.returncode == 0, r.stderr
    # 16-20: the map spends vertices only on detail above the navigation error
    assert re.search(r"\b(1[6-9]|20) vertices", r.stdout) and (tmp_path / "o" / "map.json").exists()
    assert not (tmp_path / "o" / "map.png").exists()             # drawing is the shell's
    assert cli_main(["plot", str(tmp_path / "o" / "map.json")]) == 0
    assert (tmp_path / "o" / "map.png").exists()
