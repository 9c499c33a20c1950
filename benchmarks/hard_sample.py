"""QMCHANGE on the hard sample preset: the detector before this work, its parallax placement and
same-structure test, the keypoints hidden by the other image's occluders, the segments' votes,
and the geometric semantics against label maps and none, on streets with shadows and phones'
cameras (``--preset default`` runs the same rows on the default street).

    python benchmarks/hard_sample.py [--seeds 0 1 2] [--preset hard|default] [--rows 6,8] [--work DIR] [--num-workers N]

For each seed, builds (or reuses, under --work) the small street with ``--preset hard``, ingests
its queries, runs pairs and align once, then detect (label-map semantics unless the row says
otherwise) with each detector configuration on a copy (the segmentations are cached once), and
prints map-side pair-mask F1 pooled over the full image (CSNet's scoring: binarised at > 127, every pixel) and over the
common area, map-side precision and recall, and query-side F1. Seed 0 is the tuning seed.
"""

import shutil
import sys

import cv2  # noqa: F401  (before pycolmap)
import pycolmap
from sample_workspace import built_street, ingested_workspace, seeds_parser, work_folder

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.stages import align, detect, pairs
from colmap_cd.tools.evaluate import evaluate_masks

# Rows before the half-octave guided descriptors pin guided_octave_shift=0 (their default then).
CONFIGS = [
    ("before (no parallax, no same-structure test, 4 px guided search, occluded keypoints judged, 6 votes)",
     dict(parallax=False, structure_ncc=0.0, guided_search_px=4.0, skip_occluded=False, min_segment_votes=6,
          guided_octave_shift=0.0)),
    ("parallax and same-structure test, occluded keypoints judged, 6 votes (the default before this work)",
     dict(skip_occluded=False, min_segment_votes=6, guided_octave_shift=0.0)),
    ("keypoints the other image's occluders hide ignored, 6 votes", dict(min_segment_votes=6, guided_octave_shift=0.0)),
    ("that, segments changed at 8 votes", dict(min_segment_votes=8, guided_octave_shift=0.0)),
    ("that, segments changed at 10 votes", dict(guided_octave_shift=0.0)),
    ("that, guided descriptors half an octave coarser (default)", dict()),
    ("default, segments changed above 0.8 of their votes (0.7)", dict(segment_change_ratio=0.8)),
    ("default, --semantics geometry", dict(semantics="geometry")),
    ("default, --semantics none", dict(semantics="none")),
]


def main():
    parser = seeds_parser(__doc__)
    parser.add_argument("--preset", choices=("hard", "default"), default="hard")
    parser.add_argument("--rows", help="only these rows of the table, 1-based, e.g. 6,8,9 (default: all)")
    args = parser.parse_args()
    try:
        configs = [CONFIGS[int(i) - 1] for i in args.rows.split(",")] if args.rows else CONFIGS
    except (ValueError, IndexError):
        parser.error(f"--rows: comma-separated numbers from 1 to {len(CONFIGS)}, got {args.rows!r}")
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    print(f"small street, --preset {args.preset}, label-map semantics, {args.num_workers or 'all'} workers")
    print("| seed | aligned pairs | detector | map F1 full | map F1 common | map P / R full | query F1 full |")
    print("|---|---|---|---|---|---|---|")
    with work_folder(args.work, "colmap_cd_hard_") as work:
        for seed in args.seeds:
            street = built_street(work, f"street_{args.preset}_s{seed}", seed=seed, preset=args.preset)
            base = ingested_workspace(street, work / f"ws_{args.preset}_s{seed}")
            pairs.main(base, pairs.PairOptions())
            aligned = align.main(base, align.AlignOptions(num_workers=args.num_workers, progress=False))["aligned"]
            gt = street / "gt" / "change_masks"
            for label, kw in configs:
                ws = Workspace.at(work / f"ws_{args.preset}_s{seed}_detect")
                if ws.root.exists():
                    shutil.rmtree(ws.root)
                shutil.copytree(base.root, ws.root)
                detect.main(ws, detect.DetectOptions(**{"semantics": f"labels:{street / 'gt' / 'semantics'}",
                                                        "num_workers": args.num_workers, "progress": False, **kw}))
                full = evaluate_masks(ws, gt, region="full").pooled
                common = evaluate_masks(ws, gt, region="common").pooled
                query = evaluate_masks(ws, gt, side="query", region="full").pooled
                print(f"| {seed} | {aligned} | {label} | {full['F1']:.3f} | {common['F1']:.3f} | "
                      f"{full['precision']:.3f} / {full['recall']:.3f} | {query['F1']:.3f} |", flush=True)
                # The next configuration starts from the cached segmentations of this one.
                shutil.rmtree(base.root / "cd_cache", ignore_errors=True)
                shutil.copytree(ws.root / "cd_cache", base.root / "cd_cache")
            shutil.rmtree(base.root, ignore_errors=True)
            shutil.rmtree(work / f"ws_{args.preset}_s{seed}_detect", ignore_errors=True)
    sys.exit(0)


if __name__ == "__main__":
    main()
