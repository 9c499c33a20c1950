"""Shared fixtures: the synthetic street and its workspaces are built once per test run, by the
first process that needs them (``make test`` runs two, pytest-xdist's workers): the others wait
for it and read the same folders."""

import json
import os
import shutil
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: see colmap_cd/__init__.py)
import pycolmap
import pytest
from filelock import FileLock

from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.tools.synth.build import SynthOptions, build_dataset

pycolmap.logging.minloglevel = pycolmap.logging.ERROR


def built_once(tmp_path_factory, name: str, build) -> Path:
    """The folder ``name``, made by ``build(folder)`` once per test run: under pytest-xdist the
    first worker builds it (behind a file lock) and the others reuse it; read only."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base  # one run's workers share it
    folder, done = shared / f"built_{name}", shared / f"built_{name}.done"
    with FileLock(str(shared / f"built_{name}.lock")):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def street(tmp_path_factory) -> Path:
    """The small sample street (seed 0), built once; tests must not modify it."""
    return built_once(tmp_path_factory, "street", lambda out: build_dataset(
        out, SynthOptions(seed=0, size="small", progress=False)))


@pytest.fixture
def map_copy(street, tmp_path) -> Workspace:
    """A private copy of the street's map workspace, not initialised."""
    root = tmp_path / "ws"
    shutil.copytree(street / "map", root)
    return Workspace.at(root)


@pytest.fixture
def workspace(map_copy) -> Workspace:
    """A private, initialised copy of the street's map workspace."""
    init_workspace(map_copy)
    return map_copy


@pytest.fixture
def query_subset(street, tmp_path):
    """A batch of the street's first ``n`` queries: (images dir, poses file, intrinsics file)."""
    def make(n=6, start=0, name="subset"):
        folder = tmp_path / name
        folder.mkdir()
        poses = (street / "queries" / "poses.txt").read_text().splitlines()[start:start + n]
        intr = (street / "queries" / "intrinsics.txt").read_text().splitlines()[start:start + n]
        (folder / "poses.txt").write_text("\n".join(poses) + "\n")
        (folder / "intrinsics.txt").write_text("\n".join(intr) + "\n")
        images = folder / "images"
        images.mkdir()
        for line in poses:
            shutil.copy(street / "queries" / "images" / line.split()[0], images)
        return images, folder / "poses.txt", folder / "intrinsics.txt"
    return make


@pytest.fixture(scope="session")
def aligned_street(street, tmp_path_factory) -> Workspace:
    """The street's map with all its queries ingested, paired and aligned (default options),
    built once; tests must not modify it (copy it with ``copy_workspace``)."""
    from colmap_cd.stages import align, pairs
    from colmap_cd.stages.queries import QueryBatchOptions, add_queries

    def build(root):
        shutil.copytree(street / "map", root)
        ws = Workspace.at(root)
        init_workspace(ws)
        add_queries(ws, QueryBatchOptions(street / "queries" / "images", street / "queries" / "poses.txt",
                                          street / "queries" / "intrinsics.txt", batch="all", progress=False))
        pairs.main(ws, pairs.PairOptions())
        align.main(ws, align.AlignOptions(progress=False))
    return Workspace.at(built_once(tmp_path_factory, "aligned", build))


@pytest.fixture
def copy_workspace(tmp_path):
    """Copy a workspace to a private folder: copy_workspace(ws) -> Workspace."""
    made = []

    def copy(ws: Workspace) -> Workspace:
        made.append(ws)
        root = tmp_path / f"copy{len(made)}_{ws.root.name}"
        shutil.copytree(ws.root, root)
        return Workspace.at(root)
    return copy


@pytest.fixture(scope="session")
def detected_street(aligned_street, street, tmp_path_factory) -> Workspace:
    """aligned_street copied, with change detection run (label-map semantics); read only."""
    from colmap_cd.stages import detect

    def build(root):
        shutil.copytree(aligned_street.root, root)
        detect.main(Workspace.at(root), detect.DetectOptions(semantics=f"labels:{street / 'gt' / 'semantics'}",
                                                             progress=False))
    return Workspace.at(built_once(tmp_path_factory, "detected", build))


