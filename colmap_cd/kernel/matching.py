"""Descriptor matching for a query-map pair: k=2 nearest neighbours both ways, the mutual
check, Lowe's ratio test, and an epipolar (fundamental matrix) filter.
"""

from __future__ import annotations

import cv2
import numpy as np

ROW_CHUNK = 2048  # query descriptors per distance block (bounds memory at ~8 MB per 1k map rows)


def _two_nearest(dist2: np.ndarray, axis: int):
    """Indices and squared distances of the two smallest entries along ``axis``."""
    part = np.argpartition(dist2, 1, axis=axis)
    i1 = np.take(part, [0], axis=axis)
    i2 = np.take(part, [1], axis=axis)
    d1 = np.take_along_axis(dist2, i1, axis=axis)
    d2 = np.take_along_axis(dist2, i2, axis=axis)
    swap = d2 < d1
    i1, i2 = np.where(swap, i2, i1), np.where(swap, i1, i2)
    d1, d2 = np.minimum(d1, d2), np.maximum(d1, d2)
    return i1.squeeze(axis), d1.squeeze(axis), d2.squeeze(axis)


def mutual_ratio_matches(desc_query: np.ndarray, desc_map: np.ndarray, ratio: float = 0.8):
    """Mutual nearest neighbours that pass the ratio test in both directions.

    Args: desc_query (N, D), desc_map (M, D) descriptors (uint8 SIFT or float).
    Returns (matches (K, 2) int64 [query index, map index], distances (K,) float32 L2).
    """
    n, m = len(desc_query), len(desc_map)
    if n < 2 or m < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    q = np.asarray(desc_query, np.float32)
    t = np.asarray(desc_map, np.float32)
    qn = (q * q).sum(1)
    tn = (t * t).sum(1)
    fwd_idx = np.empty(n, np.int64)
    fwd_d1 = np.empty(n, np.float32)
    fwd_d2 = np.empty(n, np.float32)
    # Column-wise best two over all query rows, kept across chunks.
    col_idx1 = np.zeros(m, np.int64)
    col_d1 = np.full(m, np.inf, np.float32)
    col_d2 = np.full(m, np.inf, np.float32)
    for start in range(0, n, ROW_CHUNK):
        stop = min(start + ROW_CHUNK, n)
        d = qn[start:stop, None] + tn[None, :] - 2.0 * (q[start:stop] @ t.T)
        np.maximum(d, 0, out=d)
        fwd_idx[start:stop], fwd_d1[start:stop], fwd_d2[start:stop] = _two_nearest(d, axis=1)
        if stop - start >= 2:
            ci, c1, c2 = _two_nearest(d, axis=0)
        else:
            ci, c1, c2 = np.zeros(m, np.int64), d[0], np.full(m, np.inf, np.float32)
        ci = ci + start
        better = c1 < col_d1
        # The new second best is the best of: old best (if beaten), new second, old second.
        new_d2 = np.where(better, np.minimum(col_d1, c2), np.minimum(col_d2, c1))
        col_idx1 = np.where(better, ci, col_idx1)
        col_d1 = np.where(better, c1, col_d1)
        col_d2 = new_d2
    r2 = ratio * ratio
    fwd_ok = fwd_d1 < r2 * fwd_d2
    bwd_ok = col_d1 < r2 * col_d2
    qi = np.arange(n)
    mutual = col_idx1[fwd_idx] == qi
    keep = fwd_ok & mutual & bwd_ok[fwd_idx]
    matches = np.stack([qi[keep], fwd_idx[keep]], axis=1)
    return matches, np.sqrt(fwd_d1[keep]).astype(np.float32)


def epipolar_inliers(points_query: np.ndarray, points_map: np.ndarray, max_error_px: float = 3.0,
                     confidence: float = 0.999, max_iterations: int = 10000) -> np.ndarray:
    """(N,) bool: matches consistent with a fundamental matrix (OpenCV USAC MAGSAC++).
    Fewer than 8 matches, or no model found, gives all False."""
    n = len(points_query)
    if n < 8:
        return np.zeros(n, bool)
    try:
        F, mask = cv2.findFundamentalMat(np.asarray(points_query, np.float64), np.asarray(points_map, np.float64),
                                         cv2.USAC_MAGSAC, max_error_px, confidence, max_iterations)
    except cv2.error:
        # OpenCV 5's USAC asserts instead of returning no model on some degenerate sets (a
        # dozen matches with repeated points: SIFT keypoints with two orientations).
        return np.zeros(n, bool)
    if F is None or mask is None:
        return np.zeros(n, bool)
    return mask.ravel().astype(bool)
