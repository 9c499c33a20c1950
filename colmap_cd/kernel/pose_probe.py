"""Evidence from a pair that alignment rejected, placed by the query's VPS pose (``detect``).

A pair is rejected when too few matches agree on a homography, and the strongest changes do
that: a facade rebuilt with every texel new leaves nothing to match. The pair still has the
query's VPS pose and the map image's 3D points, so each 3D-backed map keypoint is projected into
the query and the guided descriptor test of QMCHANGE (``guided.guided_found``) asks whether its
patch is still there:

  1. candidates: map keypoints with a 3D point at least ``min_depth_m`` away, not on an
     excluded class, seen from the two cameras by rays at most ``probe_max_view_angle_deg``
     apart (a pair seen from further round is rejected for that alone, and the descriptor test
     does not carry across such a view: the point is ``oblique``), projected in front of the
     query and at least ``probe_margin_px`` inside its frame, not where the query shows an
     excluded class (road, sky, a parked car: nothing to compare with), and not behind another
     of the map image's points from the query's viewpoint (a z-buffer of 8 px cells);
  2. the pose's error: each candidate's nearest query keypoint by descriptor within
     ``probe_search_px`` of its projection, kept when it passes Lowe's ratio (0.8) against the
     second nearest there; with at least ``probe_min_matches`` of them, every projection moves by
     their median offset (at these distances a pose error is mostly a shift; an unchanged
     surface supplies the agreeing points, a changed one cannot);
  3. the guided test at the corrected projections, with a ``probe_guided_search_px`` 3 x 3 search
     for what the shift leaves; the frames' scale and orientation come from a homography fitted
     to all candidates' (map, projected) positions.

A candidate found is ``unchanged``, one not found ``changed``; the rest are ``ignored`` with
their reason, as in an aligned pair. As an aligned pair's mask decides over the votes of a
segment, the map image's visual segments with at least ``min_segment_votes`` votes of which more
than ``probe_segment_ratio`` are changed form the probe's mask, less those whose grey levels still
correlate with the query's warped by that homography (QMCHANGE's same-structure test) (a changed facade whose windows
sit where the old ones did still changes a share of its keypoints far above an unchanged
one's). Only the map side votes and has a mask: no homography holds over the pair to carry it
to the query.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from colmap_cd.kernel.change_masks import (
    DetectOptions,
    SideInputs,
    _same_structure_here,
    at_keypoints,
    changed_area,
    in_classes,
)
from colmap_cd.kernel.guided import guided_found
from colmap_cd.kernel.keypoint_states import CHANGED, IGNORED, UNCHANGED, IgnoredBecause
from colmap_cd.kernel.lens import ImageTransfer
from colmap_cd.kernel.segmentation.semantic import OCCLUDING_IDS

ZBUFFER_CELL_PX = 8
RATIO = 0.8


@dataclass
class ProbeResult:
    """The map side of a rejected pair: per map keypoint a state and a reason, and the fit."""

    states: np.ndarray  # (N,) uint8 KeypointState
    reasons: np.ndarray  # (N,) uint8 IgnoredBecause
    in_mask: np.ndarray  # (N,) bool: in a segment the probe's votes say changed
    mask: np.ndarray | None  # (H, W) uint8 0/255 the map image's changed segments; None: nothing tested
    num_candidates: int  # map keypoints tested
    num_matched: int  # agreeing descriptor matches the pose correction used (0: none applied)
    offset_px: tuple  # (dx, dy) median shift applied to the projections, query pixels


def probe_options(options: DetectOptions) -> DetectOptions:
    """detect's options with the probe's guided search."""
    return replace(options, guided_search_px=options.probe_guided_search_px,
                   segment_change_ratio=options.probe_segment_ratio)


def _occluded(projected: np.ndarray, depth: np.ndarray, size, margin: float = 0.5, ratio: float = 0.1) -> np.ndarray:
    """(K,) bool: points behind the nearest projected point of their z-buffer cell by more than
    max(margin m, ratio x depth)."""
    w, h = size
    cols = np.clip((projected[:, 0] // ZBUFFER_CELL_PX).astype(int), 0, w // ZBUFFER_CELL_PX)
    rows = np.clip((projected[:, 1] // ZBUFFER_CELL_PX).astype(int), 0, h // ZBUFFER_CELL_PX)
    cell = rows * (w // ZBUFFER_CELL_PX + 1) + cols
    nearest = np.full(cell.max() + 1 if len(cell) else 1, np.inf)
    np.minimum.at(nearest, cell, depth)
    return depth > nearest[cell] + np.maximum(margin, ratio * nearest[cell])


def _pose_offset(map_desc: np.ndarray, projected: np.ndarray, query_kp: np.ndarray, query_desc: np.ndarray,
                 radius_px: float) -> tuple[np.ndarray, int]:
    """(2,) median of (query keypoint - projection) over the ratio-test matches within radius_px,
    and their number."""
    from scipy.spatial import cKDTree
    if len(query_kp) < 2 or len(projected) == 0:
        return np.zeros(2), 0
    tree = cKDTree(query_kp)
    near = tree.query_ball_point(projected, radius_px)
    offsets = []
    md = map_desc.astype(np.float32)
    qd = query_desc.astype(np.float32)
    for i, js in enumerate(near):
        if len(js) < 2:
            continue
        d = np.linalg.norm(qd[js] - md[i], axis=1)
        first, second = np.partition(d, 1)[:2]
        if first < RATIO * second:
            offsets.append(query_kp[js[int(np.argmin(d))]] - projected[i])
    if not offsets:
        return np.zeros(2), 0
    return np.median(np.asarray(offsets), axis=0), len(offsets)


def probe_pair(map_image: SideInputs, query_image: SideInputs, query_cam_from_world: tuple, excluded: np.ndarray,
               options: DetectOptions) -> ProbeResult:
    """The map keypoints' votes of one rejected pair (module docstring). map_image.xyz (N, 3)
    world points; query_image.project: world -> query pixels by the VPS pose, which is
    query_cam_from_world (R (3, 3), t (3,)). ``options``' guided search is the probe's
    (``probe_options``)."""
    n = len(map_image.kp)
    states = np.full(n, IGNORED, np.uint8)
    reasons = np.full(n, IgnoredBecause.NO_3D_POINT, np.uint8)
    has = map_image.has_3d & np.all(np.isfinite(map_image.xyz), axis=1) if map_image.xyz is not None \
        else np.zeros(n, bool)
    if query_image.project is None or not has.any():
        return ProbeResult(states, reasons, np.zeros(n, bool), None, 0, 0, (0.0, 0.0))
    reasons[has] = IgnoredBecause.JUDGED
    too_close = has & (map_image.depth < options.min_depth_m) if options.min_depth_m > 0 else np.zeros(n, bool)
    reasons[too_close] = IgnoredBecause.TOO_CLOSE
    excluded_here = np.zeros(n, bool)
    if map_image.labels is not None:
        h, w = map_image.labels.shape
        rows = np.clip(map_image.kp[:, 1].astype(int), 0, h - 1)
        cols = np.clip(map_image.kp[:, 0].astype(int), 0, w - 1)
        excluded_here = in_classes(map_image.labels[rows, cols], excluded) & has
    reasons[excluded_here & ~too_close] = IgnoredBecause.EXCLUDED
    judged = has & ~too_close & ~excluded_here
    if map_image.centre is not None:
        R, t = query_cam_from_world
        ray_q, ray_m = map_image.xyz[judged] + R.T @ t, map_image.xyz[judged] - map_image.centre
        cosine = np.einsum("ij,ij->i", ray_q, ray_m) / np.maximum(
            np.linalg.norm(ray_q, axis=1) * np.linalg.norm(ray_m, axis=1), 1e-12)
        oblique = np.zeros(n, bool)
        oblique[judged] = cosine < np.cos(np.radians(options.probe_max_view_angle_deg))
        reasons[oblique] = IgnoredBecause.OBLIQUE
        judged &= ~oblique

    projected = np.full((n, 2), np.inf)
    projected[has] = query_image.project(map_image.xyz[has])
    w, h = query_image.size
    m = options.probe_margin_px
    inside = np.all(np.isfinite(projected), axis=1)
    inside[inside] = ((projected[inside, 0] >= m) & (projected[inside, 0] < w - m)
                      & (projected[inside, 1] >= m) & (projected[inside, 1] < h - m))
    reasons[judged & ~inside] = IgnoredBecause.OUTSIDE
    judged &= inside
    idx = np.nonzero(judged)[0]
    if len(idx):
        R, t = query_cam_from_world
        hidden = _occluded(projected[idx], (map_image.xyz[idx] @ R[2] + t[2]), query_image.size)
        if query_image.labels is not None:
            rows = np.clip(projected[idx, 1].astype(int), 0, h - 1)
            cols = np.clip(projected[idx, 0].astype(int), 0, w - 1)
            hidden |= in_classes(query_image.labels[rows, cols], np.union1d(excluded, OCCLUDING_IDS))
        reasons[idx[hidden]] = IgnoredBecause.HIDDEN
        judged[idx[hidden]] = False
    idx = np.nonzero(judged)[0]
    if len(idx) < 2:
        return ProbeResult(states, reasons, np.zeros(n, bool), None, 0, 0, (0.0, 0.0))

    offset, matched = _pose_offset(map_image.desc[idx], projected[idx], query_image.kp, query_image.desc,
                                   options.probe_search_px)
    if matched < options.probe_min_matches:
        offset, matched = np.zeros(2), 0
    placed = projected + offset
    # Scale and orientation of the frames: the homography of all candidates' positions.
    source = map_image.lens.to_pinhole(map_image.kp[idx]) if map_image.lens is not None else map_image.kp[idx]
    target = query_image.lens.to_pinhole(placed[idx]) if query_image.lens is not None else placed[idx]
    H = cv2.findHomography(source.astype(np.float64), target.astype(np.float64), 0)[0] if len(idx) >= 4 else None
    if H is None:
        return ProbeResult(states, reasons, np.zeros(n, bool), None, 0, matched, tuple(map(float, offset)))
    query_from_map = ImageTransfer(H, map_image.lens, query_image.lens)
    candidate = np.zeros(n, bool)
    candidate[idx] = True
    found = guided_found(map_image, query_image, query_from_map, candidate, placed, options)
    states[candidate] = np.where(found[candidate], UNCHANGED, CHANGED)
    mask = changed_area(map_image.size, map_image.kp[idx], ~found[idx], map_image.segments, options)
    if options.structure_ncc > 0:  # segments whose grey levels still correlate: only the light changed
        map_from_query = query_from_map.inverse()
        covered = map_from_query.footprint(query_image.size, map_image.size)
        mask &= ~_same_structure_here(map_image, query_image, map_from_query, covered, mask, options)
    return ProbeResult(states, reasons, at_keypoints(mask, map_image.kp) & candidate, mask.astype(np.uint8) * 255,
                       int(len(idx)), matched, tuple(map(float, offset)))
