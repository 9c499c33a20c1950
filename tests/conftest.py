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
from helpers import QUARTER

from colmap_cd.colmap.workspace import Workspace, init_workspace
from colmap_cd.tools.synth.workspaces import sample_street, sample_workspace, write_query_batch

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
    return built_once(tmp_path_factory, "street", sample_street)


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
        return write_query_batch(street, tmp_path / name, slice(start, start + n))
    return make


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


def _chain(tmp_path_factory, name, street, stages, base=None, **kwargs) -> Workspace:
    return Workspace.at(built_once(tmp_path_factory, name, lambda root: sample_workspace(
        root, street, stages, base=base, **kwargs)))


# The street's workspaces, each built once from the one before and read only (copy one with
# copy_workspace to change it): default options, label-map semantics.
@pytest.fixture(scope="session")
def aligned_street(street, tmp_path_factory) -> Workspace:
    """The street's map with all its queries ingested (batch "all"), paired and aligned."""
    return _chain(tmp_path_factory, "aligned", street, ("pairs", "align"), batch="all")


@pytest.fixture(scope="session")
def detected_street(aligned_street, street, tmp_path_factory) -> Workspace:
    """aligned_street with change detection run."""
    return _chain(tmp_path_factory, "detected", street, ("detect",), base=aligned_street)


@pytest.fixture(scope="session")
def propagated_street(detected_street, street, tmp_path_factory) -> Workspace:
    """detected_street with aggregate, describe (VLAD), propagate and evidence run: every 3D
    point's state."""
    return _chain(tmp_path_factory, "propagated", street, ("aggregate", "describe", "propagate", "evidence"),
                  base=detected_street)


@pytest.fixture(scope="session")
def quarter_street(street, tmp_path_factory) -> Path:
    """The sample street with every fourth of its queries (its map, ground truth and held-out
    images whole): what the tests that run a stage again and again or re-map use; read only."""
    def build(out):
        for sub in ("map", "gt", "localization"):
            shutil.copytree(street / sub, out / sub)
        shutil.copy(street / "summary.json", out)
        write_query_batch(street, out / "queries", QUARTER)
    return built_once(tmp_path_factory, "quarter", build)


@pytest.fixture(scope="session")
def quarter_aligned(quarter_street, tmp_path_factory) -> Workspace:
    """The quarter street's map with its queries (batch "quarter"), paired and aligned."""
    return _chain(tmp_path_factory, "quarter_aligned", quarter_street, ("pairs", "align"), batch="quarter")


@pytest.fixture(scope="session")
def quarter_detected(quarter_aligned, quarter_street, tmp_path_factory) -> Workspace:
    """quarter_aligned with change detection run."""
    return _chain(tmp_path_factory, "quarter_detected", quarter_street, ("detect",), base=quarter_aligned)


@pytest.fixture(scope="session")
def quarter_propagated(quarter_detected, quarter_street, tmp_path_factory) -> Workspace:
    """quarter_detected with aggregate (master masks of 5 pairs: a quarter of the queries gives
    few map images 20), describe, propagate and evidence run."""
    return _chain(tmp_path_factory, "quarter_propagated", quarter_street,
                  ("aggregate", "describe", "propagate", "evidence"), base=quarter_detected,
                  options={"aggregate": {"min_pairs": 5}})


@pytest.fixture(scope="session")
def quarter_demo(quarter_street, tmp_path_factory) -> Path:
    """``colmap-cd demo`` run on a copy of quarter_street with master masks of 5 pairs (its stdout
    in OUT/demo.out): OUT/map holds its batch run with export (WS/filtered) and re-mapping
    (WS/merged), OUT/report its report."""
    import subprocess
    import sys

    def build(out):
        shutil.copytree(quarter_street, out)
        (out / "demo.toml").write_text("[aggregate]\nmin-pairs = 5\n")  # as quarter_propagated
        proc = subprocess.run([sys.executable, "-m", "colmap_cd.cli", "demo", str(out), "--config",
                               str(out / "demo.toml"), "--workers", "2", "--quiet"], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr[-3000:]
        (out / "demo.out").write_text(proc.stdout)
    return built_once(tmp_path_factory, "quarter_demo", build)


@pytest.fixture(scope="session")
def remapped_street(quarter_demo) -> Workspace:
    """The quarter street's map after the demo's ``run``: every stage, the filtered map in
    WS/filtered and the changed areas re-mapped into WS/merged (default options); read only."""
    return Workspace.at(quarter_demo / "map")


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
STREET_FIXTURES = {"street", "aligned_street", "detected_street", "propagated_street", "remapped_street",
                   "quarter_street", "quarter_demo", "quarter_aligned", "quarter_detected", "quarter_propagated"}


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
