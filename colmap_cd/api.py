"""colmap_cd's Python API: one function per command, taking paths and the command's options
object (the dataclasses the command line fills, with the paper's values by default) and
returning what the command prints, as data. Errors are the command line's: an ``InputError``
(exit status 2 there) names the file, line or flag; ``StorageError`` a database that cannot take
writes; ``WorkerDiedError`` (exit status 3) a worker process that died in the middle of the work.

    from colmap_cd import api

    api.init("/data/office")
    api.add_queries("/data/office", api.QueryBatchOptions("/data/q/images", "/data/q/poses.txt",
                                                          batch="monday"))
    for stage in ("pairs", "align", "detect", "aggregate", "describe", "propagate", "evidence"):
        print(stage, getattr(api, stage)("/data/office"))
    api.export("/data/office", api.ExportOptions(output="/data/office/filtered"))

A workspace is a path (``WS/database.db``, ``WS/images``, ``WS/sparse/0``, as COLMAP lays it out) or
a ``Workspace`` (``api.Workspace.at(WS, database, image_path, sparse)`` for other layouts).
Importing this module loads no stage: each function imports what it runs, and the options
classes load when first named (``api.AlignOptions``). docs/api.md lists the functions.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # loaded on first use by __getattr__ below
    from colmap_cd.colmap.workspace import InitOptions, Workspace
    from colmap_cd.errors import InputError, StorageError, WorkerDiedError
    from colmap_cd.stages.aggregate import AggregateOptions
    from colmap_cd.stages.align import AlignOptions
    from colmap_cd.stages.describe import DescribeOptions
    from colmap_cd.stages.detect import DetectOptions
    from colmap_cd.stages.evidence import ChangesOptions, EvidenceOptions
    from colmap_cd.stages.export import ExportOptions
    from colmap_cd.stages.pairs import PairOptions
    from colmap_cd.stages.propagate import PropagateOptions
    from colmap_cd.stages.queries import QueryBatchOptions
    from colmap_cd.stages.remap import RemapOptions
    from colmap_cd.tools.compare import CompareOptions
    from colmap_cd.tools.demo import DemoOptions
    from colmap_cd.tools.evaluate import EvaluateMasksOptions
    from colmap_cd.tools.localize import LocalizeInputs, LocalizeOptions
    from colmap_cd.tools.releases import ReleaseOptions
    from colmap_cd.tools.report import ReportOptions
    from colmap_cd.tools.run import BatchOptions, RunsOptions
    from colmap_cd.tools.synth.build import SynthOptions
    from colmap_cd.tools.watch import WatchOptions

__all__ = [
    # the workspace and its map
    "Workspace", "init", "status", "add_queries",
    # the stages
    "pairs", "align", "detect", "aggregate", "describe", "propagate", "evidence", "export", "remap",
    # around the stages
    "run", "runs", "changes", "watch", "release", "versions", "diff", "checkout", "rollback",
    "localize", "evaluate_localization", "evaluate_masks", "evaluate_points", "compare", "report",
    "synth", "demo",
    # the options classes, as the commands' flags fill them
    "InitOptions", "QueryBatchOptions", "PairOptions", "AlignOptions", "DetectOptions", "AggregateOptions",
    "DescribeOptions", "PropagateOptions", "EvidenceOptions", "ExportOptions", "RemapOptions", "BatchOptions",
    "RunsOptions", "ChangesOptions", "WatchOptions", "ReleaseOptions", "LocalizeInputs", "LocalizeOptions",
    "EvaluateMasksOptions", "CompareOptions", "ReportOptions", "SynthOptions", "DemoOptions",
    # errors
    "InputError", "StorageError", "WorkerDiedError",
]

# name -> "module:attribute", loaded on first use.
_LAZY = {
    "Workspace": "colmap_cd.colmap.workspace:Workspace",
    "InitOptions": "colmap_cd.colmap.workspace:InitOptions",
    "QueryBatchOptions": "colmap_cd.stages.queries:QueryBatchOptions",
    "PairOptions": "colmap_cd.stages.pairs:PairOptions",
    "AlignOptions": "colmap_cd.stages.align:AlignOptions",
    "DetectOptions": "colmap_cd.stages.detect:DetectOptions",
    "AggregateOptions": "colmap_cd.stages.aggregate:AggregateOptions",
    "DescribeOptions": "colmap_cd.stages.describe:DescribeOptions",
    "PropagateOptions": "colmap_cd.stages.propagate:PropagateOptions",
    "EvidenceOptions": "colmap_cd.stages.evidence:EvidenceOptions",
    "ExportOptions": "colmap_cd.stages.export:ExportOptions",
    "RemapOptions": "colmap_cd.stages.remap:RemapOptions",
    "BatchOptions": "colmap_cd.tools.run:BatchOptions",
    "RunsOptions": "colmap_cd.tools.run:RunsOptions",
    "ChangesOptions": "colmap_cd.stages.evidence:ChangesOptions",
    "WatchOptions": "colmap_cd.tools.watch:WatchOptions",
    "ReleaseOptions": "colmap_cd.tools.releases:ReleaseOptions",
    "LocalizeInputs": "colmap_cd.tools.localize:LocalizeInputs",
    "LocalizeOptions": "colmap_cd.tools.localize:LocalizeOptions",
    "EvaluateMasksOptions": "colmap_cd.tools.evaluate:EvaluateMasksOptions",
    "CompareOptions": "colmap_cd.tools.compare:CompareOptions",
    "ReportOptions": "colmap_cd.tools.report:ReportOptions",
    "SynthOptions": "colmap_cd.tools.synth.build:SynthOptions",
    "DemoOptions": "colmap_cd.tools.demo:DemoOptions",
    "InputError": "colmap_cd.errors:InputError",
    "StorageError": "colmap_cd.errors:StorageError",
    "WorkerDiedError": "colmap_cd.errors:WorkerDiedError",
}


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module, _, attribute = _LAZY[name].partition(":")
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def _ws(workspace: str | os.PathLike | Workspace) -> Workspace:
    from colmap_cd.colmap.workspace import Workspace
    return workspace if isinstance(workspace, Workspace) else Workspace.at(Path(workspace))


def _stage(name: str, workspace, options) -> dict:
    from colmap_cd import registry
    spec = registry.spec(name)
    return spec.main(_ws(workspace), options if options is not None else spec.options_class())


# --- the workspace ------------------------------------------------------------------------------

def init(workspace, options: InitOptions | None = None) -> dict:
    """``colmap-cd init``: validate the COLMAP workspace and create (or migrate) its cd_ tables;
    a no-op when done. Returns {"schema": created/migrated/current, "upgraded", "feature_agreement",
    ...} (colmap.workspace.init_workspace's summary)."""
    import json

    from colmap_cd.colmap.workspace import InitOptions, init_workspace
    from colmap_cd.errors import InputError
    options = options or InitOptions()
    extraction = None
    if options.extraction_options:
        path = Path(options.extraction_options)
        try:
            extraction = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError("no such file", path=path) from None
        except json.JSONDecodeError as e:
            raise InputError(f"not valid JSON ({e})", path=path) from None
    return init_workspace(_ws(workspace), extraction, upgrade=options.upgrade, sift_view=options.sift_view,
                          progress=options.progress, features=options.features)


def status(workspace) -> dict:
    """``colmap-cd status``: {"map_images", "query_images", "points3D", "tables": {cd_ table: rows}}."""
    from colmap_cd.colmap.workspace import open_workspace
    store, headers = open_workspace(_ws(workspace), readonly=True, full_model=False)
    try:
        return {"map_images": len(headers.images), "query_images": len(store.query_image_ids()),
                "points3D": headers.num_points3D, "tables": store.table_counts()}
    finally:
        store.close()


def add_queries(workspace, options: QueryBatchOptions) -> dict:
    """``colmap-cd queries add``: ingest a batch of query images with their VPS poses (SIFT as the
    map's). Returns {"batch", "added", "skipped", "inferred_cameras"} (image names)."""
    from dataclasses import asdict

    from colmap_cd.stages.queries import add_queries as add
    return asdict(add(_ws(workspace), options))


# --- the stages: each returns the counts it records in cd_runs ({"skipped": True} when nothing
# changed since its last run) ------------------------------------------------------------------

def pairs(workspace, options: PairOptions | None = None) -> dict:
    """``colmap-cd pairs``: QMGIPS, the query-map image pairs (or those of an hloc pairs file)."""
    return _stage("pairs", workspace, options)


def align(workspace, options: AlignOptions | None = None) -> dict:
    """``colmap-cd align``: QMALIGN, a homography per selected pair (or the reason it is rejected)."""
    return _stage("align", workspace, options)


def detect(workspace, options: DetectOptions | None = None) -> dict:
    """``colmap-cd detect``: QMCHANGE, the aligned pairs' change masks and keypoint votes."""
    return _stage("detect", workspace, options)


def aggregate(workspace, options: AggregateOptions | None = None) -> dict:
    """``colmap-cd aggregate``: master masks of the map images with enough detected pairs."""
    return _stage("aggregate", workspace, options)


def describe(workspace, options: DescribeOptions | None = None) -> dict:
    """``colmap-cd describe``: a global descriptor per map image (VLAD, or a TorchScript network)."""
    return _stage("describe", workspace, options)


def propagate(workspace, options: PropagateOptions | None = None) -> dict:
    """``colmap-cd propagate``: indirect change, from master images to similar map images."""
    return _stage("propagate", workspace, options)


def evidence(workspace, options: EvidenceOptions | None = None) -> dict:
    """``colmap-cd evidence``: every 3D point's state and confidence, fused from the votes."""
    return _stage("evidence", workspace, options)


def export(workspace, options: ExportOptions) -> dict:
    """``colmap-cd export``: the filtered model (without the changed points) in options.output."""
    return _stage("export", workspace, options)


def remap(workspace, options: RemapOptions) -> dict:
    """``colmap-cd remap``: the changed areas re-mapped by SfM and merged, in options.output."""
    return _stage("remap", workspace, options)


# --- around the stages --------------------------------------------------------------------------

def run(workspace, options: BatchOptions) -> dict:
    """``colmap-cd run``: one batch through every stage. Returns {"batch", "summary",
    "stages": {stage: (counts, seconds)}}."""
    from colmap_cd.tools.run import run_batch
    return run_batch(_ws(workspace), options)


def runs(workspace) -> list[dict]:
    """``colmap-cd runs``: the run log (cd_runs), oldest first."""
    from colmap_cd.colmap.workspace import open_workspace
    store, _ = open_workspace(_ws(workspace), readonly=True, full_model=False)
    try:
        return store.runs()
    finally:
        store.close()


def changes(workspace, options: ChangesOptions | None = None) -> dict:
    """``colmap-cd changes``: {"stale", "summary", "images", "points"}: the 3D points of
    options.state and the significantly changed map images; with ``format="ply"`` the points are
    also written to options.out."""
    from colmap_cd.stages.evidence import STATES, ChangesOptions, summarise_changes, write_states_ply
    options = options or ChangesOptions()
    states = STATES if options.state == "all" else (options.state,)
    result = summarise_changes(_ws(workspace), options.significant, states=states)
    if options.format == "ply":
        write_states_ply(options.out, result["points"])
    return result


def watch(workspace, inbox, options: WatchOptions | None = None, report=print) -> int:
    """``colmap-cd watch``: process the inbox's ready batches in order (with ``once``, those there
    now); ``report`` gets each line the command prints. Returns the batches processed."""
    from colmap_cd.tools.watch import WatchOptions
    from colmap_cd.tools.watch import watch as run_watch
    return run_watch(_ws(workspace), Path(inbox), options or WatchOptions(), report=report)


def release(workspace, options: ReleaseOptions | None = None) -> dict:
    """``colmap-cd release``: the next map version when the map changed ({"version", ...}), or
    {"nothing_changed": True, "current"}."""
    from colmap_cd.tools import releases
    return releases.main(_ws(workspace), options or releases.ReleaseOptions())


def versions(workspace) -> list[dict]:
    """``colmap-cd versions``: every map version with its status, counts and stored bytes."""
    from colmap_cd.tools import releases
    return releases.versions(_ws(workspace))


def diff(workspace, a: int, b: int) -> dict:
    """``colmap-cd diff``: {"points3D" / "images": {"removed", "added", "changed"}} from version a to b."""
    from colmap_cd.tools import releases
    return releases.diff(_ws(workspace), a, b)


def checkout(workspace, version: int, out, overwrite: bool = False, text: bool = False) -> dict | None:
    """``colmap-cd checkout``: version ``version`` as a model folder ``out``; its manifest (None
    for version 0, the workspace's model)."""
    from colmap_cd.tools import releases
    release = releases.checkout(_ws(workspace), version, Path(out), overwrite, text)
    return None if release is None else release.manifest


def rollback(workspace, version: int) -> list[int]:
    """``colmap-cd rollback``: make an older version current again; returns the versions withdrawn."""
    from colmap_cd.tools import releases
    return releases.rollback(_ws(workspace), version)


def localize(inputs: LocalizeInputs, options: LocalizeOptions | None = None) -> dict:
    """``colmap-cd localize``: the queries of inputs.intrinsics localised against inputs.model;
    poses to inputs.out (hloc's format) and its log beside. Returns the counts."""
    from colmap_cd.tools.localize import LocalizeOptions
    from colmap_cd.tools.localize import localize as run_localize
    return run_localize(inputs.model, inputs.database, inputs.images, inputs.intrinsics, inputs.out,
                        options or LocalizeOptions())


def evaluate_localization(poses, gt, names=None) -> dict:
    """``colmap-cd evaluate localization``: the paper's table of localised poses against true
    ones (hloc's format both); ``names``: only these queries (a set, or a file of names)."""
    from colmap_cd.tools.localize import evaluate_localization as evaluate
    if names is not None and not isinstance(names, (set, frozenset, list, tuple)):
        names = {line.split()[0] for line in Path(names).read_text().splitlines()
                 if line.strip() and not line.startswith("#")}
    return evaluate(Path(poses), Path(gt), None if names is None else set(names))


def evaluate_masks(workspace, options: EvaluateMasksOptions) -> dict:
    """``colmap-cd evaluate masks``: pair or master masks against ground-truth change masks
    (options.gt: a folder of PNGs or one holding change_masks/)."""
    from colmap_cd.errors import InputError
    from colmap_cd.tools.evaluate import evaluate_masks as evaluate
    from colmap_cd.tools.evaluate import ground_truth
    gt = ground_truth(options.gt).masks
    if gt is None:
        raise InputError("no change masks there (change_masks/ or *.png)", path=options.gt)
    return evaluate(_ws(workspace), gt, options.side, options.masks, options.region, options.per).as_dict()


def evaluate_points(workspace, gt) -> dict:
    """``colmap-cd evaluate points``: changed-point precision, recall and F1 by source, against a
    points3D_state.txt (or a folder holding one)."""
    from colmap_cd.errors import InputError
    from colmap_cd.tools.evaluate import evaluate_points as evaluate
    from colmap_cd.tools.evaluate import ground_truth
    path = ground_truth(Path(gt)).points
    if path is None:
        raise InputError("no points3D_state.txt there", path=gt)
    return evaluate(_ws(workspace), path)


def compare(options: CompareOptions, kernel: DetectOptions | None = None) -> dict:
    """``colmap-cd compare``: the change mask of options.image_a against options.image_b, written
    to options.out (and the overlay). Returns {"changed_fraction", "alignment", "num_inliers",
    "num_keypoints", "num_changed", "num_unchanged"} and, with options.gt, {"scores"}."""
    from colmap_cd.tools.compare import compare_files, compare_options
    return compare_files(options, kernel or compare_options())


def report(workspace, options: ReportOptions) -> dict:
    """``colmap-cd report``: the HTML report in options.out; {"index", "pairs", "masters", "pages"}."""
    from colmap_cd.tools.report import write_report
    return write_report(_ws(workspace), options)


def synth(out, options: SynthOptions | None = None) -> dict:
    """``colmap-cd synth``: a synthetic street with ground truth in ``out``; its summary."""
    from colmap_cd.tools.synth.build import SynthOptions, build_dataset
    return build_dataset(Path(out), options or SynthOptions())


def demo(options: DemoOptions | None = None) -> dict:
    """``colmap-cd demo``: the whole mission on the sample street; {"report", "seconds", "batch",
    "metrics", "localization"}."""
    from colmap_cd.tools.demo import DemoOptions, run_demo
    return run_demo(options or DemoOptions())
