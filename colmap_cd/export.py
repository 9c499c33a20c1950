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


from .errors import InputError
from .options import option
from .models import filter_model, write_model_atomically
from .outputs import check_output_folder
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
