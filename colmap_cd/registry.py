"""The stages, each declared once: what ``run``, the command line, the TOML config, invalidation,
the "run X first" messages and the report's stage order are derived from.

A declaration names its module (``colmap_cd.stages.<module>``, holding ``main(ws, options)``, the
options class and ``summary(counts, options)``, the lines its command prints) instead of
importing it, so that the skeleton (``stage.py``) and the command line read the
dependencies without importing every stage and its libraries.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


@dataclass(frozen=True)
class StageSpec:
    """One stage of the pipeline.

    results: the result sets it writes (``store.RESULT_SETS``), cleared when its results are
    invalidated; resets: the status updates that send its work units back (``store.RESETS``);
    the first result set or reset counts the work units sent back. depends_on: the stages whose
    results its results are computed from (a new result there clears its results); requires:
    the stages whose results must exist before it runs. replaces: a run with other options
    computes beside the results and swaps them in when it commits; stages that only add
    (``pairs``) or write elsewhere (``export``, ``remap``) do not. in_run: ``always``, ``asked``
    (``run --export/--remap``) or ``never``.

    Stages whose work units run on the executor declare them: ``task(worker, unit)`` computes
    one unit in a worker, ``worker`` is the WorkerState class a worker builds once, and
    ``write(ctx, store, results)`` writes a batch of results (one transaction) in the main
    process; ``StageContext.map_units`` runs them. Whole-map stages (pairs, propagate, export,
    remap) compute and write in their body, in one transaction.
    """

    name: str
    module: str
    options: str  # the options class's name in the module
    summary: str  # one line for --help
    depends_on: tuple[str, ...] = ()
    requires: tuple[str, ...] = ()
    results: tuple[str, ...] = ()
    resets: tuple[str, ...] = ()
    unit: str = "item"  # what its work units are, for progress and counts
    parallel: bool = False  # its work units run on the executor (--workers, --executor dask)
    replaces: bool = True
    in_run: str = "always"
    task: str = ""  # the module's function computing one work unit
    worker: str = ""  # the module's WorkerState class
    write: str = ""  # the module's function writing a batch of results
    chunksize: int = 2  # work units sent to a worker at a time

    def __post_init__(self):
        assert self.parallel == bool(self.task and self.worker and self.write), self.name

    @property
    def module_path(self) -> str:
        return f"colmap_cd.stages.{self.module}"

    def load(self):
        return importlib.import_module(self.module_path)

    @property
    def options_class(self):
        return getattr(self.load(), self.options)

    @property
    def main(self):
        return self.load().main


STAGES = (
    StageSpec("pairs", "pairs", "PairOptions", "QMGIPS: select query-map image pairs by their poses",
              unit="query", replaces=False),
    StageSpec("align", "align", "AlignOptions", "QMALIGN: homography alignment of the selected pairs",
              depends_on=("pairs",), requires=("pairs",), results=("alignments",), resets=("pairs_aligned",),
              unit="pair", parallel=True, task="align_pair", worker="AlignWorker", write="write_alignments",
              chunksize=4),
    StageSpec("detect", "detect", "DetectOptions", "QMCHANGE: change masks and keypoint votes of aligned pairs",
              depends_on=("align",), requires=("align",), results=("pair_masks", "feature_votes", "probes"),
              resets=("pairs_detected",), unit="pair", parallel=True, task="detect_pair_unit", worker="DetectWorker",
              write="write_detections", chunksize=4),
    StageSpec("aggregate", "aggregate", "AggregateOptions", "QMPOST: master change masks and direct marking",
              depends_on=("detect",), requires=("detect",), results=("master_masks", "direct_marks"),
              unit="map image", parallel=True, task="aggregate_image", worker="AggregateWorker",
              write="write_master_masks", chunksize=1),
    StageSpec("describe", "describe", "DescribeOptions", "global descriptors of the map images",
              results=("global_descriptors", "retrieval_models"), unit="map image", parallel=True,
              task="describe_image", worker="VladWorker", write="write_descriptors", chunksize=8),
    StageSpec("propagate", "propagate", "PropagateOptions", "QMPOST: indirect change from the master masks",
              depends_on=("aggregate", "describe"), requires=("aggregate", "describe"),
              results=("indirect_marks",)),
    StageSpec("evidence", "evidence", "EvidenceOptions", "every pair's votes fused into 3D point states, over "
              "batches", depends_on=("detect", "propagate"), requires=("detect",),
              results=("point_changes", "point_evidence"), unit="3D point"),
    StageSpec("export", "export", "ExportOptions", "a filtered COLMAP model without the changed 3D points",
              requires=("evidence",), replaces=False, in_run="asked"),
    StageSpec("remap", "remap", "RemapOptions", "re-map the changed areas by SfM and merge them into the "
              "filtered map", requires=("evidence",), replaces=False, in_run="asked"),
)
BY_NAME = {s.name: s for s in STAGES}
#: Every recorded stage in pipeline order, ``queries add`` first (the report's order).
PIPELINE_ORDER = ("queries_add",) + tuple(s.name for s in STAGES)


def spec(name: str) -> StageSpec:
    return BY_NAME[name]


def downstream(stage: str) -> list[str]:
    """The stage and every stage that depends on it, directly or not, upstream first."""
    found = [stage]
    for s in found:
        found.extend(d.name for d in STAGES if s in d.depends_on and d.name not in found)
    return [s.name for s in STAGES if s.name in found]  # STAGES lists every stage after its dependencies
