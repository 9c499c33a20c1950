"""Felzenszwalb-Huttenlocher graph segmentation, compiled by numba.

The algorithm of scikit-image's ``skimage.segmentation.felzenszwalb`` (Gaussian smoothing, the
8-connected pixel graph weighted by the colour difference, Kruskal order with the adaptive
threshold ``Int(C) + k / |C|`` kept in float32 as scikit-image keeps it, then the merge of
segments under ``min_size``), 8-12 times faster (benchmarks/bench_felzenszwalb.py, on the street's,
TSUNAMI's and Strecha's images): scikit-image's union-find compresses no paths,
and its sort is an argsort of the weights. Here the sort is of one 64-bit key per edge, the
weight's float64 bits with the edge in its low bits (the weights lose their last 52 - b
mantissa bits, b = bits of 4 x pixels: 21 for 640 x 480, a relative 5e-10), by a radix sort of
the weight's bits alone (the keys are made in edge order), the union-find halves its paths, and
the min_size pass looks only at edges touching a small segment.
Kruskal's order visits the pixels at random, so the merge waits on memory (a 1024 x 683 image's
forest and segment sizes, 14 MB, do not fit the caches): it prefetches the forest entries of the
edges a few ahead, and the roots' sizes of those nearer, the results unchanged.

The segments equal scikit-image's on every image compared (the sample street's, the TSUNAMI
pairs'; ``tests/test_segmentation.py`` compares them on a synthetic street's images). Edges of
equal weight are taken in pixel order, scikit-image's in the order its unstable sort leaves.
"""

from __future__ import annotations

import cv2
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

# Offsets of an edge's two pixels from its pixel p = y * w + x, by direction:
# right (p, p+1), down (p, p+w), down-right (p, p+w+1), up-right from below (p+1, p+w).
_DIRECTIONS = 4
# Edges ahead of the one merged whose roots' entries are fetched (and twice as far, their pixels'):
# fewer leaves the loads in the way, more lets the cache drop them (benchmarks/README.md, "Issue 35").
_PREFETCH_EDGES = 8
# Bits of the radix sort's digits: three passes over the weight bits of an image of 2^16 pixels
# or more (45 bits or fewer above its index bits), and the 2^15 buckets' offsets (256 kB) stay
# in the core's cache; 14 and 16 bits were slower.
_RADIX_BITS = 15


@intrinsic
def _prefetch(typingctx, array, index):
    """Ask the CPU to bring array[index] (a 1-D array) into its caches; a hint, never a fault."""
    def codegen(context, builder, signature, args):
        data = context.make_array(signature.args[0])(context, builder, args[0]).data
        byte_ptr, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        prefetch = cgutils.get_or_insert_function(
            builder.module, ir.FunctionType(ir.VoidType(), [byte_ptr, i32, i32, i32]), "llvm.prefetch.p0")
        # read, the highest locality, the data cache
        builder.call(prefetch, [builder.bitcast(builder.gep(data, [args[1]]), byte_ptr), i32(0), i32(3), i32(1)])
        return context.get_dummy_value()
    return types.void(array, index), codegen


@njit(cache=True)
def _edge_keys(image: np.ndarray, index_bits: int) -> np.ndarray:
    """(E,) uint64 sort keys of the 8-connected graph of a smoothed (h, w, c) float64 image:
    the Euclidean colour difference's float64 bits, low ``index_bits`` bits replaced by
    p * 4 + direction."""
    h, w, c = image.shape
    n = h * (w - 1) + (h - 1) * w + 2 * (h - 1) * (w - 1)
    keys = np.empty(n, np.uint64)
    low = np.uint64((1 << index_bits) - 1)
    k = 0
    for y in range(h):
        for x in range(w):
            for d in range(_DIRECTIONS):
                if d == 0:
                    if x + 1 >= w:
                        continue
                    y0, x0, y1, x1 = y, x, y, x + 1
                elif d == 1:
                    if y + 1 >= h:
                        continue
                    y0, x0, y1, x1 = y, x, y + 1, x
                elif d == 2:
                    if y + 1 >= h or x + 1 >= w:
                        continue
                    y0, x0, y1, x1 = y, x, y + 1, x + 1
                else:
                    if y + 1 >= h or x + 1 >= w:
                        continue
                    y0, x0, y1, x1 = y, x + 1, y + 1, x
                s = 0.0
                for ch in range(c):
                    t = image[y1, x1, ch] - image[y0, x0, ch]
                    s += t * t
                bits = np.float64(np.sqrt(s)).view(np.uint64)
                keys[k] = (bits & ~low) | np.uint64((y * w + x) * _DIRECTIONS + d)
                k += 1
    return keys


@njit(cache=True)
def _sorted_keys(keys: np.ndarray, index_bits: int) -> np.ndarray:
    """keys (E,) uint64 in increasing order of their low ``index_bits`` bits (as _edge_keys
    makes them), sorted: a stable least-significant-digit radix sort of the bits above, so equal
    weights stay in edge order and the order is that of the whole keys; keys is overwritten.
    numpy sorts 64-bit values by comparisons, 3-4 times slower on a 1024 x 683 image's 2.8
    million keys (benchmarks/README.md, "Issue 35")."""
    n = keys.size
    num_digits = (64 - index_bits + _RADIX_BITS - 1) // _RADIX_BITS
    buckets = 1 << _RADIX_BITS
    digit_mask = np.uint64(buckets - 1)
    counts = np.zeros((num_digits, buckets), np.int64)
    for i in range(n):
        high = keys[i] >> np.uint64(index_bits)
        for d in range(num_digits):
            counts[d, (high >> np.uint64(_RADIX_BITS * d)) & digit_mask] += 1
    src, dst = keys, np.empty_like(keys)
    offsets = np.empty(buckets, np.int64)
    for d in range(num_digits):
        if counts[d].max() == n:  # every key has this digit: already in order
            continue
        total = 0
        for b in range(buckets):
            offsets[b] = total
            total += counts[d, b]
        shift = np.uint64(index_bits + _RADIX_BITS * d)
        for i in range(n):
            b = (src[i] >> shift) & digit_mask
            dst[offsets[b]] = src[i]
            offsets[b] += 1
        src, dst = dst, src
    return src


