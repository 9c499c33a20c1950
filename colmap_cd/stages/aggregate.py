"""QMPOST, change mask aggregation: master change masks per map image, and direct marking.

A single pair's mask is noisy (segments that do not follow the change, a query that saw a
car, an alignment off by a few pixels). For each map image with at least ``min_pairs`` detected
pairs, the map-side masks of its pairs are averaged into a mean mask; the master mask is where
the mean reaches ``threshold`` (the paper: 20 pairs, 50 %, i.e. a pixel must be changed in half
of the masks). Each pair says something only inside its common area (the query's footprint
under H), so the mean at a pixel is taken over the pairs whose footprint covers it, and pixels
covered by fewer than ``min_coverage`` of the pairs get none (0).

The mean of the pairs' query images warped onto the map image (the paper's "average of the
aligned supporting queries") is stored with each master mask, for the report.

Map keypoints with a 3D point inside a master mask are marked changed in
cd_observation_changes (source ``direct``, evidence the mean mask at the keypoint).

Work units are map images: an image is done again when it has more detected pairs than its
master mask was made of (a new batch of queries adds to the evidence).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple

import cv2
import numpy as np

from colmap_cd.colmap.map_geometry import MapGeometry, map_geometry
from colmap_cd.colmap.sift_view import stage_model_dir
from colmap_cd.colmap.workspace import ImageReader, Workspace
from colmap_cd.db.blobs import decode_homography, decode_image, encode_image
from colmap_cd.db.store import Store
from colmap_cd.kernel.change_masks import at_keypoints
from colmap_cd.kernel.lens import ImageTransfer, lenses_by_image
from colmap_cd.options import StageOptions, option
from colmap_cd.stages.detect import detected_pair_counts
from colmap_cd.stages.executors import WorkerState
from colmap_cd.stages.stage import run_stage


class ObservationChange(NamedTuple):
    image_id: int
    point2D_idx: int
    point3D_id: int


@dataclass
class AggregateOptions(StageOptions):
    min_pairs: int = option(20, "detected pairs a map image needs for a master mask (the paper's 20 fits a street "
                            "with many queries per image)")
    threshold: float = option(0.5, "share of the pairs' masks a pixel needs to be changed")
    # Near the image border only a few queries overlap, and their mean is as noisy as one mask.
    min_coverage: float = option(0.25, "share of the image's pairs that must cover a pixel before their mean counts")
    mean_queries: bool = option(True, "store the mean of the aligned queries (the report shows it)")
    write_batch: int = option(8, "results written per transaction", runtime=True)

    def check(self):
        self.require("min_pairs", self.min_pairs >= 1, "must be at least 1")
        self.require("threshold", 0 < self.threshold <= 1, "must be in (0, 1]")
        self.require("min_coverage", 0 <= self.min_coverage <= 1, "must be in [0, 1]")


@dataclass
class MasterMask:
    """The aggregate of one map image's pairs, and the observations it marks changed."""

    map_image_id: int
    num_pairs: int
    mean: np.ndarray  # (h, w) float32 in [0, 1]: mean of the covering pairs' masks
    binary: np.ndarray  # (h, w) bool: mean >= threshold
    support: np.ndarray  # (h, w) bool: covered by enough pairs for the mean to count
    mean_query: np.ndarray | None  # (h, w, 3) uint8 BGR, or None
    point2D_idx: np.ndarray  # (K,) map keypoints with a 3D point inside the binary mask
    point3D_ids: np.ndarray  # (K,) their 3D points
    evidence: np.ndarray  # (K,) the mean mask at those keypoints


