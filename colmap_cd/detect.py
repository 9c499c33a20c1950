"""QMCHANGE: change masks for each aligned query-map pair, on both sides.

For each side of a pair (map image with H = map_from_query; query image with H^-1):
  1. the common area: the other image's footprint warped into this image, minus the pixels of
     excluded semantic classes;
  2. each keypoint of this image is *ignored* when it has no 3D point (map side), its point is
     closer than ``min_depth_m`` to the camera, it lies on an excluded class or outside the
     common area, or where the other image shows an excluded class that stands in front of
     surfaces (OCCLUDING_CLASSES: a parked van hides the facade behind it from that image;
     the segments' decision still covers those pixels, from the votes around them);
     otherwise it is *unchanged* when its patch is found in the other image and
     *changed* if not. ``match="guided"`` (default) compares its SIFT descriptor with the other
     image's descriptor at the frame H transfers it to, against a threshold calibrated on the
     pair (``guided_unchanged``); ``match="detected"`` (the paper's test) looks for a keypoint
     of the other image, warped into this one, within ``radius_px`` with a descriptor distance
     below ``descriptor_factor`` x the median nearest-neighbour distance of the pair;
     ``match="both"`` takes either;
  3. votes: this image's keypoints and, with ``cross_votes``, the other image's voting
     keypoints warped into this image (a change seen only in the other image, such as new
     texture on what was a blank wall, has no keypoints here to vote for it);
  4. each visual segment with at least ``min_segment_votes`` votes is changed when the changed
     share of its votes exceeds ``segment_change_ratio``. Without visual segments, disks of
     ``disk_radius_px`` around the changed votes are used. With ``structure_ncc`` a changed
     segment whose grey levels still correlate with the other image's is unchanged after all
     (``same_structure``: the light changed, not the surface);
  5. with ``combine_sides`` the other side's changed segments, warped into this image, join
     this side's (the paper's combined change mask); then blobs smaller than ``min_blob_px`` are
     removed and holes smaller than ``max_hole_px`` filled, within the common area.
Query keypoints have no 3D points, so on the query side every keypoint votes (no depth filter).
With ``parallax`` map keypoints with a 3D point are placed in the query by projecting the point
with the query's VPS pose (``projected_into``) instead of by H, which holds for one plane only,
and query keypoints (no 3D points) are moved by the parallax error of H that the map keypoints
around them show (``query_placed_by_neighbours``).

Cameras with distortion: H holds between the two cameras' pinhole pixels (see lens.py), so every
transfer between the images (common areas, warped keypoints, guided frames, warped masks) goes
through each image's lens; keypoints, segments, votes and masks stay in each image's own pixels,
where the ``radius_px`` comparison and the votes are made.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from tqdm import tqdm

from .errors import InputError
from .lens import ImageTransfer, Lens, lenses_by_image
from .map_geometry import MapGeometry, map_geometry
from .segmentation.semantic import DEFAULT_EXCLUDED, OCCLUDING_IDS, excluded_ids, semantic_backend
from .segmentation.visual import SuperpixelOptions, segment_backend
from .options import option, resolved_spec
from .stage import StageOptions, WorkerState, run_stage
from .store import Store
from .workspace import ImageReader, Workspace

CHANGED, UNCHANGED, IGNORED = "changed", "unchanged", "ignored"
MATCH_TESTS = ("guided", "detected", "both")


@dataclass
class DetectOptions(StageOptions):
    semantics: str = option("none", "semantic classes: none, geometry (ground and sky from the map's own geometry), "
                            "labels:DIR (label maps, DIR/<image name>.png, ADE20K ids) or torchscript:PATH",
                            metavar="BACKEND")
    segments: str = option("felzenszwalb", "visual segments: felzenszwalb, felzenszwalb-opencv, slic, none or "
                           "torchscript:PATH", metavar="BACKEND")
    excluded_classes: tuple = option(DEFAULT_EXCLUDED, "ADE20K class names never counted as change", flag="--exclude",
                                     metavar="NAME,NAME,...")
    radius_px: float = option(50.0, "detected test: search radius of the other image's keypoints", unit="px")
    descriptor_factor: float = option(1.2, "detected test: unchanged below this times the pair's median "
                                      "nearest-neighbour descriptor distance")
    min_depth_m: float = option(3.0, "map keypoints whose 3D point is closer to the camera are ignored; 0: off",
                                unit="m")
    # A change seen only in the other image (new texture on a blank wall) has no keypoints here.
    cross_votes: bool = option(True, "the other image's keypoints, warped, vote in this image's segments too")
    combine_sides: bool = option(True, "each side's mask also takes the other side's, warped")
    # Chosen on the hard preset's seed 0 (benchmarks/README.md, "The hard preset, continued").
    min_segment_votes: int = option(10, "votes a segment needs before it can change", flag="--min-votes")
    segment_change_ratio: float = option(0.7, "share of a segment's votes that must be changed",
                                         flag="--segment-ratio")
    min_blob_px: int = option(400, "changed regions smaller than this are dropped", unit="px")
    max_hole_px: int = option(2000, "holes smaller than this in a changed region are filled", unit="px")
    disk_radius_px: int = option(20, "radius of the disk a changed keypoint marks without segments", unit="px")
    match: str = option("guided", "how a keypoint is found unchanged: guided (its descriptor at the frame H "
                        "transfers it to), detected (the paper's: the other image's keypoints nearby) or both",
                        choices=MATCH_TESTS)
    guided_quantile: float = option(0.1, "guided test: unchanged below this quantile of the distances to unrelated "
                                    "positions")
    # detect needs no search: its pairs are aligned and map keypoints placed by their 3D points;
    # compare aligns two photos by one homography and searches (COMPARE_SEARCH_PX).
    guided_search_px: float = option(0.0, "guided test: also try 8 positions this far around the transferred one; "
                                     "0: off", unit="px")
    guided_min_size_px: float = option(4.0, "guided test: a keypoint's frame is at least this wide", unit="px")
    # 0.5 takes a quarter less time than 0 at the same F1 (benchmarks/README.md).
    guided_octave_shift: float = option(0.5, "guided test: descriptors sampled in the pyramid octave of a scale "
                                        "this many octaves larger (0-1; larger is faster and coarser)",
                                        unit="octaves")
    # A shadow, an exposure or a colour cast changes brightness, not structure.
    structure_ncc: float = option(0.4, "a changed segment that correlates this much with the other image (NCC of "
                                  "blurred grey levels) is unchanged; 0: off")
    structure_blur_px: float = option(2.0, "same-structure test: sigma of the blur", unit="px")
    structure_min_std: float = option(4.0, "same-structure test: flatter segments are not judged",
                                      unit="grey levels")
    # H is one plane; kiosks, signs and poles stand in front of it.
    parallax: bool = option(True, "map keypoints go where the query's VPS pose projects their 3D points "
                            "(shifted by the pair's median offset from H), not where H takes them")
    query_parallax: bool = option(True, "with parallax, query keypoints move by the median parallax error of "
                                  "the map keypoints around them")
    query_parallax_px: float = option(20.0, "radius of those map keypoints", unit="px")
    skip_occluded: bool = option(True, "keypoints where the other image shows an occluder (car, tree, person) "
                                 "are ignored")
    superpixels: SuperpixelOptions = option(help="superpixel parameters", factory=SuperpixelOptions)
    write_batch: int = option(32, "results written per transaction", runtime=True)
    batch_size: int = option(8, "images per TorchScript forward pass", runtime=True)

    def check(self):
        self.semantics, self.segments = resolved_spec(self.semantics), resolved_spec(self.segments)
        excluded_ids(self.excluded_classes)
        self.require("radius_px", self.radius_px > 0, "must be positive")
        self.require("descriptor_factor", self.descriptor_factor > 0, "must be positive")
        self.require("min_depth_m", self.min_depth_m >= 0, "must be at least 0")
        self.require("min_segment_votes", self.min_segment_votes >= 1, "must be at least 1")
        self.require("segment_change_ratio", 0 <= self.segment_change_ratio < 1, "must be in [0, 1)")
        self.require("batch_size", self.batch_size >= 1, "must be at least 1")
        if isinstance(self.superpixels, dict):  # from a TOML table
            self.superpixels = SuperpixelOptions(**self.superpixels)
        self.require("match", self.match in MATCH_TESTS, f"must be one of {', '.join(MATCH_TESTS)}")
        self.require("guided_quantile", 0 < self.guided_quantile < 1, "must be in (0, 1)")
        self.require("guided_search_px", self.guided_search_px >= 0, "must be at least 0 (0: no search)")
        self.require("guided_octave_shift", 0 <= self.guided_octave_shift <= 1, "must be in [0, 1]")
        self.require("structure_ncc", 0 <= self.structure_ncc < 1, "must be in [0, 1)")


@dataclass
class SideResult:
    mask: np.ndarray  # (H, W) uint8 0/255
    states: np.ndarray  # (N,) object: changed / unchanged / ignored per keypoint
    reasons: np.ndarray  # (N,) object: why ignored (None otherwise)

    @property
    def changed_fraction(self) -> float:
        return float((self.mask > 0).mean())


def classify_keypoints(kp: np.ndarray, desc: np.ndarray, other_kp_warped: np.ndarray,
                       other_desc: np.ndarray, candidate: np.ndarray, radius_px: float,
                       threshold: float) -> np.ndarray:
    """(N,) bool unchanged flags for the candidate keypoints (others False).

    A keypoint is unchanged when some keypoint of the other image, warped into this image,
    lies within radius_px and its descriptor is no farther than ``threshold`` (L2).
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
    unchanged[idx] = best <= threshold
    return unchanged


