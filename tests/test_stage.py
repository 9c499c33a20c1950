"""The stage skeleton: options checked at construction, runs recorded (also when they fail),
the declared invalidation chain, and results that depend on a model file's content."""

from dataclasses import dataclass

import pytest

from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.options import StageOptions, option
from colmap_cd.registry import downstream
from colmap_cd.stages.aggregate import observation_changes
from colmap_cd.stages.executors import WorkerState
from colmap_cd.stages.stage import invalidate, run_stage


@dataclass
class _Options(StageOptions):
    radius_px: float = option(50.0, "a radius", flag="--radius")
    min_votes: int = option(6, "votes")
    batch_size: int = option(8, "images per batch", runtime=True)

    def check(self):
        self.require("radius_px", self.radius_px > 0, "must be positive")
        self.require("min_votes", self.min_votes >= 1, "must be at least 1")


def test_options_are_checked_at_construction_with_the_flag_in_the_message():
    with pytest.raises(InputError, match=r"^--radius must be positive, got -1\.0$"):
        _Options(radius_px=-1.0)
    with pytest.raises(InputError, match=r"^--min-votes must be at least 1, got 0$"):
        _Options(min_votes=0)
    with pytest.raises(InputError, match=r"^--workers must be at least 0"):
        _Options(num_workers=-2)
    # Run-time fields do not decide results, so they are not recorded.
    assert _Options(batch_size=2, num_workers=3, progress=False).result_options() == {"radius_px": 50.0, "min_votes": 6}


def test_dependency_chain():
    assert downstream("align") == ["align", "detect", "aggregate", "propagate", "evidence"]
    assert downstream("detect") == ["detect", "aggregate", "propagate", "evidence"]
    assert downstream("describe") == ["describe", "propagate", "evidence"]
    assert downstream("propagate") == ["propagate", "evidence"]
    assert downstream("evidence") == ["evidence"]


def _table_counts(ws):
    with Store(ws.database) as s:
        counts = s.table_counts()
        counts["direct"], counts["indirect"] = (len(observation_changes(s, src)) for src in ("direct", "indirect"))
        counts["detected"] = len(s.pairs("detected"))
    return counts


def test_invalidating_aggregate_clears_exactly_what_depends_on_it(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    before = _table_counts(ws)
    assert before["cd_master_masks"] and before["direct"] and before["indirect"] and before["cd_point_changes"]
    with Store(ws.database) as s:
        with s.transaction():
            assert invalidate(s, "aggregate") == before["cd_master_masks"]
    after = _table_counts(ws)
    assert after["cd_master_masks"] == after["cd_observation_changes"] == after["cd_point_changes"] == 0
    kept = ("cd_pair_masks", "cd_feature_votes", "cd_alignments", "cd_global_descriptors", "cd_retrieval_models",
            "detected")
    assert {k: after[k] for k in kept} == {k: before[k] for k in kept}


def test_invalidating_describe_keeps_master_masks(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    before = _table_counts(ws)
    with Store(ws.database) as s:
        with s.transaction():
            invalidate(s, "describe")
    after = _table_counts(ws)
    assert after["cd_global_descriptors"] == after["cd_retrieval_models"] == after["indirect"] == 0
    assert after["cd_point_changes"] == 0
    assert after["cd_master_masks"] == before["cd_master_masks"] and after["direct"] == before["direct"]


class _Worker(WorkerState):
    def __init__(self):
        self.seen = []


def _fail_on_three(worker, item):
    if item == 3:
        raise RuntimeError("unit 3 failed")
    return item


def test_a_run_that_raises_is_recorded_failed_with_what_it_wrote(propagated_street, copy_workspace):
    ws = copy_workspace(propagated_street)
    options = _Options(num_workers=1, write_batch=2, progress=False)
    written = []

    def body(ctx):
        ctx.counts["written"] = 0

        def write(store, results):
            written.extend(results)
            ctx.counts["written"] += len(results)

        ctx.map([1, 2, 3, 4], _fail_on_three, _Worker, write, unit="image")

    with pytest.raises(RuntimeError, match="unit 3 failed"):
        run_stage(ws, "test_stage", options, body)
    with Store(ws.database) as s:
        run = s.runs()[-1]
    assert run["stage"] == "test_stage" and run["status"] == "failed" and run["finished_at"]
    assert run["counts"] == {"written": 2} and written == [1, 2]
    assert run["options"] == options.result_options()


def _broken_worker():
    raise InputError("worker could not open its inputs")


@pytest.mark.parametrize("num_workers", [1, 2])
def test_a_worker_that_cannot_start_fails_the_run(propagated_street, copy_workspace, num_workers):
    ws = copy_workspace(propagated_street)

    def body(ctx):
        ctx.map(list(range(8)), _fail_on_three, _broken_worker, lambda store, results: None, unit="image")

    with pytest.raises(InputError, match="worker could not open its inputs"):
        run_stage(ws, "test_stage", _Options(num_workers=num_workers, progress=False), body)


def test_a_second_process_on_one_workspace_is_refused_until_the_first_is_gone(aligned_street, copy_workspace,
                                                                             capsys):
    """Another colmap-cd process holds the workspace (here: stopped in the middle, then killed):
    a stage and init are refused with one line, exit 2, and nothing written; once
    the holder is gone, even killed with SIGKILL, the same command runs."""
    import signal
    import subprocess
    import sys

    from helpers import cd_rows

    from colmap_cd.cli import main
    from colmap_cd.colmap.workspace import workspace_lock

    ws = copy_workspace(aligned_street)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom colmap_cd.colmap.workspace import Workspace, workspace_lock\n"
         "with workspace_lock(Workspace.at(sys.argv[1])):\n    print('held', flush=True)\n    time.sleep(120)\n",
         str(ws.root)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = cd_rows(ws.database)
        for argv in (["detect", str(ws.root), "--quiet"], ["init", str(ws.root), "--quiet"]):
            assert main(argv) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and "another colmap-cd process is working on this workspace" in err[0], err
        assert cd_rows(ws.database) == before
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert main(["pairs", str(ws.root), "--quiet"]) == 0  # a stage that writes, and takes no time
    with Store(ws.database, readonly=True) as s:
        assert s.runs()[-1]["stage"] == "pairs" and s.runs()[-1]["status"] == "finished"
        assert s.integrity_check() == "ok"
    # Within one process the lock is re-entrant (run holds it over its stages).
    with workspace_lock(ws), workspace_lock(ws):
        pass
