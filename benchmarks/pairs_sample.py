"""Pair selection on the sample streets: the paper's gates against co-visibility (issue 24).

    python benchmarks/pairs_sample.py [--seeds 0] [--presets default] [--max-pairs 10 3]
        [--work DIR] [--workers N]

For each preset and seed, builds the small street (kept in --work) and runs ``colmap-cd run``
on its query batch with label-map semantics, as the demo does, once per selection: the gates,
hybrid (the gates, co-visibility for the queries they leave without a pair) and co-visibility
alone with each ``--max-pairs`` (none: ``--max-pairs`` with no value). Prints pairs selected and aligned,
pair-mask F1 (map side, common area), master-mask F1 (full image), changed 3D points
precision / recall, and the time of the run and of its detect stage.
"""

import argparse
import shutil
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages.aggregate import master_mask_pair_counts
from colmap_cd.stages.pairs import PairOptions
from colmap_cd.tools.evaluate import evaluate_masks, evaluate_points
from colmap_cd.tools.run import BatchOptions, run_batch
from colmap_cd.tools.synth.build import SynthOptions, build_dataset


def street(work: Path, preset: str, seed: int, workers: int) -> Path:
    folder = work / f"{preset}_{seed}"
    if not (folder / "summary.json").is_file():
        build_dataset(folder, SynthOptions(seed=seed, preset=preset, num_workers=workers, progress=False,
                                           overwrite=True))
    return folder


def run_with(folder: Path, work: Path, label: str, pairs: dict, workers: int) -> dict:
    ws = Workspace.at(work / f"{folder.name}_{label}_ws")
    if ws.root.exists():
        shutil.rmtree(ws.root)
    shutil.copytree(folder / "map", ws.root)
    q, gt = folder / "queries", folder / "gt"
    config = work / f"{label}.toml"
    config.write_text("[pairs]\n" + "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in pairs.items()))
    started = time.perf_counter()
    run_batch(ws, BatchOptions(images=q / "images", poses=q / "poses.txt", intrinsics=q / "intrinsics.txt",
                               batch="sample", config=config, semantics=f"labels:{gt / 'semantics'}",
                               num_workers=workers, progress=False))
    seconds = time.perf_counter() - started
    with Store(ws.database, readonly=True) as s:
        status = [p.status for p in s.pairs()]
        detect = next(r for r in reversed(s.runs()) if r["stage"] == "detect" and r["status"] == "finished")
        masters = bool(master_mask_pair_counts(s))
    points = evaluate_points(ws, gt / "points3D_state.txt")["all"]
    return {"pairs": len(status), "aligned": status.count("detected"),
            "pair_f1": evaluate_masks(ws, gt / "change_masks").pooled["F1"],
            "master_f1": evaluate_masks(ws, gt / "change_masks", masks="master", region="full").pooled["F1"]
            if masters else float("nan"),
            "precision": points["precision"], "recall": points["recall"], "run_s": seconds,
            "detect_s": (datetime.fromisoformat(detect["finished_at"])
                         - datetime.fromisoformat(detect["started_at"])).total_seconds()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--presets", nargs="+", default=["default"])
    parser.add_argument("--max-pairs", type=int, nargs="*", default=[10, 3])
    parser.add_argument("--work", type=Path)
    parser.add_argument("--workers", type=int, default=0)
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="pairs_sample_"))
    work.mkdir(parents=True, exist_ok=True)
    settings = [("gates", {"selection": "gates"}), ("hybrid (default)", {"selection": "hybrid"})]
    settings += [(f"covisibility, max {n}", {"selection": "covisibility", "max_pairs": n}) for n in args.max_pairs]
    for _, options in settings:
        PairOptions(**options).check()
    print("| preset | seed | selection | pairs / aligned | pair F1 | master F1 | changed points P / R | run s | "
          "detect s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for preset in args.presets:
        for seed in args.seeds:
            folder = street(work, preset, seed, args.workers)
            for label, options in settings:
                name = label.split(" (")[0].replace(", max ", "").replace(" ", "")
                r = run_with(folder, work, name, options, args.workers)
                print(f"| {preset} | {seed} | {label} | {r['pairs']} / {r['aligned']} | {r['pair_f1']:.3f} | "
                      f"{r['master_f1']:.3f} | {r['precision']:.3f} / {r['recall']:.3f} | {r['run_s']:.0f} | "
                      f"{r['detect_s']:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