_OPENCV_SIFT = None


def _sift_at(gray: np.ndarray, frames: np.ndarray, octave_shift: float = 0.0) -> np.ndarray:
    """(N, 128) float32 OpenCV SIFT descriptors of gray at frames (N, 4): x, y (px), size (px
    diameter), angle (rad); computed in one pass over the image pyramid.

    Each frame is put in a pyramid octave and layer by its scale (sigma = size / 2), so a
    descriptor is sampled from an image blurred and subsampled to its scale: anti-aliased, and
    a fixed number of pixels per descriptor whatever its size. The octave is the one SIFT's
    detector would take (sigma in [1.6, 3.2) x 2^octave) for a scale octave_shift octaves
    larger: frames in the upper part of an octave go to the next, coarser one, at its first
    layer (blurred up to 2^octave_shift times more than the frame's scale), where the
    descriptor's window has a quarter of the pixels (its cost grows with sigma^2 in an octave).
    """
    global _OPENCV_SIFT
    if _OPENCV_SIFT is None:
        _OPENCV_SIFT = cv2.SIFT_create()
    out = np.zeros((len(frames), 128), np.float32)
    if len(frames) == 0:
        return out
    points, sizes, angles = frames[:, :2], frames[:, 2], frames[:, 3]
    sigma = np.maximum(np.asarray(sizes, np.float64) / 2, 1e-3)
    octave = np.clip(np.floor(np.log2(sigma / 1.6) + octave_shift), 0, 7).astype(int)
    layer = np.clip(np.round(3 * np.log2(sigma / (1.6 * 2.0 ** octave))), 0, 3).astype(int)
    # Python floats and ints (tolist): cv2.KeyPoint converts numpy scalars slowly.
    keypoints = list(map(cv2.KeyPoint, points[:, 0].tolist(), points[:, 1].tolist(), sizes.tolist(),
                         (np.degrees(angles) % 360.0).tolist(), [0.0] * len(frames),
                         (octave | (layer << 8)).tolist(), range(len(frames))))
    kept, desc = _OPENCV_SIFT.compute(gray, keypoints)
    if desc is not None:
        out[[k.class_id for k in kept]] = desc
    return out


