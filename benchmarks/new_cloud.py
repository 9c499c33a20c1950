"""The paper's claim against the alternative it rejects: detecting changes in the sample batch
against building a new point cloud from the same queries and comparing point clouds, same
machine, one run.

    python benchmarks/new_cloud.py [--work DIR] [--workers N] [--matchers spatial [exhaustive]]

Both start from the queries' SIFT features, extracted once by `queries add` (neither time
includes them). colmap_cd: pairs, align, detect, aggregate, describe, propagate and evidence
(`colmap-cd run`'s stages, label-map semantics), changed points from cd_point_changes. The
alternative, as a new user with VPS poses would run it with COLMAP (Debian's 3.8, on the CPU):
a database of the queries (their cameras, keypoints and descriptors, their VPS camera centres
as location priors), `colmap spatial_matcher` (its defaults: each query with its 50 nearest
within 100 m) or `colmap exhaustive_matcher` (every pair), `colmap point_triangulator` with
the queries' VPS poses fixed, then a map point counts as changed when a query sees it (it
projects inside a query image, 0-50 m in front) and the new cloud has no point within r of it.
r is chosen on the ground truth among 0.1-1 m (the alternative's best case). Changed-point
precision, recall and F1 against the street's ground truth, nuisance points left out, as
`colmap-cd evaluate points` scores them.
"""

import os
import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import harness
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import aggregate, align, describe, detect, evidence, pairs, propagate
from colmap_cd.stages.align import alignments
from colmap_cd.tools.evaluate import evaluate_points, read_point_states

RADII_M = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0)
MAX_DEPTH_M = 50.0


def colmap(*args) -> float:
    """Run Debian's colmap (3.8) headless; returns its wall time."""
    start = time.perf_counter()
    subprocess.run(["colmap", *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                   env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    return time.perf_counter() - start


def query_database(ws: Workspace, db: Path) -> dict[int, tuple]:
    """A COLMAP 3.8 database of ws's queries (their own ids, cameras, keypoints, descriptors, and
    camera centres as location priors); returns query id -> (name, camera_id, R, t)."""
    colmap("database_creator", "--database_path", str(db))
    with Store(ws.database, readonly=True) as store:
        ids, rotations, translations = store.query_poses()
        images = store.images()
        queries = {int(i): (images[int(i)].name, images[int(i)].camera_id, R, t)
                   for i, R, t in zip(ids, rotations, translations)}
    src = sqlite3.connect(f"file:{ws.database}?mode=ro", uri=True)
    dst = sqlite3.connect(db)
    try:
        camera_ids = sorted({c for _, c, _, _ in queries.values()})
        for row in src.execute(f"SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras "
                               f"WHERE camera_id IN ({','.join(map(str, camera_ids))})"):
            dst.execute("INSERT INTO cameras VALUES (?, ?, ?, ?, ?, ?)", row)
        for image_id, (name, camera_id, R, t) in queries.items():
            centre = -R.T @ t
            dst.execute("INSERT INTO images (image_id, name, camera_id, prior_tx, prior_ty, prior_tz) "
                        "VALUES (?, ?, ?, ?, ?, ?)", (image_id, name, camera_id, *map(float, centre)))
            kp = src.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)).fetchone()
            desc = src.execute("SELECT rows, cols, data FROM descriptors WHERE image_id = ?", (image_id,)).fetchone()
            dst.execute("INSERT INTO keypoints VALUES (?, ?, ?, ?)", (image_id, *kp))
            dst.execute("INSERT INTO descriptors VALUES (?, ?, ?, ?)", (image_id, *desc))
        dst.commit()
    finally:
        src.close()
        dst.close()
    return queries


def posed_model(queries: dict, cameras: dict, out: Path) -> None:
    """A COLMAP text model of the queries at their VPS poses, no points (point_triangulator's input)."""
    out.mkdir(parents=True)
    with open(out / "cameras.txt", "w") as f:
        for camera_id in sorted({c for _, c, _, _ in queries.values()}):
            cam = cameras[camera_id]
            f.write(f"{camera_id} {cam.model.name} {cam.width} {cam.height} "
                    f"{' '.join(repr(float(p)) for p in cam.params)}\n")
    with open(out / "images.txt", "w") as f:
        for image_id, (name, camera_id, R, t) in sorted(queries.items()):
            x, y, z, w = map(float, pycolmap.Rotation3d(R).quat)
            f.write(f"{image_id} {w!r} {x!r} {y!r} {z!r} {' '.join(repr(float(v)) for v in t)} {camera_id} {name}\n\n")
    (out / "points3D.txt").write_text("")


