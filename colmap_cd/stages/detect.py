"""QMCHANGE over a workspace (``colmap-cd detect``): every aligned pair's change masks and its map
keypoints' votes, by the kernel in change_masks.py, and the map keypoints' votes of every
rejected pair, placed by the query's VPS pose (pose_probe.py), on the executor's workers.

Map images' inputs (keypoints, 3D points through MapGeometry, segmentations) are read once per
worker and kept across their pairs; the learned backends run in batches before the workers
start (segmentation/cache.py), so forked workers never run torch.
"""

from __future__ import annotations

import json
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Iterator, NamedTuple

import cv2
import numpy as np
import pycolmap

from colmap_cd.colmap.map_geometry import MapGeometry, map_geometry
from colmap_cd.colmap.sift_view import stage_model_dir, view_key
from colmap_cd.colmap.workspace import ImageReader, Workspace
from colmap_cd.db.blobs import decode_homography, decode_image, encode_image
from colmap_cd.db.store import Store
from colmap_cd.kernel.change_masks import detect_pair, keypoint_frames
from colmap_cd.kernel.keypoint_states import REASON_NAMES, STATE_NAMES
from colmap_cd.kernel.lens import lenses_by_image
from colmap_cd.kernel.pair_inputs import DetectOptions, SideInputs
from colmap_cd.kernel.pose_probe import probe_options, probe_pair
from colmap_cd.kernel.segmentation.semantic import excluded_ids, semantic_backend
from colmap_cd.kernel.segmentation.visual import segment_backend, segmentations_at
from colmap_cd.kernel.working_size import homography_to_working, mask_to_photo, offset_to_photo, resized, to_working
from colmap_cd.stages.executors import WorkerState
from colmap_cd.stages.geometry_semantics import GeometrySemantics
from colmap_cd.stages.pairs import set_statuses
from colmap_cd.stages.segmentation_cache import SegmentationCache, precompute_batched, segment_cache
from colmap_cd.stages.stage import run_stage

__all__ = ["DetectOptions", "main"]


class AlignedPair(NamedTuple):
    """A pair with its homography, as the stages after align read it."""

    pair_id: int
    query_image_id: int
    map_image_id: int
    map_from_query: np.ndarray  # (3, 3) H, query pixels -> map pixels


class PairMask(NamedTuple):
    """One side's change mask of a detected pair."""

    pair_id: int
    query_image_id: int
    map_image_id: int
    map_from_query: np.ndarray  # (3, 3)
    mask: np.ndarray  # (h, w) uint8 0/255


class MaskFraction(NamedTuple):
    """How much of one side of a detected pair its mask marks."""

    pair_id: int
    map_image_id: int
    side: str  # "map" or "query"
    changed_fraction: float  # share of the image's pixels marked changed


class Vote(NamedTuple):
    """One keypoint's verdict in a detected (or probed) pair, the map image's side."""

    pair_id: int
    point2D_idx: int
    state: str  # changed, unchanged or ignored
    reason: str | None  # why it was ignored


class Probe(NamedTuple):
    """How a rejected pair was probed by its query's VPS pose."""

    pair_id: int
    num_candidates: int  # map keypoints tested
    num_matched: int  # descriptor matches that corrected the pose (0: not corrected)
    offset_x: float  # the correction, query pixels
    offset_y: float


class RejectedPair(NamedTuple):
    """A rejected pair detect probes by the query's VPS pose (no homography)."""

    pair_id: int
    query_image_id: int
    map_image_id: int
    map_from_query: None = None


