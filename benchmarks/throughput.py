"""Queries per hour through ``colmap-cd run``, on real photos and the sample street, with the
local process pool and a dask LocalCluster of one and two worker processes (issue 35).

    python benchmarks/throughput.py [--work DIR] [--sets castle-P30 fountain-P11] [--seeds 0]
        [--large fountain-P11] [--executors local dask]

Workloads, each run end to end (`colmap-cd run`, defaults, a fresh copy of the map each time,
initialised first) with ``--workers`` local workers (default: every core) and on dask:
  - a real-photo set of ``real_photos.py`` (Strecha's photos, a COLMAP 3.8 map, the batch with the
    planted poster, VPS poses from ``colmap-cd localize``; prepared by real_photos.py under
    WORK/real unless already there);
  - the sample street of each ``--seeds`` seed (its whole batch, label-map semantics);
  - ``--large SET``: that set's batch resized to 4,000 x 3,000 (intrinsics scaled with it), for
    the peak memory of a worker on phone-sized photos (detect judges at its working size).

Table ``runs``: seconds end to end, per query, queries per hour, the scaling of two dask workers
over one, the changed-point precision and recall (``evaluate points``; the same whatever the
executor), the peak resident memory of the driver (the ``run`` process) and of the largest
worker process (sampled every 50 ms), and the machines of this size that 10^6 queries a day
would need at that rate. Table ``steps`` (the local pool's run of each workload) puts each step
beside its baseline, measured in the same run: ``queries add`` (within ``run``, where the
stages' compiled code loads on a thread beside it, and alone) against pycolmap's own extraction
of the same photos; ``align`` against OpenCV (its SIFT, brute-force k = 2 both ways
with the ratio test, and a MAGSAC++ homography, on the same pairs, one process); ``detect``
against one OpenCV SIFT extraction of a query photo. Table ``align_profile``: where align's
time goes on those pairs (its kernel's parts, one process, one thread, as a pool worker runs
it). On dask every stage's work units run on the cluster's workers, the queries' SIFT too; the
driver reads the batch, selects pairs and writes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import cv2
import harness
import numpy as np
import psutil
import pycolmap
import real_photos

from colmap_cd.colmap.features import extraction_options_from_dict
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.formats import read_intrinsics, write_intrinsics
from colmap_cd.stages.queries import QueryBatchOptions, add_queries
from colmap_cd.tools.evaluate import evaluate_points

QUERIES_PER_DAY = 1_000_000
LARGE_SIZE = (4000, 3000)
RATIO = 0.8


class Workload:
    """A map, a query batch and the truth of its changed points."""

    def __init__(self, name: str, map_dir: Path, images: Path, poses: Path, intrinsics: Path, truth: Path,
                 semantics: str | None = None):
        self.name, self.map_dir, self.images, self.poses = name, map_dir, images, poses
        self.intrinsics, self.truth, self.semantics = intrinsics, truth, semantics

    @property
    def names(self) -> list[str]:
        return [line.split()[0] for line in self.poses.read_text().splitlines() if line.strip()]


def real_workload(work: Path, name: str) -> Workload:
    root = work / "real" / name
    if not (root / "vps_localized.txt").is_file() or not (root / "queries_posters" / "images").is_dir():
        real_photos.one_set(real_photos.DATA, name, work / "real", 3, None, reuse=True)
    return Workload(name, root / "map_built", root / "queries_posters" / "images", root / "vps_localized.txt",
                    root / "intrinsics.txt", root / "gt" / "points3D_state.txt")


def street_workload(work: Path, seed: int) -> Workload:
    street = harness.sample_street(work / f"street_{seed}", seed=seed)
    queries = street / "queries"
    return Workload(f"sample street, seed {seed}", street / "map", queries / "images", queries / "poses.txt",
                    queries / "intrinsics.txt", street / "gt" / "points3D_state.txt",
                    f"labels:{street / 'gt' / 'semantics'}")


def large_workload(work: Path, base: Workload) -> Workload:
    """``base``'s batch resized to LARGE_SIZE, each camera's intrinsics scaled with its photo."""
    root = work / "large" / base.name
    images = root / "images"
    if not images.is_dir():
        shutil.rmtree(root, ignore_errors=True)
        (root / "tmp").mkdir(parents=True)
        cameras = []
        for camera in read_intrinsics(base.intrinsics):
            name = camera.name
            sx, sy = LARGE_SIZE[0] / camera.width, LARGE_SIZE[1] / camera.height
            fx, fy, cx, cy = camera.params
            # Pixel-centre coordinates c become (c + 0.5) s - 0.5.
            cameras.append((name, {"model": "PINHOLE", "width": LARGE_SIZE[0], "height": LARGE_SIZE[1],
                                   "params": [fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5]}))
            photo = cv2.resize(cv2.imread(str(base.images / name)), LARGE_SIZE, interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(root / "tmp" / name), photo, [cv2.IMWRITE_JPEG_QUALITY, 92])
        write_intrinsics(root / "intrinsics.txt", cameras)
        os.replace(root / "tmp", images)
    return Workload(f"{base.name} at {LARGE_SIZE[0]} x {LARGE_SIZE[1]}", base.map_dir, images, base.poses,
                    root / "intrinsics.txt", base.truth, base.semantics)


@contextmanager
def peak_memory(driver_pid: list, worker_pids: set):
    """Yields a dict whose "driver" and "worker" are, afterwards, the peak resident set sizes
    (bytes) of the process ``driver_pid[0]`` and of the largest of its descendants or of
    ``worker_pids`` (a cluster's worker processes), sampled every 50 ms."""
    out = {"driver": 0, "worker": 0}

    def sample():
        if not driver_pid:
            return
        try:
            driver = psutil.Process(driver_pid[0])
            out["driver"] = max(out["driver"], driver.memory_info().rss)
            workers = driver.children(recursive=True)
        except psutil.Error:
            workers = []
        workers += [psutil.Process(p) for p in worker_pids if psutil.pid_exists(p)]
        for p in workers:
            try:
                out["worker"] = max(out["worker"], p.memory_info().rss)
            except psutil.Error:
                pass
    with harness.sampled(sample):
        yield out


def stage_seconds(table: str) -> dict[str, float]:
    """Seconds of each stage from the table ``colmap-cd run`` prints (| stage | did | seconds |)."""
    out = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0] not in ("stage", "---"):
            try:
                out[cells[0]] = float(cells[2])
            except ValueError:
                pass
    return out