def observed_by_queries(xyz: np.ndarray, queries: dict, cameras: dict) -> np.ndarray:
    """(P,) bool: the point projects inside at least one query image, 0-50 m in front of it."""
    seen = np.zeros(len(xyz), bool)
    for _, camera_id, R, t in queries.values():
        cam = cameras[camera_id]
        local = xyz @ R.T + t
        front = (local[:, 2] > 0) & (local[:, 2] < MAX_DEPTH_M) & ~seen
        if not front.any():
            continue
        uv = np.asarray(cam.img_from_cam(local[front]))
        inside = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & \
            (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        seen[np.nonzero(front)[0][inside]] = True
    return seen


def scores(predicted: set, changed: set) -> tuple[float, float, float]:
    tp = len(predicted & changed)
    precision = tp / len(predicted) if predicted else 1.0
    recall = tp / len(changed) if changed else 1.0
    return precision, recall, 2 * tp / (len(predicted) + len(changed)) if predicted or changed else 1.0


MATCHERS = {  # COLMAP 3.8's defaults but the CPU and the VPS centres as metric locations
    "spatial": ["spatial_matcher", "--SpatialMatching.is_gps", "0", "--SpatialMatching.ignore_z", "0"],
    "exhaustive": ["exhaustive_matcher"],
}


def new_cloud(ws: Workspace, street: Path, work: Path, matcher: str) -> dict:
    """The alternative's times, cloud and best changed-point scores, with one COLMAP matcher."""
    db = work / "queries.db"
    queries = query_database(ws, db)
    with Store(ws.database, readonly=True) as store:
        cameras = {i: pycolmap.Camera(camera_id=i, model=c.model, width=c.width, height=c.height, params=c.params)
                   for i, c in store.cameras().items()}
    posed_model(queries, cameras, work / "posed")
    match_s = colmap(*MATCHERS[matcher], "--database_path", str(db), "--SiftMatching.use_gpu", "0")
    with sqlite3.connect(db) as conn:
        tried = conn.execute("SELECT count(*) FROM matches").fetchone()[0]
        verified = conn.execute("SELECT count(*) FROM two_view_geometries WHERE rows > 0").fetchone()[0]
    (work / "cloud").mkdir()
    triangulate_s = colmap("point_triangulator", "--database_path", str(db),
                           "--image_path", str(street / "queries" / "images"), "--input_path", str(work / "posed"),
                           "--output_path", str(work / "cloud"))
    start = time.perf_counter()
    compared = compare_clouds(ws, street, work / "cloud", queries, cameras)
    compare_s = time.perf_counter() - start
    return {"match_s": match_s, "triangulate_s": triangulate_s, "compare_s": compare_s, "tried": tried,
            "verified": verified, **compared}


def compare_clouds(ws: Workspace, street: Path, cloud_dir: Path, queries: dict, cameras: dict) -> dict:
    """The map's points seen by the queries and their distance to the new cloud; the changed-
    point scores at the best radius."""
    new_xyz = np.array([p.xyz for p in pycolmap.Reconstruction(cloud_dir).points3D.values()]).reshape(-1, 3)
    model = pycolmap.Reconstruction(ws.sparse)
    point_ids = np.array(sorted(model.point3D_ids()), np.int64)
    map_xyz = np.array([model.points3D[int(i)].xyz for i in point_ids])
    seen = observed_by_queries(map_xyz, queries, cameras)
    distance, _ = cKDTree(new_xyz).query(map_xyz[seen], k=1)

    truth = read_point_states(street / "gt" / "points3D_state.txt")
    scored = np.array([truth[int(i)] != "nuisance" for i in point_ids])[seen]
    changed = {int(i) for i in point_ids if truth[int(i)] == "changed"}
    best = None
    for radius in RADII_M:
        predicted = {int(i) for i in point_ids[seen][scored & (distance > radius)]}
        p, r, f1 = scores(predicted, changed)
        if best is None or f1 > best["F1"]:
            best = {"radius": radius, "precision": p, "recall": r, "F1": f1}
    return {"points": len(new_xyz), "seen": int(seen.sum()), **best}


def ours(ws: Workspace, street: Path, num_workers: int) -> dict:
    workers = {"num_workers": num_workers}
    times = {}
    for name, run in (("pairs", lambda: pairs.main(ws, pairs.PairOptions(progress=False))),
                      ("align", lambda: align.main(ws, align.AlignOptions(progress=False, **workers))),
                      ("detect", lambda: detect.main(ws, detect.DetectOptions(
                          semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False, **workers))),
                      ("aggregate", lambda: aggregate.main(ws, aggregate.AggregateOptions(progress=False, **workers))),
                      ("describe", lambda: describe.main(ws, describe.DescribeOptions(progress=False, **workers))),
                      ("propagate", lambda: propagate.main(ws, propagate.PropagateOptions(progress=False))),
                      ("evidence", lambda: evidence.main(ws, evidence.EvidenceOptions(progress=False)))):
        start = time.perf_counter()
        run()
        times[name] = time.perf_counter() - start
    with Store(ws.database, readonly=True) as store:
        num_pairs = len(alignments(store))
    return {"times": times, "pairs": num_pairs, **evaluate_points(ws, street / "gt" / "points3D_state.txt")["all"]}


def main():
    parser = harness.parser(__doc__)
    parser.add_argument("--matchers", nargs="+", choices=sorted(MATCHERS), default=["spatial"],
                        help="COLMAP's matchers for the new cloud (default: spatial)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    with harness.work_folder(args.work, "colmap_cd_new_cloud_") as tmp:
        street = harness.sample_street(tmp / "street")
        for old in ("ws", *(f"alternative_{m}" for m in MATCHERS)):
            shutil.rmtree(tmp / old, ignore_errors=True)
        ws = harness.ingested_workspace(street, tmp / "ws")
        with Store(ws.database, readonly=True) as store:
            num_queries = len(store.query_poses()[0])
        mine = ours(ws, street, args.workers or os.cpu_count())
        t = mine["times"]
        ours_s = sum(t.values())
        print(f"{num_queries} queries of the sample street; SIFT extracted once for both, not timed; "
              f"{os.cpu_count()} cores")
        table = results.table("methods", [
            ("method", "method", "{}"), ("runs", "what it runs", "{}"), ("pairs", "pairs", "{}"),
            ("seconds", "time (s)", "{:.1f}"), ("vs", "vs colmap_cd", "{:.2f}x"),
            ("PR", "changed points P / R", "{:.3f} / {:.3f}"), ("F1", "F1", "{:.3f}")])
        table.add(method="colmap_cd", runs=f"pairs {t['pairs']:.1f} + align {t['align']:.1f} + detect "
                  f"{t['detect']:.1f} + aggregate {t['aggregate']:.1f} + describe {t['describe']:.1f} + propagate "
                  f"{t['propagate']:.1f} + evidence {t['evidence']:.1f} s", pairs=f"{mine['pairs']} query-map aligned",
                  seconds=ours_s, vs=1.0,
                  PR=(mine["precision"], mine["recall"]), F1=mine["F1"])
        for matcher in args.matchers:
            work = tmp / f"alternative_{matcher}"
            work.mkdir()
            alt = new_cloud(ws, street, work, matcher)
            shutil.rmtree(work)
            alt_s = alt["match_s"] + alt["triangulate_s"] + alt["compare_s"]
            table.add(method=f"new cloud (COLMAP 3.8 {MATCHERS[matcher][0]})",
                      runs=f"matching {alt['match_s']:.1f} + point_triangulator {alt['triangulate_s']:.1f} + "
                      f"comparison {alt['compare_s']:.1f} s; {alt['points']} new points, r = {alt['radius']} m (best)",
                      pairs=f"{alt['tried']} query-query ({alt['verified']} verified)", seconds=alt_s,
                      vs=alt_s / ours_s, PR=(alt["precision"], alt["recall"]), F1=alt["F1"])
    results.write()
    sys.exit(0)


if __name__ == "__main__":
    main()
