"""QMCHANGE on the hard sample preset: the detector's parallax placement and same-structure test,
each on and off, on streets with shadows and phones' cameras, against the default preset.

    python benchmarks/hard_sample.py [--seeds 0 1 2] [--work DIR] [--num-workers N]

For each seed, builds (or reuses, under --work) the small street with ``--preset hard``, ingests
its queries, runs pairs and align once, then detect (label-map semantics) with each detector
configuration on a copy (the segmentations are cached once), and prints map-side pair-mask F1
pooled over the full image (CSNet's scoring: binarised at > 127, every pixel) and over the
common area, map-side precision and recall, and query-side F1. Seed 0 is the tuning seed.
"""

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import pycolmap

from colmap_cd import align, detect, pairs
from colmap_cd.evaluate import evaluate_masks
from colmap_cd.synth.build import SynthOptions, build_dataset
from colmap_cd.workspace import Workspace
from sample_workspace import ingested_workspace

CONFIGS = [
    ("before (no parallax, no same-structure test)", dict(parallax=False, structure_ncc=0.0)),
    ("same-structure test only (NCC >= 0.4)", dict(parallax=False)),
    ("parallax placement only", dict(structure_ncc=0.0)),
    ("both (default)", dict()),
]


def hard_street(work: Path, seed: int) -> Path:
    out = work / f"street_hard_s{seed}"
    if not (out / "summary.json").is_file():
        build_dataset(out, SynthOptions(seed=seed, size="small", preset="hard", progress=False, overwrite=True))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--work", type=Path, help="keep the streets here (default: a temporary folder)")
    parser.add_argument("--num-workers", type=int, default=0)
    args = parser.parse_args()
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    work = args.work or Path(tempfile.mkdtemp(prefix="colmap_cd_hard_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"small street, --preset hard, label-map semantics, {args.num_workers or 'all'} workers")
    print("| seed | aligned pairs | detector | map F1 full | map F1 common | map P / R full | query F1 full |")
    print("|---|---|---|---|---|---|---|")
    try:
        for seed in args.seeds:
            street = hard_street(work, seed)
            base = ingested_workspace(street, work / f"ws_hard_s{seed}")
            pairs.main(base, pairs.PairOptions())
            aligned = align.main(base, align.AlignOptions(num_workers=args.num_workers, progress=False))["aligned"]
            gt = street / "gt" / "change_masks"
            for label, kw in CONFIGS:
                ws = Workspace.at(work / f"ws_hard_s{seed}_detect")
                if ws.root.exists():
                    shutil.rmtree(ws.root)
                shutil.copytree(base.root, ws.root)
                detect.main(ws, detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}",
                                                     num_workers=args.num_workers, progress=False, **kw))
                full = evaluate_masks(ws, gt, region="full").pooled
                common = evaluate_masks(ws, gt, region="common").pooled
                query = evaluate_masks(ws, gt, side="query", region="full").pooled
                print(f"| {seed} | {aligned} | {label} | {full['F1']:.3f} | {common['F1']:.3f} | "
                      f"{full['precision']:.3f} / {full['recall']:.3f} | {query['F1']:.3f} |", flush=True)
                # The next configuration starts from the cached segmentations of this one.
                shutil.rmtree(base.root / "cd_cache", ignore_errors=True)
                shutil.copytree(ws.root / "cd_cache", base.root / "cd_cache")
            shutil.rmtree(base.root, ignore_errors=True)
            shutil.rmtree(work / f"ws_hard_s{seed}_detect", ignore_errors=True)
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    sys.exit(0)


if __name__ == "__main__":
    main()
