"""`colmap-cd run`: one command for a batch, options from TOML, and `colmap-cd runs`."""

import json
import subprocess
import sys

import pytest
from helpers import cd_rows

from colmap_cd.cli import main as cli
from colmap_cd.config import read_config, stage_options
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.stages.evidence import point_changes
from colmap_cd.tools.run import BatchOptions, run_batch


def _config(tmp_path, text):
    path = tmp_path / "options.toml"
    path.write_text(text)
    return path


def test_config_errors_name_the_file_table_and_key(tmp_path):
    with pytest.raises(InputError, match=r"options.toml: unknown table \[allign\]"):
        read_config(_config(tmp_path, "[allign]\nmin_inliers = 80\n"))
    with pytest.raises(InputError, match=r"options.toml: \[align\] has unknown option 'min_inlier'"):
        read_config(_config(tmp_path, "[align]\nmin_inlier = 80\n"))
    with pytest.raises(InputError, match="options.toml: not valid TOML"):
        read_config(_config(tmp_path, "[align\n"))
    with pytest.raises(InputError, match="no such config file"):
        read_config(tmp_path / "none.toml")
    config = read_config(_config(tmp_path, "[align]\nmin_inliers = 2\n"))
    with pytest.raises(InputError, match="--min-inliers must be at least 4, got 2"):
        stage_options("align", config, {})


def test_defaults_config_and_flags_in_that_order(tmp_path):
    config = read_config(_config(tmp_path, '[detect]\nsemantics = "none"\nradius_px = 40.0\n'
                                           '[aggregate]\nmin_pairs = 10\n'))
    detect = stage_options("detect", config, {"semantics": "labels:/x"})
    assert detect.semantics == "labels:/x" and detect.radius_px == 40.0 and detect.min_segment_votes == 10
    assert stage_options("aggregate", config, {}).min_pairs == 10
    assert stage_options("propagate", config, {}).min_similarity == 0.25


def test_a_small_first_batch_runs_every_stage(map_copy, query_subset, street, tmp_path, capsys):
    """Six queries: with the default 20 pairs per master mask none forms, and the points still
    get states from the pairs' votes; with min_pairs = 1 from the config master masks form and
    the whole pipeline runs again, export included."""
    ws = map_copy.root
    assert cli(["init", str(ws), "--quiet"]) == 0
    images, poses, intrinsics = query_subset(6)
    argv = ["run", str(ws), "--images", str(images), "--poses", str(poses), "--intrinsics", str(intrinsics),
            "--semantics", f"labels:{street / 'gt' / 'semantics'}", "--batch", "first", "--workers", "1", "--quiet",
            "--num-threads", "1", "--extraction-memory-gb", "2"]
    assert cli(argv) == 0
    out = capsys.readouterr().out
    assert "batch first: 6 queries" in out and " 0 master masks" in out and "| evidence |" in out
    config = _config(tmp_path, "[aggregate]\nmin_pairs = 1\n")
    assert cli(argv + ["--config", str(config), "--export", str(tmp_path / "filtered")]) == 0
    out = capsys.readouterr().out
    assert "| queries add | added 0, skipped 6 |" in out and "| propagate |" in out and "| export |" in out
    assert (tmp_path / "filtered" / "points3D.bin").is_file()
    assert cli(["runs", str(ws), "--json"]) == 0
    runs = json.loads(capsys.readouterr().out)
    aggregate_runs = [r for r in runs if r["stage"] == "aggregate"]
    assert [r["options"]["min_pairs"] for r in aggregate_runs] == [20, 1]
    assert all(r["status"] == "finished" for r in runs)


def test_a_bad_extraction_option_stops_run_and_watch_before_any_work(map_copy, query_subset, capsys):
    ws = map_copy.root
    images, poses, intrinsics = query_subset(2)
    assert cli(["run", str(ws), "--images", str(images), "--poses", str(poses), "--intrinsics", str(intrinsics),
                "--extraction-memory-gb", "0", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--extraction-memory-gb must be positive" in err, err
    with Store(ws / "database.db", readonly=True) as store:
        assert store.schema_version() is None  # not even initialised
    # watch refuses it at its start, not batch after batch.
    (inbox := ws.parent / "inbox").mkdir()
    assert cli(["watch", str(ws), str(inbox), "--extraction-memory-gb", "0", "--once", "--quiet"]) == 2
    assert "--extraction-memory-gb must be positive" in capsys.readouterr().err


def test_rerunning_a_batch_changes_nothing(propagated_street, copy_workspace, street):
    ws = copy_workspace(propagated_street)
    before = cd_rows(ws.database)
    q = street / "queries"
    result = run_batch(ws, BatchOptions(q / "images", q / "poses.txt", q / "intrinsics.txt", batch="all",
                                        semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False))
    stages = result["stages"]
    assert stages["queries add"][0] == {"added": 0, "skipped": 186}
    assert stages["align"][0]["pairs"] == stages["detect"][0]["pairs"] == stages["aggregate"][0]["map_images"] == 0
    assert stages["describe"][0]["described"] == 0 and stages["propagate"][0] == {"skipped": True}
    assert stages["evidence"][0] == {"skipped": True}
    after = cd_rows(ws.database)
    assert {k: v for k, v in after.items() if k != "cd_runs"} == {k: v for k, v in before.items() if k != "cd_runs"}
    s = result["summary"]
    assert (s["pairs"], s["aligned"], s["masks"], s["master_masks"]) == (198, 163, 163, 5)
    with Store(ws.database) as store:
        assert s["points_changed"] == len(point_changes(store, changed_only=True)) > 1000


_SIGNATURES_AFTER_A_RUN = r"""
import json, sys
from numba.core.registry import CPUDispatcher
from colmap_cd.cli import main
from colmap_cd.kernel.preload import preload_worker_code

def signatures():
    return {f"{m}.{n}": sorted(map(str, d.signatures)) for m, mod in list(sys.modules.items())
            if m.startswith("colmap_cd.") for n, d in vars(mod).items() if isinstance(d, CPUDispatcher)}

preload_worker_code()
before = signatures()
code = main(sys.argv[1:])
print(json.dumps({"code": code, "before": before, "after": signatures()}))
"""


def test_the_preloaded_code_is_what_a_runs_stages_call(map_copy, query_subset, tmp_path):
    """The loops the driver preloads for its pool workers (kernel/preload.py) are every compiled
    loop, in every signature, that a run's stages call: in a fresh process that preloads and then
    runs a batch in process (--workers 1), no compiled loop gains a signature."""
    images, poses, intrinsics = query_subset(6)
    command = ["run", str(map_copy.root), "--images", str(images), "--poses", str(poses), "--intrinsics",
               str(intrinsics), "--batch", "b", "--workers", "1", "--quiet"]
    done = subprocess.run([sys.executable, "-c", _SIGNATURES_AFTER_A_RUN, *command], capture_output=True, text=True,
                          cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.splitlines()[-1])
    assert out["code"] == 0
    loaded = {name for name, signatures in out["before"].items() if signatures}
    assert {"colmap_cd.kernel.matching_loops.fold_two_nearest", "colmap_cd.kernel.segmentation.felzenszwalb._merge",
            "colmap_cd.kernel.segmentation.felzenszwalb._edge_keys"} <= loaded
    assert out["after"] == out["before"]
