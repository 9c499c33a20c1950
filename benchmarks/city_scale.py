"""City scale: a 17,652-image map and 1,945 queries (the paper's D285 run), pairs, align and
detect with 1 and 2 workers, local and dask, time per pair and peak memory, against the same
batch on the sample street's own 48-image map in the same run.

    python benchmarks/city_scale.py [--work DIR] [--map-images N] [--queries N]

The city is the small street (seed 0) tiled on a grid of 368 blocks (city_workspace.py: real
images, SIFT features, matches and points, 7.5 GB of database). Queries arrive in batches, as
crowd-sourced ones do: the first four blocks' queries (186 each) are one batch per executor
configuration, then the other 1,201 as one batch with 2 local workers, so the last rows show
how memory grows with the pairs of a batch and with those already done. Each batch is
ingested (`queries add`), paired (`pairs` over every query so far) and run through align and
detect (label-map semantics, nothing cached), each step the `colmap-cd` command in its own
process, as a user runs it. Memory is the peak over the processes a step started (the command,
its pool workers, a LocalCluster's worker processes; not dask's scheduler, which runs in this
benchmark's process), RSS and PSS: forked workers share the driver's pages, which RSS counts
once per process and PSS splits.
"""

import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import harness
import psutil
from city_workspace import build_city
from executors import peak_tree_memory

CONFIGURATIONS = (("local", 1), ("local", 2), ("dask", 1), ("dask", 2))


def batch_files(city: Path, first: int, count: int, name: str) -> tuple[Path, Path]:
    """poses and intrinsics files of queries first .. first + count - 1 of the city."""
    out = []
    for kind in ("poses", "intrinsics"):
        lines = (city / "queries" / f"{kind}.txt").read_text().splitlines()[first:first + count]
        path = city / "queries" / f"{name}.{kind}.txt"
        path.write_text("\n".join(lines) + "\n")
        out.append(path)
    return out[0], out[1]


class Table:
    """The steps' table: a row per step of a batch."""

    def __init__(self, results: harness.Results):
        self.table = results.table("steps", [
            ("map", "map", "{}"), ("batch", "batch", "{}"), ("queries", "queries", "{}"),
            ("before", "pairs done before", "{}"), ("step", "step", "{}"), ("executor", "executor, workers", "{}"),
            ("pairs", "pairs", "{}"), ("seconds", "s", "{:.1f}"), ("s_per_pair", "s/pair", "{:.3f}"),
            ("peak_gib", "peak memory RSS / PSS (GiB)", "{:.2f} / {:.2f}")])

    def row(self, where, batch, num_queries, before, step, executor, count, seconds, peak):
        self.table.add(map=where, batch=batch, queries=num_queries, before=before, step=step, executor=executor,
                       pairs=count, seconds=seconds, s_per_pair=seconds / count if count else None,
                       peak_gib=(peak["rss"] / 2**30, peak["pss"] / 2**30))


def colmap_cd(*args) -> tuple[float, dict]:
    """Run the colmap-cd command in its own process: (wall seconds, peak memory of every process
    this one started: the command, its pool workers and a LocalCluster's workers, not this
    benchmark's own process, where the cluster's scheduler runs)."""
    with peak_tree_memory(include_self=False) as peak:
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "colmap_cd.cli", *map(str, args), "--quiet"], check=True,
                       stdout=subprocess.DEVNULL)
        seconds = time.perf_counter() - start
    return seconds, peak


def count(ws: Path, table: str, what: str = "*") -> int:
    with sqlite3.connect(f"file:{ws / 'database.db'}?mode=ro", uri=True) as conn:
        return conn.execute(f"SELECT count({what}) FROM {table}").fetchone()[0]  # noqa: S608


