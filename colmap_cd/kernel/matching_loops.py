"""The compiled loop of matching.py's nearest-neighbour search (numba): imported when
descriptors are first matched, so that what never matches never loads numba."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def fold_two_nearest(products, norms_query, norms_map, start, row_idx, row_d1, row_d2, col_idx, col_d1, col_d2):
    """Fold one block of descriptor products into the two smallest squared distances of every
    query row and every map column, in one pass over the block.

    products (r, m) float32: q[start:start + r] @ t.T; norms_query (n,), norms_map (m,) float32:
    the squared norms. row_* (n,) are written for rows start..start + r; col_* (m,) are running
    values over the blocks so far (col_d1 / col_d2 start at inf). The squared distance is
    |q|^2 + |t|^2 - 2 q.t clamped at 0, in float32 as numpy computes it."""
    r, m = products.shape
    two = np.float32(2.0)
    zero = np.float32(0.0)
    for a in range(r):
        i = start + a
        qi = norms_query[i]
        b1 = np.float32(np.inf)
        b2 = b1
        j1 = 0
        for j in range(m):
            d = qi + norms_map[j] - two * products[a, j]
            if d < zero:
                d = zero
            if d < b2:
                if d < b1:
                    b2 = b1
                    b1 = d
                    j1 = j
                else:
                    b2 = d
            if d < col_d2[j]:
                if d < col_d1[j]:
                    col_d2[j] = col_d1[j]
                    col_d1[j] = d
                    col_idx[j] = i
                else:
                    col_d2[j] = d
        row_idx[i] = j1
        row_d1[i] = b1
        row_d2[i] = b2