class DetectWorker(WorkerState):
    """A worker's read-only connection, the map model's arrays (MapGeometry), its backends
    (built once by main() and inherited through fork, so a TorchScript model is loaded once; a
    dask worker loads it from its file) and the inputs of recent images, which recur across
    pairs (a map image's in several batches' pairs, a query's in its two or three pairs)."""

    CACHE_MAP_IMAGES = 64
    CACHE_QUERIES = 8

    def __init__(self, ws: Workspace, options: DetectOptions, semantics, segments, geometry: Path):
        self.store = Store(ws.database, readonly=True)
        self.geometry = MapGeometry(geometry)
        self.reader = ImageReader(ws, self.store)
        self.options = options
        self.probe_options = probe_options(options)
        self.excluded = excluded_ids(options.excluded_classes)
        self.semantics, self.segments = semantics, segments
        self.semantic_cache = SegmentationCache(ws.root, "semantics", semantics.spec)
        self.segment_cache = segment_cache(ws.root, segments, options.working_size)
        self.map_inputs: dict[int, SideInputs] = {}
        self.query_inputs: dict[int, SideInputs] = {}
        self.segmented: set[int] = set()  # images whose cached inputs hold their segmentations
        self.lens = lenses_by_image(self.store.images(), self.store.cameras())
        ids, rotations, translations = self.store.query_poses()
        self.query_poses = {int(i): (R, t) for i, R, t in zip(ids, rotations, translations)}

    def side_inputs(self, image_id: int, segmented: bool = True) -> SideInputs:
        """The image's inputs, with its segmentations unless ``segmented`` is False (a rejected
        pair's probe reads none of the query's: a query met only in probes is never segmented)."""
        cache, size = ((self.map_inputs, self.CACHE_MAP_IMAGES) if image_id in self.geometry
                       else (self.query_inputs, self.CACHE_QUERIES))
        side, image = cache.get(image_id), None
        if side is None:
            if len(cache) >= size:
                evicted = next(iter(cache))
                cache.pop(evicted)
                self.segmented.discard(evicted)
            side, image = self._read(image_id)
            cache[image_id] = side
        if segmented and image_id not in self.segmented:
            self._segment(image_id, side, image)
        return side

    def _read(self, image_id: int) -> tuple[SideInputs, np.ndarray]:
        """The image's inputs in its working frame (working_size.py), segmentations left out, and
        its working image (h, w, 3) uint8 BGR."""
        image, name = self.reader.read(image_id)
        keypoints = self.store.keypoints(image_id)
        kp = keypoints[:, :2].astype(np.float64)
        desc = self.store.descriptors(image_id)
        has_3d = np.ones(len(kp), bool)
        depth = np.full(len(kp), np.inf)
        world, project, centre = None, None, None
        if image_id in self.geometry:
            cam_from_world, _, point3D_ids, world = self.geometry.image(image_id)
            has_3d = point3D_ids >= 0
            depth[has_3d] = (world[has_3d] @ cam_from_world[:, :3].T + cam_from_world[:, 3])[:, 2]
            centre = -cam_from_world[:, :3].T @ cam_from_world[:, 3]
        elif image_id in self.query_poses:
            project = partial(_project, self.query_poses[image_id], self.lens[image_id].camera)
        labels = (self.semantic_cache.get(image_id, lambda: self.semantics.predict(name, image))
                  if getattr(self.semantics, "cached", True) else self.semantics.predict(name, image))
        photo = SideInputs(kp, desc, has_3d, depth, labels, None, (image.shape[1], image.shape[0]), None,
                           keypoint_frames(keypoints), self.lens[image_id], world, project, centre=centre)
        side = to_working(photo, self.options.working_size)
        # Segments and grey levels from the working image itself, not resized from the photo's.
        image = resized(image, side.size)
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        return replace(side, gray=gray), image

    def _segment(self, image_id: int, side: SideInputs, image: np.ndarray | None) -> None:
        """Add the image's segmentations to its cached inputs, from its working image (read
        again when None: a query met first in a probe)."""
        if image is None:
            image = resized(self.reader.read(image_id)[0], side.size)
        side.segments = self.segment_cache.get(image_id, lambda: self.segments.predict(image))
        side.more_segments = segmentations_at(image, self.options.segment_scales,
                                              self.options.superpixels.felzenszwalb_sigma)
        self.segmented.add(image_id)