# The 3 x 3 search of the guided test in steps, offset-major; the middle one is no offset.
SEARCH_OFFSETS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], np.float64)
# The guided test's null distribution is estimated on at most this many keypoints per side.
NULL_SAMPLES = 200


@dataclass
class _GuidedFrames:
    """Frames of one image's candidate keypoints, here and transferred into the other image."""
    idx: np.ndarray  # (n,) keypoint indices (candidates whose frame transfers)
    here: np.ndarray  # (n, 4) x, y, size (diameter, px), angle (rad) in this image
    there: np.ndarray  # (k, n, 4) the same in the other image at the k search offsets (9, or 1 without search)

    @property
    def centre(self) -> int:
        """Index of the offset (0, 0) in ``there``."""
        return len(self.there) // 2


def _guided_frames(this: SideInputs, other_from_this: ImageTransfer, candidate: np.ndarray,
                   options: "DetectOptions", kp_there: np.ndarray | None = None) -> _GuidedFrames:
    """kp_there (N, 2): where this image's keypoints are in the other image, when known better
    than by the transfer (parallax); scale and orientation still come from the transfer."""
    idx = np.nonzero(candidate)[0]
    kp, scale, angle = this.kp[idx], this.frames[idx, 0], this.frames[idx, 1]
    size = np.maximum(2.0 * scale, options.guided_min_size_px)
    tip = kp + np.stack([np.cos(angle), np.sin(angle)], axis=1) * size[:, None] / 2
    there, tip_there = other_from_this.points(kp), other_from_this.points(tip)
    axis = tip_there - there
    if kp_there is not None:
        there = kp_there[idx]
    size_there = 2 * np.linalg.norm(axis, axis=1)
    angle_there = np.arctan2(axis[:, 1], axis[:, 0])
    ok = np.all(np.isfinite(there), axis=1) & np.isfinite(size_there) & (size_there > 0)
    n = int(ok.sum())
    here = np.column_stack([kp[ok], size[ok], angle[ok]])
    offsets = options.guided_search_px * SEARCH_OFFSETS if options.guided_search_px > 0 else np.zeros((1, 2))
    shifted = there[ok][None] + offsets[:, None]
    there = np.concatenate([shifted, np.broadcast_to(np.column_stack([size_there[ok], angle_there[ok]]),
                                                     (len(offsets), n, 2))], axis=2)
    return _GuidedFrames(idx[ok], here, there)


class _GuidedTest:
    """The guided test of one image's keypoints, in two rounds of descriptors.

    Round 1: the keypoints' own descriptors, the other image's at the transferred frames with
    no offset, and, for the null, at every offset of an unrelated keypoint's transferred frame
    (a derangement of at most NULL_SAMPLES keypoints). A keypoint is unchanged when the best of
    its distances over the search is below the null's quantile, so one whose centre distance
    already is needs no search; round 2 computes the other offsets for the rest only (most
    keypoints of a pair are unchanged, and most of those are found at the centre).
    """

    def __init__(self, frames: _GuidedFrames, quantile: float):
        self.frames, self.quantile = frames, quantile
        n = len(frames.idx)
        rng = np.random.default_rng(0)
        unrelated = rng.permutation(n)
        unrelated = np.where(unrelated == np.arange(n), (unrelated + 1) % n, unrelated)
        self.sample = np.sort(rng.choice(n, NULL_SAMPLES, replace=False)) if n > NULL_SAMPLES else np.arange(n)
        self.partners = unrelated[self.sample]
        self.found = np.zeros(n, bool)
        self.rest = np.zeros(0, int)
        self.threshold = -np.inf  # below 2 keypoints there is no null: nothing is found

    def first_there(self) -> np.ndarray:
        """(n + 9 k, 4) frames in the other image for round 1: the centres, then the null's."""
        there = self.frames.there
        return np.vstack([there[self.frames.centre], there[:, self.partners].reshape(-1, 4)])

    def first(self, here_desc: np.ndarray, there_desc: np.ndarray) -> None:
        """here_desc (n, 128) at this image's frames, there_desc (n + k s, 128) at first_there()."""
        n = len(self.frames.idx)
        self.here_desc = here_desc
        if n < 2:
            return
        null_desc = there_desc[n:].reshape(len(self.frames.there), len(self.sample), 128)
        null = np.linalg.norm(null_desc - here_desc[self.sample][None], axis=2).min(0)
        self.threshold = np.quantile(null, self.quantile)
        self.found = np.linalg.norm(there_desc[:n] - here_desc, axis=1) <= self.threshold
        if len(self.frames.there) > 1:
            self.rest = np.nonzero(~self.found)[0]

    def second_there(self) -> np.ndarray:
        """((k - 1) r, 4) frames in the other image for round 2: the other offsets of the rest."""
        offsets = np.delete(np.arange(len(self.frames.there)), self.frames.centre)
        return self.frames.there[offsets][:, self.rest].reshape(-1, 4)

    def second(self, there_desc: np.ndarray) -> None:
        if len(self.rest) == 0:
            return
        there_desc = there_desc.reshape(len(self.frames.there) - 1, len(self.rest), 128)
        best = np.linalg.norm(there_desc - self.here_desc[self.rest][None], axis=2).min(0)
        self.found[self.rest] = best <= self.threshold

    def unchanged(self, num_keypoints: int) -> np.ndarray:
        """(num_keypoints,) bool: the candidates found in the other image."""
        out = np.zeros(num_keypoints, bool)
        out[self.frames.idx] = self.found
        return out


