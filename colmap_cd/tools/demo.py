"""colmap-cd demo: the whole mission on the synthetic sample street.

Builds the small street (seed 0) into OUT unless it is there already, runs ``colmap-cd run`` on
its query batch (label-map semantics, export and re-mapping included), scores pair masks, master
masks and changed 3D points against the street's ground truth, localises the street's held-out
images against the original, the filtered and the re-mapped map, and writes the HTML report to
OUT/report. A second demo on the same folder reuses what the first one did.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.options import Options, option, option_of, progress_option, workers_option
from colmap_cd.tools.evaluate import evaluate_masks, evaluate_points
from colmap_cd.tools.localize import LocalizeOptions, evaluate_localization, localize
from colmap_cd.tools.report import ReportOptions, write_report
from colmap_cd.tools.run import BatchOptions, run_batch
from colmap_cd.tools.synth.build import SynthOptions, build_dataset

log = logging.getLogger(__name__)

#: Maps the held-out images are localised against: label -> folder under OUT/map.
MAPS = {"original": "sparse/0", "filtered": "filtered", "re-mapped": "merged"}


@dataclass
class DemoOptions(Options):
    output: Path = option(Path("sample_reconstructions/street_small"), "the sample street's folder, built when "
                          "missing", positional=True, metavar="DIR")
    config: Path | None = option_of(BatchOptions, "config")
    num_workers: int = workers_option()
    progress: bool = progress_option()


def run_demo(options: DemoOptions) -> dict:
    """Run the demo in ``options.output``; returns {"report", "seconds", "batch", "metrics",
    "localization"} (metrics' master_masks_F1 is None when the batch formed no master mask)."""
    started = time.perf_counter()
    out, num_workers, progress = Path(options.output), options.num_workers, options.progress
    if not (out / "summary.json").is_file():
        log.info("building the sample street in %s", out)
        build_dataset(out, SynthOptions(seed=0, size="small", num_workers=num_workers, progress=progress))
    ws = Workspace.at(out / "map")
    init_workspace(ws)
    queries, gt = out / "queries", out / "gt"
    batch = run_batch(ws, BatchOptions(
        images=queries / "images", poses=queries / "poses.txt", intrinsics=queries / "intrinsics.txt",
        batch="demo", config=options.config, semantics=f"labels:{gt / 'semantics'}", export=ws.root / MAPS["filtered"],
        remap=ws.root / MAPS["re-mapped"], overwrite=True, num_workers=num_workers, progress=progress))
    metrics = {
        "pair_masks_map_F1": evaluate_masks(ws, gt / "change_masks").pooled["F1"],
        "master_masks_F1": (evaluate_masks(ws, gt / "change_masks", masks="master", region="full").pooled["F1"]
                            if batch["summary"]["master_masks"] else None),
        "changed_points": evaluate_points(ws, gt / "points3D_state.txt")["all"],
    }
    loc = out / "localization"
    localization, results = {}, []
    for label, folder in MAPS.items():
        poses = loc / f"results_{folder.replace('/', '_')}.txt"
        localize(ws.root / folder, ws.database, loc / "images", loc / "intrinsics.txt", poses,
                 LocalizeOptions(num_workers=num_workers, progress=progress))
        localization[label] = evaluate_localization(poses, loc / "poses_true.txt")
        results.append(f"{label}={poses}")
    report = write_report(ws, ReportOptions(out=out / "report", gt=gt, localization=tuple(results),
                                            localization_gt=loc / "poses_true.txt", overwrite=True,
                                            progress=progress))
    return {"report": report["index"], "seconds": time.perf_counter() - started, "batch": batch,
            "metrics": metrics, "localization": localization}