def _project(cam_from_world: tuple, camera: pycolmap.Camera, xyz: np.ndarray) -> np.ndarray:
    """(K, 2) pixels of world points (K, 3) in a camera at cam_from_world (R (3, 3), t (3,)); inf
    behind it."""
    R, t = cam_from_world
    cam = xyz @ R.T + t
    out = np.full((len(xyz), 2), np.inf)
    front = cam[:, 2] > 1e-6
    if front.any():
        out[front] = np.asarray(camera.img_from_cam(cam[front]), np.float64)
    out[~np.all(np.isfinite(out), axis=1)] = np.inf
    return out


def detect_pair_unit(worker: DetectWorker, pair):
    """One work unit: (pair_id, query_image_id, map_image_id, H) of an aligned pair -> (pair_id,
    map SideResult, query SideResult); with H None, a rejected pair -> (pair_id, ProbeResult, None)."""
    pair_id, query_id, map_id, map_from_query = pair
    map_image = worker.side_inputs(map_id)
    query_image = worker.side_inputs(query_id, segmented=map_from_query is not None)
    if map_from_query is None:
        probed = probe_pair(map_image, query_image, worker.query_poses[query_id], worker.excluded,
                            worker.probe_options)
        mask = None if probed.mask is None else mask_to_photo(probed.mask, map_image)
        return pair_id, replace(probed, mask=mask, offset_px=offset_to_photo(probed.offset_px, query_image)), None
    map_side, query_side = detect_pair(map_image, query_image,
                                       homography_to_working(map_from_query, map_image, query_image),
                                       worker.excluded, worker.options)
    return (pair_id, replace(map_side, mask=mask_to_photo(map_side.mask, map_image)),
            replace(query_side, mask=mask_to_photo(query_side.mask, query_image)))


def write_detections(ctx, store: Store, results: list) -> None:
    """Write a batch of detect_pair_unit results."""
    record_detections(store, results)
    probed = sum(r[2] is None for r in results)
    ctx.counts["detected"] += len(results) - probed
    ctx.counts["probed"] += probed


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    if not c["pairs"] and not c.get("rejected_pairs"):
        yield "every aligned pair has its change masks already: nothing to do"
        return
    probed = f"; {c['probed']} rejected pairs probed by their VPS poses" if c.get("rejected_pairs") else ""
    yield f"detected changes in {c['detected']} of {c['pairs']} aligned pairs to do{probed}"


def main(ws: Workspace, options: DetectOptions) -> dict:
    """Detect changes in every aligned pair without masks; returns counts of this run."""
    # Backends are built (and validated) before any work and before workers are forked.
    geometry = GeometrySemantics.from_workspace(ws) if options.semantics == "geometry" else None
    semantics = semantic_backend(options.semantics, geometry)
    segments = segment_backend(options.segments, options.superpixels)

    def body(ctx):
        # A map image's or a query's pairs meet in one worker, which reads its inputs and describes
        # its keypoints' own frames once.
        todo = aligned_pairs_with_H(ctx.store)
        # Only pairs within the paper's gates were expected to align: one further apart is rejected
        # for its view alone, and its probe would read the view as change (benchmarks/README.md).
        rejected = (rejected_pairs_to_probe(ctx.store, options.probe_max_distance_m,
                                                      np.radians(options.probe_max_angle_deg))
                    if options.probe_rejected else [])
        ctx.counts.update(pairs=len(todo), detected=0, rejected_pairs=len(rejected), probed=0)
        todo = work_order(todo + rejected)
        # Learned backends run here, in batches, so forked workers never run torch.
        image_ids = sorted({i for _, query_id, map_id, _ in todo for i in (query_id, map_id)})
        precompute_batched(ws, ctx.store, {"semantics": semantics, "segments": segments}, image_ids,
                           options.batch_size, options.progress, options.working_size)
        geometry = map_geometry(ws.root / "cd_cache", stage_model_dir(ws, ctx.store)).folder
        ctx.map_units(todo, ws, options, semantics, segments, geometry)

    def identity(store: Store) -> dict:
        out = {"semantics_backend": semantics.spec, "segments_backend": segments.spec}
        view = view_key(store)
        if view is not None:  # the view's keypoints and points are what detect judges
            out["sift_view"] = view
        if hasattr(semantics, "digest"):  # the label maps the detected pairs were computed with
            images = store.images()
            out["label_maps"] = semantics.digest({images[i].name for i in detected_image_ids(store)})
        return out

    return run_stage(ws, "detect", options, body, identity=identity)