def fresh_map(load: Workload, root: Path) -> Workspace:
    """A fresh copy of the workload's map at root, initialised (``colmap-cd init``)."""
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(load.map_dir, root, symlinks=True)
    subprocess.run([sys.executable, "-m", "colmap_cd.cli", "init", str(root), "--quiet"], check=True,
                   stdout=subprocess.DEVNULL)
    return Workspace.at(root)


def timed_run(load: Workload, root: Path, executor: str, workers: int, scheduler: str | None = None,
              worker_pids: set = frozenset()) -> dict:
    """``colmap-cd run`` of the workload on a fresh copy of its map at root, initialised first
    (untimed: a service initialises its map once)."""
    fresh_map(load, root)
    command = [sys.executable, "-m", "colmap_cd.cli", "run", str(root), "--images", str(load.images),
               "--poses", str(load.poses), "--intrinsics", str(load.intrinsics), "--batch", "throughput",
               "--quiet", "--workers", str(workers), "--executor", executor]
    command += ["--scheduler", scheduler] if scheduler else []
    command += ["--semantics", load.semantics] if load.semantics else []
    pid: list[int] = []
    with peak_memory(pid, set(worker_pids)) as peak, tempfile.TemporaryFile("w+") as out, \
            tempfile.TemporaryFile("w+") as err:
        started = time.perf_counter()
        proc = subprocess.Popen(command, stdout=out, stderr=err)
        pid.append(proc.pid)
        proc.wait()
        seconds = time.perf_counter() - started
        if proc.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"colmap-cd run failed on {load.name}: {err.read()[-1500:]}")
        out.seek(0)
        stages = stage_seconds(out.read())
    ws = Workspace.at(root)
    with Store(ws.database, readonly=True) as store:
        statuses = [p.status for p in store.pairs()]
        queries = len(store.query_poses()[0])
    scores = evaluate_points(ws, load.truth)["all"]
    return {"seconds": seconds, "queries": queries, "pairs": len(statuses), "detected": statuses.count("detected"),
            "stages": stages, "ingest_s": stages.get("queries add", float("nan")), "precision": scores["precision"],
            "recall": scores["recall"], "driver_mb": peak["driver"] / 2**20, "worker_mb": peak["worker"] / 2**20}


