"""Crash safety: a stage killed with SIGKILL in the middle of its work leaves a consistent
database, and the next run finishes the rest with the results of an uninterrupted run."""

import os
import signal
import subprocess
import sys
import time

import pytest
from helpers import table_rows

from colmap_cd.db.store import Store
from colmap_cd.stages.aggregate import observation_changes

# Runs one stage on the workspace argv[2] with 2 worker processes and small write batches (so a
# kill lands between many commits); the options decide nothing else than the defaults.
RUN_STAGE = """
import sys
from colmap_cd.stages import aggregate, align, detect, propagate
from colmap_cd.colmap.workspace import Workspace
stage, root, labels = sys.argv[1:4]
ws = Workspace.at(root)
run = dict(num_workers=2, progress=False)
if stage == "align":
    align.main(ws, align.AlignOptions(write_batch=8, **run))
elif stage == "detect":
    detect.main(ws, detect.DetectOptions(semantics="labels:" + labels, write_batch=4, **run))
elif stage == "aggregate":
    aggregate.main(ws, aggregate.AggregateOptions(write_batch=2, **run))
else:
    propagate.main(ws, propagate.PropagateOptions(progress=False))
"""

RESULTS = {"align": "cd_alignments", "detect": "cd_pair_masks", "aggregate": "cd_master_masks",
           "propagate": "cd_observation_changes"}
# What each stage's results are compared on after the resumed run (what it and the stages
# before it wrote; the reference also holds what later stages wrote).
COMPARED = {"align": ("cd_pairs", "cd_alignments"), "detect": ("cd_pairs", "cd_pair_masks"),
            "aggregate": ("cd_master_masks", "cd_feature_votes"), "propagate": ("cd_observation_changes",)}


def _compared(db, stage) -> dict:
    rows = table_rows(db, COMPARED[stage])
    if stage == "aggregate":  # and the direct marks it wrote (propagate's indirect ones are cleared)
        with Store(db, readonly=True) as s:
            rows["direct"] = sorted(map(repr, observation_changes(s, "direct")))
    return rows


def _count(db, table) -> int:
    with Store(db, readonly=True) as s:
        return s.count_rows(table)


def _running(db, stage) -> bool:
    with Store(db, readonly=True) as s:
        return any(r["stage"] == stage and r["status"] == "running" for r in s.runs())


def _kill_when(cmd, until, limit_s=300.0) -> bool:
    """Start cmd and SIGKILL it once until() holds; False when it finished first."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    started = time.monotonic()
    try:
        while proc.poll() is None and time.monotonic() - started < limit_s:
            if until():
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                return True
            time.sleep(0.02)
        return False
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture
def before_stage(quarter_aligned, quarter_detected, propagated_street, copy_workspace):
    """A copy of the workspace as it is before ``stage`` ran, and the finished reference: the
    quarter street's for align and detect (47 queries, 50 pairs), the whole street's after."""
    from colmap_cd.stages.stage import invalidate

    def make(stage):
        reference = {"align": quarter_aligned, "detect": quarter_detected}.get(stage, propagated_street)
        ws = copy_workspace(reference)
        with Store(ws.database) as s, s.transaction():
            invalidate(s, stage)
        return ws, reference
    return make


# Kill points: as soon as the stage's run is recorded (before or while the first units
# run), after its first committed batch, and when about half its results are in.
@pytest.mark.parametrize("stage,when", [("align", "first"), ("align", "half"), ("detect", "started"),
                                        ("detect", "first"), ("detect", "half"), ("aggregate", "first"),
                                        ("propagate", "started")])
def test_a_stage_killed_midway_resumes_to_the_uninterrupted_result(stage, when, before_stage, street):
    ws, reference = before_stage(stage)
    db = ws.database
    total = _count(reference.database, RESULTS[stage])
    assert total > 4
    target = {"started": None, "first": 1, "half": total // 2}[when]

    def until():
        if target is None:
            return _running(db, stage)
        return _count(db, RESULTS[stage]) >= target

    cmd = [sys.executable, "-c", RUN_STAGE, stage, str(ws.root), str(street / "gt" / "semantics")]
    assert _kill_when(cmd, until), f"{stage} finished before the kill point {when!r}"
    written = _count(db, RESULTS[stage])
    assert written < total
    with Store(db, readonly=True) as s:
        assert s.integrity_check() == "ok"

    # The next run (the killed run's worker processes died with it: the lock is free).
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert _compared(db, stage) == _compared(reference.database, stage)
    with Store(db, readonly=True) as s:
        runs = [r for r in s.runs() if r["stage"] == stage]
        # The killed run is recorded failed (interrupted) by the next one.
        assert [r["status"] for r in runs[-2:]] == ["failed", "finished"]
        assert runs[-2]["counts"].get("interrupted") is True


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(c) for c in f.read().split()]


def test_a_worker_killed_midway_ends_the_command_with_exit_3(before_stage):
    """A pool worker SIGKILLed (as the out-of-memory killer does) while align runs: the command
    ends at once with one line and exit status 3 instead of waiting for ever for the unit the
    worker held; what was committed stays and the next run finishes the rest."""
    ws, reference = before_stage("align")
    cmd = [sys.executable, "-m", "colmap_cd.cli", "align", str(ws.root), "--workers", "2", "--write-batch", "8",
           "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started = time.monotonic()
        while _count(ws.database, RESULTS["align"]) < 1 and time.monotonic() - started < 300:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        workers = _children(proc.pid)
        assert len(workers) == 2
        os.kill(workers[0], signal.SIGKILL)
        killed = time.monotonic()
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 3, err
    assert time.monotonic() - killed < 60
    assert err.strip().splitlines() == [
        "colmap-cd: error: a worker process was killed by SIGKILL in the middle of its work (out of memory? "
        "fewer --workers need less); what was committed stays, the next run goes on from there"]
    with Store(ws.database, readonly=True) as s:
        assert s.integrity_check() == "ok"
    assert subprocess.run(cmd, capture_output=True, timeout=600).returncode == 0
    assert _compared(ws.database, "align") == _compared(reference.database, "align")
