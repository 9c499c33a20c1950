"""The localiser's time and accuracy per query: FLANN on the 3D-backed keypoints with bounded
query features (today's ``localize``) against the exhaustive mutual matcher on every keypoint
with the map's own extraction (the localiser before issue 24), in the same run.

    python benchmarks/bench_localize.py FOLDER [FOLDER ...] [--workers N]

Each FOLDER is a folder ``benchmarks/real_photos.py --work`` made for one set (``map_built/``,
``queries_unchanged/images``, ``intrinsics.txt``; the true cameras come from the data set), or
a sample street built by ``colmap-cd synth`` after a ``demo`` (``map/``, ``localization/``).
Prints per folder and setting: queries localised, median error (cm) and rotation (degrees)
against the true poses, median inliers, and seconds per query: SIFT extraction, matching and
PnP (the log's column), and the whole command's wall time divided by the queries.
"""

from __future__ import annotations

import sys
import time
from functools import partial
from pathlib import Path

import harness
import numpy as np
import pycolmap

from colmap_cd.colmap.features import extract_sift
from colmap_cd.db.store import Store
from colmap_cd.formats import read_intrinsics, read_poses
from colmap_cd.kernel.matching import mutual_ratio_matches
from colmap_cd.kernel.poses import quaternions_to_rotations
from colmap_cd.stages.describe import load_descriptors
from colmap_cd.stages.executors import LocalExecutor
from colmap_cd.tools import localize as loc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_photos import DATA, read_true_camera  # noqa: E402


class ExhaustiveIndex(loc.MapIndex):
    """The localiser before issue 24: every keypoint of the map image, matched exhaustively
    (mutual nearest neighbours with the ratio test, numpy), kept when it has a 3D point."""

    def map_features(self, image_id: int):
        if image_id not in self.features:
            image = self.model.images[image_id]
            xyz = np.full((image.num_points2D(), 3), np.nan)
            idx = np.asarray(image.get_observation_point2D_idxs(), np.int64)
            if len(idx):
                xyz[idx] = [self.model.points3D[image.points2D[i].point3D_id].xyz for i in idx]
            self.features[image_id] = (self.store.descriptors(image_id), xyz)
        return self.features[image_id]


def exhaustive_query(index: ExhaustiveIndex, q: loc.QueryUnit) -> dict:
    """localize_query with ExhaustiveIndex's matching."""
    started = time.perf_counter()
    similarity = index.global_descriptors @ q.global_descriptor
    retrieved = index.image_ids[np.argsort(-similarity, kind="stable")[:min(index.options.top_k, len(index.image_ids))]]
    points2D, points3D = [], []
    for image_id in retrieved:
        descriptors, xyz = index.map_features(int(image_id))
        matches, _ = mutual_ratio_matches(q.descriptors, descriptors, index.options.ratio)
        matches = matches[~np.isnan(xyz[matches[:, 1], 0])]
        points2D.append(q.keypoints[matches[:, 0]])
        points3D.append(xyz[matches[:, 1]])
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = index.options.max_error_px
    result = pycolmap.estimate_and_refine_absolute_pose(np.concatenate(points2D).astype(np.float64),
                                                        np.concatenate(points3D), q.camera, estimation)
    row = {"name": q.name, "num_inliers": int(result["num_inliers"]) if result else 0}
    if result:
        row.update(R=result["cam_from_world"].rotation.matrix(), t=np.asarray(result["cam_from_world"].translation))
    row["seconds"] = time.perf_counter() - started
    return row


def folder_layout(work: Path):
    """(workspace, query image folder, intrinsics, true cam_from_world by name)."""
    if (work / "map_built").is_dir():
        ws, images, intrinsics = work / "map_built", work / "queries_unchanged" / "images", work / "intrinsics.txt"
        cameras = {e.name: read_true_camera(DATA / work.name / "gt_dense_cameras" / f"{e.name}.camera")
                   for e in read_intrinsics(intrinsics)}
        return ws, images, intrinsics, {n: (c.R, c.t) for n, c in cameras.items()}
    truth = {e.name: (quaternions_to_rotations(e.qvec)[0], e.tvec)
             for e in read_poses(work / "localization" / "poses_true.txt")}
    return work / "map", work / "localization" / "images", work / "localization" / "intrinsics.txt", truth


def run(work: Path, setting: str, workers: int) -> dict:
    ws, images, intrinsics, truth = folder_layout(work)
    options = loc.LocalizeOptions(num_workers=workers, progress=False)
    entries = read_intrinsics(intrinsics)
    started = time.perf_counter()
    with Store(ws / "database.db", readonly=True) as store:
        spec, _ = load_descriptors(store, None)
        describer = loc._query_describer(store, spec, options)
        extraction = loc.query_extraction(store.meta()["feature_extraction"], options if setting == "today" else None)
    extract_started = time.perf_counter()
    features = extract_sift(images, [e.name for e in entries], extraction, progress=False)
    extract_s = (time.perf_counter() - extract_started) / len(entries)
    units = loc.query_units(images, entries, features, describer)
    index_class, task = ((loc.MapIndex, loc.localize_query) if setting == "today"
                         else (ExhaustiveIndex, exhaustive_query))
    state = partial(index_class, ws / "sparse" / "0", ws / "database.db", spec, options)
    rows = list(LocalExecutor(workers).map(units, task, state, False, unit="query", desc="localize"))
    wall = (time.perf_counter() - started) / len(entries)
    errors, angles = [], []
    for r in rows:
        if "R" in r:
            d, a = loc.pose_errors(r["R"], np.asarray(r["t"]).reshape(3), *truth[r["name"]])
            errors.append(d)
            angles.append(a)
    return {"localized": len(errors), "queries": len(rows), "error_cm": 100 * float(np.median(errors)),
            "rotation_deg": float(np.median(angles)), "inliers": float(np.median([r["num_inliers"] for r in rows])),
            "extract_s": extract_s, "match_pnp_s": float(np.mean([r["seconds"] for r in rows])), "wall_s": wall}


def main() -> int:
    parser = harness.parser(__doc__)
    parser.add_argument("folders", type=Path, nargs="+", metavar="FOLDER",
                        help="a real_photos.py --work set folder or a sample street after a demo")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    table = results.table("localisers", [
        ("folder", "folder", "{}"), ("localiser", "localiser", "{}"), ("localised", "localised", "{}/{}"),
        ("error", "median error (cm) / rotation (deg)", "{:.1f} / {:.2f}"), ("inliers", "median inliers", "{:.0f}"),
        ("extract_s", "extraction s/query", "{:.2f}"), ("match_pnp_s", "matching + PnP s/query", "{:.2f}"),
        ("wall_s", "wall s/query", "{:.2f}")])
    for work in args.folders:
        for setting, label in (("before", "exhaustive mutual, all keypoints, the map's extraction (before)"),
                               ("today", "FLANN on 3D-backed keypoints, 4096 features from octave 0 (today)")):
            r = run(work, setting, args.workers)
            table.add(folder=work.name, localiser=label, localised=(r["localized"], r["queries"]),
                      error=(r["error_cm"], r["rotation_deg"]), inliers=r["inliers"], extract_s=r["extract_s"],
                      match_pnp_s=r["match_pnp_s"], wall_s=r["wall_s"])
    results.write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
