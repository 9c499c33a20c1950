"""`compare` tuned away from TSUNAMI: synthetic streets and real photos with a planted poster, then
the TSUNAMI pairs as a check, with a leave-one-out figure (issue 24).

    python benchmarks/compare_sets.py [--work DIR] [--candidates NAME ...] [--pairs-per-street 24]
        [--seeds 0 1 2] [--tsunami DIR] [--strecha DIR]

Every candidate (a set of compare's options, CANDIDATES) runs on the same pairs, without
semantics, as a user who runs ``colmap-cd compare A B`` would:

- **synthetic streets** (``synth``, the default and hard presets, each seed): map image A against
  a query B within the paper's gates of it (true poses), aligned by compare (``--align auto``);
  scored against A's ground-truth change mask over the common area. Seed 0 is the tuning seed,
  the others held out;
- **real photos with a planted poster** (Strecha's fountain-P11 and castle-P30, the maps of
  ``real_photos.py``): each query photo with its poster against the nearest map photo, both
  ways round (the change in A, or in B), ground truth the poster drawn through A's true camera,
  common area; and the same pairs without the poster: the share of A's pixels marked;
- **TSUNAMI** (``--align identity``, a check only): pooled over the 3 pairs, and leave-one-out:
  for each pair, the candidate best on the other two, scored on it (what tuning on TSUNAMI
  would give on a pair it did not see).

Prints one row per candidate: F1 (P / R) pooled per set, the unchanged real pairs' marked share,
TSUNAMI's pooled and per-pair F1; then the leave-one-out row. The work folder keeps the streets
and the maps (``--work``; they are built when missing: a few minutes each).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import harness
import numpy as np
import pycolmap

from colmap_cd.errors import InputError
from colmap_cd.formats import read_poses
from colmap_cd.kernel.metrics import confusion, scores
from colmap_cd.kernel.poses import centres_and_axes, quaternions_to_rotations
from colmap_cd.kernel.segmentation.visual import SuperpixelOptions
from colmap_cd.tools.compare import compare_images, compare_options, image_difference, read_image
from colmap_cd.tools.synth.build import SynthOptions, build_dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_photos  # noqa: E402

TSUNAMI = harness.SHARED_DATA / "tsunami_dev"
GATE_M, GATE_RAD = 1.0, 0.2
DIFF_THRESHOLDS = np.round(np.arange(0.0, 2.01, 0.1), 2)  # as compare_tsunami.py

# name -> compare's options (DetectOptions fields) over compare's defaults; the first is the default.
# The rows after it are issue 24's: segments judged by their own votes (BY_OWN_VOTES), the rows
# after the densities with the density rule off, as they were tried.
BY_OWN_VOTES = {"vote_blur_px": 0.0, "segment_scales": (), "segment_change_ratio": 0.7, "guided_search_px": 4.0}
CANDIDATES = {
    "default (votes smoothed 10 px at 3 segment scales, density 0.3, ratio 0.6, search 12 px)": {},
    "the same, density 0.2, ratio 0.55 (best on TSUNAMI's even pairs)": {"segment_min_density": 0.2,
                                                                          "segment_change_ratio": 0.55},
    "the same, density 0.5": {"segment_min_density": 0.5},
    "the same, votes smoothed 7 px (the default before)": {"vote_blur_px": 7.0},
    "the same, one segment scale": {"segment_scales": ()},
    "issue 24's default (own votes, density 0.5, search 4 px)": {**BY_OWN_VOTES, "segment_min_density": 0.5},
    "density 0 (before issue 24)": {**BY_OWN_VOTES, "segment_min_density": 0.0},
    "density 0.25": {**BY_OWN_VOTES, "segment_min_density": 0.25},
    "density 0.75": {**BY_OWN_VOTES, "segment_min_density": 0.75},
    "density 1": {**BY_OWN_VOTES, "segment_min_density": 1.0},
    "density 0, finer segments (scale 200, min 200 px)": {
        **BY_OWN_VOTES, "segment_min_density": 0.0,
        "superpixels": SuperpixelOptions(felzenszwalb_scale=200, felzenszwalb_min_size=200)},
    "density 0, segment ratio 0.8": {**BY_OWN_VOTES, "segment_min_density": 0.0, "segment_change_ratio": 0.8},
    "density 0, A's side only (no combined sides)": {**BY_OWN_VOTES, "segment_min_density": 0.0,
                                                     "combine_sides": False},
    "density 0, no guided search (detect's)": {**BY_OWN_VOTES, "segment_min_density": 0.0, "guided_search_px": 0.0},
    "density 0, min votes 20": {**BY_OWN_VOTES, "segment_min_density": 0.0, "min_segment_votes": 20},
}


def street_pairs(folder: Path, limit: int):
    """Up to ``limit`` (map image path, query image path, A's GT mask) of a synth street, the map
    image and query within the paper's gates by their true poses, spread evenly over the pairs."""
    model = pycolmap.Reconstruction(str(folder / "map" / "sparse" / "0"))
    maps = []
    for image in model.images.values():
        pose = image.cam_from_world()
        c, axis = centres_and_axes(pose.rotation.matrix()[None], pose.translation[None])
        maps.append((image.name, c[0], axis[0]))
    queries = read_poses(folder / "gt" / "queries_poses_true.txt")
    qc, qa = centres_and_axes(quaternions_to_rotations(np.array([e.qvec for e in queries])),
                              np.array([e.tvec for e in queries]))
    pairs = []
    for name, c, axis in sorted(maps, key=lambda m: m[0]):
        near = (np.linalg.norm(qc - c, axis=1) <= GATE_M) & (np.arccos(np.clip(qa @ axis, -1, 1)) <= GATE_RAD)
        pairs += [(name, queries[j].name) for j in np.nonzero(near)[0]]
    pick = np.linspace(0, len(pairs) - 1, min(limit, len(pairs))).round().astype(int) if pairs else []
    for i in pick:
        m, q = pairs[i]
        gt = cv2.imread(str(folder / "gt" / "change_masks" / m.replace(".jpg", ".png")), cv2.IMREAD_GRAYSCALE)
        yield folder / "map" / "images" / m, folder / "queries" / "images" / q, gt


def poster_pairs(data: Path, name: str, work: Path):
    """(A, B, A's GT mask, (A, B) without the poster) of one Strecha set: each query photo with
    the poster of real_photos.py against its nearest map photo, both ways round."""
    photos = data / name / "images"
    names = sorted(p.name for p in photos.iterdir() if p.suffix == ".jpg")
    cameras = {n: real_photos.read_true_camera(data / name / "gt_dense_cameras" / f"{n}.camera") for n in names}
    query_names = names[1::3]
    map_names = [n for n in names if n not in query_names]
    built = work / name / "map_built"
    if not (built / "sparse" / "0").is_dir():
        real_photos.build_map(built, photos, map_names, cameras)
    model = pycolmap.Reconstruction(str(built / "sparse" / "0"))
    poster = real_photos.plant_poster(model, {n: cameras[n] for n in query_names}, np.random.default_rng(0))
    for q in query_names:
        m = min(map_names, key=lambda n: np.linalg.norm(cameras[n].centre - cameras[q].centre))
        query, map_photo = cv2.imread(str(photos / q)), cv2.imread(str(photos / m))
        with_poster, query_gt = poster.render(query, cameras[q])
        _, map_gt = poster.render(map_photo, cameras[m])
        yield map_photo, with_poster, map_gt, (map_photo, query)
        yield with_poster, map_photo, query_gt, (query, map_photo)


def scored(a, b, gt, options, align):
    """(2, 2) confusion of compare's A mask against gt over the common area; None if no alignment."""
    try:
        result = compare_images(a, b, options, align=align)
    except InputError:
        return None, None
    h, w = gt.shape
    common = cv2.warpPerspective(np.full(b.shape[:2], 255, np.uint8), result.a_from_b, (w, h),
                                 flags=cv2.INTER_NEAREST) > 0
    return confusion(gt, result.mask, common), result


def main() -> int:
    parser = harness.parser(__doc__, seeds=(0, 1, 2))
    parser.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES),
                        metavar="NAME", help="the candidates (default: all)")
    parser.add_argument("--pairs-per-street", type=int, default=24, metavar="N", help="pairs per street (default: 24)")
    parser.add_argument("--tsunami", type=Path, default=TSUNAMI, metavar="DIR",
                        help="TSUNAMI pairs (default: ../shared/data/tsunami_dev)")
    parser.add_argument("--strecha", type=Path, default=real_photos.DATA, metavar="DIR",
                        help="Strecha's sets (default: ../shared/data/strecha_dev)")
    parser.add_argument("--tsunami-only", action="store_true", help="only the TSUNAMI rows (no streets, no maps)")
    return harness.main(__file__, parser, run)