def work_order(todo: list[AlignedPair]) -> list[AlignedPair]:
    """The pairs in the order the workers take them, 4 a chunk: by map image when map images
    have more pairs each than queries (a street: a map image's 3 or 4), by query otherwise
    (real photos: a query's 2 or 3), so that the image whose inputs recur meets in one worker."""
    per_query = len(todo) / max(len({p.query_image_id for p in todo}), 1)
    per_map = len(todo) / max(len({p.map_image_id for p in todo}), 1)
    by = (lambda p: (p.query_image_id, p.pair_id)) if per_query > per_map else (lambda p: (p.map_image_id, p.pair_id))
    return sorted(todo, key=by)


def aligned_pairs_with_H(store: Store) -> list[AlignedPair]:
    """The pairs still ``aligned``, by pair id."""
    rows = store.conn.execute(
        "SELECT p.pair_id, p.query_image_id, p.map_image_id, a.H FROM cd_pairs p JOIN cd_alignments a"
        " USING (pair_id) WHERE p.status = 'aligned' ORDER BY p.pair_id").fetchall()
    return [AlignedPair(r[0], r[1], r[2], decode_homography(r[3])) for r in rows]


def record_detections(store: Store, results) -> None:
    """Record ``(pair_id, map SideResult, query SideResult)`` of aligned pairs (both masks
    as PNG, the map keypoints' votes with whether the map-side mask covers them, the status
    ``detected``) and ``(pair_id, ProbeResult, None)`` of rejected pairs (the votes and a
    cd_probes row with the probe's map-side mask; the status stays ``rejected``)."""
    set_statuses(store, (("detected", None, pair_id) for pair_id, _, query_side in results if query_side is not None))
    for pair_id, map_side, query_side in results:
        if query_side is not None:
            for side, r in (("map", map_side), ("query", query_side)):
                store.conn.execute("INSERT OR REPLACE INTO cd_pair_masks (pair_id, side, mask, changed_fraction)"
                                   " VALUES (?, ?, ?, ?)",
                                   (int(pair_id), side, encode_image(r.mask), r.changed_fraction))
        else:
            mask = None if map_side.mask is None else encode_image(map_side.mask)
            store.conn.execute("INSERT OR REPLACE INTO cd_probes (pair_id, num_candidates, num_matched, offset_x,"
                               " offset_y, mask) VALUES (?, ?, ?, ?, ?, ?)",
                               (int(pair_id), map_side.num_candidates, map_side.num_matched, *map_side.offset_px, mask))
        store.conn.execute("DELETE FROM cd_feature_votes WHERE pair_id = ?", (int(pair_id),))
        # One statement per pair, its rows as a JSON array that SQLite unpacks: half the time
        # of binding ~3,000 rows one by one (the driver writes while the workers detect).
        votes = json.dumps(list(zip(STATE_NAMES[map_side.states].tolist(), REASON_NAMES[map_side.reasons].tolist(),
                                    map_side.in_mask.astype(int).tolist())))
        store.conn.execute(
            "INSERT INTO cd_feature_votes (pair_id, point2D_idx, state, reason, in_mask) SELECT ?, key,"
            " json_extract(value, '$[0]'), json_extract(value, '$[1]'), json_extract(value, '$[2]')"
            " FROM json_each(?)", (int(pair_id), votes))


def rejected_pairs_to_probe(store: Store, max_distance_m: float, max_angle_rad: float) -> list[RejectedPair]:
    """The rejected pairs without probe results whose cameras are within the distance and
    the axis angle, by pair id."""
    return [RejectedPair(*r) for r in store.conn.execute(
        "SELECT pair_id, query_image_id, map_image_id FROM cd_pairs WHERE status = 'rejected'"
        " AND distance_m <= ? AND angle_rad <= ?"
        " AND pair_id NOT IN (SELECT pair_id FROM cd_probes) ORDER BY pair_id",
        (float(max_distance_m), float(max_angle_rad)))]


