"""`compare` on real street photo pairs (TSUNAMI), tuned on some pairs and reported on the others,
against image differencing and marking every pixel changed.

    python benchmarks/compare_tsunami.py [DATA_DIR ...] [--candidates NAME ...] [--results FILE.json]

DATA_DIR (default ../shared/data/tsunami_dev and ../shared/data/tsunami_more: 50 pairs) hold
t0/NAME.jpg, t1/NAME.jpg and mask/NAME.png (255 = changed), the layout of the TSUNAMI subset of the
Panoramic Change Detection dataset (Sakurada and Okatani, BMVC 2015). The pairs are aligned
already, so every method runs with ``--align identity`` and without semantics. Pooled F1 of the
change class over the full image, on every pair, on the tuning pairs (even numbers) and on the
held-out pairs (odd numbers):

- **methods**: compare's defaults, the kernel's other tests, image differencing (each grey image
  standardised, absolute difference, Gaussian blur) at its best threshold on these same pairs (an
  upper bound for the baseline), every pixel marked changed;
- **candidates**: compare's settings tried for issue 36 (CANDIDATES, over compare's defaults);
- **held out**: the candidate best on the tuning pairs, scored on the held-out ones; and by
  leave-some-out over all the pairs (five folds by pair number modulo 5: each fold scored by the
  candidate best on the other four);
- **swap**: the default with the images the other way round (t1 against t0): its F1, and the F1
  of one order's mask against the other's.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import harness
import numpy as np

from colmap_cd.kernel.metrics import confusion, scores
from colmap_cd.tools.compare import SiftExtractor, compare_images, compare_options, image_difference, read_image

DIFF_THRESHOLDS = np.round(np.arange(0.0, 2.01, 0.1), 2)
FOLDS = 5

# name -> compare's options over its defaults; the first is the default. "issue 24's default" is
# compare's default before issue 36: segments judged by their own votes, one scale, density 0.5.
CANDIDATES = {
    "default": {},
    "issue 24's default (own votes, density 0.5, search 4 px)": {
        "vote_blur_px": 0.0, "segment_scales": (), "segment_min_density": 0.5, "segment_change_ratio": 0.7,
        "guided_search_px": 4.0},
    "density 0.2, ratio 0.55": {"segment_min_density": 0.2, "segment_change_ratio": 0.55},
    "density 0.5": {"segment_min_density": 0.5},
    "one segment scale (400)": {"segment_scales": ()},
    "search 4 px": {"guided_search_px": 4.0},
    "votes smoothed 7 px (the default before)": {"vote_blur_px": 7.0},
}


def load_pairs(roots: list[Path]):
    """(name, t0 image, t1 image, mask) of every pair of the folders, by name."""
    found = {p.stem: root for root in roots for p in (root / "t0").glob("*.jpg")}
    if not found:
        sys.exit(f"{', '.join(map(str, roots))}: no t0/*.jpg")
    for name in sorted(found):
        root = found[name]
        gt = cv2.imread(str(root / "mask" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        yield name, read_image(root / "t0" / f"{name}.jpg"), read_image(root / "t1" / f"{name}.jpg"), gt


def pooled(confusions: list, keep) -> float:
    return scores(sum(c for i, c in enumerate(confusions) if keep(i)))["F1"]


def chosen(by_candidate: dict, keep) -> str:
    """The candidate with the best pooled F1 on the pairs ``keep(i)`` selects."""
    return max(by_candidate, key=lambda k: pooled(by_candidate[k], keep))


def main(roots: list[Path], candidates: list[str], results: harness.Results):
    pairs = list(load_pairs(roots))
    numbers = [int(name) for name, *_ in pairs]

    def tuning(i):
        return numbers[i] % 2 == 0

    def held(i):
        return numbers[i] % 2 == 1

    def everywhere(i):
        return True
    print(f"{len(pairs)} pairs from {', '.join(map(str, roots))}: tuning on the {sum(map(tuning, range(len(pairs))))} "
          f"even, held out the {sum(map(held, range(len(pairs))))} odd\n")
    extractor = SiftExtractor()

    def run(options, swap=False):
        masks, confusions, seconds = [], [], 0.0
        for _, a, b, gt in pairs:
            started = time.perf_counter()
            mask = compare_images(*((b, a) if swap else (a, b)), options, align="identity", extractor=extractor).mask
            seconds += time.perf_counter() - started
            masks.append(mask)
            confusions.append(confusion(gt, mask))
        return masks, confusions, seconds / len(pairs)

    columns = [("F1", "F1", "{:.3f}"), ("precision", "precision", "{:.3f}"), ("recall", "recall", "{:.3f}"),
               ("F1_tuning", "F1 tuning pairs", "{:.3f}"), ("F1_held", "F1 held-out pairs", "{:.3f}"),
               ("median_pair", "median pair F1", "{:.3f}")]
    methods = results.table("methods", [("method", "method", "{}")] + columns + [("s_per_pair", "s/pair", "{:.2f}")])

    def add(table, key, label, confusions, seconds=None):
        s = scores(sum(confusions))
        table.add(**{key: label}, F1=s["F1"], precision=s["precision"], recall=s["recall"],
                  F1_tuning=pooled(confusions, tuning), F1_held=pooled(confusions, held),
                  median_pair=float(np.median([scores(c)["F1"] for c in confusions])), s_per_pair=seconds)

    by_candidate, candidate_seconds, default_masks = {}, {}, None
    for label in candidates:
        masks, confusions, seconds = run(compare_options(**CANDIDATES[label]))
        by_candidate[label], candidate_seconds[label] = confusions, seconds
        if label == "default":
            default_masks = masks
            add(methods, "method", "compare (default)", confusions, seconds)
    _, confusions, seconds = run(compare_options(match="detected"))
    add(methods, "method", "compare --match detected (the paper's nearest detected keypoint test)", confusions,
        seconds)
    if "issue 24's default (own votes, density 0.5, search 4 px)" in by_candidate:
        add(methods, "method", "compare before issue 36 (issue 24's default)",
            by_candidate["issue 24's default (own votes, density 0.5, search 4 px)"])
    differences = [image_difference(a, b) for _, a, b, _ in pairs]
    by_threshold = {t: [confusion(gt, np.where(d > t, 255, 0).astype(np.uint8)) for d, (*_, gt) in
                        zip(differences, pairs)] for t in DIFF_THRESHOLDS}
    best_t = chosen(by_threshold, everywhere)
    add(methods, "method", f"image differencing, threshold {best_t:g} tuned on these pairs", by_threshold[best_t])
    add(methods, "method", "every pixel changed", [confusion(gt, np.full_like(gt, 255)) for *_, gt in pairs])

    table = results.table("candidates", [("candidate", "candidate", "{}")] + columns
                          + [("s_per_pair", "s/pair", "{:.2f}")])
    for label, confusions in by_candidate.items():
        add(table, "candidate", label, confusions, candidate_seconds[label])

    held_out = results.table("held_out", [("protocol", "protocol", "{}"), ("chosen", "chosen", "{}"),
                                          ("F1", "F1 on the pairs not tuned on", "{:.3f}")])
    pick = chosen(by_candidate, tuning)
    held_out.add(protocol="tuned on the even pairs, scored on the odd", chosen=pick,
                 F1=pooled(by_candidate[pick], held))
    picks, folded = [], []
    for fold in range(FOLDS):
        pick = chosen(by_candidate, lambda i: numbers[i] % FOLDS != fold)
        picks.append(pick)
        folded += [c for i, c in enumerate(by_candidate[pick]) if numbers[i] % FOLDS == fold]
    held_out.add(protocol=f"leave-some-out over all {len(pairs)} ({FOLDS} folds by number mod {FOLDS})",
                 chosen=" / ".join(picks), F1=scores(sum(folded))["F1"])
    t_pick = chosen(by_threshold, tuning)
    held_out.add(protocol="image differencing, threshold tuned on the even pairs, scored on the odd",
                 chosen=f"{t_pick:g}", F1=pooled(by_threshold[t_pick], held))

    if default_masks is not None:
        swapped_masks, swapped, _ = run(compare_options(), swap=True)
        agreement = [confusion(m, s) for m, s in zip(default_masks, swapped_masks)]
        swap = results.table("swap", [("order", "order", "{}"), ("F1", "F1", "{:.3f}"),
                                      ("agreement", "F1 of one order's mask against the other's (min over pairs)",
                                       "{}")])
        swap.add(order="t0 against t1", F1=scores(sum(by_candidate["default"]))["F1"], agreement="")
        swap.add(order="t1 against t0", F1=scores(sum(swapped))["F1"],
                 agreement=f"{scores(sum(agreement))['F1']:.3f} ({min(scores(c)['F1'] for c in agreement):.3f})")
    results.write()


if __name__ == "__main__":
    parser = harness.parser(__doc__)
    parser.add_argument("data", type=Path, nargs="*", metavar="DATA_DIR",
                        default=[harness.SHARED_DATA / "tsunami_dev", harness.SHARED_DATA / "tsunami_more"],
                        help="t0/, t1/ and mask/ of TSUNAMI pairs (default: ../shared/data/tsunami_dev and "
                             "tsunami_more)")
    parser.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES),
                        help="the settings tried (default: all; the default first)")
    args = harness.parse(parser)
    roots, args.data = args.data, [str(root) for root in args.data]  # as the results file records them
    main(roots, args.candidates, harness.Results(__file__, args))
