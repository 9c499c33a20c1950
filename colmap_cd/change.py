"""QMCHANGE: change masks for each aligned query-map pair, on both sides.

For the map side (the query side is the same with roles swapped and H^-1):
  1. the common area: the query image's footprint warped into the map image by H, minus the
     pixels of excluded semantic classes;
  2. each map keypoint with a 3D point is *ignored* when its point is closer than
     ``min_depth_m`` to the map camera, lies on an excluded class or outside the common area;
     otherwise it is *unchanged* when a query keypoint warped by H lies within ``radius_px`` with
     a descriptor distance below ``descriptor_factor`` x the median nearest-neighbour distance
     of the pair, and *changed* if not;
  3. each visual segment with at least ``min_segment_votes`` votes is changed when the changed
     share of its votes exceeds ``segment_change_ratio``; the union of changed segments within
     the common area, without blobs smaller than ``min_blob_px`` and with holes smaller than
     ``max_hole_px`` filled, is the mask. Without visual segments, disks of ``disk_radius_px``
     around the changed keypoints make the mask.
Query keypoints have no 3D points, so on the query side every keypoint votes (no depth filter).
"""

from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from skimage.morphology import remove_small_holes, remove_small_objects
from threadpoolctl import threadpool_limits

from .errors import InputError
from .formats import validate_image_name
from .homography import transfer
from .parallel import release_worker, result_options, run_batched
from .segmentation.semantic import DEFAULT_EXCLUDED, excluded_ids, semantic_backend
from .segmentation.visual import SuperpixelOptions, segment_backend
from .store import Store, utc_now
from .workspace import Workspace, open_workspace

log = logging.getLogger(__name__)

CHANGED, UNCHANGED, IGNORED = "changed", "unchanged", "ignored"


@dataclass
class DetectOptions:
    semantics: str = "none"  # none | labels:DIR | torchscript:PATH
    segments: str = "felzenszwalb"  # felzenszwalb | slic | none | torchscript:PATH
    excluded_classes: tuple = DEFAULT_EXCLUDED
    radius_px: float = 50.0
    descriptor_factor: float = 1.2
    min_depth_m: float = 3.0  # 0 disables the depth filter
    min_segment_votes: int = 4
    segment_change_ratio: float = 0.7
    min_blob_px: int = 400
    max_hole_px: int = 2000
    disk_radius_px: int = 20
    superpixels: SuperpixelOptions = field(default_factory=SuperpixelOptions)
    num_workers: int = field(default=0, metadata={"runtime": True})
    write_batch: int = field(default=32, metadata={"runtime": True})
    progress: bool = field(default=True, metadata={"runtime": True})

    def result_options(self) -> dict:
        """The options that decide the results (recorded in cd_runs)."""
        return result_options(self)


@dataclass
class SideResult:
    mask: np.ndarray  # (H, W) uint8 0/255
    states: np.ndarray  # (N,) object: changed / unchanged / ignored per keypoint
    reasons: np.ndarray  # (N,) object: why ignored (None otherwise)

    @property
    def changed_fraction(self) -> float:
        return float((self.mask > 0).mean())