def aggregate_masks(masks: list[np.ndarray], coverages: list[np.ndarray], threshold: float,
                    min_coverage: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean (h, w) float32, binary (h, w) bool master mask and support (h, w) bool (where the
    mean counts) of one map image.

    masks: the pairs' map-side masks, (h, w) uint8 0/255 each; coverages: (h, w) bool, where
    each pair's query image lands (its common area). The mean at a pixel is over the pairs
    covering it; pixels covered by fewer than ``min_coverage`` x len(masks) pairs (and at
    least one) get 0.
    """
    changed = np.zeros(masks[0].shape, np.float32)
    covered = np.zeros(masks[0].shape, np.float32)
    for mask, cover in zip(masks, coverages):
        changed += (mask > 127) & cover
        covered += cover
    support = covered >= max(1.0, min_coverage * len(masks))
    mean = np.where(support, changed / np.maximum(covered, 1), 0).astype(np.float32)
    return mean, mean >= threshold, support


def direct_marks(keypoints: np.ndarray, point3D_ids: np.ndarray, mean: np.ndarray, binary: np.ndarray):
    """Keypoints (N, 2) of the map image with a 3D point (point3D_ids (N,), -1 for none) that
    fall inside the binary mask: (point2D_idx (K,), point3D_id (K,), evidence (K,) the mean
    mask there)."""
    idx = np.nonzero((point3D_ids >= 0) & (at_keypoints(binary, keypoints) > 0))[0]
    return idx, point3D_ids[idx], at_keypoints(mean, keypoints[idx]).astype(np.float64)


class AggregateWorker(WorkerState):
    def __init__(self, ws: Workspace, options: AggregateOptions, geometry: Path):
        self.store = Store(ws.database, readonly=True)
        self.geometry = MapGeometry(geometry)
        self.reader = ImageReader(ws, self.store)
        self.cameras = self.store.cameras()
        self.images = self.store.images()
        self.lens = lenses_by_image(self.images, self.cameras)
        self.options = options


def aggregate_image(worker: AggregateWorker, map_image_id: int) -> MasterMask:
    """One work unit: a map image id -> its MasterMask."""
    o = worker.options
    pairs = map_side_masks(worker.store, map_image_id)  # (pair_id, query_image_id, H, mask)
    size = (pairs[0][3].shape[1], pairs[0][3].shape[0])
    coverages, masks = [], []
    query_sum = np.zeros((size[1], size[0], 3), np.float32) if o.mean_queries else None
    query_count = np.zeros((size[1], size[0]), np.float32)
    for _, query_id, map_from_query, mask in pairs:
        camera = worker.cameras[worker.images[query_id].camera_id]
        to_map = ImageTransfer(map_from_query, worker.lens[query_id], worker.lens[map_image_id])
        cover = to_map.footprint((camera.width, camera.height), size)
        coverages.append(cover)
        masks.append(mask)
        if o.mean_queries:
            image, _ = worker.reader.read(query_id)
            query_sum += to_map.warp(image, size).astype(np.float32) * cover[..., None]
            query_count += cover
    mean, binary, support = aggregate_masks(masks, coverages, o.threshold, o.min_coverage)
    mean_query = None
    if o.mean_queries:
        mean_query = np.clip(query_sum / np.maximum(query_count, 1)[..., None] + 0.5, 0, 255).astype(np.uint8)
    _, keypoints, point_ids, _ = worker.geometry.image(map_image_id)
    return MasterMask(map_image_id, len(pairs), mean, binary, support, mean_query,
                      *direct_marks(keypoints, point_ids, mean, binary))


def write_master_masks(ctx, store: Store, results: list[MasterMask]) -> None:
    """Write a batch of aggregate_image results."""
    record_master_masks(store, results, ctx.options.threshold)
    ctx.counts["master_masks"] += len(results)
    ctx.counts["observations_changed"] += sum(len(r.point2D_idx) for r in results)


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    yield (f"{c['master_masks']} master masks ({c['map_images']} map images to do, "
           f"{c['images_below_min_pairs']} with fewer than {o.min_pairs} detected pairs), "
           f"{c['observations_changed']} observations marked changed")


def main(ws: Workspace, options: AggregateOptions) -> dict:
    """Master masks of every map image with enough detected pairs that has none yet or got
    new pairs since; returns counts of this run."""
    def body(ctx):
        store = ctx.store
        detected = detected_pair_counts(store)  # map_image_id -> detected pairs
        done = master_mask_pair_counts(store)  # map_image_id -> pairs its master mask has
        todo = sorted(i for i, n in detected.items() if n >= options.min_pairs and done.get(i) != n)
        ctx.counts.update(map_images=len(todo), master_masks=0, observations_changed=0,
                          images_below_min_pairs=sum(1 for n in detected.values() if n < options.min_pairs))
        geometry = map_geometry(ws.root / "cd_cache", stage_model_dir(ws, store)).folder
        ctx.map_units(todo, ws, options, geometry)

    return run_stage(ws, "aggregate", options, body)


def map_side_masks(store: Store, map_image_id: int) -> list[tuple]:
    """(pair_id, query_image_id, H (3, 3) map_from_query, mask (h, w) uint8) of the map
    image's detected pairs, by pair id."""
    rows = store.conn.execute(
        "SELECT p.pair_id, p.query_image_id, a.H, m.mask FROM cd_pair_masks m JOIN cd_pairs p USING (pair_id)"
        " JOIN cd_alignments a USING (pair_id) WHERE m.side = 'map' AND p.map_image_id = ? ORDER BY p.pair_id",
        (int(map_image_id),)).fetchall()
    return [(r[0], r[1], decode_homography(r[2]), decode_image(r[3])) for r in rows]


def master_mask_pair_counts(store: Store) -> dict[int, int]:
    """map_image_id -> number of pairs its master mask was made of."""
    return dict(store.conn.execute("SELECT map_image_id, num_pairs FROM cd_master_masks"))


def record_master_masks(store: Store, results, threshold: float) -> None:
    """Record aggregate.MasterMask results: the masks, and the image's direct observation
    changes in place of any it had (an image with a master mask gets no indirect ones)."""
    for r in results:
        mean_query = encode_image(r.mean_query, ".jpg") if r.mean_query is not None else None
        store.conn.execute(
            "INSERT OR REPLACE INTO cd_master_masks (map_image_id, num_pairs, mean_mask, binary_mask,"
            " mean_query, threshold, support_mask) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (int(r.map_image_id), int(r.num_pairs), encode_image(np.round(r.mean * 255).astype(np.uint8)),
             encode_image(np.where(r.binary, 255, 0).astype(np.uint8)), mean_query, float(threshold),
             encode_image(np.where(r.support, 255, 0).astype(np.uint8))))
        store.conn.execute("DELETE FROM cd_observation_changes WHERE image_id = ?", (int(r.map_image_id),))
        store.conn.executemany(
            "INSERT INTO cd_observation_changes (image_id, point2D_idx, point3D_id, source, evidence,"
            " master_image_id) VALUES (?, ?, ?, 'direct', ?, ?)",
            ((int(r.map_image_id), int(i), int(p), float(e), int(r.map_image_id))
             for i, p, e in zip(r.point2D_idx, r.point3D_ids, r.evidence)))


