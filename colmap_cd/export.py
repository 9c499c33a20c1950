"""Local map update: a filtered COLMAP model for localisation (the ``export`` command).

The exported model is the workspace's model without the observations marked changed in
cd_observation_changes (``include="direct"``: only those a master mask marked; ``"all"``:
direct and indirect); a 3D point left with fewer than 2 observations is deleted, as COLMAP
deletes it. Cameras, images, poses and every other observation are kept, so a localiser that
matches against the model's tracks sees only the unchanged structure. The model is written to
a temporary folder beside ``out`` and renamed; the workspace's own model is never touched.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from .errors import InputError
from .options import option
from .outputs import check_output_folder, folder_written_atomically
from .stage import StageOptions, run_stage
from .workspace import Workspace

log = logging.getLogger(__name__)

INCLUDE = ("direct", "all")


@dataclass
class ExportOptions(StageOptions):
    output: str = option("", "model folder to write", flag="--out", metavar="OUT")
    include: str = option("all", "which marked observations to remove: direct (inside master masks) or all (direct "
                          "and indirect)", choices=INCLUDE)
    overwrite: bool = option(False, "replace an existing OUT")
    text: bool = option(False, "write a text model (cameras.txt, images.txt, points3D.txt) instead of binary")

    def check(self):
        self.output = str(self.output)
        self.require("output", bool(self.output), "must name a folder")
        self.require("include", self.include in INCLUDE, f"must be one of {', '.join(INCLUDE)}")


def filter_model(model: pycolmap.Reconstruction, observations) -> dict:
    """Delete ``observations`` ((image_id, point2D_idx) pairs) from the model in place;
    returns counts of observations and 3D points before and after."""
    before = {"observations": model.compute_num_observations(), "points3D": model.num_points3D()}
    removed = 0
    for image_id, point2D_idx in observations:
        image = model.images[image_id]
        if image.points2D[point2D_idx].has_point3D():
            model.delete_observation(image_id, point2D_idx)
            removed += 1
    after = {"observations": model.compute_num_observations(), "points3D": model.num_points3D()}
    return {"observations_before": before["observations"], "observations_after": after["observations"],
            "observations_marked": removed,
            "observations_removed": before["observations"] - after["observations"],
            "points3D_before": before["points3D"], "points3D_after": after["points3D"],
            "points3D_removed": before["points3D"] - after["points3D"]}


def write_model_atomically(model: pycolmap.Reconstruction, out: Path, overwrite: bool, text: bool = False) -> None:
    """Write a COLMAP model folder whole or not at all (``outputs.folder_written_atomically``)."""
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with folder_written_atomically(out, overwrite) as tmp:
        if text:
            model.write_text(tmp)
        else:
            model.write_binary(tmp)


def main(ws: Workspace, options: ExportOptions) -> dict:
    """Write the filtered model to ``options.output``; returns the counts (also in cd_runs)."""
    out = Path(options.output)
    if out.resolve() == Path(ws.sparse).resolve():
        raise InputError(f"{out}: refusing to overwrite the workspace's own model")
    check_output_folder(out, options.overwrite)

    def body(ctx):
        store = ctx.store
        sources = ("direct",) if options.include == "direct" else ("direct", "indirect")
        if options.include == "all" and store.results_options("propagate") is None:
            log.warning("no change propagation yet: only the observations inside master masks (direct) are "
                        "removed; run 'colmap-cd describe' and 'colmap-cd propagate' for the rest")
        marked = [(image_id, idx) for source in sources for image_id, idx, _ in store.observation_changes(source)]
        model = ctx.model
        ctx.counts.update(filter_model(model, marked), include=options.include, output=str(out))
        write_model_atomically(model, out, options.overwrite, options.text)

    return run_stage(ws, "export", options, body)
