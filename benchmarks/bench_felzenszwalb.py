"""Felzenszwalb segmentation: colmap_cd's compiled implementation against scikit-image's (the
same algorithm) and OpenCV's (contrib's ximgproc), time per image and whether the segments are
scikit-image's.

    python benchmarks/bench_felzenszwalb.py [STREET] [--tsunami DIR] [--images N]

On N map and query images of the small sample street (built in a temporary folder unless
STREET is given; 640 x 480) and on the TSUNAMI dev pairs (1024 x 224) when present, at the
detector's parameters (scale 400, sigma 0.8, min size 400); one thread each (the stages run one
image per worker). "Same segments" counts images segmented into the same regions as by
scikit-image (whatever their numbering), "same ids" those with scikit-image's ids at every pixel.
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from sample_workspace import sample_street
from skimage.segmentation import felzenszwalb as skimage_felzenszwalb

from colmap_cd.kernel.segmentation.felzenszwalb import felzenszwalb

SCALE, SIGMA, MIN_SIZE = 400, 0.8, 400
DEFAULT_TSUNAMI = Path(__file__).resolve().parents[2] / "shared" / "data" / "tsunami_dev"


def methods():
    opencv = cv2.ximgproc.segmentation.createGraphSegmentation(SIGMA, SCALE, MIN_SIZE)
    return [
        ("scikit-image felzenszwalb (baseline)",
         lambda rgb: skimage_felzenszwalb(rgb, scale=SCALE, sigma=SIGMA, min_size=MIN_SIZE)),
        ("colmap_cd felzenszwalb (numba)", lambda rgb: felzenszwalb(rgb, SCALE, SIGMA, MIN_SIZE)),
        ("OpenCV ximgproc GraphSegmentation", lambda rgb: opencv.processImage(np.ascontiguousarray(rgb[..., ::-1]))),
    ]


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (h, w) segmentations have the same segments, whatever their numbering."""
    pairs = np.unique(np.stack([a.ravel(), b.ravel()], 1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def rows(label: str, images: list[np.ndarray]) -> bool:
    """Print one table row per implementation; whether colmap_cd's gave scikit-image's ids on
    every image."""
    reference, exact = None, True
    for name, segment in methods():
        segment(images[0])  # warm-up (numba loads its compiled code once per process)
        start = time.perf_counter()
        segments = [segment(rgb) for rgb in images]
        seconds = (time.perf_counter() - start) / len(images)
        if reference is None:
            reference, base = segments, seconds
        same = sum(same_partition(a, b) for a, b in zip(reference, segments))
        ids = sum(np.array_equal(a, b) for a, b in zip(reference, segments))
        count = np.mean([len(np.unique(s)) for s in segments])
        h, w = images[0].shape[:2]
        print(f"| {label} ({w}x{h}) | {name} | {seconds:.3f} | {base / seconds:.1f}x | {count:.0f} | "
              f"{same}/{len(images)} | {ids}/{len(images)} |", flush=True)
        if name.startswith("colmap_cd"):
            exact = ids == len(images)
    return exact


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("street", nargs="?", type=Path)
    parser.add_argument("--tsunami", type=Path, default=DEFAULT_TSUNAMI)
    parser.add_argument("--images", type=int, default=30)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        street = sample_street(args.street, Path(tmp))
        paths = sorted((street / "map" / "images").glob("*.jpg"))[: args.images // 2]
        paths += sorted((street / "queries" / "images").glob("*.jpg"))[: args.images - len(paths)]
        print("| images | implementation | s per image | speed-up | segments per image "
              "| same segments as scikit-image's "
              "| same ids |")
        print("|---|---|---|---|---|---|---|")
        exact = rows("sample street", [np.ascontiguousarray(cv2.imread(str(p))[..., ::-1]) for p in paths])
        tsunami = sorted(args.tsunami.glob("t[01]/*.jpg"))
        if tsunami:
            exact &= rows("TSUNAMI dev", [np.ascontiguousarray(cv2.imread(str(p))[..., ::-1]) for p in tsunami])
    sys.exit(0 if exact else 1)  # colmap_cd's segments must be scikit-image's


if __name__ == "__main__":
    main()