@njit(cache=True)
def _find(parent: np.ndarray, n: int) -> int:
    while parent[n] != n:
        parent[n] = parent[parent[n]]  # path halving
        n = parent[n]
    return n


@njit(cache=True)
def _edge_ends(index: np.int64, w: int) -> tuple:
    """The two pixels of the edge p * 4 + direction (branch-free: directions are in random order)."""
    p, d = index >> 2, index & 3
    return p + (d == 3), p + 1 + (d > 0) * (w - 1) + (d == 2)


@njit(cache=True)
def _merge(keys: np.ndarray, weights: np.ndarray, index_bits: int, h: int, w: int, k: float,
           min_size: int) -> np.ndarray:
    """(h * w,) int32 segment ids, numbered in raster order of their first pixels, from the
    sorted edge keys and their weights."""
    n = keys.size
    low = np.uint64((1 << index_bits) - 1)
    num_pixels = h * w
    # A segment's root is its first pixel (scikit-image's too), which numbers the segments alike.
    parent = np.arange(num_pixels).astype(np.int32)
    internal_size = np.zeros((num_pixels, 2))  # per root: Int(C), |C|; side by side, one cache line
    internal_size[:, 1] = 1.0
    flat_size = internal_size.reshape(-1)
    ahead = _PREFETCH_EDGES
    for i in range(n):
        if i + 2 * ahead < n:
            a, b = _edge_ends(np.int64(keys[i + 2 * ahead] & low), w)
            _prefetch(parent, a)
            _prefetch(parent, b)
        if i + ahead < n:
            a, b = _edge_ends(np.int64(keys[i + ahead] & low), w)
            a, b = parent[a], parent[b]  # fetched by now; mostly the roots already
            _prefetch(parent, a)
            _prefetch(parent, b)
            _prefetch(flat_size, 2 * a)
            _prefetch(flat_size, 2 * b)
        a, b = _edge_ends(np.int64(keys[i] & low), w)
        a, b = _find(parent, a), _find(parent, b)
        if a == b:
            continue
        weight = weights[i]
        if (weight < np.float32(internal_size[a, 0] + k / internal_size[a, 1])
                and weight < np.float32(internal_size[b, 0] + k / internal_size[b, 1])):
            if a > b:
                a, b = b, a
            parent[b] = a
            internal_size[a, 1] += internal_size[b, 1]
            internal_size[a, 0] = weight
    small = np.empty(num_pixels, np.bool_)
    for p in range(num_pixels):  # every parent precedes its child: one pass flattens the forest
        parent[p] = parent[parent[p]]
        small[p] = internal_size[parent[p], 1] < min_size
    # Segments only grow, so an edge between two pixels of segments already min_size large can
    # merge nothing: only edges touching a small segment need their roots found.
    for i in range(n):
        a, b = _edge_ends(np.int64(keys[i] & low), w)
        if not (small[a] or small[b]):
            continue
        a, b = _find(parent, a), _find(parent, b)
        if a != b and (internal_size[a, 1] < min_size or internal_size[b, 1] < min_size):
            if a > b:
                a, b = b, a
            parent[b] = a
            internal_size[a, 1] += internal_size[b, 1]
    labels = np.empty(num_pixels, np.int32)
    count = 0
    for p in range(num_pixels):
        root = _find(parent, p)
        if root == p:
            labels[p] = count
            count += 1
        else:
            labels[p] = labels[root]
    return labels


def felzenszwalb(image: np.ndarray, scale: float, sigma: float, min_size: int) -> np.ndarray:
    """(h, w) int32 segment ids of an (h, w) or (h, w, c) image (uint8, or float in [0, 1]), as
    ``skimage.segmentation.felzenszwalb(image, scale, sigma, min_size)`` gives them."""
    if image.ndim == 2:
        image = image[..., None]
    h, w = image.shape[:2]
    smoothed = image / 255.0 if image.dtype == np.uint8 else image.astype(np.float64)
    if sigma > 0:
        # scipy.ndimage.gaussian_filter's kernel (radius 4 sigma) and border (reflect), in OpenCV.
        radius = int(4.0 * sigma + 0.5)
        smoothed = cv2.GaussianBlur(smoothed, (2 * radius + 1, 2 * radius + 1), sigma, sigmaY=sigma,
                                    borderType=cv2.BORDER_REFLECT)
        if smoothed.ndim == 2:
            smoothed = smoothed[..., None]
    index_bits = int(h * w * _DIRECTIONS).bit_length()
    # Non-negative float64 values sort as their bits do.
    keys = _sorted_keys(_edge_keys(np.ascontiguousarray(smoothed), index_bits), index_bits)
    weights = (keys & ~np.uint64((1 << index_bits) - 1)).view(np.float64)
    return _merge(keys, weights, index_bits, h, w, scale / 255.0, min_size).reshape(h, w)
