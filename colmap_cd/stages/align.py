"""QMALIGN: align each selected query-map pair by a homography (query pixels -> map pixels).

The homography holds between pinhole cameras: for a camera with distortion, keypoints are first
undistorted into its pinhole pixels (lens.py), and H takes the query's pinhole pixels to the
map's. For pinhole cameras these are the images' pixels.

Per pair, from the SIFT features already in the database: mutual k=2 matching with the ratio
test, an epipolar filter, then the 5-DOF homography RANSAC (with refinement) and OpenCV's
8-DOF one; ``auto`` keeps whichever has more inliers. Pairs with fewer than ``min_inliers``
are rejected with the reason. Pairs are aligned in parallel; results are written in batches,
one transaction each, so an interrupted run resumes with the pairs still ``selected``.
"""

from __future__ import annotations

from typing import Iterator

import numpy as np

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.blobs import decode_homography
from colmap_cd.db.store import Store
from colmap_cd.kernel.alignment import AlignOptions, align_features
from colmap_cd.kernel.lens import lenses_by_image
from colmap_cd.stages.executors import WorkerState
from colmap_cd.stages.pairs import set_statuses
from colmap_cd.stages.stage import run_stage


class AlignWorker(WorkerState):
    """A worker's read-only connection, the cameras' lenses and sizes, and the features of
    recent images in pinhole pixels (map images recur across pairs)."""

    CACHE_IMAGES = 256

    def __init__(self, database: str, options: AlignOptions):
        self.store = Store(database, readonly=True)
        self.options = options
        images = self.store.images()
        self.lens = lenses_by_image(images, self.store.cameras())
        self.features = {}  # image_id -> (keypoints (N, 2) pinhole pixels, descriptors (N, 128))

    def image_features(self, image_id: int):
        if image_id not in self.features:
            if len(self.features) >= self.CACHE_IMAGES:
                self.features.pop(next(iter(self.features)))
            keypoints = self.lens[image_id].to_pinhole(self.store.keypoints(image_id)[:, :2])
            self.features[image_id] = (keypoints, self.store.descriptors(image_id))
        return self.features[image_id]


def align_pair(worker: AlignWorker, pair):
    """One work unit: (pair_id, query_image_id, map_image_id) -> (pair_id, PairAlignment)."""
    pair_id, query_id, map_id = pair
    kq, dq = worker.image_features(query_id)
    km, dm = worker.image_features(map_id)
    lq, lm = worker.lens[query_id], worker.lens[map_id]
    return pair_id, align_features(kq, dq, km, dm, worker.options, lq.K[:2, 2], lm.K[:2, 2], lm.size)


def write_alignments(ctx, store: Store, results: list) -> None:
    """Write a batch of align_pair results and count them by status."""
    record_alignments(store, results)
    for _, result in results:
        ctx.counts[result.status] += 1


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    yield f"aligned {c['aligned']}, rejected {c['rejected']} of {c['pairs']} pairs to do"


def main(ws: Workspace, options: AlignOptions) -> dict:
    """Align every pair still ``selected``; returns counts of this run."""
    def body(ctx):
        # By map image: the pairs of one map image tend to meet in one worker's cache.
        todo = sorted(((p.pair_id, p.query_image_id, p.map_image_id) for p in ctx.store.pairs("selected")),
                      key=lambda p: (p[2], p[0]))
        ctx.counts.update(pairs=len(todo), aligned=0, rejected=0)
        ctx.map_units(todo, str(ws.database), options)

    return run_stage(ws, "align", options, body)


def record_alignments(store: Store, results) -> None:
    """Record ``(pair_id, PairAlignment)`` outcomes: the pair's status and reason, and for
    aligned pairs their cd_alignments row."""
    set_statuses(store, ((r.status, r.reason, pair_id) for pair_id, r in results))
    for pair_id, r in results:
        if r.status != "aligned":
            continue
        store.conn.execute(
            "INSERT OR REPLACE INTO cd_alignments (pair_id, model, H, num_matches, num_inliers, sigma_x,"
            " sigma_y, rmse_px, num_epipolar, num_inliers_initial, inliers_5dof, inliers_8dof)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (int(pair_id), r.model, np.ascontiguousarray(r.H, dtype=np.float64).tobytes(), r.num_matches,
             r.num_inliers, r.sigma_x, r.sigma_y, r.rmse_px, r.num_epipolar, r.num_inliers_initial,
             r.inliers_5dof, r.inliers_8dof))


def alignments(store: Store) -> list[dict]:
    """Every cd_alignments row joined with its pair, H as a (3, 3) array."""
    cur = store.conn.execute(
        "SELECT a.pair_id, p.query_image_id, p.map_image_id, a.model, a.H, a.num_matches, a.num_inliers,"
        " a.sigma_x, a.sigma_y, a.rmse_px, a.num_epipolar, a.num_inliers_initial, a.inliers_5dof,"
        " a.inliers_8dof FROM cd_alignments a JOIN cd_pairs p USING (pair_id) ORDER BY a.pair_id")
    names = [d[0] for d in cur.description]
    out = []
    for row in cur:
        item = dict(zip(names, row))
        item["H"] = decode_homography(item["H"])
        out.append(item)
    return out
