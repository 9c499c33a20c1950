"""The executors side by side: align + detect on the sample street with the local process pool
and with a dask.distributed LocalCluster, 1 and 2 workers, in one run.

    python benchmarks/executors.py [--work DIR] [--size small|medium] [--run-only]

Builds (or reuses, under --work) the street (seed 0), ingests its queries and selects pairs once,
then for each executor and worker count runs align and detect (label-map semantics, nothing
cached) on a fresh copy and prints wall time per pair, the speed-up over one local worker,
whether the results equal the local pool's bit for bit, and the peak memory of the whole
process tree (driver, pool or dask workers; RSS and PSS, sampled every 50 ms). A last row runs the
whole `colmap-cd run` of the batch (2 local workers) for its peak memory (--run-only: just that).
"""

import shutil
import sqlite3
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import harness
import psutil

from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import align, detect, pairs
from colmap_cd.tools.run import BatchOptions, run_batch

RESULTS = ("cd_alignments", "cd_pair_masks", "cd_feature_votes")


@contextmanager
def peak_tree_memory(include_self: bool = True):
    """Yields a dict whose "rss" and "pss" are, afterwards, the peak sums over this process
    (unless not include_self) and all its descendants of their resident and proportional set
    sizes (bytes). Forked workers share the driver's pages, which RSS counts in each process
    and PSS splits between them."""
    out = {"rss": 0, "pss": 0}
    me = psutil.Process()

    def sample():
        rss = pss = 0
        for p in [me] * include_self + me.children(recursive=True):
            try:
                info = p.memory_full_info()
            except psutil.Error:
                continue
            rss, pss = rss + info.rss, pss + info.pss
        out["rss"], out["pss"] = max(out["rss"], rss), max(out["pss"], pss)
    with harness.sampled(sample):
        yield out


def rows(db: Path) -> dict:
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return {t: sorted(map(repr, conn.execute(f"SELECT * FROM {t}"))) for t in RESULTS}
    finally:
        conn.close()


def timed_stages(base: Workspace, root: Path, street: Path, executor: dict) -> tuple[float, float, dict, dict]:
    """(align s, detect s, peak tree memory {"rss", "pss"} bytes, result rows) on a copy of base."""
    if root.exists():
        shutil.rmtree(root)
    shutil.copytree(base.root, root)
    ws = Workspace.at(root)
    with peak_tree_memory() as peak:
        start = time.perf_counter()
        align.main(ws, align.AlignOptions(progress=False, **executor))
        aligned = time.perf_counter()
        detect.main(ws, detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False,
                                             **executor))
        done = time.perf_counter()
    result = rows(ws.database)
    shutil.rmtree(root)
    return aligned - start, done - aligned, peak, result


def main():
    parser = harness.parser(__doc__)
    parser.add_argument("--size", default="small", choices=("small", "medium"), help="the street (default: small)")
    parser.add_argument("--run-only", action="store_true", help="only the peak memory of `run`")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    from distributed import LocalCluster

    with harness.work_folder(args.work, "colmap_cd_executors_") as work:
        street = harness.sample_street(work / f"street_{args.size}_s0", seed=0, size=args.size)
        base_root = work / f"ws_executors_{args.size}"
        base = Workspace.at(base_root) if base_root.exists() else harness.ingested_workspace(street, base_root)
        pairs.main(base, pairs.PairOptions(progress=False))
        with Store(base.database, readonly=True) as store:
            num_pairs = len(store.pairs())
        print(f"{args.size} street seed 0: {num_pairs} pairs selected; {psutil.cpu_count()} cores")
        table = None if args.run_only else results.table("executors", [
            ("executor", "executor", "{}"), ("workers", "workers", "{}"),
            ("align_s_per_pair", "align s/pair", "{:.3f}"),
            ("detect_s_per_pair", "detect s/pair", "{:.3f}"), ("seconds", "align + detect s", "{:.1f}"),
            ("speed_up", "speed-up", "{:.2f}x"), ("same", "same results", "{}"),
            ("peak_gib", "peak memory, process tree: RSS / PSS", "{:.2f} / {:.2f} GiB")])
        reference, baseline, differ = None, None, False
        for executor, workers in () if args.run_only else (("local", 1), ("local", 2), ("dask", 1), ("dask", 2)):
            if executor == "local":
                options, cluster = {"num_workers": workers}, None
            else:
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=None)
                options = {"executor": "dask", "scheduler": cluster.scheduler_address}
            try:
                a, d, peak, result = timed_stages(base, work / "ws_executors_run", street, options)
            finally:
                if cluster is not None:
                    cluster.close()
            reference = reference or result
            differ |= result != reference
            baseline = baseline or a + d
            table.add(executor=executor, workers=workers, align_s_per_pair=a / num_pairs,
                      detect_s_per_pair=d / num_pairs, seconds=a + d, speed_up=baseline / (a + d),
                      same="yes" if result == reference else "NO", peak_gib=(peak["rss"] / 2**30, peak["pss"] / 2**30))

        run_root = work / "ws_executors_run"
        shutil.rmtree(run_root, ignore_errors=True)
        shutil.copytree(street / "map", run_root)
        init_workspace(Workspace.at(run_root))
        with peak_tree_memory() as peak:
            start = time.perf_counter()
            run_batch(Workspace.at(run_root), BatchOptions(
                street / "queries" / "images", street / "queries" / "poses.txt", street / "queries" / "intrinsics.txt",
                batch="bench", semantics=f"labels:{street / 'gt' / 'semantics'}", num_workers=2, progress=False))
            seconds = time.perf_counter() - start
        run = results.table("run", [("command", "command", "{}"), ("seconds", "s", "{:.1f}"),
                                    ("peak_gib", "peak memory of the process tree: RSS / PSS", "{:.2f} / {:.2f} GiB")])
        run.add(command="`colmap-cd run` of the batch, 2 local workers", seconds=seconds,
                peak_gib=(peak["rss"] / 2**30, peak["pss"] / 2**30))
        shutil.rmtree(run_root)
    results.write()
    sys.exit(1 if differ else 0)  # a result that differs between the executors fails the benchmark


if __name__ == "__main__":
    main()
