"""One command for a batch of queries (``colmap-cd run``): ingest, then every stage in order.

queries add → pairs → align → detect → aggregate → describe → propagate [→ export] [→ remap]
(the order of ``registry.STAGES``). A workspace without cd_ tables is initialised first. Each
stage skips the work already done, so a second batch adds to the evidence of the first and a
re-run does nothing. Options come from the stages' dataclasses (the paper's values), then a
TOML file (``--config``: a table per stage, keys as the stage's flags without the dashes, e.g.
``[align] min-inliers = 80``), then the command's own flags. What each stage ran with is
recorded in cd_runs (``colmap-cd runs WS``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from colmap_cd import registry
from colmap_cd.colmap.outputs import check_output_folder
from colmap_cd.colmap.workspace import Workspace, init_workspace, workspace_lock
from colmap_cd.config import read_config, stage_options
from colmap_cd.db.store import Store
from colmap_cd.kernel.preload import preload_in_background
from colmap_cd.options import ExecutorOptions, Options, json_option, option, option_of
from colmap_cd.stages.queries import QueryBatchOptions, add_queries, check_extraction

log = logging.getLogger(__name__)




@dataclass
class BatchOptions(ExecutorOptions):
    images: Path = option_of(QueryBatchOptions, "images")
    poses: Path = option_of(QueryBatchOptions, "poses")
    intrinsics: Path | None = option_of(QueryBatchOptions, "intrinsics")
    batch: str | None = option_of(QueryBatchOptions, "batch")
    num_threads: int = option_of(QueryBatchOptions, "num_threads")
    extraction_memory_gb: float = option_of(QueryBatchOptions, "extraction_memory_gb")
    config: Path | None = option(None, "stage options, a table per stage with the flags as keys: [align] "
                                 "min-inliers = 80", metavar="FILE.toml")
    semantics: str | None = option(None, "detect's semantic backend (overrides [detect] semantics): none, geometry, "
                                   "labels:DIR or torchscript:PATH", metavar="BACKEND")
    export: Path | None = option(None, "also export the filtered model to this folder", metavar="OUT")
    remap: Path | None = option(None, "also re-map the changed areas into this model folder", metavar="OUT")
    overwrite: bool = option(False, "replace existing --export and --remap folders")

    def check(self) -> None:
        check_extraction(self)


@dataclass
class RunsOptions(Options):
    json: bool = json_option()


def run_batch(ws: Workspace, options: BatchOptions, before_stage=None) -> dict:
    """Ingest the batch and run every stage; returns {"batch", "stages": {stage: (counts,
    seconds)}, "summary": {...}}. Options are all built (and checked) before any work.
    before_stage(name): called before each stage after the ingestion (watch stops there)."""
    with workspace_lock(ws):
        return _run_batch(ws, options, before_stage)


def _run_batch(ws: Workspace, options: BatchOptions, before_stage=None) -> dict:
    config = read_config(options.config) if options.config else {}
    executor = {"num_workers": options.num_workers, "executor": options.executor, "scheduler": options.scheduler}
    asked = {"export": options.export, "remap": options.remap}
    order = [s for s in registry.STAGES if s.in_run == "always" or (s.in_run == "asked" and asked.get(s.name))]
    overrides = {s.name: {"progress": options.progress, **(executor if s.parallel else {})} for s in order}
    if options.semantics:
        overrides["detect"]["semantics"] = options.semantics
    for name, out in asked.items():
        if out:
            overrides[name].update(output=str(out), overwrite=options.overwrite)
    built = {s.name: stage_options(s.name, config, overrides[s.name]) for s in order}
    for out in asked.values():  # before any work, not after every stage
        if out:
            check_output_folder(out, options.overwrite)

    ingest = QueryBatchOptions(options.images, options.poses, options.intrinsics, options.batch,
                               num_threads=options.num_threads, extraction_memory_gb=options.extraction_memory_gb,
                               progress=options.progress, **executor)
    stages = {}
    with Store(ws.database, readonly=True) as s:
        initialised = s.schema_version() is not None
    if not initialised:
        started = time.perf_counter()
        summary = init_workspace(ws)
        log.info("%s: no cd_ tables yet: initialised the workspace (%d map images, %d 3D points)",
                 ws.root, summary["map_images"], summary["points3D"])
        stages["init"] = ({"map_images": summary["map_images"]}, time.perf_counter() - started)
    if options.executor == "local":  # the stages' pool workers, forked from this process, inherit it
        preload_in_background()
    started = time.perf_counter()
    result = add_queries(ws, ingest)
    stages["queries add"] = ({"added": len(result.added), "skipped": len(result.skipped)},
                             time.perf_counter() - started)
    for s in order:
        if before_stage is not None:
            before_stage(s.name)
        started = time.perf_counter()
        counts = s.main(ws, built[s.name])
        stages[s.name] = (counts, time.perf_counter() - started)
    changes = {"points_changed": 0, "points_changed_direct": 0, "points_changed_indirect": 0, "significant_images": 0}
    if "evidence" in stages:
        counts = stages["evidence"][0]
        if counts.get("skipped"):  # nothing changed: the recorded results hold the figures
            from colmap_cd.stages.evidence import summarise_changes
            counts = summarise_changes(ws)["summary"]
        changes = {k: counts[k] for k in changes}
    with Store(ws.database, readonly=True) as store:
        pairs = store.pairs()
        status = [p.status for p in pairs]
        masters = store.count_rows("cd_master_masks")
        num_queries = len(store.query_image_ids())
        ids = store.image_ids_by_name()
        batch_ids = {ids[name] for name in result.added + result.skipped if name in ids}
    aligned = ("aligned", "detected")
    summary = {"batch": result.batch, "queries": num_queries,
               "queries_in_batch": len(result.added) + len(result.skipped), "pairs": len(status),
               "aligned": sum(st in aligned for st in status),
               "aligned_in_batch": sum(p.status in aligned for p in pairs if p.query_image_id in batch_ids),
               "masks": sum(st == "detected" for st in status), "master_masks": masters,
               "points_changed": changes["points_changed"],
               "points_changed_direct": changes["points_changed_direct"],
               "points_changed_indirect": changes["points_changed_indirect"],
               "significant_images": changes["significant_images"]}
    return {"batch": result.batch, "stages": stages, "summary": summary}