def guided_unchanged(a: SideInputs, b: SideInputs, b_from_a: ImageTransfer, candidate_a: np.ndarray,
                     candidate_b: np.ndarray, options: "DetectOptions",
                     a_in_b: np.ndarray | None = None, b_in_a: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(N_a,), (N_b,) bool: candidate keypoints of each image whose patch is still there in the other.

    Detectors do not fire again on the same structure under other light or season, so the nearest
    detected keypoint test misses much of what is unchanged. Here each image's SIFT descriptor at
    a keypoint is compared with the other image's descriptor at the transferred frame (position,
    scale and orientation through the homography and the lenses; with ``guided_search_px`` the best
    of a 3 x 3 search of that step, for residual misalignment). The threshold is calibrated per pair: the
    ``guided_quantile`` quantile of the same distance to unrelated positions (another keypoint's
    transferred frame), so a pair with harsher changes in light is judged as fairly. Each image's
    descriptors of one round, its own frames and those transferred into it, come from one pass
    over its pyramid (``_GuidedTest`` has the two rounds).
    """
    if a.gray is None or b.gray is None or a.frames is None or b.frames is None:
        raise ValueError("the guided test needs both images and the keypoints' frames (SideInputs.gray, .frames)")
    fa = _guided_frames(a, b_from_a, candidate_a, options, a_in_b)
    fb = _guided_frames(b, b_from_a.inverse(), candidate_b, options, b_in_a)
    test_a, test_b = _GuidedTest(fa, options.guided_quantile), _GuidedTest(fb, options.guided_quantile)
    shift = options.guided_octave_shift
    own_a, a_at_b_frames = _described(a, fa, test_b.first_there(), shift)
    own_b, b_at_a_frames = _described(b, fb, test_a.first_there(), shift)
    test_a.first(own_a, b_at_a_frames)
    test_b.first(own_b, a_at_b_frames)
    test_a.second(_sift_at(b.gray, test_a.second_there(), shift))
    test_b.second(_sift_at(a.gray, test_b.second_there(), shift))
    return test_a.unchanged(len(a.kp)), test_b.unchanged(len(b.kp))


def _described(side: SideInputs, frames: _GuidedFrames, other_frames: np.ndarray,
               octave_shift: float) -> tuple[np.ndarray, np.ndarray]:
    """((n, 128), (m, 128)) float32 descriptors of side's image at its own frames (frames.here,
    remembered in side.own_desc) and at other_frames (m, 4), in one pass over its pyramid."""
    if side.own_desc is None:
        side.own_desc = np.zeros((len(side.kp), 128), np.float32)
        side.described = np.zeros(len(side.kp), bool)
    new = ~side.described[frames.idx]
    num_new = int(new.sum())
    desc = _sift_at(side.gray, np.vstack([frames.here[new], other_frames]), octave_shift)
    side.own_desc[frames.idx[new]] = desc[:num_new]
    side.described[frames.idx[new]] = True
    return side.own_desc[frames.idx], desc[num_new:]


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


@dataclass
class SideInputs:
    """One image of a pair: keypoints in its pixels, their data and the image's segmentations."""
    kp: np.ndarray  # (N, 2) float64 pixel coordinates (COLMAP convention, centre of pixel 0 at 0.5)
    desc: np.ndarray  # (N, 128) uint8 SIFT descriptors
    has_3d: np.ndarray  # (N,) bool: the keypoint observes a 3D point (all True for queries)
    depth: np.ndarray  # (N,) float64 depth of that point in this camera, metres (inf if none)
    labels: np.ndarray | None  # (h, w) ADE20K ids, or None without semantics
    segments: np.ndarray | None  # (h, w) int32 segment ids, or None
    size: tuple  # (w, h)
    gray: np.ndarray | None = None  # (h, w) uint8 grey image for the guided test, or None (test off)
    frames: np.ndarray | None = None  # (N, 2) keypoint scale (px) and orientation (rad), or None
    lens: Lens | None = None  # the camera's distortion, or None for a pinhole camera
    xyz: np.ndarray | None = None  # (N, 3) world points of the keypoints (NaN where none), map images
    project: object = None  # world points (K, 3) -> (K, 2) pixels (inf behind) by the VPS pose, queries
    # The guided test's OpenCV SIFT descriptors of this image's keypoints at their own frames
    # ((N, 128) float32, valid where described): the same in every pair, and a map image's
    # inputs are kept across its pairs (DetectWorker).
    own_desc: np.ndarray | None = None
    described: np.ndarray | None = None


def keypoint_frames(keypoints: np.ndarray) -> np.ndarray:
    """(N, 2) scale (px) and orientation (rad) of keypoints in COLMAP's layouts: (x, y, a11, a12,
    a21, a22) affine frames, (x, y, scale, orientation), or (x, y) (scale 1, orientation 0)."""
    k = np.asarray(keypoints, np.float64)
    if k.shape[1] >= 6:
        a11, a12, a21, a22 = k[:, 2], k[:, 3], k[:, 4], k[:, 5]
        return np.stack([np.sqrt(np.abs(a11 * a22 - a12 * a21)), np.arctan2(a21, a11)], axis=1)
    if k.shape[1] == 4:
        return k[:, 2:4].copy()
    return np.stack([np.ones(len(k)), np.zeros(len(k))], axis=1)


