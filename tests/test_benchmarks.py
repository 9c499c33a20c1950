"""The benchmarks share one command line and one results format (benchmarks/harness.py): every
script starts and shows the shared flags, and a table written through the harness reads back as
the JSON rows scripts/bench_tables.py renders."""

import contextlib
import io
import json
import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS = ROOT / "benchmarks"
MODULES = {"harness.py", "city_workspace.py"}  # imported by the scripts, not run
SCRIPTS = sorted(p.name for p in BENCHMARKS.glob("*.py") if p.name not in MODULES)


@pytest.fixture
def on_path(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))


@pytest.mark.parametrize("script", SCRIPTS)
def test_every_benchmark_takes_the_shared_flags(script, on_path, monkeypatch):
    if script == "bench_torchscript.py":
        pytest.importorskip("torch")
    monkeypatch.setattr(sys, "argv", [script, "--help"])
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as done:
        runpy.run_path(str(BENCHMARKS / script), run_name="__main__")
    assert done.value.code == 0
    text = out.getvalue()
    assert all(flag in text for flag in ("--work DIR", "--workers N", "--results FILE.json")), text


def test_results_are_json_rows_with_the_machine(on_path, tmp_path, capsys):
    import harness
    args = harness.parse(harness.parser("A benchmark.\n\nMore.", seeds=(0, 1)),
                         ["--seeds", "1", "--results", str(tmp_path / "b.json")])
    results = harness.Results("benchmarks/b.py", args)
    table = results.table("t", [("seed", "seed", "{}"), ("pr", "P / R", "{:.3f} / {:.3f}"), ("s", "s", "{:.1f}")])
    table.add(seed=1, pr=(0.9876, 0.5), s=float("nan"))
    printed = capsys.readouterr().out.splitlines()
    assert printed == ["| seed | P / R | s |", "|---|---|---|", "| 1 | 0.988 / 0.500 | - |"]
    with pytest.raises(KeyError):
        table.add(nosuch=1)
    data = json.loads(results.write().read_text())
    assert data["benchmark"] == "b" and data["args"]["seeds"] == [1]
    assert data["tables"]["t"]["rows"] == [{"seed": 1, "pr": [0.9876, 0.5], "s": None}]
    assert data["machine"]["cores"] >= 1 and data["machine"]["date"] and "pycolmap" in data["machine"]["packages"]


def test_tables_are_written_from_the_files_and_a_hand_edit_is_found(on_path, tmp_path, monkeypatch):
    import harness
    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    import bench_tables
    args = harness.parse(harness.parser("A benchmark."), ["--results", str(tmp_path / "b.json")])
    results = harness.Results("benchmarks/b.py", args)
    table = results.table("t", [("seed", "seed", "{}"), ("f1", "F1", "{:.3f}")])
    for seed, f1 in ((0, 0.8431), (1, 0.9)):
        table.add(seed=seed, f1=f1)
    results.write()
    files = bench_tables.Results(tmp_path)
    doc = ("intro\n<!-- results: b.json t seed=0 -->\n| seed | F1 |\n|---|---|\n| 0 | 0.850 |\n"
           "<!-- /results -->\nafter\n")
    written = bench_tables.rewrite(doc, files)
    assert "| 0 | 0.843 |" in written and "| 1 |" not in written and "0.850" not in written
    assert written.startswith("intro\n") and written.endswith("<!-- /results -->\nafter\n")
    assert bench_tables.rewrite(written, files) == written  # what --check compares
    with pytest.raises(SystemExit, match="no such results file"):
        bench_tables.rewrite("<!-- results: nosuch.json t -->\n<!-- /results -->\n", files)


def test_real_photos_leaves_out_the_points_mostly_on_castles_tractor(on_path):
    import numpy as np
    import pycolmap
    import real_photos
    boxes = real_photos.read_vehicle("castle-P30")
    queries = {f"{i:04d}.jpg" for i in range(1, 30, 3)}  # real_photos' every third photo from the second
    assert len(boxes) == 19 and not set(boxes) & queries
    assert all(0 <= x0 < x1 <= 1024 and 0 <= y0 < y1 <= 683 for x0, y0, x1, y1 in boxes.values())
    assert real_photos.read_vehicle("fountain-P11") == {}
    # A point seen in three map photos: on the tractor in 0002 and 0003 (their boxes), not in 0005.
    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 500.0, 1024, 683))
    track = pycolmap.Track()
    for image_id, (name, xy) in enumerate((("0002.jpg", (500, 500)), ("0003.jpg", (700, 500)),
                                           ("0005.jpg", (100, 100))), start=1):
        model.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=image_id,
                                                          points2D=[pycolmap.Point2D(np.array(xy, float))]),
                                           pycolmap.Rigid3d())
        track.add_element(image_id, 0)
    point = model.points3D[model.add_point3D(np.array([0.0, 0.0, 5.0]), track)]
    assert real_photos.vehicle_share(model, point, boxes) == 2 / 3
    assert real_photos.vehicle_share(model, point, {}) == 0
