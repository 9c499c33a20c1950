"""The QMCHANGE kernel: change masks of one aligned pair, on both sides, and its keypoints' votes
(functions of arrays; ``detect`` runs it over a workspace's pairs, ``compare`` over two photos).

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
     share of its votes exceeds ``segment_change_ratio`` (with ``vote_blur_px``: when the mean
     over its pixels of the votes' changed share, both smoothed, does; ``_smoothed_share``).
     Without visual segments, disks of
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

from dataclasses import dataclass

import cv2
import numpy as np

from colmap_cd.kernel.guided import guided_unchanged
from colmap_cd.kernel.keypoint_states import CHANGED, IGNORED, UNCHANGED, IgnoredBecause
from colmap_cd.kernel.lens import ImageTransfer
from colmap_cd.kernel.pair_inputs import DetectOptions, SideInputs
from colmap_cd.kernel.segmentation.semantic import OCCLUDING_IDS


@dataclass
class SideResult:
    mask: np.ndarray  # (H, W) uint8 0/255
    states: np.ndarray  # (N,) uint8 KeypointState per keypoint
    reasons: np.ndarray  # (N,) uint8 IgnoredBecause per keypoint
    in_mask: np.ndarray  # (N,) bool: the mask covers the keypoint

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
    from scipy.spatial import cKDTree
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
    states: np.ndarray  # (N,) uint8 KeypointState
    reasons: np.ndarray  # (N,) uint8 IgnoredBecause
    common: np.ndarray  # (h, w) bool where the other image lands in this one
    valid: np.ndarray  # (h, w) bool common area minus excluded classes
    candidate: np.ndarray  # (N,) bool keypoints judged (not ignored)


def at_keypoints(image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """(N,) values of an (h, w) image at (N, 2) keypoints (COLMAP pixel coordinates)."""
    h, w = image.shape[:2]
    return image[np.clip(keypoints[:, 1].astype(int), 0, h - 1), np.clip(keypoints[:, 0].astype(int), 0, w - 1)]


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
    states = np.full(n, IGNORED, np.uint8)
    reasons = np.full(n, IgnoredBecause.JUDGED, np.uint8)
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
    reasons[outside] = IgnoredBecause.OUTSIDE
    reasons[hidden_kp] = IgnoredBecause.HIDDEN
    reasons[excluded_kp] = IgnoredBecause.EXCLUDED
    reasons[too_close] = IgnoredBecause.TOO_CLOSE
    reasons[~this.has_3d] = IgnoredBecause.NO_3D_POINT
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
                 options: DetectOptions, more_segments: tuple = ()) -> np.ndarray:
    """(h, w) bool: the segments whose votes say changed (step 4); points (M, 2) pixels of this
    image, changed (M,) bool; more_segments: the image's segmentations at ``segment_scales``
    (with ``vote_blur_px``). Without segments, disks around the changed votes."""
    w, h = size
    if segments is None:
        area = np.zeros((h, w), np.uint8)
        for x, y in points[changed]:
            cv2.circle(area, (int(x), int(y)), options.disk_radius_px, 1, -1)
        return area.astype(bool)
    rows, cols = _pixel_index(points, size)
    seg_ids = segments[rows, cols]
    n = int(segments.max()) + 1
    if options.vote_blur_px > 0:
        share = _smoothed_share(size, rows, cols, changed, seg_ids, segments, n, options)
        return np.mean([segment_means(share, s) for s in (segments, *more_segments)], axis=0) > \
            options.segment_change_ratio
    total = np.bincount(seg_ids, minlength=n)
    bad = np.bincount(seg_ids, weights=changed.astype(float), minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        is_changed = (total >= options.min_segment_votes) & (bad / total > options.segment_change_ratio)
    if options.segment_min_density > 0:
        pixels = np.bincount(segments.ravel(), minlength=n)
        per_pixel = total.sum() / max(pixels[total > 0].sum(), 1)
        is_changed &= total >= options.segment_min_density * per_pixel * pixels
    return is_changed[segments]


def _smoothed_share(size, rows: np.ndarray, cols: np.ndarray, changed: np.ndarray, seg_ids: np.ndarray,
                    segments: np.ndarray, n: int, options: DetectOptions) -> np.ndarray:
    """(h, w) float32: the votes' changed share at each pixel, both counts smoothed by a Gaussian
    of ``vote_blur_px`` (votes at rows, cols; seg_ids their segments), 0 where the smoothed votes
    per pixel are below ``segment_min_density`` times the image's (over the segments with votes).
    Averaged over a segment's pixels (``segment_means``), a vote counts a few pixels around it, so
    a segment's decision leans on its neighbours' votes near its border; a wide sparse segment (a
    sky, a road) is mostly 0s and stays unchanged unless its votes cover it."""
    w, h = size

    def blurred(weights):
        counts = np.zeros((h, w), np.float32)
        np.add.at(counts, (rows, cols), weights)
        return cv2.GaussianBlur(counts, (0, 0), options.vote_blur_px)
    votes = blurred(np.ones(len(rows), np.float32))
    changed_votes = blurred(changed.astype(np.float32))
    pixels = np.bincount(segments.ravel(), minlength=n)
    voted = np.bincount(seg_ids, minlength=n) > 0
    per_pixel = len(rows) / max(int(pixels[voted].sum()), 1)
    dense = votes >= options.segment_min_density * per_pixel
    return np.where(dense, changed_votes / np.maximum(votes, 1e-12), 0.0).astype(np.float32)


def segment_means(values: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """(h, w): each pixel's segment's mean of ``values`` (h, w) over its pixels."""
    n = int(segments.max()) + 1
    return (np.bincount(segments.ravel(), values.ravel(), n) / np.maximum(np.bincount(segments.ravel(), minlength=n),
                                                                          1))[segments]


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
                            map_image.segments, options, map_image.more_segments)
    query_area = changed_area(query_image.size, *_votes(query_image, q, map_kp_in_query, m.states,
                                                        options.cross_votes), query_image.segments, options,
                              query_image.more_segments)
    if options.structure_ncc > 0:
        map_area &= ~_same_structure_here(map_image, query_image, map_from_query, m.common, map_area, options)
        query_area &= ~_same_structure_here(query_image, map_image, query_from_map, q.common, query_area, options)
    if options.combine_sides:
        map_area, query_area = (map_area | warp_area(query_area, map_from_query, map_image.size),
                                query_area | warp_area(map_area, query_from_map, query_image.size))
    map_mask, query_mask = clean_mask(map_area, m.valid, options), clean_mask(query_area, q.valid, options)
    return (SideResult(map_mask, m.states, m.reasons, at_keypoints(map_mask, map_image.kp) > 0),
            SideResult(query_mask, q.states, q.reasons, at_keypoints(query_mask, query_image.kp) > 0))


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
    from scipy.spatial import cKDTree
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