@contextmanager
def local_cluster(workers: int):
    """A dask LocalCluster of ``workers`` processes with one thread each: (address, worker pids)."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=50) as cluster, Client(cluster) as client:
        pids = set(client.run(os.getpid).values())
        yield cluster.scheduler_address, pids


def ingest_alone_seconds(load: Workload, root: Path) -> float:
    """Seconds per query of ``queries add`` alone (``add_queries`` in this process, every core, as
    pycolmap's extraction below) on a fresh copy of the map at root, initialised first: within
    ``run`` the workers' code loads on a thread beside it."""
    ws = fresh_map(load, root)
    options = QueryBatchOptions(load.images, load.poses, load.intrinsics, "throughput", progress=False)
    started = time.perf_counter()
    add_queries(ws, options)
    seconds = time.perf_counter() - started
    shutil.rmtree(root)
    return seconds / len(load.names)


def extraction_seconds(ws: Workspace, load: Workload) -> float:
    """Seconds per photo of pycolmap's own SIFT extraction of the batch (the options ``ws``
    records for its map, every core), into a scratch database."""
    with Store(ws.database, readonly=True) as store:
        options = extraction_options_from_dict(json.loads(store.meta()["feature_extraction"]))
    with tempfile.TemporaryDirectory(prefix="throughput_sift_") as tmp:
        started = time.perf_counter()
        pycolmap.extract_features(Path(tmp) / "features.db", load.images, image_names=load.names,
                                  camera_mode=pycolmap.CameraMode.PER_IMAGE, extraction_options=options,
                                  device=pycolmap.Device.cpu)
        return (time.perf_counter() - started) / len(load.names)


def opencv_chain(ws: Workspace, load: Workload) -> dict:
    """OpenCV on the run's pairs, one process: SIFT of every photo of them (seconds per photo,
    keypoints per photo), then per pair brute-force k = 2 both ways, mutual ratio test and a MAGSAC++
    homography (seconds per pair), and one SIFT extraction of a query photo (seconds)."""
    with Store(ws.database, readonly=True) as store:
        pairs = [(p.query_image_id, p.map_image_id) for p in store.pairs()]
        names = {image_id: image.name for image_id, image in store.images().items()}
    map_ids = {m for _, m in pairs}
    folders = {i: ws.images if i in map_ids else load.images for p in pairs for i in p}
    sift = cv2.SIFT_create()
    features, started = {}, time.perf_counter()
    for image_id, folder in folders.items():
        features[image_id] = sift.detectAndCompute(cv2.imread(str(folder / names[image_id]), cv2.IMREAD_GRAYSCALE),
                                                   None)
    sift_s = (time.perf_counter() - started) / len(features)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    started = time.perf_counter()
    for q, m in pairs:
        (kq, dq), (km, dm) = features[q], features[m]
        fwd, bwd = matcher.knnMatch(dq, dm, k=2), matcher.knnMatch(dm, dq, k=2)
        back = {b[0].queryIdx: b[0].trainIdx for b in bwd if len(b) == 2 and b[0].distance < RATIO * b[1].distance}
        good = [f[0] for f in fwd if len(f) == 2 and f[0].distance < RATIO * f[1].distance
                and back.get(f[0].trainIdx) == f[0].queryIdx]
        if len(good) >= 4:
            cv2.findHomography(np.float32([kq[g.queryIdx].pt for g in good]),
                               np.float32([km[g.trainIdx].pt for g in good]), cv2.USAC_MAGSAC, 3.0)
    match_s = (time.perf_counter() - started) / len(pairs)
    query = next(q for q, _ in pairs)
    image = cv2.imread(str(load.images / names[query]), cv2.IMREAD_GRAYSCALE)
    started = time.perf_counter()
    sift.detectAndCompute(image, None)
    return {"sift_s": sift_s, "keypoints": float(np.mean([len(f[0]) for f in features.values()])),
            "match_s": match_s, "one_sift_s": time.perf_counter() - started}


ALIGN_PARTS = ("features read", "descriptor matching", "epipolar filter", "5-DOF RANSAC", "8-DOF RANSAC")


def align_profile(ws: Workspace) -> dict[str, float]:
    """Seconds per pair of each part of align's kernel on the run's pairs, one process, one
    thread (as a pool worker runs it): ALIGN_PARTS."""
    from threadpoolctl import threadpool_limits

    from colmap_cd.kernel.alignment import AlignOptions
    from colmap_cd.kernel.homography import ransac_5dof, ransac_8dof
    from colmap_cd.kernel.lens import lenses_by_image
    from colmap_cd.kernel.matching import epipolar_inliers, mutual_ratio_matches

    o = AlignOptions()
    seconds = dict.fromkeys(ALIGN_PARTS, 0.0)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    with Store(ws.database, readonly=True) as store, threadpool_limits(1):
        pairs = [(p.query_image_id, p.map_image_id) for p in store.pairs()]
        lens = lenses_by_image(store.images(), store.cameras())
        mutual_ratio_matches(np.zeros((2, 128), np.uint8), np.zeros((2, 128), np.uint8))  # numba's load
        for q, m in pairs:
            started = time.perf_counter()
            kq, dq = lens[q].to_pinhole(store.keypoints(q)[:, :2]), store.descriptors(q)
            km, dm = lens[m].to_pinhole(store.keypoints(m)[:, :2]), store.descriptors(m)
            t1 = time.perf_counter()
            matches, _ = mutual_ratio_matches(dq, dm, o.ratio)
            t2 = time.perf_counter()
            pq, pm = kq[matches[:, 0]].astype(np.float64), km[matches[:, 1]].astype(np.float64)
            epi = epipolar_inliers(pq, pm, o.epipolar_max_error_px, o.confidence, o.max_iterations)
            t3 = time.perf_counter()
            pq, pm = pq[epi], pm[epi]
            ransac_5dof(pq, pm, o.max_error_px, o.confidence, o.max_iterations, refine=o.refine,
                        centre_query=lens[q].K[:2, 2], centre_target=lens[m].K[:2, 2])
            t4 = time.perf_counter()
            ransac_8dof(pq, pm, o.max_error_px, o.confidence, o.max_iterations)
            t5 = time.perf_counter()
            for part, (a, b) in zip(ALIGN_PARTS, [(started, t1), (t1, t2), (t2, t3), (t3, t4), (t4, t5)]):
                seconds[part] += (b - a) / len(pairs)
    cv2.setNumThreads(threads)
    return seconds


def main() -> int:
    parser = harness.parser(__doc__, seeds=(0,))
    parser.add_argument("--sets", nargs="*", default=["castle-P30", "fountain-P11"],
                        help="real_photos.py's sets (default: castle-P30 fountain-P11)")
    parser.add_argument("--large", nargs="*", default=["fountain-P11"], metavar="SET",
                        help="sets also run at 4000 x 3000 (default: fountain-P11)")
    parser.add_argument("--executors", nargs="+", choices=["local", "dask"], default=["local", "dask"])
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    with harness.work_folder(args.work, "colmap_cd_throughput_") as work:
        real = {name: real_workload(work, name) for name in args.sets}
        loads = [*real.values(), *(street_workload(work, seed) for seed in args.seeds)]
        loads += [large_workload(work, real[name]) for name in args.large if name in real]
        print(f"{os.cpu_count()} cores; {len(loads)} workloads", file=sys.stderr)
        runs = results.table("runs", [
            ("workload", "workload", "{}"), ("executor", "executor", "{}"), ("workers", "workers", "{}"),
            ("queries", "queries / pairs (detected)", "{} / {} ({})"), ("seconds", "run s", "{:.1f}"),
            ("per_query", "s per query", "{:.2f}"), ("stages", "add / align / detect s", "{:.1f} / {:.1f} / {:.1f}"),
            ("per_hour", "queries per hour", "{:,.0f}"),
            ("scaling", "2 workers / 1", "{:.2f}x"), ("PR", "changed points P / R", "{:.3f} / {:.3f}"),
            ("memory", "peak MB driver / worker", "{:.0f} / {:.0f}"),
            ("machines", "machines for 10^6 a day", "{:.0f}")])
        step_rows, profile_rows = [], []
        step_columns = [
            ("workload", "workload", "{}"),
            ("ingest", "queries add s/query in run, alone (pycolmap's extraction)", "{:.2f}, {:.2f} ({:.2f})"),
            ("align", "align s/pair (OpenCV SIFT + BF k=2 + MAGSAC, keypoints)", "{:.3f} ({:.3f}, {:.0f})"),
            ("detect", "detect s/pair (one OpenCV SIFT extraction)", "{:.3f} ({:.3f})"),
            ("others", "the other stages s", "{:.1f}")]
        local = args.workers or os.cpu_count()
        configs = [("local", local)] * ("local" in args.executors)
        configs += [("dask", 1), ("dask", 2)] * ("dask" in args.executors)
        for load in loads:
            per_hour = {}
            for executor, workers in configs:
                root = work / "runs" / f"{load.name}_{executor}{workers}".replace(" ", "_").replace(",", "")
                if executor == "dask":
                    with local_cluster(workers) as (address, pids):
                        r = timed_run(load, root, executor, workers, address, pids)
                else:
                    r = timed_run(load, root, executor, workers)
                per_hour[executor, workers] = 3600 * r["queries"] / r["seconds"]
                scaling = per_hour[executor, 2] / per_hour[executor, 1] if (executor, 1) in per_hour and \
                    workers == 2 else None
                runs.add(workload=load.name, executor=executor, workers=workers,
                         queries=(r["queries"], r["pairs"], r["detected"]), seconds=r["seconds"],
                         per_query=r["seconds"] / r["queries"],
                         stages=tuple(r["stages"].get(s, 0.0) for s in ("queries add", "align", "detect")),
                         per_hour=per_hour[executor, workers], scaling=scaling,
                         PR=(r["precision"], r["recall"]), memory=(r["driver_mb"], r["worker_mb"]),
                         machines=QUERIES_PER_DAY / (24 * per_hour[executor, workers]))
                if executor == "local":
                    base = opencv_chain(Workspace.at(root), load)
                    stages = r["stages"]
                    extraction = extraction_seconds(Workspace.at(root), load)
                    alone = ingest_alone_seconds(load, root.with_name(root.name + "_ingest"))
                    profile_rows.append({"workload": load.name, **align_profile(Workspace.at(root))})
                    step_rows.append(dict(
                        workload=load.name, ingest=(r["ingest_s"] / r["queries"], alone, extraction),
                        align=(stages.get("align", 0) / r["pairs"], base["match_s"], base["keypoints"]),
                        detect=(stages.get("detect", 0) / r["pairs"], base["one_sift_s"]),
                        others=sum(v for k, v in stages.items() if k not in ("queries add", "align", "detect"))))
                shutil.rmtree(root)
        steps = results.table("steps", step_columns, title="each step beside its baseline (the local pool's runs)")
        for row in step_rows:
            steps.add(**row)
        profile = results.table("align_profile", [("workload", "workload", "{}"), ("part", "part", "{}"),
                                                  ("seconds", "s per pair", "{:.3f}"), ("share", "share", "{:.0%}")],
                                title="align's kernel, one process and one thread, per pair")
        for row in profile_rows:
            total = sum(row[p] for p in ALIGN_PARTS)
            for part in ALIGN_PARTS:
                profile.add(workload=row["workload"], part=part, seconds=row[part], share=row[part] / total)
    results.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
