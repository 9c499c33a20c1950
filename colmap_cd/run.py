"""One command for a batch of queries (``colmap-cd run``): ingest, then every stage in order.

queries add → pairs → align → detect → aggregate → describe → propagate [→ export] [→ remap].
Each stage skips the work already done, so a second batch adds to the evidence of the first
and a re-run does nothing. Options come from the stages' dataclasses (the paper's values), then
a TOML file (``--config``: a table per stage, keys as the dataclass fields, e.g.
``[align] min_inliers = 80``), then the command's own flags. What each stage ran with is
recorded in cd_runs (``colmap-cd runs WS``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import aggregate, align, detect, pairs, propagate, remap, retrieval, update
from .errors import InputError
from .queries import QueryBatchOptions, add_queries
from .store import Store
from .workspace import Workspace, workspace_lock

log = logging.getLogger(__name__)

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

#: The stages ``run`` runs, in order, with their options classes.
STAGES = {
    "pairs": (pairs.main, pairs.PairOptions),
    "align": (align.main, align.AlignOptions),
    "detect": (detect.main, detect.DetectOptions),
    "aggregate": (aggregate.main, aggregate.AggregateOptions),
    "describe": (retrieval.main, retrieval.DescribeOptions),
    "propagate": (propagate.main, propagate.PropagateOptions),
    "export": (update.main, update.ExportOptions),
    "remap": (remap.main, remap.RemapOptions),
}
RUNTIME_KEYS = {"num_workers", "executor", "scheduler", "progress"}  # set by the command
PARALLEL_STAGES = ("align", "detect", "aggregate", "describe")  # the stages whose work units run on workers


@dataclass
class BatchOptions:
    images: Path
    poses: Path
    intrinsics: Path | None = None
    batch: str | None = None
    config: Path | None = None
    semantics: str | None = None  # overrides [detect] semantics
    export: Path | None = None
    remap: Path | None = None
    num_workers: int = 0
    executor: str = "local"  # or "dask", with scheduler: the executor of PARALLEL_STAGES
    scheduler: str = ""
    progress: bool = True
    stage_options: dict = field(default_factory=dict)  # filled from the config


def read_config(path: Path) -> dict[str, dict]:
    """{stage: {field: value}} from a TOML file; unknown tables or keys are an InputError
    naming them."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such config file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid TOML ({e})") from None
    for stage, table in data.items():
        if stage not in STAGES:
            raise InputError(f"{path}: unknown table [{stage}] (one of {', '.join(STAGES)})")
        if not isinstance(table, dict):
            raise InputError(f"{path}: [{stage}] must be a table of options")
        known = {f.name for f in dataclasses.fields(STAGES[stage][1])} - RUNTIME_KEYS
        unknown = sorted(set(table) - known)
        if unknown:
            raise InputError(f"{path}: [{stage}] has unknown option {unknown[0]!r} (known: {', '.join(sorted(known))})")
    return data


def stage_options(stage: str, config: dict, overrides: dict) -> object:
    """The options of one stage: dataclass defaults < config table < overrides."""
    cls = STAGES[stage][1]
    values = {**config.get(stage, {}), **overrides}
    if "excluded_classes" in values:
        values["excluded_classes"] = tuple(values["excluded_classes"])
    try:
        return cls(**values)
    except TypeError as e:
        raise InputError(f"[{stage}]: {e}") from None


def _has_master_masks(ws: Workspace) -> bool:
    with Store(ws.database, readonly=True) as s:
        return bool(s.master_mask_pair_counts())


def run_batch(ws: Workspace, options: BatchOptions) -> dict:
    """Ingest the batch and run every stage; returns {"batch", "stages": {stage: (counts,
    seconds)}, "summary": {...}}. Options are all built (and checked) before any work."""
    with workspace_lock(ws):
        return _run_batch(ws, options)


def _run_batch(ws: Workspace, options: BatchOptions) -> dict:
    config = read_config(options.config) if options.config else {}
    executor = {"num_workers": options.num_workers, "executor": options.executor, "scheduler": options.scheduler}
    overrides = {stage: {"progress": options.progress, **(executor if stage in PARALLEL_STAGES else {})}
                 for stage in STAGES}
    if options.semantics:
        overrides["detect"]["semantics"] = options.semantics
    order = ["pairs", "align", "detect", "aggregate", "describe", "propagate"]
    if options.export:
        order.append("export")
        overrides["export"].update(output=str(options.export), overwrite=True)
    if options.remap:
        order.append("remap")
        overrides["remap"].update(output=str(options.remap), overwrite=True)
    built = {stage: stage_options(stage, config, overrides[stage]) for stage in order}

    stages = {}
    started = time.perf_counter()
    result = add_queries(ws, QueryBatchOptions(options.images, options.poses, options.intrinsics, options.batch,
                                               progress=options.progress))
    stages["queries add"] = ({"added": len(result.added), "skipped": len(result.skipped)},
                             time.perf_counter() - started)
    for stage in order:
        if stage == "propagate" and not _has_master_masks(ws):
            log.warning("no map image has %d detected pairs yet, so there are no master masks: propagate%s "
                        "wait for more batches", built["aggregate"].min_pairs,
                        ", export and remap" if len(order) > order.index(stage) + 1 else "")
            break
        started = time.perf_counter()
        counts = STAGES[stage][0](ws, built[stage])
        stages[stage] = (counts, time.perf_counter() - started)
    empty = {"points_changed_direct": 0, "points_changed_indirect": 0, "significant_images": 0}
    changes = propagate.summarise_changes(ws)["summary"] if "propagate" in stages else empty
    with Store(ws.database, readonly=True) as s:
        status = [p[5] for p in s.pairs()]
        masters = len(s.master_mask_pair_counts())
        num_queries = len(s.query_image_ids())
    summary = {"batch": result.batch, "queries": num_queries, "pairs": len(status),
               "aligned": sum(st in ("aligned", "detected") for st in status),
               "masks": sum(st == "detected" for st in status), "master_masks": masters,
               "points_changed_direct": changes["points_changed_direct"],
               "points_changed_indirect": changes["points_changed_indirect"],
               "significant_images": changes["significant_images"]}
    return {"batch": result.batch, "stages": stages, "summary": summary}

