"""How long QMCHANGE takes per pair, segmentations included, against one OpenCV SIFT extraction
on an image of the same scene, and where the time goes.

    python benchmarks/detect_speed.py [--seed 0] [--work DIR] [--workers N] [--profile-pairs 40]

Builds (or reuses, under --work) the small street with ``--preset hard`` (640 x 480 images, a
distorted map camera), ingests its queries, runs pairs and align once, then times, in this run:
  - OpenCV SIFT (``cv2.SIFT_create().detectAndCompute``, default threads) on 40 of its images,
    the median of 3 rounds, before and after each detect run (this machine's speed drifts by
    up to 2 x within minutes: the ratio is to the mean of the two);
  - the detect stage (label-map semantics) with --workers workers: from scratch, again with
    every segmentation cached, and from scratch with OpenCV's Felzenszwalb; wall time per aligned
    pair, its ratio to one SIFT extraction, and map-side F1 over the full image;
  - a profile of --profile-pairs pairs in one process (OpenCV single-threaded, nothing cached):
    the share of each part of the stage.
"""

import cProfile
import pstats
import shutil
import sys
import time
from pathlib import Path

import cv2
import harness

from colmap_cd.colmap.map_geometry import map_geometry
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.kernel.segmentation.semantic import semantic_backend
from colmap_cd.kernel.segmentation.visual import segment_backend
from colmap_cd.stages import align, detect, pairs
from colmap_cd.stages.detect import aligned_pairs_with_H
from colmap_cd.tools.evaluate import evaluate_masks

# Profile rows: (label, functions whose cumulative time the row is). Rows are disjoint.
PARTS = [
    ("segmentation (Felzenszwalb)", [("visual.py", "predict")]),
    ("guided test: SIFT descriptors at frames", [("guided.py", "_sift_at")]),
    ("transfers through the lenses (footprints, warps)", [("lens.py", "footprint"), ("lens.py", "warp")]),
    ("same-structure test", [("change_masks.py", "same_structure")]),
    ("clean_mask (blobs, holes)", [("change_masks.py", "clean_mask")]),
]


def sift_seconds(ws: Workspace, count: int = 40, rounds: int = 3) -> float:
    """Seconds of one OpenCV SIFT extraction (default threads) on the street's images: the
    median of ``rounds`` rounds over ``count`` images (one round varied by 30 % between runs)."""
    names = sorted(p for p in ws.images.iterdir() if p.suffix == ".jpg")[:count]
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in names]
    sift = cv2.SIFT_create()
    sift.detectAndCompute(images[0], None)  # warm-up
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for image in images:
            sift.detectAndCompute(image, None)
        times.append((time.perf_counter() - start) / len(images))
    return sorted(times)[len(times) // 2]


def timed_detect(base: Workspace, work: Path, street: Path, keep_cache: bool, **kw) -> tuple[float, float]:
    """(seconds, map F1 full) of detect on a copy of base (its segmentation cache kept or not)."""
    ws = Workspace.at(work)
    if ws.root.exists():
        shutil.rmtree(ws.root)
    shutil.copytree(base.root, ws.root, ignore=None if keep_cache else shutil.ignore_patterns("cd_cache"))
    start = time.perf_counter()
    detect.main(ws, detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False, **kw))
    seconds = time.perf_counter() - start
    f1 = evaluate_masks(ws, street / "gt" / "change_masks", region="full").pooled["F1"]
    if keep_cache is False:  # later runs reuse this one's segmentations
        shutil.rmtree(base.root / "cd_cache", ignore_errors=True)
        shutil.copytree(ws.root / "cd_cache", base.root / "cd_cache")
    shutil.rmtree(ws.root)
    return seconds, f1


