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

import argparse
import shutil
import sqlite3
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import psutil
import pycolmap
from sample_workspace import built_street, ingested_workspace, work_folder

from colmap_cd.colmap.workspace import Workspace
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
    stop = threading.Event()
    me = psutil.Process()

    def sample():
        while not stop.is_set():
            rss = pss = 0
            for p in [me] * include_self + me.children(recursive=True):
                try:
                    info = p.memory_full_info()
                except psutil.Error:
                    continue
                rss, pss = rss + info.rss, pss + info.pss
            out["rss"], out["pss"] = max(out["rss"], rss), max(out["pss"], pss)
            stop.wait(0.05)
    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        yield out
    finally:
        stop.set()
        thread.join()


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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, help="keep the street here (default: a temporary folder)")
    parser.add_argument("--size", default="small", choices=("small", "medium"))
    parser.add_argument("--run-only", action="store_true", help="only the peak memory of `run`")
    args = parser.parse_args()
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    from distributed import LocalCluster

    with work_folder(args.work, "colmap_cd_executors_") as work:
        street = built_street(work, f"street_{args.size}_s0", seed=0, size=args.size)
        base_root = work / f"ws_executors_{args.size}"
        base = Workspace.at(base_root) if base_root.exists() else ingested_workspace(street, base_root)
        pairs.main(base, pairs.PairOptions(progress=False))
        with sqlite3.connect(base.database) as conn:
            num_pairs = conn.execute("SELECT count(*) FROM cd_pairs").fetchone()[0]
        print(f"{args.size} street seed 0: {num_pairs} pairs selected; {psutil.cpu_count()} cores")
        if not args.run_only:
            print("| executor | workers | align s/pair | detect s/pair | align + detect s | speed-up | "
                  "same results | peak memory, process tree: RSS / PSS |")
            print("|---|---|---|---|---|---|---|---|")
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
            print(f"| {executor} | {workers} | {a / num_pairs:.3f} | {d / num_pairs:.3f} | {a + d:.1f} | "
                  f"{baseline / (a + d):.2f}x | {'yes' if result == reference else 'NO'} | "
                  f"{peak['rss'] / 2**30:.2f} / {peak['pss'] / 2**30:.2f} GiB |", flush=True)

        run_root = work / "ws_executors_run"
        shutil.rmtree(run_root, ignore_errors=True)
        shutil.copytree(street / "map", run_root)
        from colmap_cd.colmap.workspace import init_workspace
        init_workspace(Workspace.at(run_root))
        with peak_tree_memory() as peak:
            start = time.perf_counter()
            run_batch(Workspace.at(run_root), BatchOptions(
                street / "queries" / "images", street / "queries" / "poses.txt", street / "queries" / "intrinsics.txt",
                batch="bench", semantics=f"labels:{street / 'gt' / 'semantics'}", num_workers=2, progress=False))
            seconds = time.perf_counter() - start
        print(f"\n`colmap-cd run` of the batch, 2 local workers: {seconds:.1f} s, peak memory of the process tree "
              f"RSS {peak['rss'] / 2**30:.2f} GiB, PSS {peak['pss'] / 2**30:.2f} GiB")
        shutil.rmtree(run_root)
    sys.exit(1 if differ else 0)  # a result that differs between the executors fails the benchmark


if __name__ == "__main__":
    main()