@pytest.fixture(scope="session")
def propagated_street(detected_street, tmp_path_factory) -> Workspace:
    """detected_street copied, with aggregate, describe (VLAD), propagate and evidence run with
    default options: every 3D point's state; read only."""
    from colmap_cd.stages import aggregate, describe, evidence, propagate

    def build(root):
        shutil.copytree(detected_street.root, root)
        ws = Workspace.at(root)
        aggregate.main(ws, aggregate.AggregateOptions(progress=False))
        describe.main(ws, describe.DescribeOptions(progress=False))
        propagate.main(ws, propagate.PropagateOptions(progress=False))
        evidence.main(ws, evidence.EvidenceOptions(progress=False))
    return Workspace.at(built_once(tmp_path_factory, "propagated", build))


@pytest.fixture(scope="session")
def remapped_street(propagated_street, tmp_path_factory) -> Workspace:
    """propagated_street copied, with the filtered map exported to WS/filtered and the changed
    areas re-mapped into WS/merged (default options), both through the command line; read only."""
    from colmap_cd.cli import main as cli

    def build(root):
        shutil.copytree(propagated_street.root, root)
        for command in ("export", "remap"):
            out = root / ("filtered" if command == "export" else "merged")
            assert cli([command, str(root), "--out", str(out), "--quiet"]) == 0, command
    return Workspace.at(built_once(tmp_path_factory, "remapped", build))


def colmap_model_analyzer(path: Path) -> dict:
    """COLMAP 3.8's own reading of a model folder: its counts (Debian's colmap command)."""
    import os
    import re
    import subprocess
    proc = subprocess.run(["colmap", "model_analyzer", "--path", str(path)], capture_output=True, text=True,
                          env={**os.environ, "QT_QPA_PLATFORM": "offscreen"}, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = proc.stdout + proc.stderr
    return {key: int(re.search(rf"^.*\b{key}: (\d+)$", text, re.M).group(1))
            for key in ("Cameras", "Images", "Registered images", "Points", "Observations")}


# The fast tier (`make check`) from measured time: a test is `slow` when its own time and the
# set-up of the shared (session or module) fixtures it needs, as tests/durations.json records
# them (`make durations` writes it), come to more than SLOW_S; a test the file does not know yet
# is slow when it needs a street. Tests marked `check` (one small end-to-end batch) run anyway.
DURATIONS = Path(__file__).with_name("durations.json")
SLOW_S = 10.0
STREET_FIXTURES = {"street", "aligned_street", "detected_street", "propagated_street", "remapped_street"}


def pytest_addoption(parser):
    parser.addoption("--record-durations", metavar="FILE", help="write each test's and each shared fixture's "
                     "measured seconds to FILE (tests/durations.json: what marks tests slow)")


def pytest_collection_modifyitems(config, items):
    measured = json.loads(DURATIONS.read_text()) if DURATIONS.is_file() else {"tests": {}, "fixtures": {}}
    for item in items:
        if item.get_closest_marker("check"):
            continue
        own = measured["tests"].get(item.nodeid)
        if own is None:
            slow = bool(STREET_FIXTURES & set(item.fixturenames))
        else:
            slow = own + sum(measured["fixtures"].get(f, 0.0) for f in item.fixturenames) > SLOW_S
        if slow:
            item.add_marker(pytest.mark.slow)


class _Recorder:
    """Each test's call time and each shared fixture's set-up time, written at the end."""

    def __init__(self, path: Path):
        self.path, self.tests, self.fixtures = path, {}, {}

    @pytest.hookimpl(hookwrapper=True)
    def pytest_fixture_setup(self, fixturedef, request):
        started = time.perf_counter()
        yield
        if fixturedef.scope in ("session", "module"):
            self.fixtures[fixturedef.argname] = round(time.perf_counter() - started, 2)

    def pytest_runtest_logreport(self, report):
        if report.when == "call":
            self.tests[report.nodeid] = round(report.duration, 2)

    def pytest_sessionfinish(self, session):
        worker = os.environ.get("PYTEST_XDIST_WORKER")
        if worker:  # a worker's fixtures; its tests' reports reach the controller, which writes
            self.path.with_name(f"{self.path.name}.{worker}").write_text(json.dumps(self.fixtures))
            return
        for part in self.path.parent.glob(f"{self.path.name}.gw*"):
            for name, seconds in json.loads(part.read_text()).items():  # the worker that built it
                self.fixtures[name] = max(seconds, self.fixtures.get(name, 0.0))
            part.unlink()
        self.path.write_text(json.dumps({"tests": dict(sorted(self.tests.items())),
                                         "fixtures": dict(sorted(self.fixtures.items()))}, indent=1) + "\n")


def pytest_configure(config):
    path = config.getoption("--record-durations")
    if path:
        config.pluginmanager.register(_Recorder(Path(path)), "colmap_cd_durations")
