"""watch: batches from an inbox in arrival order, each exactly once, a failed one set aside, and a
watcher killed at any moment ending, once restarted, where an uninterrupted one ends."""

import fcntl
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import pytest

from colmap_cd.colmap.workspace import ImageReader, Workspace
from colmap_cd.db.store import Store
from colmap_cd.stages.evidence import point_changes
from colmap_cd.tools.watch import WatchOptions, watch


def _inbox(street, root, batches=((0, 4), (4, 4)), bad=True):
    """An inbox of query batches of the street (start, count), READY in order, and a bad one
    after the first."""
    inbox = root / "inbox"
    for k, (start, n) in enumerate(batches):
        folder = inbox / f"b{k + 1}"
        (folder / "images").mkdir(parents=True)
        poses = (street / "queries" / "poses.txt").read_text().splitlines()[start:start + n]
        intr = (street / "queries" / "intrinsics.txt").read_text().splitlines()[start:start + n]
        (folder / "poses.txt").write_text("\n".join(poses) + "\n")
        (folder / "intrinsics.txt").write_text("\n".join(intr) + "\n")
        for line in poses:
            shutil.copy(street / "queries" / "images" / line.split()[0], folder / "images")
        (folder / "READY").touch()
        os.utime(folder / "READY", ns=(k * 10**9, k * 10**9))
    if bad:
        folder = inbox / "bad"
        (folder / "images").mkdir(parents=True)
        (folder / "poses.txt").write_text("x.jpg 1 0 0 0 nan 0 0\n")
        (folder / "READY").touch()
        os.utime(folder / "READY", ns=(5 * 10**8,) * 2)
    return inbox


def _state(ws: Workspace) -> dict:
    with Store(ws.database, readonly=True) as s:
        return {"batches": s.batches(), "queries": sorted(s.query_names()),
                "pairs": sorted((p.query_image_id, p.map_image_id, p.status) for p in s.pairs()),
                "points": sorted((r.point3D_id, r.state, round(r.confidence or 0, 9)) for r in point_changes(s))}


def test_watch_once_processes_the_ready_batches_in_order_and_sets_the_bad_one_aside(street, map_copy, tmp_path):
    inbox = _inbox(street, tmp_path)
    (inbox / "unfinished" / "images").mkdir(parents=True)  # no READY yet
    lines = []
    assert watch(map_copy, inbox, WatchOptions(once=True, progress=False, num_workers=1, release_every=2),
                 report=lines.append) == 2
    assert [line.split(":")[0] for line in lines] == ["b1", "bad", "b2", "release"]
    assert "4 queries" in lines[0] and "failed (" in lines[1] and "non-finite" in lines[1]
    # Eight queries mark no point at the release's confidence: the release finds nothing to do.
    assert lines[3] == "release: the map has not changed since version 0"
    assert sorted(p.name for p in (inbox / "done").iterdir()) == ["b1", "b2"]
    error = (inbox / "failed" / "bad.error.txt").read_text()
    # It names the poses file where it is now, in failed/.
    assert "non-finite" in error and error.startswith(str(inbox / "failed" / "bad" / "poses.txt")), error
    assert (inbox / "unfinished").is_dir()
    assert _state(map_copy)["batches"] == ["b1", "b2"]
    # The workspace keeps the batches' images: it reads them again once the batches left the inbox.
    shutil.rmtree(inbox / "done")
    assert sorted(p.name for p in (map_copy.root / "queries").iterdir()) == ["b1", "b2"]
    with Store(map_copy.database, readonly=True) as s:
        reader = ImageReader(map_copy, s)
        assert all(reader.read(image_id)[0].shape == (480, 640, 3) for image_id in s.query_image_ids())
    # Nothing left to do: a second pass does nothing.
    assert watch(map_copy, inbox, WatchOptions(once=True, progress=False), report=lines.append) == 0


def _watcher(ws, inbox, *flags):
    return subprocess.Popen([sys.executable, "-m", "colmap_cd.cli", "watch", str(ws.root), str(inbox), "--quiet",
                             "--workers", "1", *flags], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_until_locked(path, timeout=120):
    """Until another process holds the flock on ``path``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            fd = os.open(path, os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                fcntl.flock(fd, fcntl.LOCK_UN)
            except BlockingIOError:
                return
            finally:
                os.close(fd)
        time.sleep(0.2)
    raise AssertionError(f"{path}: nobody took the lock")


def test_a_second_watcher_refuses_and_sigterm_stops_between_stages(street, map_copy, tmp_path):
    inbox = _inbox(street, tmp_path, batches=((0, 4),), bad=False)
    first = _watcher(map_copy, inbox, "--interval", "0.5")
    _wait_until_locked(map_copy.root / "watch.lock")
    second = _watcher(map_copy, inbox, "--once")
    _, err = second.communicate(timeout=120)
    assert second.returncode == 2 and "another watcher is running on this workspace" in err
    first.send_signal(signal.SIGTERM)
    out, err = first.communicate(timeout=600)
    assert first.returncode == 0, err
    # Either it finished b1 before the signal, or it stopped between two of b1's stages.
    assert ("b1: 4 queries" in out) or ("stopped by SIGTERM before" in out and (inbox / "b1").is_dir())


@pytest.fixture(scope="module")
def uninterrupted(street, tmp_path_factory):
    """What one watcher that nobody stops makes of _inbox's batches on a copy of the street's
    map: (its state, the seconds it took)."""
    root = tmp_path_factory.mktemp("uninterrupted")
    shutil.copytree(street / "map", root / "ws")
    ws = Workspace.at(root / "ws")
    started = time.monotonic()
    watch(ws, _inbox(street, root), WatchOptions(once=True, progress=False, num_workers=1), report=lambda _: None)
    return _state(ws), time.monotonic() - started


@pytest.mark.parametrize("trial", range(3))
def test_killed_at_a_random_moment_and_restarted_ends_as_uninterrupted(street, map_copy, uninterrupted, tmp_path,
                                                                       trial):
    reference, seconds = uninterrupted
    inbox = _inbox(street, tmp_path / "killed")
    proc = _watcher(map_copy, inbox, "--once")
    # A moment within the work: the command's start (about a second) and the uninterrupted time.
    time.sleep(random.Random(trial).uniform(1, 1 + seconds))
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    restarted = _watcher(map_copy, inbox, "--once")
    _, err = restarted.communicate(timeout=900)
    assert restarted.returncode == 0, err
    assert _state(map_copy) == reference
    assert sorted(p.name for p in (inbox / "done").iterdir()) == ["b1", "b2"]
    assert sorted(p.name for p in (inbox / "failed").iterdir()) == ["bad", "bad.error.txt"]
