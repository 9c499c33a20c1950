"""Pair selection on the sample streets: the paper's gates against co-visibility (issue 24).

    python benchmarks/pairs_sample.py [--seeds 0] [--presets default] [--max-pairs 10 3]
        [--work DIR] [--workers N]

For each preset and seed, builds the small street (kept in --work) and runs ``colmap-cd run``
on its query batch with label-map semantics, as the demo does, once per selection: the gates,
hybrid (the gates, co-visibility for the queries they leave without a pair) and co-visibility
alone with each ``--max-pairs`` (none: ``--max-pairs`` with no value). Prints pairs selected and
aligned, pair-mask F1 (map side, common area), master-mask F1 (full image), changed 3D points
precision / recall, and the time of the run and of its detect stage.
"""

import shutil
import sys
import time
from datetime import datetime
from pathlib import Path

import harness

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages.aggregate import master_mask_pair_counts
from colmap_cd.stages.pairs import PairOptions
from colmap_cd.tools.evaluate import evaluate_masks, evaluate_points
from colmap_cd.tools.run import BatchOptions, run_batch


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
    parser = harness.parser(__doc__, seeds=(0,))
    parser.add_argument("--presets", nargs="+", default=["default"], help="the streets' presets (default: default)")
    parser.add_argument("--max-pairs", type=int, nargs="*", default=[10, 3], metavar="N",
                        help="co-visibility's --max-pairs (default: 10 3)")
    return harness.main(__file__, parser, run)


def run(args, work: Path, results: harness.Results) -> None:
    settings = [("gates", {"selection": "gates"}), ("hybrid (default)", {"selection": "hybrid"})]
    settings += [(f"covisibility, max {n}", {"selection": "covisibility", "max_pairs": n}) for n in args.max_pairs]
    for _, options in settings:
        PairOptions(**options).check()
    table = results.table("selections", [
        ("preset", "preset", "{}"), ("seed", "seed", "{}"), ("selection", "selection", "{}"),
        ("pairs", "pairs / aligned", "{} / {}"), ("pair_F1", "pair F1", "{:.3f}"), ("master_F1", "master F1", "{:.3f}"),
        ("PR", "changed points P / R", "{:.3f} / {:.3f}"), ("run_s", "run s", "{:.0f}"),
        ("detect_s", "detect s", "{:.0f}")])
    for preset in args.presets:
        for seed in args.seeds:
            folder = harness.sample_street(work / f"{preset}_{seed}", seed=seed, preset=preset,
                                           num_workers=args.workers)
            for label, options in settings:
                name = label.split(" (")[0].replace(", max ", "").replace(" ", "")
                r = run_with(folder, work, name, options, args.workers)
                table.add(preset=preset, seed=seed, selection=label, pairs=(r["pairs"], r["aligned"]),
                          pair_F1=r["pair_f1"], master_F1=r["master_f1"], PR=(r["precision"], r["recall"]),
                          run_s=r["run_s"], detect_s=r["detect_s"])


if __name__ == "__main__":
    sys.exit(main())
