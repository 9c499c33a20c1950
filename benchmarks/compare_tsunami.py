"""`compare` on real street photo pairs against image differencing and marking every pixel changed.

    python benchmarks/compare_tsunami.py [DATA_DIR] [--results FILE.json]

DATA_DIR (default ../shared/data/tsunami_dev) holds t0/NAME.jpg, t1/NAME.jpg and mask/NAME.png
(255 = changed), the layout of the TSUNAMI subset of the Panoramic Change Detection dataset
(Sakurada and Okatani, BMVC 2015). The pairs are aligned already, so every method runs with
``--align identity`` and without semantics. Prints pooled and per-pair F1 of:
  - compare with the default options (guided descriptor test), and with the paper's detected-
    keypoint test instead (``--match detected``) and with both;
  - normalised image differencing (each grey image standardised, absolute difference, Gaussian
    blur), its threshold tuned on these same pairs (an upper bound for the baseline);
  - every pixel marked changed.
"""

import sys
import time
from pathlib import Path

import cv2
import harness
import numpy as np

from colmap_cd.kernel.metrics import confusion, scores
from colmap_cd.tools.compare import compare_images, compare_options, image_difference, read_image

DIFF_THRESHOLDS = np.round(np.arange(0.0, 2.01, 0.1), 2)


def load_pairs(root: Path):
    names = sorted(p.stem for p in (root / "t0").glob("*.jpg"))
    if not names:
        sys.exit(f"{root}: no t0/*.jpg")
    for name in names:
        gt = cv2.imread(str(root / "mask" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        yield name, read_image(root / "t0" / f"{name}.jpg"), read_image(root / "t1" / f"{name}.jpg"), gt


def main(root: Path, results: harness.Results):
    pairs = list(load_pairs(root))
    methods = {
        "compare (default: guided descriptor test)": compare_options(),
        "compare --guided-search 0 (detect's default)": compare_options(guided_search_px=0),
        "compare --match detected (the paper's nearest detected keypoint test)": compare_options(match="detected"),
        "compare --match both": compare_options(match="both"),
    }
    rows = []
    for label, options in methods.items():
        total, per_pair, seconds = np.zeros((2, 2), np.int64), [], 0.0
        for name, a, b, gt in pairs:
            t0 = time.perf_counter()
            mask = compare_images(a, b, options, align="identity").mask
            seconds += time.perf_counter() - t0
            c = confusion(gt, mask)
            total += c
            per_pair.append(scores(c)["F1"])
        rows.append((label, scores(total), per_pair, seconds / len(pairs)))
    diffs = [image_difference(a, b) for _, a, b, _ in pairs]
    best = None
    for t in DIFF_THRESHOLDS:
        cs = [confusion(gt, np.where(d > t, 255, 0).astype(np.uint8)) for d, (_, _, _, gt) in zip(diffs, pairs)]
        s = scores(sum(cs))
        if best is None or s["F1"] > best[1]["F1"]:
            best = (t, s, [scores(c)["F1"] for c in cs])
    t, s, per_pair = best
    rows.append((f"image differencing, threshold {t:g} tuned on these pairs", s, per_pair, None))
    cs = [confusion(gt, np.full_like(gt, 255)) for _, _, _, gt in pairs]
    rows.append(("every pixel changed", scores(sum(cs)), [scores(c)["F1"] for c in cs], None))

    print(f"{len(pairs)} pairs from {root}, pooled over pairs\n")
    table = results.table("methods", [
        ("method", "method", "{}"), ("F1", "F1", "{:.3f}"), ("precision", "precision", "{:.3f}"),
        ("recall", "recall", "{:.3f}"), ("F1_per_pair", "F1 per pair", "{}"), ("s_per_pair", "s/pair", "{:.2f}")])
    for label, s, per_pair, sec in rows:
        table.add(method=label, F1=s["F1"], precision=s["precision"], recall=s["recall"],
                  F1_per_pair=" / ".join(f"{f:.3f}" for f in per_pair), s_per_pair=sec)
    results.write()


if __name__ == "__main__":
    parser = harness.parser(__doc__)
    parser.add_argument("data", type=Path, nargs="?", default=harness.SHARED_DATA / "tsunami_dev", metavar="DATA_DIR",
                        help="t0/, t1/ and mask/ of TSUNAMI pairs (default: ../shared/data/tsunami_dev)")
    args = harness.parse(parser)
    main(args.data, harness.Results(__file__, args))
