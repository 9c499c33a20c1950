"""The compiled per-pixel loops of lens.py's raster transfers (numba): imported when a raster
is first transferred, so that what only moves points never loads numba."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def bilinear(lattice: np.ndarray, step: int, h: int, w: int) -> np.ndarray:
    """(h, w, 2) float64 values at pixel indices (r, c) from (hl, wl, 2) values at indices
    (step i, step j), bilinearly; a cell with a non-finite node is inf."""
    out = np.empty((h, w, 2))
    hl, wl = lattice.shape[0], lattice.shape[1]
    for r in range(h):
        i = min(r // step, hl - 2)
        fy = r / step - i
        for c in range(w):
            j = min(c // step, wl - 2)
            fx = c / step - j
            for d in range(2):
                v = ((lattice[i, j, d] * (1 - fx) + lattice[i, j + 1, d] * fx) * (1 - fy)
                     + (lattice[i + 1, j, d] * (1 - fx) + lattice[i + 1, j + 1, d] * fx) * fy)
                out[r, c, d] = v
            if not (np.isfinite(out[r, c, 0]) and np.isfinite(out[r, c, 1])):
                out[r, c, 0] = np.inf
                out[r, c, 1] = np.inf
    return out


@njit(cache=True)
def remap_of(coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap's (h, w) float32 x and y maps of (h, w, 2) source pixels: OpenCV's raster is
    COLMAP's pixels - 0.5, and pixels without a source (inf) sample far outside."""
    h, w = coords.shape[0], coords.shape[1]
    map_x, map_y = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    for r in range(h):
        for c in range(w):
            x, y = coords[r, c, 0], coords[r, c, 1]
            map_x[r, c] = x - 0.5 if np.isfinite(x) else -1e6
            map_y[r, c] = y - 0.5 if np.isfinite(y) else -1e6
    return map_x, map_y


@njit(cache=True)
def inside(coords: np.ndarray, w: float, h: float) -> np.ndarray:
    """(h', w') bool: the (h', w', 2) source pixels that fall in a w x h source image."""
    out = np.empty((coords.shape[0], coords.shape[1]), np.bool_)
    for r in range(coords.shape[0]):
        for c in range(coords.shape[1]):
            x, y = coords[r, c, 0], coords[r, c, 1]
            out[r, c] = x >= 0 and x < w and y >= 0 and y < h
    return out
