"""The colmap-cd command line: outputs, and one-line errors with exit status 2."""

import json
import re
import subprocess
import sys

import pytest
from helpers import keep_first_pairs, sparse_checksums

from colmap_cd.cli import main
from colmap_cd.db.schema import SCHEMA_VERSION
from colmap_cd.db.store import Store


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_init_queries_status_round_trip(map_copy, query_subset, capsys):
    ws = map_copy.root
    code, out, _ = _run(capsys, "init", ws, "--quiet")
    assert code == 0 and f"created cd_ schema version {SCHEMA_VERSION}; 48 map images" in out
    code, out, _ = _run(capsys, "init", ws, "--quiet")
    assert code == 0 and "already initialised" in out
    images, poses, intrinsics = query_subset(3)
    code, out, _ = _run(capsys, "queries", "add", ws, "--images", images, "--poses", poses,
                        "--intrinsics", intrinsics, "--batch", "b1", "--quiet")
    assert code == 0 and "batch b1: added 3 queries, skipped 0" in out
    code, out, _ = _run(capsys, "status", ws)
    assert code == 0
    lines = dict(line.split(None, 1) for line in out.splitlines() if not line.startswith(("map", "query", "3D")))
    assert lines["cd_queries"].strip() == "3" and lines["cd_runs"].strip() == "1"
    assert "map images     48" in out and "query images   3" in out


@pytest.mark.parametrize("case", ["missing workspace", "bad pose line", "not colmap", "status before init"])
def test_bad_input_gives_one_line_and_exit_2(map_copy, query_subset, capsys, case, tmp_path):
    ws = map_copy.root
    images, poses, intrinsics = query_subset(2)
    if case == "missing workspace":
        argv = ["init", tmp_path / "nowhere"]
    elif case == "bad pose line":
        assert main(["init", str(ws), "--quiet"]) == 0
        capsys.readouterr()
        poses.write_text(poses.read_text() + "extra.jpg 1 0 0\n")
        argv = ["queries", "add", ws, "--images", images, "--poses", poses, "--quiet"]
    elif case == "not colmap":
        map_copy.database.write_text("hello")
        argv = ["init", ws]
    else:
        argv = ["status", ws]
    before = sparse_checksums(map_copy.sparse)
    code, out, err = _run(capsys, *argv)
    assert code == 2
    assert err.startswith("colmap-cd: error: ") and err.count("\n") == 1, err
    assert sparse_checksums(map_copy.sparse) == before


def test_console_script_exit_status(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "colmap_cd.cli", "init", str(tmp_path / "none")],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"colmap-cd: error: {tmp_path / 'none' / 'database.db'}: no such database"


def test_usage_error_exit_status(capsys):
    with pytest.raises(SystemExit) as e:
        main(["queries", "add"])
    assert e.value.code == 2


def test_pairs_align_and_detect_commands_do_the_work(aligned_street, copy_workspace, street, capsys):
    ws = copy_workspace(aligned_street)
    code, out, _ = _run(capsys, "pairs", ws.root, "--quiet")
    assert code == 0 and out.strip() == ("198 pairs (180 queries within 1 m and 11.46 degrees, the others by "
                                         "co-visibility) for 186 of 186 queries, 0 new")
    keep_first_pairs(ws)
    code, out, _ = _run(capsys, "align", ws.root, "--workers", "2", "--quiet")
    aligned, rejected = map(int, re.fullmatch(r"aligned (\d+), rejected (\d+) of 16 pairs to do", out.strip()).groups())
    assert code == 0 and aligned + rejected == 16 and aligned >= 10
    code, out, _ = _run(capsys, "align", ws.root, "--quiet")
    assert code == 0 and out.strip() == "aligned 0, rejected 0 of 0 pairs to do"
    labels = f"labels:{street / 'gt' / 'semantics'}"
    code, out, _ = _run(capsys, "detect", ws.root, "--semantics", labels, "--workers", "2", "--quiet")
    probed = f"; {rejected} rejected pairs probed by their VPS poses" if rejected else ""
    assert code == 0 and out.strip() == f"detected changes in {aligned} of {aligned} aligned pairs to do{probed}"
    with Store(ws.database) as s:
        assert s.count_rows("cd_probes") == rejected
    code, out, err = _run(capsys, "align", ws.root, "--min-inliers", "2", "--quiet")
    assert code == 2 and err.strip() == "colmap-cd: error: --min-inliers must be at least 4, got 2"
    with pytest.raises(SystemExit) as e:
        main(["align", str(ws.root), "--model", "7dof"])
    assert e.value.code == 2


def test_detect_and_evaluate_commands(detected_street, street, copy_workspace, capsys):
    ws = copy_workspace(detected_street)
    labels = f"labels:{street / 'gt' / 'semantics'}"
    # The command's defaults are DetectOptions' defaults: nothing to detect again.
    code, out, _ = _run(capsys, "detect", ws.root, "--semantics", labels, "--quiet")
    assert code == 0 and out.strip() == "every aligned pair has its change masks already: nothing to do"
    code, out, _ = _run(capsys, "evaluate", "masks", ws.root, "--gt", street / "gt" / "change_masks", "--json")
    result = json.loads(out)
    with Store(ws.database, readonly=True) as store:
        num_detected = len(store.pairs("detected"))
    assert code == 0 and result["side"] == "map" and result["num_masks"] == num_detected > 100
    assert result["pooled"]["F1"] >= 0.82  # measured on seed 0: 0.849 (0.838 on a CPU without AVX)
    code, _, err = _run(capsys, "detect", ws.root, "--batch-size", "0")
    assert code == 2 and err.strip() == "colmap-cd: error: --batch-size must be at least 1, got 0"


def test_demo_command_runs_the_mission_on_the_sample(quarter_demo):
    """The demo (run by the fixture, the command line in a process of its own) on the sample's
    map with every fourth query."""
    out = quarter_demo
    text = (out / "demo.out").read_text()
    lines = text.splitlines()
    assert re.match(r"demo: 47 queries, \d+ of \d+ pairs aligned, [1-9]\d* master masks, [1-9]\d* changed 3D points",
                    lines[0]), lines[0]
    pairs_f1, master_f1, precision, recall = map(float, re.search(
        r"pairs \(map side\) ([\d.]+), master masks ([\d.]+); changed 3D points precision ([\d.]+), recall ([\d.]+)",
        text).groups())
    # Measured: 0.850, 0.890; 0.967 / 0.787 (the whole batch: 0.843, 0.888; 0.988 / 0.923).
    assert pairs_f1 >= 0.80 and master_f1 >= 0.84 and precision >= 0.92 and recall >= 0.74
    rows = {line.split(" | ")[0].strip("| "): line for line in lines
            if re.match(r"\| (original|filtered|re-mapped) ", line)}
    assert sorted(rows) == ["filtered", "original", "re-mapped"]
    for row in rows.values():
        localised, _, error = row.strip("| ").split(" | ")[1:]
        done, total = map(int, localised.split("/"))
        assert done == total and float(error) < 0.01
    index = out / "report" / "index.html"
    assert lines[-1].startswith(f"report: {index}") and index.is_file()