def run(args, work: Path, results: harness.Results) -> int:

    sets: dict[str, list] = {}
    for preset in () if args.tsunami_only else ("default", "hard"):
        for seed in args.seeds:
            folder = work / f"{preset}_{seed}"
            if not (folder / "summary.json").is_file():
                build_dataset(folder, SynthOptions(seed=seed, preset=preset, progress=False, overwrite=True))
            key = "synth, seed 0 (tuning)" if seed == 0 else "synth, held seeds"
            sets.setdefault(key, []).extend(
                (read_image(a), read_image(b), gt, None, "auto")
                for a, b, gt in street_pairs(folder, args.pairs_per_street))
    for name in () if args.tsunami_only else ("fountain-P11", "castle-P30"):
        sets[f"{name}, poster"] = [(a, b, gt, clean, "auto")
                                   for a, b, gt, clean in poster_pairs(args.strecha, name, work)]
    tsunami = [(read_image(args.tsunami / "t0" / f"{n}.jpg"), read_image(args.tsunami / "t1" / f"{n}.jpg"),
                cv2.imread(str(args.tsunami / "mask" / f"{n}.png"), cv2.IMREAD_GRAYSCALE))
               for n in sorted(p.stem for p in (args.tsunami / "t0").glob("*.jpg"))]
    print(", ".join([f"{k}: {len(v)} pairs" for k, v in sets.items()] + [f"TSUNAMI: {len(tsunami)} pairs"]) + "\n")
    table = results.table("candidates", [("candidate", "candidate", "{}")]
                          + [(f"set_{i}", f"{k}: F1 (P / R)", "{}") for i, k in enumerate(sets)]
                          + [("tsunami", "TSUNAMI F1 (per pair)", "{}"), ("s_per_pair", "s/pair", "{:.2f}")])
    tsunami_confusions = {}
    for label in args.candidates:
        options = compare_options(**CANDIDATES[label])
        cells, seconds, count = [], 0.0, 0
        for key, pairs in sets.items():
            total, failed, marked = np.zeros((2, 2), np.int64), 0, []
            for a, b, gt, clean, align in pairs:
                started = time.perf_counter()
                c, _ = scored(a, b, gt, options, align)
                seconds, count = seconds + time.perf_counter() - started, count + 1
                if c is None:
                    failed += 1
                    continue
                total += c
                if clean is not None:
                    _, result = scored(*clean, gt, options, align)
                    if result is not None:
                        marked.append(result.changed_fraction)
            s = scores(total)
            cells.append(f"{s['F1']:.3f} ({s['precision']:.3f} / {s['recall']:.3f})"
                         + (f", {failed} unaligned" if failed else "")
                         + (f"; unchanged: {100 * np.mean(marked):.1f} % marked" if marked else ""))
        per_pair = [confusion(gt, compare_images(a, b, options, align="identity").mask) for a, b, gt in tsunami]
        tsunami_confusions[label] = per_pair
        f1 = [scores(c)["F1"] for c in per_pair]
        table.add(candidate=label, **{f"set_{i}": c for i, c in enumerate(cells)},
                  tsunami=f"{scores(sum(per_pair))['F1']:.3f} ({' / '.join(f'{x:.3f}' for x in f1)})",
                  s_per_pair=seconds / count if count else None)
    # The baselines on the same pairs: marking every pixel, and image differencing with its
    # threshold chosen on all three pairs (its best) or, left out, on the other two.
    every_pixel = [confusion(gt, np.full_like(gt, 255)) for _, _, gt in tsunami]
    differences = [image_difference(a, b) for a, b, _ in tsunami]
    by_threshold = {t: [confusion(gt, np.where(d > t, 255, 0).astype(np.uint8)) for d, (_, _, gt) in
                        zip(differences, tsunami)] for t in DIFF_THRESHOLDS}
    best_t = max(by_threshold, key=lambda t: scores(sum(by_threshold[t]))["F1"])
    print(f"\nTSUNAMI baselines: every pixel changed {scores(sum(every_pixel))['F1']:.3f}; image differencing at "
          f"its best threshold on the 3 pairs ({best_t:g}) {scores(sum(by_threshold[best_t]))['F1']:.3f}, "
          f"left out {leave_one_out(by_threshold)[0]:.3f}")
    f1, held = leave_one_out(tsunami_confusions)
    print(f"TSUNAMI leave-one-out (the candidate best on the other two pairs, on each): pooled F1 {f1:.3f}; "
          + ", ".join(f"pair {i}: {k} {scores(c)['F1']:.3f}" for i, (k, c) in enumerate(held)))
    baselines = results.table("tsunami", [("method", "TSUNAMI", "{}"), ("F1", "pooled F1", "{:.3f}")])
    baselines.add(method="every pixel changed", F1=scores(sum(every_pixel))["F1"])
    baselines.add(method=f"image differencing at its best threshold ({best_t:g})",
                  F1=scores(sum(by_threshold[best_t]))["F1"])
    baselines.add(method="image differencing, threshold left out", F1=leave_one_out(by_threshold)[0])
    baselines.add(method="compare, the candidate best on the other pairs (leave-one-out)", F1=f1)
    results.write()
    return 0


def leave_one_out(confusions: dict) -> tuple[float, list]:
    """Pooled F1 when each pair is scored by the setting best on the others ({setting: [(2, 2)
    per pair]}), and [(setting, confusion)] per pair."""
    held = []
    for i in range(len(next(iter(confusions.values())))):
        best = max(confusions, key=lambda k: scores(sum(c for j, c in enumerate(confusions[k]) if j != i))["F1"])
        held.append((best, confusions[best][i]))
    return scores(sum(c for _, c in held))["F1"], held


if __name__ == "__main__":
    sys.exit(main())