def profile(base: Workspace, street: Path, count: int, tmp: Path) -> tuple[float, list]:
    """(seconds per pair, [(part, seconds per pair)]) of ``count`` pairs in this process."""
    cv2.setNumThreads(1)
    options = detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}", progress=False)
    geometry = map_geometry(tmp / "cd_cache", base.sparse).folder
    worker = detect.DetectWorker(base, options, semantic_backend(options.semantics),
                                 segment_backend(options.segments, options.superpixels), geometry)
    worker.semantic_cache.folder, worker.segment_cache.folder = tmp / "semantics", tmp / "segments"
    with Store(base.database, readonly=True) as store:
        todo = sorted(aligned_pairs_with_H(store), key=lambda p: (p[2], p[0]))[:count]
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.enable()
    for pair in todo:
        detect.detect_pair_unit(worker, pair)
    profiler.disable()
    total = time.perf_counter() - start
    worker.close()
    cv2.setNumThreads(-1)
    stats = pstats.Stats(profiler).stats
    rows = []
    for label, functions in PARTS:
        seconds = sum(v[3] for (path, _, name), v in stats.items()
                      if any(path.endswith(f) and name == n for f, n in functions))
        rows.append((label, seconds / len(todo)))
    rows.append(("the rest (reading inputs, votes, keypoint tests)", total / len(todo) - sum(s for _, s in rows)))
    return total / len(todo), rows


def main():
    parser = harness.parser(__doc__)
    parser.add_argument("--seed", type=int, default=0, help="the hard street's seed (default: 0)")
    parser.add_argument("--profile-pairs", type=int, default=40, metavar="N", help="pairs profiled (default: 40)")
    args = harness.parse(parser)
    results = harness.Results(__file__, args)
    with harness.work_folder(args.work, "colmap_cd_speed_") as work:
        street = harness.sample_street(work / f"street_hard_s{args.seed}", seed=args.seed, preset="hard")
        base = harness.ingested_workspace(street, work / "ws_speed_base") if not (work / "ws_speed_base").exists() \
            else Workspace.at(work / "ws_speed_base")
        pairs.main(base, pairs.PairOptions())
        align.main(base, align.AlignOptions(num_workers=args.workers, progress=False))
        with Store(base.database, readonly=True) as store:
            num_pairs = len(aligned_pairs_with_H(store))
            num_images = len({i for _, q, m, _ in aligned_pairs_with_H(store) for i in (q, m)})
        sift = [sift_seconds(base)]
        runs = [("detect, from scratch", False, {}),
                ("detect, segmentations cached", True, {}),
                ("detect --segments felzenszwalb-opencv, from scratch", False, dict(segments="felzenszwalb-opencv"))]
        print(f"hard street seed {args.seed}: {num_pairs} aligned pairs, {num_images} images, "
              f"{args.workers or 'all'} workers")
        table = results.table("runs", [("run", "run", "{}"), ("s_per_pair", "s per pair", "{:.3f}"),
                                       ("sift_s", "one SIFT extraction s (before / after)", "{}"),
                                       ("x_sift", "x one SIFT extraction", "{:.1f}"),
                                       ("map_F1", "map F1 full", "{:.3f}")])
        for label, keep, kw in runs:
            seconds, f1 = timed_detect(base, work / "ws_speed_run", street, keep, num_workers=args.workers, **kw)
            sift.append(sift_seconds(base))
            around = (sift[-2] + sift[-1]) / 2
            table.add(run=label, s_per_pair=seconds / num_pairs, sift_s=f"{sift[-2]:.3f} / {sift[-1]:.3f}",
                      x_sift=seconds / num_pairs / around, map_F1=f1)
        per_pair, rows = profile(base, street, args.profile_pairs, work / "profile_cache")
        parts = results.table("profile", [("part", "part", "{}"), ("s_per_pair", "s per pair", "{:.3f}"),
                                          ("share", "share", "{:.0f} %")],
                              title=f"profile, one process, {args.profile_pairs} pairs: {per_pair:.3f} s per pair")
        for label, seconds in rows:
            parts.add(part=label, s_per_pair=seconds, share=100 * seconds / per_pair)
        shutil.rmtree(work / "profile_cache", ignore_errors=True)
    results.write()
    sys.exit(0)


if __name__ == "__main__":
    main()
