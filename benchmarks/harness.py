"""What every benchmark shares: one command line, the sample streets and workspaces (made as the
tests make them, by colmap_cd.tools.synth.workspaces), the machine's facts, and its results:
each table it prints is also kept as JSON rows in benchmarks/results/<benchmark>.json with the
machine, the packages, the date and the commit. ``python scripts/bench_tables.py`` writes
benchmarks/README.md's tables and the README's Results table from those files.

    results = harness.Results(__file__, args)
    table = results.table("seeds", [("seed", "seed", "{}"), ("f1", "F1", "{:.3f}")])
    table.add(seed=0, f1=0.843)          # prints "| 0 | 0.843 |"
    results.write()                       # benchmarks/results/<benchmark>.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: see colmap_cd/__init__.py)
import pycolmap

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.tools.synth.workspaces import sample_street, sample_workspace, write_query_batch

__all__ = ["RESULTS", "SHARED_DATA", "Results", "Table", "machine", "main", "parse", "parser", "sample_street",
           "sample_workspace", "ingested_workspace", "sampled", "work_folder", "write_query_batch"]

RESULTS = Path(__file__).with_name("results")
#: The real data sets beside the checkout (../shared/data: TSUNAMI, Strecha), read where they are.
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
PACKAGES = ("pycolmap", "numpy", "scipy", "numba", "opencv-python-headless", "open3d-cpu", "scikit-image", "torch",
            "dask", "distributed")


def parser(doc: str, *, seeds: tuple[int, ...] | None = None) -> argparse.ArgumentParser:
    """The benchmark's command line: its docstring as help, --work, --workers, --results and,
    for the benchmarks over sample streets, --seeds."""
    p = argparse.ArgumentParser(description=doc.strip().split("\n\n")[0],
                                epilog="\n\n".join(doc.strip().split("\n\n")[1:]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", type=Path, metavar="DIR",
                   help="keep the streets and workspaces here, reused by the next run (default: a temporary folder)")
    p.add_argument("--workers", type=int, default=0, metavar="N", help="worker processes; 0: every core (default)")
    p.add_argument("--results", type=Path, metavar="FILE.json",
                   help="where the JSON rows go (default: benchmarks/results/<benchmark>.json)")
    if seeds is not None:
        p.add_argument("--seeds", type=int, nargs="+", default=list(seeds), metavar="SEED",
                       help=f"the sample streets' seeds (default: {' '.join(map(str, seeds))})")
    return p


def parse(p: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """The arguments, with pycolmap's log quiet for the benchmark's tables."""
    args = p.parse_args(argv)
    pycolmap.logging.minloglevel = pycolmap.logging.ERROR
    return args


def main(script: str, parser: argparse.ArgumentParser, run, name=None) -> int:
    """A benchmark's whole command: parse, then ``run(args, work, results)`` in --work (or a
    temporary folder) and write its results, as benchmarks/results/<name>.json (``name(args)``,
    default the script's name, for benchmarks whose options make another file). Returns run's
    exit status (None: 0)."""
    args = parse(parser)
    if args.results is None and name is not None:
        args.results = RESULTS / f"{name(args)}.json"
    results = Results(script, args)
    with work_folder(args.work, f"colmap_cd_{Path(script).stem}_") as work:
        status = run(args, work, results)
    results.write()
    return status or 0


@contextmanager
def sampled(sample, period_s: float = 0.05):
    """Call ``sample()`` every ``period_s`` seconds in a thread while the ``with`` block runs
    (the benchmarks' memory samplers)."""
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            sample()
            stop.wait(period_s)
    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


@contextmanager
def work_folder(work: Path | None, prefix: str):
    """``work`` (kept), or a temporary folder removed afterwards."""
    folder = Path(work) if work else Path(tempfile.mkdtemp(prefix=prefix))
    folder.mkdir(parents=True, exist_ok=True)
    try:
        yield folder
    finally:
        if not work:
            shutil.rmtree(folder, ignore_errors=True)


def ingested_workspace(street: Path, root: Path) -> Workspace:
    """A copy of the street's map at root, initialised, with all its queries ingested (batch
    "sample")."""
    return sample_workspace(root, street)


def machine() -> dict:
    """The facts a figure depends on: CPU, cores, memory, Python and package versions, the date
    and the commit it was measured at."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory_gib = None
    try:
        kib = next(int(line.split()[1]) for line in Path("/proc/meminfo").read_text().splitlines()
                   if line.startswith("MemTotal:"))
        memory_gib = round(kib / 2**20, 1)
    except (OSError, StopIteration):
        pass
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": memory_gib, "python": platform.python_version(),
            "packages": packages, "date": datetime.date.today().isoformat(), "commit": commit, "dirty": dirty}


class Table:
    """A markdown table printed as its rows come and kept as JSON rows. columns: (key, header,
    format) each; format is a str.format pattern for the value (None prints as "-")."""

    def __init__(self, name: str, columns: list[tuple[str, str, str]], title: str | None = None):
        self.name, self.columns, self.title, self.rows = name, list(columns), title, []
        if title:
            print(f"\n{title}\n")
        print(render_header(self.columns), flush=True)

    def add(self, **values) -> dict:
        unknown = set(values) - {key for key, _, _ in self.columns}
        if unknown:
            raise KeyError(f"table {self.name}: no column {sorted(unknown)[0]!r}")
        row = {key: _plain(values.get(key)) for key, _, _ in self.columns}
        self.rows.append(row)
        print(render_row(self.columns, row), flush=True)
        return row

    def as_json(self) -> dict:
        return {"title": self.title, "columns": [list(c) for c in self.columns], "rows": self.rows}


def render_header(columns) -> str:
    return "| " + " | ".join(header for _, header, _ in columns) + " |\n|" + "---|" * len(columns)


def render_row(columns, row: dict) -> str:
    return "| " + " | ".join(format_cell(fmt, row.get(key)) for key, _, fmt in columns) + " |"


def format_cell(fmt: str, value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, list):
        return "-" if None in value else fmt.format(*value)
    return fmt.format(value)


def _plain(value):
    """A JSON value: numpy scalars and tuples as Python's, NaN as None."""
    if hasattr(value, "item") and not isinstance(value, (list, tuple)):
        value = value.item()
    if isinstance(value, tuple):
        value = [_plain(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


class Results:
    """The tables of one benchmark run and the file they go to."""

    def __init__(self, script: str, args: argparse.Namespace | None = None):
        self.name = Path(script).stem
        self.args = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args or argparse.Namespace()).items()
                     if k not in ("results",)}
        self.path = Path(getattr(args, "results", None) or RESULTS / f"{self.name}.json")
        self.tables: dict[str, Table] = {}

    def table(self, name: str, columns: list[tuple[str, str, str]], title: str | None = None) -> Table:
        self.tables[name] = Table(name, columns, title)
        return self.tables[name]

    def write(self) -> Path:
        """The JSON file, replaced whole (a run cut short leaves the last one)."""
        data = {"benchmark": self.name, "command": " ".join([f"benchmarks/{self.name}.py", *sys.argv[1:]]),
                "args": self.args, "machine": machine(),
                "tables": {name: table.as_json() for name, table in self.tables.items()}}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
        os.replace(tmp, self.path)
        print(f"\nresults: {self.path}", file=sys.stderr)
        return self.path