@dataclass
class _Classified:
    states: np.ndarray  # (N,) object: changed / unchanged / ignored
    reasons: np.ndarray  # (N,) object: why ignored (None otherwise)
    common: np.ndarray  # (h, w) bool where the other image lands in this one
    valid: np.ndarray  # (h, w) bool common area minus excluded classes
    candidate: np.ndarray  # (N,) bool keypoints judged (not ignored)


def _pixel_index(points: np.ndarray, size) -> tuple[np.ndarray, np.ndarray]:
    w, h = size
    return np.clip(points[:, 1].astype(int), 0, h - 1), np.clip(points[:, 0].astype(int), 0, w - 1)


def _classify(this: SideInputs, other: SideInputs, this_from_other: ImageTransfer, other_kp_here: np.ndarray,
              excluded: np.ndarray, options: DetectOptions, median_distance: float) -> _Classified:
    """Steps 1-2 for this image's keypoints against the other image's, with the detected test
    (the guided test runs on both images at once, in detect_pair); other_kp_here (M, 2) are the
    other image's keypoints warped into this image."""
    common = this_from_other.footprint(other.size, this.size)
    valid = common.copy()
    if this.labels is not None:
        valid &= ~in_classes(this.labels, excluded)
    n = len(this.kp)
    states = np.full(n, IGNORED, dtype=object)
    reasons = np.full(n, None, dtype=object)
    rows, cols = _pixel_index(this.kp, this.size)
    excluded_kp = in_classes(this.labels[rows, cols], excluded) if this.labels is not None else np.zeros(n, bool)
    outside = ~common[rows, cols]
    # What the other image shows of an excluded class (a van parked in front of the facade)
    # hides this image's surface there: nothing to compare it with.
    hidden_kp = np.zeros(n, bool)
    occluders = np.intersect1d(excluded, OCCLUDING_IDS)
    if other.labels is not None and options.skip_occluded and len(occluders):
        hidden = warp_area(in_classes(other.labels, occluders), this_from_other, this.size)
        hidden_kp = hidden[rows, cols] & ~outside
    too_close = (this.has_3d & (this.depth < options.min_depth_m) if options.min_depth_m > 0
                 else np.zeros(n, bool))
    reasons[outside] = "outside common area"
    reasons[hidden_kp] = "excluded class in the other image"
    reasons[excluded_kp] = "excluded class"
    reasons[too_close] = "too close"
    reasons[~this.has_3d] = "no 3D point"
    candidate = this.has_3d & ~too_close & ~excluded_kp & ~outside & ~hidden_kp
    states[candidate] = CHANGED
    if options.match in ("detected", "both"):
        unchanged = classify_keypoints(this.kp, this.desc, other_kp_here, other.desc, candidate,
                                       options.radius_px, options.descriptor_factor * median_distance)
        states[candidate & unchanged] = UNCHANGED
    return _Classified(states, reasons, common, valid, candidate)


def _votes(this: SideInputs, own: _Classified, warped: np.ndarray, other_states: np.ndarray,
           cross_votes: bool) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) vote positions in this image and (M,) bool changed flags (step 3); warped (K, 2)
    are the other image's keypoints in this image, other_states (K,) their states."""
    voted = own.states != IGNORED
    points, changed = [this.kp[voted]], [own.states[voted] == CHANGED]
    if cross_votes:
        w, h = this.size
        inside = (other_states != IGNORED) & np.all(np.isfinite(warped), axis=1)
        inside &= (warped[:, 0] >= 0) & (warped[:, 0] < w) & (warped[:, 1] >= 0) & (warped[:, 1] < h)
        rows, cols = _pixel_index(np.where(inside[:, None], warped, 0), this.size)
        inside &= own.valid[rows, cols]  # e.g. not on a car parked in front of this image
        points.append(warped[inside])
        changed.append(other_states[inside] == CHANGED)
    return np.concatenate(points), np.concatenate(changed)