def run_batch(table: Table, where: str, ws: Path, images: Path, poses: Path, intrinsics: Path,
              semantics: Path, batch: str, executor: str, workers: int) -> None:
    """queries add, pairs, align and detect of one batch, a table row each."""
    from distributed import LocalCluster
    before = count(ws, "cd_alignments")
    queries_before = count(ws, "cd_queries")
    seconds, peak = colmap_cd("queries", "add", ws, "--images", images, "--poses", poses, "--intrinsics", intrinsics,
                              "--batch", batch)
    n = count(ws, "cd_queries") - queries_before
    table.row(where, batch, n, before, "queries add (SIFT, 2 threads)", "", 0, seconds, peak)
    pairs_before = count(ws, "cd_pairs")
    seconds, peak = colmap_cd("pairs", ws)
    map_images = count(ws, 'images') - queries_before - n
    table.row(where, batch, n, before, f"pairs ({queries_before + n} queries x {map_images}"
              " map images)", "", count(ws, "cd_pairs") - pairs_before, seconds, peak)
    cluster = None
    if executor == "dask":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None)
        options = ["--executor", "dask", "--scheduler", cluster.scheduler_address]
    else:
        options = ["--workers", workers]
    try:
        todo = count(ws, "cd_pairs") - pairs_before
        seconds, peak = colmap_cd("align", ws, *options)
        table.row(where, batch, n, before, "align", f"{executor}, {workers}", todo, seconds, peak)
        detected_before = count(ws, "cd_pair_masks", "DISTINCT pair_id")  # a row per side
        seconds, peak = colmap_cd("detect", ws, "--semantics", f"labels:{semantics}", *options)
        table.row(where, batch, n, before, "detect", f"{executor}, {workers}",
                  count(ws, "cd_pair_masks", "DISTINCT pair_id") - detected_before, seconds, peak)
    finally:
        if cluster is not None:
            cluster.close()


def main():
    parser = harness.parser(__doc__)
    parser.add_argument("--map-images", type=int, default=17_652, metavar="N", help="map images (default: 17652)")
    parser.add_argument("--queries", type=int, default=1_945, metavar="N", help="queries (default: 1945)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)

    with harness.work_folder(args.work, "colmap_cd_city_") as work:
        street = harness.sample_street(work / "street_small_s0", seed=0)
        city = work / "city"
        start = time.perf_counter()
        figures = build_city(street, city, args.map_images, args.queries)
        seconds = time.perf_counter() - start
        print(f"city: {figures['map_images']} map images in {figures['blocks']} blocks, {figures['points3D']} points, "
              f"{figures['observations']} observations, database {figures['database_bytes'] / 2**30:.1f} GiB; "
              f"queries in {figures['query_blocks']} blocks; built in {seconds:.0f} s; {psutil.cpu_count()} cores\n")
        table = Table(results)

        # The baseline: the first batch on the street's own map.
        small = work / "ws_street"
        shutil.rmtree(small, ignore_errors=True)
        shutil.copytree(street / "map", small)
        colmap_cd("init", small)
        run_batch(table, "street (48 images)", small, street / "queries" / "images",
                  street / "queries" / "poses.txt", street / "queries" / "intrinsics.txt", street / "gt" / "semantics",
                  "c0000", "local", 2)
        shutil.rmtree(small)

        ws = city / "map"
        seconds, peak = colmap_cd("init", ws)
        table.row("city", "", 0, 0, "init (validate, cd_ tables)", "", 0, seconds, peak)
        per_block = len((street / "queries" / "poses.txt").read_text().splitlines())
        first = 0
        for block, (executor, workers) in enumerate(CONFIGURATIONS):
            poses, intrinsics = batch_files(city, first, per_block, f"c{block:04d}")
            run_batch(table, "city", ws, city / "queries" / "images", poses, intrinsics, city / "semantics",
                      f"c{block:04d}", executor, workers)
            first += per_block
        poses, intrinsics = batch_files(city, first, args.queries - first, "rest")
        run_batch(table, "city", ws, city / "queries" / "images", poses, intrinsics, city / "semantics",
                  "rest", "local", 2)
        print(f"\n{count(ws, 'cd_pair_masks', 'DISTINCT pair_id')} pairs with masks in the city's database")
    results.write()
    sys.exit(0)


if __name__ == "__main__":
    main()
