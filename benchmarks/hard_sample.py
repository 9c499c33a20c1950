"""QMCHANGE on the hard sample preset: the detector before this work, its parallax placement and
same-structure test, the keypoints hidden by the other image's occluders, the segments' votes,
and the geometric semantics against label maps and none, on streets with shadows and phones'
cameras (``--preset default`` runs the same rows on the default street).

    python benchmarks/hard_sample.py [--seeds 0 1 2] [--preset hard|default] [--rows 6,8] [--work DIR]
        [--workers N]

For each seed, builds (or reuses, under --work) the small street with ``--preset hard``, ingests
its queries, runs pairs and align once, then detect (label-map semantics unless the row says
otherwise) with each detector configuration on a copy (the segmentations are cached once), and
prints map-side pair-mask F1 pooled over the full image (CSNet's scoring: binarised at > 127,
every pixel) and over the common area, map-side precision and recall, and query-side F1. Seed 0
is the tuning seed. The results go to benchmarks/results/hard_sample_<preset>.json.
"""

import shutil
import sys

import harness

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import detect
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
    parser = harness.parser(__doc__, seeds=(0, 1, 2))
    parser.add_argument("--preset", choices=("hard", "default"), default="hard", help="the street (default: hard)")
    parser.add_argument("--rows", help="only these rows of the table, 1-based, e.g. 6,8,9 (default: all)")
    args = harness.parse(parser)
    if args.results is None:
        args.results = harness.RESULTS / f"hard_sample_{args.preset}.json"
    results = harness.Results(__file__, args)
    try:
        configs = [CONFIGS[int(i) - 1] for i in args.rows.split(",")] if args.rows else CONFIGS
    except (ValueError, IndexError):
        parser.error(f"--rows: comma-separated numbers from 1 to {len(CONFIGS)}, got {args.rows!r}")
    print(f"small street, --preset {args.preset}, label-map semantics, {args.workers or 'all'} workers")
    table = results.table("detectors", [
        ("seed", "seed", "{}"), ("aligned", "aligned pairs", "{}"), ("detector", "detector", "{}"),
        ("map_F1_full", "map F1 full", "{:.3f}"), ("map_F1_common", "map F1 common", "{:.3f}"),
        ("map_PR_full", "map P / R full", "{:.3f} / {:.3f}"), ("query_F1_full", "query F1 full", "{:.3f}")])
    with harness.work_folder(args.work, "colmap_cd_hard_") as work:
        for seed in args.seeds:
            street = harness.sample_street(work / f"street_{args.preset}_s{seed}", seed=seed, preset=args.preset)
            shutil.rmtree(work / f"ws_{args.preset}_s{seed}", ignore_errors=True)
            base = harness.sample_workspace(work / f"ws_{args.preset}_s{seed}", street, ("pairs", "align"),
                                            num_workers=args.workers)
            with Store(base.database, readonly=True) as s:
                aligned = len(s.pairs("aligned"))
            gt = street / "gt" / "change_masks"
            for label, kw in configs:
                ws = Workspace.at(work / f"ws_{args.preset}_s{seed}_detect")
                if ws.root.exists():
                    shutil.rmtree(ws.root)
                shutil.copytree(base.root, ws.root)
                detect.main(ws, detect.DetectOptions(**{"semantics": f"labels:{street / 'gt' / 'semantics'}",
                                                        "num_workers": args.workers, "progress": False, **kw}))
                full = evaluate_masks(ws, gt, region="full").pooled
                common = evaluate_masks(ws, gt, region="common").pooled
                query = evaluate_masks(ws, gt, side="query", region="full").pooled
                table.add(seed=seed, aligned=aligned, detector=label, map_F1_full=full["F1"],
                          map_F1_common=common["F1"], map_PR_full=(full["precision"], full["recall"]),
                          query_F1_full=query["F1"])
                # The next configuration starts from the cached segmentations of this one.
                shutil.rmtree(base.root / "cd_cache", ignore_errors=True)
                shutil.copytree(ws.root / "cd_cache", base.root / "cd_cache")
            shutil.rmtree(base.root, ignore_errors=True)
            shutil.rmtree(work / f"ws_{args.preset}_s{seed}_detect", ignore_errors=True)
    results.write()
    sys.exit(0)


if __name__ == "__main__":
    main()