def changed_area(size, points: np.ndarray, changed: np.ndarray, segments: np.ndarray | None,
                 options: DetectOptions) -> np.ndarray:
    """(h, w) bool: the segments whose votes say changed (step 4); points (M, 2) pixels of this
    image, changed (M,) bool. Without segments, disks around the changed votes."""
    w, h = size
    if segments is None:
        area = np.zeros((h, w), np.uint8)
        for x, y in points[changed]:
            cv2.circle(area, (int(x), int(y)), options.disk_radius_px, 1, -1)
        return area.astype(bool)
    rows, cols = _pixel_index(points, size)
    seg_ids = segments[rows, cols]
    n = int(segments.max()) + 1
    total = np.bincount(seg_ids, minlength=n)
    bad = np.bincount(seg_ids, weights=changed.astype(float), minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        is_changed = (total >= options.min_segment_votes) & (bad / total > options.segment_change_ratio)
    return is_changed[segments]


def same_structure(gray: np.ndarray, other_here: np.ndarray, covered: np.ndarray, area: np.ndarray,
                   segments: np.ndarray, options: DetectOptions) -> np.ndarray:
    """(h, w) bool: the segments of ``area`` whose grey levels (gray (h, w) uint8) correlate
    with the other image's warped into this one (other_here (h, w) uint8, valid where covered)
    at least ``structure_ncc``: zero-mean NCC over the segment's covered pixels, after a blur of
    ``structure_blur_px``. NCC ignores a gain and an offset per segment, which is what a shadow,
    an exposure change or a colour cast does to a surface, but not a new texture or object.
    Segments flatter than ``structure_min_std`` in either image are left out."""
    def blurred(image):
        image = image.astype(np.float32)
        return cv2.GaussianBlur(image, (0, 0), options.structure_blur_px) if options.structure_blur_px > 0 else image

    a, b = blurred(gray), blurred(other_here)
    inside = area & covered
    ids = segments[inside]
    n = int(segments.max()) + 1
    a, b = a[inside].astype(np.float64), b[inside].astype(np.float64)
    count = np.bincount(ids, minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        mean_a = np.bincount(ids, a, n) / count
        mean_b = np.bincount(ids, b, n) / count
        var_a = np.bincount(ids, a * a, n) / count - mean_a ** 2
        var_b = np.bincount(ids, b * b, n) / count - mean_b ** 2
        ncc = (np.bincount(ids, a * b, n) / count - mean_a * mean_b) / np.sqrt(var_a * var_b)
    textured = (var_a >= options.structure_min_std ** 2) & (var_b >= options.structure_min_std ** 2)
    same = (count >= 20) & textured & (ncc >= options.structure_ncc)
    return same[segments] & area


def warp_area(area: np.ndarray, this_from_other: ImageTransfer, size) -> np.ndarray:
    """The other image's (h', w') bool area warped into this image of size (w, h)."""
    return this_from_other.warp(area.astype(np.uint8), size, nearest=True) > 0


def in_classes(labels: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(h, w) bool: pixels of a label map whose class is one of ids (np.isin, by table for uint8)."""
    if labels.dtype != np.uint8:
        return np.isin(labels, ids)
    table = np.zeros(256, bool)
    table[ids] = True  # ids are ADE20K ids, uint8 (excluded_ids)
    return table[labels]


def without_components(mask: np.ndarray, max_size: int) -> np.ndarray:
    """(h, w) bool mask without its 4-connected components of at most max_size pixels
    (skimage.morphology.remove_small_objects's rule, in OpenCV)."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=4)
    keep = stats[:, cv2.CC_STAT_AREA] > max_size
    keep[0] = False  # OpenCV's label 0 is the background
    return keep[labels]


def clean_mask(area: np.ndarray, valid: np.ndarray, options: DetectOptions) -> np.ndarray:
    """(h, w) uint8 0/255: area within valid, blobs of at most ``min_blob_px`` removed and holes
    of at most ``max_hole_px`` filled (4-connected, as scikit-image's remove_small_objects and
    remove_small_holes count them)."""
    mask = area & valid
    if options.min_blob_px > 0:
        mask = without_components(mask, options.min_blob_px)
    if options.max_hole_px > 0:
        mask = ~without_components(~mask, options.max_hole_px)
    mask &= valid
    return np.where(mask, 255, 0).astype(np.uint8)


def detect_pair(map_image: SideInputs, query_image: SideInputs, map_from_query: np.ndarray,
                excluded: np.ndarray, options: DetectOptions) -> tuple[SideResult, SideResult]:
    """Both sides of one aligned pair: (map SideResult, query SideResult). map_from_query (3, 3)
    takes the query's pinhole pixels to the map's (the images' pixels for pinhole cameras)."""
    map_from_query = ImageTransfer(map_from_query, query_image.lens, map_image.lens)
    query_from_map = map_from_query.inverse()
    # Only the detected test's threshold uses the pair's median nearest-neighbour distance.
    median = median_nn_distance(map_image.desc, query_image.desc) if options.match != "guided" else 0.0
    query_kp_in_map = map_from_query.points(query_image.kp)
    map_kp_in_query = query_from_map.points(map_image.kp)
    if options.parallax:
        by_H = map_kp_in_query
        map_kp_in_query = projected_into(map_image, query_image, map_kp_in_query)
        if options.query_parallax:
            query_kp_in_map = query_placed_by_neighbours(query_image.kp, query_kp_in_map, map_image.kp,
                                                         map_kp_in_query, by_H, map_from_query, options)
    m = _classify(map_image, query_image, map_from_query, query_kp_in_map, excluded, options, median)
    q = _classify(query_image, map_image, query_from_map, map_kp_in_query, excluded, options, median)
    if options.match in ("guided", "both"):
        guided_m, guided_q = guided_unchanged(map_image, query_image, query_from_map, m.candidate, q.candidate,
                                              options, map_kp_in_query if options.parallax else None,
                                              query_kp_in_map if options.parallax else None)
        m.states[m.candidate & guided_m] = UNCHANGED
        q.states[q.candidate & guided_q] = UNCHANGED
    map_area = changed_area(map_image.size, *_votes(map_image, m, query_kp_in_map, q.states, options.cross_votes),
                            map_image.segments, options)
    query_area = changed_area(query_image.size, *_votes(query_image, q, map_kp_in_query, m.states,
                                                        options.cross_votes), query_image.segments, options)
    if options.structure_ncc > 0:
        map_area &= ~_same_structure_here(map_image, query_image, map_from_query, m.common, map_area, options)
        query_area &= ~_same_structure_here(query_image, map_image, query_from_map, q.common, query_area, options)
    if options.combine_sides:
        map_area, query_area = (map_area | warp_area(query_area, map_from_query, map_image.size),
                                query_area | warp_area(map_area, query_from_map, query_image.size))
    return (SideResult(clean_mask(map_area, m.valid, options), m.states, m.reasons),
            SideResult(clean_mask(query_area, q.valid, options), q.states, q.reasons))


def projected_into(map_image: SideInputs, query_image: SideInputs, transferred: np.ndarray) -> np.ndarray:
    """(N, 2) map keypoints in the query: their 3D points projected by the query's VPS pose and
    shifted by the median of (transferred - projected) over the keypoints both place (the pose's
    error, mostly a shift at these distances), where they have a point; ``transferred`` (H's
    placement) elsewhere."""
    if map_image.xyz is None or query_image.project is None:
        return transferred
    has = np.all(np.isfinite(map_image.xyz), axis=1)
    if not has.any():
        return transferred
    projected = np.full_like(transferred, np.inf)
    projected[has] = query_image.project(map_image.xyz[has])
    both = np.all(np.isfinite(projected), axis=1) & np.all(np.isfinite(transferred), axis=1)
    if both.sum() < 10:
        return transferred
    shifted = projected + np.median(transferred[both] - projected[both], axis=0)
    out = transferred.copy()
    ok = np.all(np.isfinite(shifted), axis=1)
    out[ok] = shifted[ok]
    return out


def query_placed_by_neighbours(query_kp: np.ndarray, transferred: np.ndarray, map_kp: np.ndarray,
                               map_kp_in_query: np.ndarray, map_kp_by_H: np.ndarray, map_from_query: ImageTransfer,
                               options: DetectOptions) -> np.ndarray:
    """(N, 2) query keypoints in the map image: H's placement (``transferred``) corrected by the
    parallax of the map keypoints around them. A map keypoint placed in the query by its 3D point
    (map_kp_in_query) and by H (map_kp_by_H) tells how far off H is there: H takes its projected
    position to ``map_from_query.points(map_kp_in_query)``, not to where it is (map_kp). Each query
    keypoint gets the median of that error over the map keypoints within ``query_parallax_px`` of
    it in the query (at least 3), where they are placed by their points; H's placement elsewhere."""
    moved = np.any(map_kp_in_query != map_kp_by_H, axis=1) & np.all(np.isfinite(map_kp_in_query), axis=1)
    if moved.sum() < 3 or len(query_kp) == 0:
        return transferred
    error = map_kp[moved] - map_from_query.points(map_kp_in_query[moved])
    ok = np.all(np.isfinite(error), axis=1)
    if ok.sum() < 3:
        return transferred
    # Every (query keypoint, map keypoint) pair within the radius, as arrays (no Python lists).
    near = cKDTree(query_kp).sparse_distance_matrix(cKDTree(map_kp_in_query[moved][ok]), options.query_parallax_px,
                                                    output_type="ndarray")
    near = near[np.argsort(near["i"], kind="stable")]
    counts = np.bincount(near["i"], minlength=len(query_kp))
    enough = (counts >= 3) & np.all(np.isfinite(transferred), axis=1)
    out = transferred.copy()
    out[enough] += _grouped_median(error[ok][near["j"]], counts)[enough]
    return out


def _grouped_median(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(G, 2) medians (as np.median) of consecutive groups of (sum counts, 2) values; NaN for
    empty groups."""
    out = np.full((len(counts), values.shape[1]), np.nan)
    groups = np.repeat(np.arange(len(counts)), counts)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    low, high = (start + (counts - 1) // 2)[has], (start + counts // 2)[has]
    for d in range(values.shape[1]):
        ordered = values[np.lexsort((values[:, d], groups)), d]
        out[has, d] = (ordered[low] + ordered[high]) / 2
    return out


def _same_structure_here(this: SideInputs, other: SideInputs, this_from_other: ImageTransfer, covered: np.ndarray,
                         area: np.ndarray, options: DetectOptions) -> np.ndarray:
    if this.segments is None or this.gray is None or other.gray is None or not area.any():
        return np.zeros_like(area)
    return same_structure(this.gray, this_from_other.warp(other.gray, this.size), covered, area, this.segments,
                          options)


class SegmentationCache:
    """Per-image segmentations under WS/cd_cache/<kind>/<backend key>/<image_id>.png, so an
    image met in many pairs is segmented once."""

    def __init__(self, root: Path, kind: str, spec: str):
        key = hashlib.sha1(spec.encode()).hexdigest()[:12]
        self.folder = Path(root) / "cd_cache" / kind / key
        self.spec = spec

    def _path(self, image_id: int) -> Path:
        return self.folder / f"{image_id}.png"

    def has(self, image_id: int) -> bool:
        return self._path(image_id).is_file()

    def get(self, image_id: int, compute):
        """The cached segmentation, or compute() stored and returned (None is not stored)."""
        path = self._path(image_id)
        cached = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if cached is not None:
            return cached.astype(np.int32) if cached.dtype == np.uint16 else cached
        value = compute()
        return None if value is None else self.put(image_id, value)

    def put(self, image_id: int, value: np.ndarray) -> np.ndarray:
        """Store a uint8 label map or integer segment ids (renumbered 0.. when they exceed
        16 bits) atomically; returns what a later get() reads back."""
        if value.dtype != np.uint8:
            if value.min() < 0 or value.max() > 65535:
                value = np.unique(value, return_inverse=True)[1].reshape(value.shape)
            if value.max() > 65535:
                raise InputError(f"{self.spec}: more than 65,536 segments in image {image_id}")
        ok, png = cv2.imencode(".png", value if value.dtype == np.uint8 else value.astype(np.uint16))
        if not ok:
            raise RuntimeError(f"{self.spec}: image {image_id}'s segmentation could not be encoded as PNG")
        self.folder.mkdir(parents=True, exist_ok=True)
        # A temporary file of its own: processes and a dask worker's threads may store one image at once.
        fd, name = tempfile.mkstemp(dir=self.folder, prefix=f"{image_id}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(png.tobytes())
            os.replace(name, self._path(image_id))
        except BaseException:  # a full disk: the error names the file, and nothing is left behind
            Path(name).unlink(missing_ok=True)
            raise
        return value if value.dtype == np.uint8 else value.astype(np.int32)


def precompute_batched(ws: Workspace, store: Store, backends: dict, image_ids, batch_size: int,
                       progress: bool = True) -> int:
    """Fill the caches of the backends that run in batches (the TorchScript ones) for image_ids,
    ``batch_size`` images per forward pass. backends: {cache kind: backend}. Run in the main
    process before the pair workers start, so they only read the cache. Returns images run."""
    reader = ImageReader(ws, store)
    done = 0
    for kind, backend in backends.items():
        if not hasattr(backend, "predict_batch"):
            continue
        cache = SegmentationCache(ws.root, kind, backend.spec)
        missing = [i for i in image_ids if not cache.has(i)]
        with tqdm(total=len(missing), desc=f"{kind} ({backend.spec})", unit="image", disable=not progress) as bar:
            for start in range(0, len(missing), batch_size):
                ids = missing[start:start + batch_size]
                for image_id, value in zip(ids, backend.predict_batch([reader.read(i)[0] for i in ids])):
                    cache.put(image_id, value)
                bar.update(len(ids))
        done += len(missing)
    return done


# --- the stage --------------------------------------------------------------------------------

class DetectWorker(WorkerState):
    """A worker's read-only connection, the map model's arrays (MapGeometry), its backends
    (built once by main() and inherited through fork, so a TorchScript model is loaded once; a
    dask worker loads it from its file) and the inputs of recent map images, which recur
    across pairs."""

    CACHE_MAP_IMAGES = 64

    def __init__(self, ws: Workspace, options: DetectOptions, semantics, segments, geometry: Path):
        self.store = Store(ws.database, readonly=True)
        self.geometry = MapGeometry(geometry)
        self.reader = ImageReader(ws, self.store)
        self.options = options
        self.excluded = excluded_ids(options.excluded_classes)
        self.semantics, self.segments = semantics, segments
        self.semantic_cache = SegmentationCache(ws.root, "semantics", semantics.spec)
        self.segment_cache = SegmentationCache(ws.root, "segments", segments.spec)
        self.map_inputs: dict[int, SideInputs] = {}
        self.lens = lenses_by_image(self.store.images(), self.store.cameras())
        ids, rotations, translations = self.store.query_poses()
        self.query_poses = {int(i): (R, t) for i, R, t in zip(ids, rotations, translations)}

    def side_inputs(self, image_id: int) -> SideInputs:
        if image_id in self.map_inputs:
            return self.map_inputs[image_id]
        inputs = self._read(image_id)
        if image_id in self.geometry:
            if len(self.map_inputs) >= self.CACHE_MAP_IMAGES:
                self.map_inputs.pop(next(iter(self.map_inputs)))
            self.map_inputs[image_id] = inputs
        return inputs

    def _read(self, image_id: int) -> SideInputs:
        image, name = self.reader.read(image_id)
        keypoints = self.store.keypoints(image_id)
        kp = keypoints[:, :2].astype(np.float64)
        desc = self.store.descriptors(image_id)
        has_3d = np.ones(len(kp), bool)
        depth = np.full(len(kp), np.inf)
        world, project = None, None
        if image_id in self.geometry:
            cam_from_world, _, point3D_ids, world = self.geometry.image(image_id)
            has_3d = point3D_ids >= 0
            depth[has_3d] = (world[has_3d] @ cam_from_world[:, :3].T + cam_from_world[:, 3])[:, 2]
        elif image_id in self.query_poses:
            project = partial(_project, self.query_poses[image_id], self.lens[image_id].camera)
        labels = self.semantic_cache.get(image_id, lambda: self.semantics.predict(name, image))
        segments = self.segment_cache.get(image_id, lambda: self.segments.predict(image))
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        return SideInputs(kp, desc, has_3d, depth, labels, segments, (image.shape[1], image.shape[0]), gray,
                          keypoint_frames(keypoints), self.lens[image_id], world, project)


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
    """One work unit: (pair_id, query_image_id, map_image_id, H) -> (pair_id, map, query)."""
    pair_id, query_id, map_id, map_from_query = pair
    map_side, query_side = detect_pair(worker.side_inputs(map_id), worker.side_inputs(query_id), map_from_query,
                                       worker.excluded, worker.options)
    return pair_id, map_side, query_side


def main(ws: Workspace, options: DetectOptions) -> dict:
    """Detect changes in every aligned pair without masks; returns counts of this run."""
    # Backends are built (and validated) before any work and before workers are forked.
    semantics = semantic_backend(options.semantics, ws)
    segments = segment_backend(options.segments, options.superpixels)

    def body(ctx):
        # By map image, 4 pairs a chunk (a map image has about 3): its pairs meet in one worker, which
        # reads its inputs and describes its keypoints' own frames once.
        todo = sorted(ctx.store.aligned_pairs_with_H(), key=lambda p: (p[2], p[0]))
        ctx.counts.update(pairs=len(todo), detected=0)
        # Learned backends run here, in batches, so forked workers never run torch.
        image_ids = sorted({i for _, query_id, map_id, _ in todo for i in (query_id, map_id)})
        precompute_batched(ws, ctx.store, {"semantics": semantics, "segments": segments}, image_ids,
                           options.batch_size, options.progress)

        def write(store, results):
            store.write_detections(results)
            ctx.counts["detected"] += len(results)

        geometry = map_geometry(ws.root / "cd_cache", ws.sparse).folder
        ctx.map(todo, detect_pair_unit, partial(DetectWorker, ws, options, semantics, segments, geometry), write,
                unit="pair", desc="detect", chunksize=4)

    return run_stage(ws, "detect", options, body,
                     identity={"semantics_backend": semantics.spec, "segments_backend": segments.spec})
