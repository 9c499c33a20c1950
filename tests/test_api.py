"""colmap_cd.api: the commands' functions return what the commands print, as data, on the
sample street's workspace (the process_batch example runs the stages through it)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from colmap_cd import api
from colmap_cd.cli import main as cli


def _printed(capsys, *argv) -> dict | list:
    assert cli([*map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_the_functions_return_what_the_commands_print(propagated_street, copy_workspace, street, tmp_path, capsys):
    ws = copy_workspace(propagated_street)
    status = api.status(ws.root)
    assert status["map_images"] == 48 and status["query_images"] == 186 and status["tables"]["cd_pairs"] == 198
    assert api.runs(ws.root) == _printed(capsys, "runs", ws.root)
    assert json.loads(json.dumps(api.changes(ws.root))) == json.loads(_run_json(capsys, "changes", ws.root))
    gt = street / "gt"
    assert api.evaluate_points(ws.root, gt) == _printed(capsys, "evaluate", "points", ws.root, "--gt", gt)
    masks = api.evaluate_masks(ws.root, api.EvaluateMasksOptions(gt=gt))
    assert masks == _printed(capsys, "evaluate", "masks", ws.root, "--gt", gt)
    # Map versions: release twice, diff, check out, roll back.
    first = api.release(ws.root, api.ReleaseOptions(progress=False))
    second = api.release(ws.root, api.ReleaseOptions(min_confidence=0.5, progress=False))
    assert (first["version"], second["version"]) == (1, 2)
    assert [v["version"] for v in api.versions(ws.root)] == [0, 1, 2]
    assert api.diff(ws.root, 1, 2)["points3D"]["removed"]
    assert api.checkout(ws.root, 1, tmp_path / "v1")["version"] == 1
    assert api.checkout(ws.root, 0, tmp_path / "v0") is None
    assert api.rollback(ws.root, 1) == [2]
    # A stage with nothing to do says so, as its command does.
    assert api.align(ws.root) == {"pairs": 0, "aligned": 0, "rejected": 0}
    with pytest.raises(api.InputError, match="--min-inliers"):
        api.AlignOptions(min_inliers=2)


def _run_json(capsys, *argv) -> str:
    assert cli([*map(str, argv), "--format", "json"]) == 0
    return capsys.readouterr().out


def test_importing_pycolmap_first_is_refused_with_the_order_to_use():
    """pycolmap imported first breaks OpenCV's PNG writer (the process aborts): colmap_cd says so
    on import; OpenCV, then pycolmap, then colmap_cd works and writes PNGs."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    refused = subprocess.run([sys.executable, "-c", "import pycolmap, colmap_cd"], capture_output=True, text=True,
                             env=env)
    assert refused.returncode == 1
    assert "ImportError: import colmap_cd (or cv2) before pycolmap" in refused.stderr
    works = subprocess.run([sys.executable, "-c", "import cv2, pycolmap, numpy\nfrom colmap_cd.db.blobs import "
                            "encode_image\nprint(len(encode_image(numpy.zeros((8, 8), numpy.uint8))))"],
                           capture_output=True, text=True, env=env)
    assert works.returncode == 0 and int(works.stdout) > 0, works.stderr
