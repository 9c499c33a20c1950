"""Sample streets and their workspaces, made one way for the tests (tests/conftest.py) and the
benchmarks (benchmarks/harness.py): a street built by ``colmap-cd synth`` once and reused, and a
workspace on a copy of its map taken through the stages one asks for."""

from __future__ import annotations

import shutil
from pathlib import Path

from colmap_cd import registry
from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.tools.synth.build import SynthOptions, build_dataset


def sample_street(out: Path, **synth_options) -> Path:
    """The street in ``out``, built with SynthOptions(**synth_options) (seed 0, small, quiet
    unless they say) when ``out`` holds no finished build; reused as it is otherwise."""
    out = Path(out)
    if not (out / "summary.json").is_file():
        build_dataset(out, SynthOptions(**{"size": "small", "progress": False, "overwrite": True, **synth_options}))
    return out


def write_query_batch(street: Path, folder: Path, lines: slice = slice(None)) -> tuple[Path, Path, Path]:
    """The street's queries ``lines`` (of its poses file) as a batch in ``folder``: (images dir,
    poses file, intrinsics file)."""
    poses = (street / "queries" / "poses.txt").read_text().splitlines()[lines]
    names = {line.split()[0] for line in poses}
    intrinsics = [line for line in (street / "queries" / "intrinsics.txt").read_text().splitlines()
                  if line.split()[0] in names]
    (folder / "images").mkdir(parents=True)
    (folder / "poses.txt").write_text("\n".join(poses) + "\n")
    (folder / "intrinsics.txt").write_text("\n".join(intrinsics) + "\n")
    for name in names:
        shutil.copy(street / "queries" / "images" / name, folder / "images" / name)
    return folder / "images", folder / "poses.txt", folder / "intrinsics.txt"


def sample_workspace(root: Path, street: Path, stages: tuple[str, ...] = (), *, base: Workspace | None = None,
                     batch: str = "sample", queries: tuple[Path, Path, Path] | None = None,
                     options: dict[str, dict] | None = None, num_workers: int = 0,
                     map_dir: Path | None = None) -> Workspace:
    """A workspace at ``root`` with ``stages`` run in their order, with their default options
    but for ``options`` ({stage: {field: value}}) and detect's label-map semantics from the
    street's ground truth. Without ``base``: a copy of the street's map, initialised, with the
    batch ``queries`` ((images, poses, intrinsics); the street's whole batch by default) added
    as ``batch``; with ``base``: a copy of that workspace (``base`` itself when it is at
    ``root``), the stages run on from there. ``map_dir``: another map of the street's images
    to copy instead of its own (synth/variants.py)."""
    from colmap_cd.stages.queries import QueryBatchOptions, add_queries

    root, street = Path(root), Path(street)
    if base is not None:
        if Path(base.root).resolve() != root.resolve():
            shutil.copytree(base.root, root)
        ws = Workspace.at(root)
    else:
        shutil.copytree(map_dir or street / "map", root)
        ws = Workspace.at(root)
        init_workspace(ws, progress=False)
        images, poses, intrinsics = queries or (street / "queries" / "images", street / "queries" / "poses.txt",
                                                street / "queries" / "intrinsics.txt")
        add_queries(ws, QueryBatchOptions(images, poses, intrinsics, batch=batch, progress=False))
    given = options or {}
    for name in sorted(stages, key=[s.name for s in registry.STAGES].index):
        spec = registry.spec(name)
        fields = {"progress": False, **given.get(name, {})}
        if name == "detect":
            fields.setdefault("semantics", f"labels:{street / 'gt' / 'semantics'}")
        if spec.parallel:
            fields.setdefault("num_workers", num_workers)
        spec.main(ws, spec.options_class(**fields))
    return ws
