"""The dask executor: the stages run on the workers of a dask.distributed LocalCluster on
loopback and write exactly what the local process pool writes."""

import shutil
import sqlite3

import pytest
from helpers import table_rows

from colmap_cd.cli import main
from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.errors import InputError
from colmap_cd.options import StageOptions
from colmap_cd.stages import aggregate, align, describe, detect, evidence, pairs, propagate
from colmap_cd.stages.queries import QueryBatchOptions, add_queries

# What the stages compute (cd_runs and cd_meta hold times and run ids).
RESULT_TABLES = ("cd_pairs", "cd_alignments", "cd_pair_masks", "cd_feature_votes", "cd_probes", "cd_master_masks",
                 "cd_global_descriptors", "cd_observation_changes", "cd_point_changes", "cd_point_evidence")


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes of two threads each (so one process runs two work units at once)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=2, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as c:
        yield c


def _result_rows(db_path) -> dict[str, list]:
    return table_rows(db_path, RESULT_TABLES)


def test_executor_options_are_checked():
    with pytest.raises(InputError, match=r"^--scheduler is needed with --executor dask"):
        StageOptions(executor="dask")
    with pytest.raises(InputError, match=r"^--executor must be one of local, dask, got 'spark'$"):
        StageOptions(executor="spark")


def test_every_parallel_stage_on_dask_writes_what_the_local_pool_writes(cluster, street, query_subset, tmp_path):
    """A batch of 24 queries through every stage, on the local pool and on dask: the same rows
    (the queries' SIFT extracted here or on the workers; pairs need 400 inliers, so that some
    are rejected and probed; master masks are made of 2 pairs, so that the batch makes some)."""
    images, poses, intrinsics = query_subset(24)
    rows = {}
    for name, executor in (("local", {"num_workers": 2}),
                           ("dask", {"executor": "dask", "scheduler": cluster.scheduler_address})):
        ws = Workspace.at(tmp_path / name)
        shutil.copytree(street / "map", ws.root)
        init_workspace(ws)
        add_queries(ws, QueryBatchOptions(images, poses, intrinsics, batch="b", progress=False, **executor))
        run = {"progress": False, **executor}
        pairs.main(ws, pairs.PairOptions(progress=False))
        counts = align.main(ws, align.AlignOptions(min_inliers=400, **run))
        assert counts["aligned"] > 8 and counts["rejected"] > 2, counts
        detect.main(ws, detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", **run))
        aggregate.main(ws, aggregate.AggregateOptions(min_pairs=2, **run))
        describe.main(ws, describe.DescribeOptions(**run))
        propagate.main(ws, propagate.PropagateOptions(progress=False))
        evidence.main(ws, evidence.EvidenceOptions(progress=False))
        rows[name] = _result_rows(ws.database)
        with sqlite3.connect(ws.database) as conn:
            rows[name]["features"] = conn.execute(
                "SELECT i.name, k.data, d.data FROM images i JOIN keypoints k USING (image_id)"
                " JOIN descriptors d USING (image_id) ORDER BY i.name").fetchall()
    for table in (*RESULT_TABLES, "features"):
        assert rows["dask"][table], table
        assert rows["dask"][table] == rows["local"][table], f"{table} differs between the dask and local executors"
    # The workers' states (read-only connections) were closed when each stage ended.
    from distributed import Client
    with Client(cluster.scheduler_address) as client:
        left = client.run(_states_left)
    assert len(left) == 2 and set(left.values()) == {0}


def _states_left() -> int:
    from colmap_cd.stages.executors import DaskExecutor
    return DaskExecutor.states_left()


def test_a_work_unit_error_on_a_worker_reaches_the_command_line(cluster, aligned_street, copy_workspace, capsys,
                                                                tmp_path):
    """Bad input found on a worker (label maps missing from their folder): the one-line error
    and exit 2, as with the local pool, and no masks written."""
    ws = copy_workspace(aligned_street)
    (tmp_path / "labels_empty").mkdir()
    argv = ["detect", str(ws.root), "--executor", "dask", "--scheduler", cluster.scheduler_address, "--quiet",
            "--semantics", f"labels:{tmp_path / 'labels_empty'}"]
    assert main(argv) == 2
    err = _our_lines(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith("colmap-cd: error:") and "missing or unreadable label map" in err[0]
    assert not _result_rows(ws.database)["cd_pair_masks"]


def test_a_scheduler_that_does_not_answer_is_one_line(aligned_street, copy_workspace, capsys):
    from colmap_cd.db.store import Store
    from colmap_cd.stages.stage import invalidate

    ws = copy_workspace(aligned_street)
    with Store(ws.database) as s, s.transaction():
        invalidate(s, "align")  # pairs to align again
    assert main(["align", str(ws.root), "--executor", "dask", "--quiet"]) == 2
    assert "--scheduler is needed with --executor dask" in capsys.readouterr().err
    assert main(["align", str(ws.root), "--executor", "dask", "--scheduler", "tcp://127.0.0.1:9", "--quiet"]) == 2
    err = _our_lines(capsys.readouterr().err)
    assert len(err) == 1 and "--scheduler tcp://127.0.0.1:9: no dask scheduler answers there" in err[0], err


def _our_lines(stderr: str) -> list[str]:
    # The LocalCluster's workers share this process's stderr and log their own view of a failed task.
    return [line for line in stderr.splitlines() if line.startswith("colmap-cd")]
