"""Local map update: a filtered COLMAP model for localisation (the ``export`` command).

The exported model is the workspace's model without its changed 3D points: by default
(``include="points"``) every observation of each point whose fused confidence of change
(cd_point_changes, the ``evidence`` stage) is at least ``min_confidence``. The paper's
observation-level paths remove the observations marked changed in cd_observation_changes
instead (``"direct"``: only those a master mask marked; ``"all"``: direct and indirect). A 3D
point left with fewer than 2 observations is deleted, as COLMAP deletes it. Cameras, images,
poses and every other observation are kept, so a localiser that matches against the model's
tracks sees only the unchanged structure. A map with a SIFT view (sift_view.py) has its own model
filtered: a marked view keypoint is the observation it stands for. The model is written to a
temporary folder beside ``out`` and renamed; the workspace's own model is never touched.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from colmap_cd.colmap.models import filter_model, observations_of, write_model_atomically
from colmap_cd.colmap.outputs import check_output_folder
from colmap_cd.colmap.sift_view import model_observations
from colmap_cd.colmap.workspace import Workspace
from colmap_cd.errors import InputError
from colmap_cd.options import StageOptions, option
from colmap_cd.stages.evidence import point_changes
from colmap_cd.stages.stage import require_stage, run_stage

log = logging.getLogger(__name__)

INCLUDE = ("points", "direct", "all")


@dataclass
class ExportOptions(StageOptions):
    output: str = option("", "model folder to write", flag="--out", required=True, metavar="OUT")
    include: str = option("points", "what to remove: points (every observation of the changed 3D points), or the "
                          "paper's marked observations: direct (inside master masks) or all (direct and indirect)",
                          choices=INCLUDE)
    # Chosen on the sample's seed 0 (benchmarks/README.md, "Issue 22").
    min_confidence: float = option(0.9, "with --include points: the confidence of change a point needs")
    overwrite: bool = option(False, "replace an existing OUT")
    text: bool = option(False, "write a text model (cameras.txt, images.txt, points3D.txt) instead of binary")

    def check(self):
        self.output = str(self.output)
        self.require("output", bool(self.output), "must name a folder")
        self.require("include", self.include in INCLUDE, f"must be one of {', '.join(INCLUDE)}")
        self.require("min_confidence", 0 < self.min_confidence < 1, "must be in (0, 1)")


def changed_points(store, min_confidence: float) -> set[int]:
    """The 3D points whose fused confidence of change is at least ``min_confidence``."""
    return {r.point3D_id for r in point_changes(store) if (r.confidence or 0) >= min_confidence}


def summary(c: dict, o) -> Iterator[str]:
    """What the command prints of a run's counts ``c`` with options ``o``: its lines."""
    yield (f"{o.output}: {c['points3D_after']} 3D points ({c['points3D_removed']} removed), "
           f"{c['observations_after']} observations ({c['observations_removed']} removed: "
           f"{c['observations_marked']} marked {c['include']}, the rest on deleted points)")


def main(ws: Workspace, options: ExportOptions) -> dict:
    """Write the filtered model to ``options.output``; returns the counts (also in cd_runs)."""
    out = Path(options.output)
    if out.resolve() == Path(ws.sparse).resolve():
        raise InputError("refusing to overwrite the workspace's own model", path=out)
    check_output_folder(out, options.overwrite)

    def body(ctx):
        store = ctx.store
        model = ctx.input_model
        if options.include == "points":
            points = changed_points(store, options.min_confidence)
            marked = observations_of(model, points)
            ctx.counts["points_changed"] = len(points)
        else:
            require_stage(store, f"export --include {options.include}", "aggregate")
            sources = ("direct",) if options.include == "direct" else ("direct", "indirect")
            if options.include == "all" and store.results_options("propagate") is None:
                log.warning("no change propagation yet: only the observations inside master masks (direct) are "
                            "removed; run 'colmap-cd describe' and 'colmap-cd propagate' for the rest")
            from colmap_cd.stages.aggregate import observation_changes  # the paper's paths only
            marked = model_observations(store, [(image_id, idx) for source in sources
                                                for image_id, idx, _ in observation_changes(store, source)])
        ctx.counts.update(filter_model(model, marked), include=options.include, output=str(out))
        write_model_atomically(model, out, options.overwrite, options.text)

    return run_stage(ws, "export", options, body)
