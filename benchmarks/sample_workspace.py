"""Shared set-up of the sample-street benchmarks: the street to use and a workspace with its
queries ingested."""

import argparse
import shutil
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import pycolmap

from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.db.store import Store
from colmap_cd.stages import queries
from colmap_cd.tools.synth.build import SynthOptions, build_dataset


def sample_street(street: Path | None, tmp: Path) -> Path:
    """The given fresh `colmap-cd synth` output, or the small street (seed 0) built in tmp."""
    if street is None:
        street = tmp / "street"
        build_dataset(street, SynthOptions(seed=0, size="small", progress=False))
    elif not (street / "map" / "database.db").is_file():
        sys.exit(f"{street}: no map/database.db; pass the output folder of 'colmap-cd synth'")
    else:
        with Store(street / "map" / "database.db") as s:
            if s.schema_version() is not None:
                sys.exit(f"{street}/map already has cd_ tables; pass a fresh 'colmap-cd synth' output")
    return street


def ingested_workspace(street: Path, root: Path) -> Workspace:
    """A copy of the street's map at root, initialised, with all its queries ingested."""
    ws = Workspace.at(root)
    shutil.copytree(street / "map", ws.root)
    init_workspace(ws)
    queries.add_queries(ws, queries.QueryBatchOptions(
        street / "queries" / "images", street / "queries" / "poses.txt",
        street / "queries" / "intrinsics.txt", batch="sample", progress=False))
    return ws


def run_from_command_line(run, doc: str) -> None:
    """``run(street or None, num_workers)`` from ``[STREET_DIR] [--num-workers N]``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("street", type=Path, nargs="?")
    parser.add_argument("--num-workers", type=int, default=0)
    args = parser.parse_args()
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    sys.exit(run(args.street, args.num_workers) or 0)  # a benchmark whose checks fail returns 1


def built_street(work: Path, name: str, **synth_options) -> Path:
    """The street ``work/name`` (small unless synth_options say) built with
    SynthOptions(**synth_options), or reused."""
    out = work / name
    if not (out / "summary.json").is_file():
        build_dataset(out, SynthOptions(**{"size": "small", "progress": False, "overwrite": True, **synth_options}))
    return out


def seeds_parser(doc: str) -> argparse.ArgumentParser:
    """The arguments of the multi-seed benchmarks: --seeds, --work, --num-workers."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--work", type=Path, help="keep the streets here (default: a temporary folder)")
    parser.add_argument("--num-workers", type=int, default=0)
    return parser


@contextmanager
def work_folder(work: Path | None, prefix: str):
    """``work`` (kept), or a temporary folder removed afterwards."""
    folder = work or Path(tempfile.mkdtemp(prefix=prefix))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        yield folder
    finally:
        if work is None:
            shutil.rmtree(folder, ignore_errors=True)
