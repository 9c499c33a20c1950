"""Felzenszwalb segmentation: colmap_cd's compiled implementation against scikit-image's (the
same algorithm) and OpenCV's (contrib's ximgproc), time per image and whether the segments are
scikit-image's.

    python benchmarks/bench_felzenszwalb.py [--work DIR] [--tsunami DIR] [--strecha DIR] [--images N]

On N map and query images of the small sample street (built in --work, reused when there;
640 x 480), on the TSUNAMI dev pairs (1024 x 224) and on every third of Strecha's photos
(castle-P30, fountain-P11; 1024 x 683, where the merge's pixels no longer fit the caches) when present, at the
detector's parameters (scale 400, sigma 0.8, min size 400); one thread each (the stages run one
image per worker). "Same segments" counts images segmented into the same regions as by
scikit-image (whatever their numbering), "same ids" those with scikit-image's ids at every pixel.
"""

import sys
import time
from pathlib import Path

import cv2
import harness
import numpy as np
from skimage.segmentation import felzenszwalb as skimage_felzenszwalb

from colmap_cd.kernel.segmentation.felzenszwalb import felzenszwalb

SCALE, SIGMA, MIN_SIZE = 400, 0.8, 400
DEFAULT_TSUNAMI = harness.SHARED_DATA / "tsunami_dev"
DEFAULT_STRECHA = harness.SHARED_DATA / "strecha_dev"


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


def rows(table: harness.Table, label: str, images: list[np.ndarray]) -> bool:
    """One table row per implementation; whether colmap_cd's gave scikit-image's ids on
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
        table.add(images=f"{label} ({w}x{h})", implementation=name, seconds=seconds, speed_up=base / seconds,
                  segments=count, same_segments=(same, len(images)), same_ids=(ids, len(images)))
        if name.startswith("colmap_cd"):
            exact = ids == len(images)
    return exact


def main():
    parser = harness.parser(__doc__)
    parser.add_argument("--tsunami", type=Path, default=DEFAULT_TSUNAMI, metavar="DIR",
                        help="TSUNAMI pairs (default: ../shared/data/tsunami_dev)")
    parser.add_argument("--strecha", type=Path, default=DEFAULT_STRECHA, metavar="DIR",
                        help="Strecha's photos (default: ../shared/data/strecha_dev)")
    parser.add_argument("--images", type=int, default=30, metavar="N", help="street images (default: 30)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    cv2.setNumThreads(1)
    with harness.work_folder(args.work, "colmap_cd_felzenszwalb_") as work:
        street = harness.sample_street(work / "street")
        paths = sorted((street / "map" / "images").glob("*.jpg"))[: args.images // 2]
        paths += sorted((street / "queries" / "images").glob("*.jpg"))[: args.images - len(paths)]
        table = results.table("implementations", [
            ("images", "images", "{}"), ("implementation", "implementation", "{}"),
            ("seconds", "s per image", "{:.3f}"), ("speed_up", "speed-up", "{:.1f}x"),
            ("segments", "segments per image", "{:.0f}"), ("same_segments", "same segments as scikit-image's", "{}/{}"),
            ("same_ids", "same ids", "{}/{}")])
        exact = rows(table, "sample street", [np.ascontiguousarray(cv2.imread(str(p))[..., ::-1]) for p in paths])
        tsunami = sorted(args.tsunami.glob("t[01]/*.jpg"))
        if tsunami:
            exact &= rows(table, "TSUNAMI dev", [np.ascontiguousarray(cv2.imread(str(p))[..., ::-1]) for p in tsunami])
        strecha = sorted(args.strecha.glob("*/images/*.jpg"))[::3]
        if strecha:
            exact &= rows(table, "Strecha", [np.ascontiguousarray(cv2.imread(str(p))[..., ::-1]) for p in strecha])
    results.write()
    sys.exit(0 if exact else 1)  # colmap_cd's segments must be scikit-image's


if __name__ == "__main__":
    main()