def master_masks(store: Store, with_mean_query: bool = False) -> list[dict]:
    """Every master mask, by map image id: map_image_id, num_pairs, threshold, mean (h, w)
    uint8 0-255, binary and support (h, w) uint8 0/255 and, when asked for, mean_query
    (h, w, 3) BGR."""
    out = []
    for image_id, num_pairs, mean, binary, mean_query, threshold, support in store.conn.execute(
            "SELECT map_image_id, num_pairs, mean_mask, binary_mask, mean_query, threshold, support_mask"
            " FROM cd_master_masks ORDER BY map_image_id"):
        out.append({"map_image_id": image_id, "num_pairs": num_pairs, "threshold": threshold,
                    "mean": decode_image(mean), "binary": decode_image(binary), "support": decode_image(support),
                    "mean_query": decode_image(mean_query, cv2.IMREAD_COLOR)
                    if with_mean_query and mean_query is not None else None})
    return out


def observation_changes(store: Store, source: str) -> list[ObservationChange]:
    """The observations one source marked changed, by image and keypoint."""
    return [ObservationChange(*r) for r in store.conn.execute(
        "SELECT image_id, point2D_idx, point3D_id FROM cd_observation_changes WHERE source = ?"
        " ORDER BY image_id, point2D_idx", (source,))]


def marked_points(store: Store) -> dict[int, str]:
    """point3D_id -> the source of its observations marked by master masks: direct when any
    is direct, else indirect."""
    return dict(store.conn.execute("SELECT point3D_id, min(source) FROM cd_observation_changes GROUP BY point3D_id"))


def replace_indirect_marks(store: Store, marks) -> None:
    """Replace the indirect observation changes (propagate's) with ``marks`` (image_id,
    point2D_idx, point3D_id, distance, master_image_id)."""
    store.clear_result_sets(("indirect_marks",))
    store.conn.executemany(
        "INSERT INTO cd_observation_changes (image_id, point2D_idx, point3D_id, source, evidence, master_image_id)"
        " VALUES (?, ?, ?, 'indirect', ?, ?)", marks)