def pair_masks(store: Store, side: str) -> list[PairMask]:
    """One side's masks of every detected pair, by pair id."""
    rows = store.conn.execute(
        "SELECT p.pair_id, p.query_image_id, p.map_image_id, a.H, m.mask FROM cd_pair_masks m"
        " JOIN cd_pairs p USING (pair_id) JOIN cd_alignments a USING (pair_id)"
        " WHERE m.side = ? ORDER BY p.pair_id", (side,)).fetchall()
    return [PairMask(r[0], r[1], r[2], decode_homography(r[3]), decode_image(r[4]))
            for r in rows]


def map_masks_of(store: Store, map_image_id: int) -> list[tuple[int, str, bool, np.ndarray]]:
    """(pair_id, its query's batch, probed, (h, w) uint8 0/255 map-side mask) of one map image's
    detected pairs and of its probed pairs that have a mask (probed True), by pair id."""
    rows = store.conn.execute(
        "SELECT m.pair_id, q.batch, 0, m.mask FROM cd_pair_masks m JOIN cd_pairs p USING (pair_id)"
        " JOIN cd_queries q ON q.image_id = p.query_image_id WHERE m.side = 'map' AND p.map_image_id = ?"
        " UNION ALL SELECT r.pair_id, q.batch, 1, r.mask FROM cd_probes r JOIN cd_pairs p USING (pair_id)"
        " JOIN cd_queries q ON q.image_id = p.query_image_id WHERE r.mask IS NOT NULL AND p.map_image_id = ?"
        " ORDER BY 1", (int(map_image_id), int(map_image_id))).fetchall()
    return [(r[0], r[1], bool(r[2]), decode_image(r[3])) for r in rows]


def pair_mask(store: Store, pair_id: int, side: str) -> np.ndarray | None:
    """(h, w) uint8 0/255 mask of one side of a detected pair, or None."""
    row = store.conn.execute("SELECT mask FROM cd_pair_masks WHERE pair_id = ? AND side = ?",
                             (int(pair_id), side)).fetchone()
    return None if row is None else decode_image(row[0])


def feature_votes(store: Store, pair_id: int) -> list[tuple]:
    """(point2D_idx, state, reason) of the map image's keypoints in one detected pair."""
    return store.conn.execute("SELECT point2D_idx, state, reason FROM cd_feature_votes WHERE pair_id = ?"
                              " ORDER BY point2D_idx", (int(pair_id),)).fetchall()


def mask_fractions(store: Store) -> list[MaskFraction]:
    """Every pair mask's changed share, by pair and side (the masks themselves not decoded)."""
    return [MaskFraction(*r) for r in store.conn.execute(
        "SELECT m.pair_id, p.map_image_id, m.side, m.changed_fraction FROM cd_pair_masks m JOIN cd_pairs p"
        " USING (pair_id) ORDER BY m.pair_id, m.side")]


def votes(store: Store) -> list[Vote]:
    """Every keypoint vote of every detected or probed pair, by pair and keypoint."""
    return [Vote(*r) for r in store.conn.execute(
        "SELECT pair_id, point2D_idx, state, reason FROM cd_feature_votes ORDER BY pair_id, point2D_idx")]


def probes(store: Store) -> list[Probe]:
    """The rejected pairs detect probed, by pair id."""
    return [Probe(*r) for r in store.conn.execute(
        "SELECT pair_id, num_candidates, num_matched, offset_x, offset_y FROM cd_probes ORDER BY pair_id")]


def detected_image_ids(store: Store) -> set[int]:
    """The query and map images of the detected pairs."""
    rows = store.conn.execute("SELECT query_image_id, map_image_id FROM cd_pairs WHERE status = 'detected'")
    return {int(i) for row in rows for i in row}


def detected_pair_counts(store: Store) -> dict[int, int]:
    """map_image_id -> number of its pairs with a map-side mask."""
    return dict(store.conn.execute(
        "SELECT p.map_image_id, count(*) FROM cd_pair_masks m JOIN cd_pairs p USING (pair_id)"
        " WHERE m.side = 'map' GROUP BY p.map_image_id"))