def footprint(H: np.ndarray, source_size, target_size) -> np.ndarray:
    """(h, w) bool: where the source image's rectangle lands in the target image under H."""
    w, h = source_size
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    # Densify the edges: a homography maps straight lines to straight lines, but corners
    # behind the camera would not; points along the edges keep the polygon sane.
    t = np.linspace(0, 1, 16, endpoint=False)[:, None]
    edge = np.concatenate([corners[i] + t * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])
    hom = edge @ H[:, :2].T + H[:, 2]
    front = hom[:, 2] > 0
    out = np.zeros((target_size[1], target_size[0]), np.uint8)
    if front.sum() < 3:
        return out.astype(bool)
    pts = hom[front, :2] / hom[front, 2:3]
    pts = np.clip(pts, -1e4, 1e4)
    # COLMAP pixel centres are at +0.5: shift to OpenCV's integer-centred raster.
    cv2.fillPoly(out, [np.round((pts - 0.5) * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return out.astype(bool)


def classify_keypoints(kp: np.ndarray, desc: np.ndarray, other_kp_warped: np.ndarray,
                       other_desc: np.ndarray, candidate: np.ndarray, radius_px: float,
                       threshold: float) -> np.ndarray:
    """(N,) bool unchanged flags for the candidate keypoints (others False).

    A keypoint is unchanged when some keypoint of the other image, warped into this image,
    lies within radius_px and its descriptor is closer than ``threshold`` (L2).
    """
    unchanged = np.zeros(len(kp), bool)
    idx = np.nonzero(candidate)[0]
    if len(idx) == 0 or len(other_kp_warped) == 0:
        return unchanged
    finite = np.all(np.isfinite(other_kp_warped), axis=1)
    other_idx = np.nonzero(finite)[0]
    if len(other_idx) == 0:
        return unchanged
    tree = cKDTree(other_kp_warped[other_idx])
    neighbours = tree.query_ball_point(kp[idx], radius_px)
    counts = np.fromiter((len(n) for n in neighbours), np.int64, len(neighbours))
    if counts.sum() == 0:
        return unchanged
    rows = np.repeat(np.arange(len(idx)), counts)
    cols = other_idx[np.fromiter((j for n in neighbours for j in n), np.int64, int(counts.sum()))]
    a = desc[idx[rows]].astype(np.float32)
    b = other_desc[cols].astype(np.float32)
    dist = np.sqrt(np.einsum("ij,ij->i", a - b, a - b))
    best = np.full(len(idx), np.inf, np.float32)
    np.minimum.at(best, rows, dist)
    unchanged[idx] = best < threshold
    return unchanged


def median_nn_distance(desc_a: np.ndarray, desc_b: np.ndarray) -> float:
    """Median over desc_a of the L2 distance to the nearest descriptor of desc_b (KNN, k=1)."""
    if len(desc_a) == 0 or len(desc_b) == 0:
        return 0.0
    a = desc_a.astype(np.float32)
    b = desc_b.astype(np.float32)
    best = np.empty(len(a), np.float32)
    bn = (b * b).sum(1)
    for s in range(0, len(a), 2048):
        blk = a[s:s + 2048]
        d = (blk * blk).sum(1)[:, None] + bn[None] - 2 * blk @ b.T
        best[s:s + 2048] = np.sqrt(np.maximum(d.min(1), 0))
    return float(np.median(best))


def mask_from_votes(size, kp, states, segments, valid, options: DetectOptions) -> np.ndarray:
    """The change mask of one side from its keypoint votes. size = (w, h)."""
    w, h = size
    changed = states == CHANGED
    voted = changed | (states == UNCHANGED)
    if segments is None:
        mask = np.zeros((h, w), np.uint8)
        for x, y in kp[changed]:
            cv2.circle(mask, (int(x), int(y)), options.disk_radius_px, 1, -1)
        mask = mask.astype(bool)
    else:
        cols = np.clip(kp[voted, 0].astype(int), 0, w - 1)
        rows = np.clip(kp[voted, 1].astype(int), 0, h - 1)
        seg_ids = segments[rows, cols]
        n = int(segments.max()) + 1
        total = np.bincount(seg_ids, minlength=n)
        bad = np.bincount(seg_ids, weights=changed[voted].astype(float), minlength=n)
        with np.errstate(divide="ignore", invalid="ignore"):
            is_changed = (total >= options.min_segment_votes) & (bad / total > options.segment_change_ratio)
        mask = is_changed[segments]
    mask &= valid
    if options.min_blob_px > 0:
        mask = remove_small_objects(mask, max_size=options.min_blob_px)
    if options.max_hole_px > 0:
        mask = remove_small_holes(mask, max_size=options.max_hole_px)
    mask &= valid
    return np.where(mask, 255, 0).astype(np.uint8)


def detect_side(kp, desc, has_3d, depth, labels, segments, size, other_kp, other_desc, other_size,
                H, excluded, options: DetectOptions, median_distance: float) -> SideResult:
    """Change detection on one side. kp (N, 2) pixels of this image, H maps the other image's
    pixels into this one; has_3d (N,) bool (all True on the query side), depth (N,) metres."""
    w, h = size
    common = footprint(H, other_size, size)
    valid = common.copy()
    if labels is not None:
        valid &= ~np.isin(labels, excluded)
    n = len(kp)
    states = np.full(n, IGNORED, dtype=object)
    reasons = np.full(n, None, dtype=object)
    cols = np.clip(kp[:, 0].astype(int), 0, w - 1)
    rows = np.clip(kp[:, 1].astype(int), 0, h - 1)
    excluded_kp = np.isin(labels[rows, cols], excluded) if labels is not None else np.zeros(n, bool)
    outside = ~common[rows, cols]
    too_close = has_3d & (depth < options.min_depth_m) if options.min_depth_m > 0 else np.zeros(n, bool)
    reasons[outside] = "outside common area"
    reasons[excluded_kp] = "excluded class"
    reasons[too_close] = "too close"
    reasons[~has_3d] = "no 3D point"
    candidate = has_3d & ~too_close & ~excluded_kp & ~outside
    unchanged = classify_keypoints(kp, desc, transfer(H, other_kp), other_desc, candidate,
                                   options.radius_px, options.descriptor_factor * median_distance)
    states[candidate] = CHANGED
    states[candidate & unchanged] = UNCHANGED
    mask = mask_from_votes(size, kp, states, segments, valid, options)
    return SideResult(mask, states, reasons)


class SegmentationCache:
    """Per-image segmentations under WS/cd_cache/<kind>/<backend key>/<image_id>.png, so an
    image met in many pairs is segmented once."""

    def __init__(self, root: Path, kind: str, spec: str):
        key = hashlib.sha1(spec.encode()).hexdigest()[:12]
        self.folder = Path(root) / "cd_cache" / kind / key
        self.spec = spec

    def get(self, image_id: int, compute):
        path = self.folder / f"{image_id}.png"
        cached = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if cached is not None:
            return cached.astype(np.int32) if cached.dtype == np.uint16 else cached
        value = compute()
        if value is None:
            return None
        self.folder.mkdir(parents=True, exist_ok=True)
        data = value.astype(np.uint16) if value.dtype != np.uint8 else value
        if value.dtype != np.uint8 and value.max() > 65535:
            return value  # too many segments for a 16-bit PNG: not cached
        tmp = path.with_suffix(f".{os.getpid()}.tmp.png")
        cv2.imwrite(str(tmp), data)
        os.replace(tmp, path)
        return value


# --- the stage --------------------------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(ws: Workspace, options: DetectOptions, single_threaded: bool):
    if single_threaded:
        _WORKER["blas_limit"] = threadpool_limits(1)
    store = Store(ws.database, readonly=True)
    model = pycolmap.Reconstruction(ws.sparse)
    _WORKER.update(store=store, model=model, ws=ws, options=options,
                   images=store.images(), cameras=store.cameras(),
                   semantics=semantic_backend(options.semantics),
                   segments=segment_backend(options.segments, options.superpixels),
                   excluded=excluded_ids(options.excluded_classes), query_dirs=store.query_image_dirs())
    _WORKER["semantic_cache"] = SegmentationCache(ws.root, "semantics", _WORKER["semantics"].spec)
    _WORKER["segment_cache"] = SegmentationCache(ws.root, "segments", _WORKER["segments"].spec)


def _image(image_id: int) -> tuple[np.ndarray, str]:
    ws = _WORKER["ws"]
    name = _WORKER["images"][image_id].name
    if image_id in _WORKER["query_dirs"]:
        path = Path(_WORKER["query_dirs"][image_id]) / validate_image_name(name, str(ws.database))
    else:
        path = ws.image_file(name)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"{path}: missing or unreadable image")
    return image, name


def _side_inputs(image_id: int):
    store, model = _WORKER["store"], _WORKER["model"]
    image, name = _image(image_id)
    kp = store.keypoints(image_id)[:, :2].astype(np.float64)
    desc = store.descriptors(image_id)
    has_3d = np.ones(len(kp), bool)
    depth = np.full(len(kp), np.inf)
    if image_id in model.images and model.images[image_id].has_pose:
        im = model.images[image_id]
        points2D = im.points2D
        has_3d = np.array([p.has_point3D() for p in points2D], bool)
        if has_3d.any():
            xyz = np.array([model.points3D[points2D[i].point3D_id].xyz for i in np.nonzero(has_3d)[0]])
            pose = im.cam_from_world()
            cam = xyz @ pose.rotation.matrix().T + np.asarray(pose.translation).reshape(3)
            depth[has_3d] = cam[:, 2]
    labels = _WORKER["semantic_cache"].get(image_id, lambda: _WORKER["semantics"].predict(name, image))
    segments = _WORKER["segment_cache"].get(image_id, lambda: _WORKER["segments"].predict(image))
    size = (image.shape[1], image.shape[0])
    return kp, desc, has_3d, depth, labels, segments, size


def _detect_task(pair):
    pair_id, query_id, map_id, H = pair
    options, excluded = _WORKER["options"], _WORKER["excluded"]
    mk, md, m3d, mdepth, mlab, mseg, msize = _side_inputs(map_id)
    qk, qd, _, _, qlab, qseg, qsize = _side_inputs(query_id)
    median = median_nn_distance(md, qd)
    map_side = detect_side(mk, md, m3d, mdepth, mlab, mseg, msize, qk, qd, qsize, H, excluded, options, median)
    query_side = detect_side(qk, qd, np.ones(len(qk), bool), np.full(len(qk), np.inf), qlab, qseg, qsize,
                             mk, md, msize, np.linalg.inv(H), excluded, options, median)
    return pair_id, map_side, query_side


def main(ws: Workspace, options: DetectOptions) -> dict:
    """Detect changes in every aligned pair without masks; returns counts of this run."""
    # Validate backends before any work (and before forking workers).
    semantic_backend(options.semantics)
    segment_backend(options.segments, options.superpixels)
    excluded_ids(options.excluded_classes)
    store, _ = open_workspace(ws)
    try:
        recorded = store.last_run_options("detect")
        if recorded is not None and recorded != options.result_options():
            with store.transaction():
                reset = store.reset_detections()
            log.info("detect options changed since the last run: %d pairs will be detected again", reset)
        todo = store.aligned_pairs_with_H()
        counts = {"pairs": len(todo), "detected": 0}
        with store.transaction():
            run_id = store.start_run("detect", options.result_options(), utc_now())
        def write(results):
            with store.transaction():
                store.write_detections(results)
            counts["detected"] += len(results)

        run_batched(todo, _detect_task, _init_worker, (ws, options), write, options.num_workers,
                    options.write_batch, "detect", options.progress, cleanup=lambda: release_worker(_WORKER))
        with store.transaction():
            store.finish_run(run_id, utc_now(), counts)
        return counts
    finally:
        store.close()
