"""Pair selection and alignment on the sample street, checked against the scene's geometry.

    python benchmarks/align_sample.py STREET_DIR [--num-workers N]

Copies STREET_DIR/map to a temporary workspace, ingests the queries, runs `pairs` and `align`,
and prints: pairs selected / aligned / rejected by reason, 5-DOF vs 8-DOF wins, inliers before
and after the 5-DOF refinement, the ground-truth transfer error of every aligned pair (facade
points, from the known scene and true poses), and pairs per second.
"""

import argparse
import collections
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap

from colmap_cd import align, pairs, queries
from colmap_cd.formats import read_intrinsics, read_poses
from colmap_cd.homography import transfer
from colmap_cd.store import Store
from colmap_cd.synth.cameras import View
from colmap_cd.synth.geometry import facade_correspondences
from colmap_cd.synth.scene import build_scene
from colmap_cd.workspace import Workspace, init_workspace


def transfer_errors(street: Path, ws: Workspace):
    """Median ground-truth transfer error (pixels) per aligned pair: {pair_id: error}."""
    summary = json.loads((street / "summary.json").read_text())
    scene = build_scene(summary["seed"], summary["size"])
    true = {e.name: e for e in read_poses(street / "gt" / "queries_poses_true.txt")}
    intr = {e.name: e for e in read_intrinsics(street / "queries" / "intrinsics.txt")}
    model = pycolmap.Reconstruction(ws.sparse)
    with Store(ws.database) as s:
        names = {i.image_id: i.name for i in s.images().values()}
        rows = s.alignments()
    out = {}
    for row in rows:
        qname, mimage = names[row["query_image_id"]], model.images[row["map_image_id"]]
        q, qi = true[qname], intr[qname]
        vq = View(qname, q.cam_from_world.rotation.matrix(), q.tvec,
                  dict(model=qi.model, width=qi.width, height=qi.height, params=tuple(qi.params)), 1)
        cam = model.cameras[mimage.camera_id]
        pose = mimage.cam_from_world()
        vm = View(mimage.name, pose.rotation.matrix(), np.asarray(pose.translation).reshape(3),
                  dict(model=cam.model.name, width=cam.width, height=cam.height, params=tuple(cam.params)), 0)
        pq, pm = facade_correspondences(scene, vq, vm)
        if len(pq):
            out[row["pair_id"]] = float(np.median(np.linalg.norm(transfer(row["H"], pq) - pm, axis=1)))
    return out


def run(street: Path, num_workers: int):
    tmp = Path(tempfile.mkdtemp(prefix="colmap_cd_align_"))
    try:
        ws = Workspace.at(tmp / "ws")
        shutil.copytree(street / "map", ws.root)
        init_workspace(ws)
        queries.add_queries(ws, queries.QueryBatchOptions(
            street / "queries" / "images", street / "queries" / "poses.txt",
            street / "queries" / "intrinsics.txt", batch="sample", progress=False))
        t0 = time.perf_counter()
        pair_counts = pairs.main(ws, pairs.PairOptions())
        t1 = time.perf_counter()
        align_counts = align.main(ws, align.AlignOptions(num_workers=num_workers, progress=False))
        t2 = time.perf_counter()
        with Store(ws.database) as s:
            all_pairs = s.pairs()
            rows = s.alignments()
        reasons = collections.Counter(
            (p[6] or "").split(" (")[0] for p in all_pairs if p[5] == "rejected")
        wins = collections.Counter(r["model"] for r in rows)
        errors = transfer_errors(street, ws)
        print(f"| figure | value |\n|---|---|")
        print(f"| pairs selected | {pair_counts['pairs_found']} ({pair_counts['queries_with_pairs']} of "
              f"{pair_counts['queries']} queries) in {1000 * (t1 - t0):.0f} ms |")
        print(f"| aligned | {align_counts['aligned']} |")
        for reason, n in sorted(reasons.items()):
            print(f"| rejected: {reason} | {n} |")
        print(f"| model chosen: 5-DOF / 8-DOF | {wins.get('5dof', 0)} / {wins.get('8dof', 0)} |")
        five = [r for r in rows if r["inliers_5dof"] is not None]
        print(f"| median 5-DOF inliers before / after refinement | "
              f"{np.median([r['num_inliers_initial'] for r in rows if r['model'] == '5dof'] or [0]):.0f} / "
              f"{np.median([r['inliers_5dof'] for r in rows if r['model'] == '5dof'] or [0]):.0f} |")
        gains = np.array([r["inliers_5dof"] - r["num_inliers_initial"] for r in rows if r["model"] == "5dof"])
        print(f"| 5-DOF refinement: pairs that gained inliers / mean gain | {(gains > 0).sum()} of {len(gains)} / "
              f"{gains.mean() if len(gains) else 0:.2f} |")
        print(f"| median inliers 5-DOF / 8-DOF (all aligned pairs) | {np.median([r['inliers_5dof'] for r in five]):.0f}"
              f" / {np.median([r['inliers_8dof'] for r in five]):.0f} |")
        print(f"| median matches / epipolar inliers | {np.median([r['num_matches'] for r in rows]):.0f} / "
              f"{np.median([r['num_epipolar'] for r in rows]):.0f} |")
        e = np.array(list(errors.values()))
        print(f"| GT transfer error per pair: median / 90th pct / max (px) | {np.median(e):.2f} / "
              f"{np.percentile(e, 90):.2f} / {e.max():.2f} ({len(e)} pairs) |")
        print(f"| align throughput | {align_counts['pairs'] / (t2 - t1):.1f} pairs/s "
              f"({num_workers or 'all'} workers) |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("street", type=Path)
    parser.add_argument("--num-workers", type=int, default=0)
    args = parser.parse_args()
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    run(args.street, args.num_workers)
    sys.exit(0)
