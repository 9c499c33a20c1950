"""Descriptor matching for a query-map pair: k=2 nearest neighbours both ways, the mutual
check, Lowe's ratio test, and an epipolar (fundamental matrix) filter.
"""

from __future__ import annotations

import cv2
import numpy as np

ROW_CHUNK = 512  # query descriptors per product block (about 2 MB per 1k map descriptors)


def mutual_ratio_matches(desc_query: np.ndarray, desc_map: np.ndarray, ratio: float = 0.8):
    """Mutual nearest neighbours that pass the ratio test in both directions (exact, brute force).

    Args: desc_query (N, D), desc_map (M, D) descriptors (uint8 SIFT or float).
    Returns (matches (K, 2) int64 [query index, map index], distances (K,) float32 L2).

    The products come from BLAS in blocks of ROW_CHUNK query rows; one compiled pass over each
    block keeps the two nearest of every row and every column. For uint8 SIFT every product,
    norm and squared distance is an integer below 2^24, so exact in float32 whatever the order of
    the sums: the matches do not depend on the blocks or the BLAS.
    """
    from colmap_cd.kernel.matching_loops import fold_two_nearest

    n, m = len(desc_query), len(desc_map)
    if n < 2 or m < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32)
    q = np.asarray(desc_query, np.float32)
    t_columns = np.ascontiguousarray(np.asarray(desc_map, np.float32).T)
    norms_query = (q * q).sum(1)
    norms_map = (t_columns * t_columns).sum(0)
    row_idx = np.empty(n, np.int64)
    row_d1 = np.empty(n, np.float32)
    row_d2 = np.empty(n, np.float32)
    col_idx = np.zeros(m, np.int64)
    col_d1 = np.full(m, np.inf, np.float32)
    col_d2 = np.full(m, np.inf, np.float32)
    for start in range(0, n, ROW_CHUNK):
        products = q[start:start + ROW_CHUNK] @ t_columns
        fold_two_nearest(products, norms_query, norms_map, start, row_idx, row_d1, row_d2, col_idx, col_d1, col_d2)
    r2 = np.float32(ratio * ratio)
    qi = np.arange(n)
    keep = (row_d1 < r2 * row_d2) & (col_idx[row_idx] == qi) & (col_d1 < r2 * col_d2)[row_idx]
    matches = np.stack([qi[keep], row_idx[keep]], axis=1)
    return matches, np.sqrt(row_d1[keep]).astype(np.float32)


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
