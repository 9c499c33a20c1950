"""An inbox of query batches processed as they arrive (the ``watch`` command).

A batch is a folder ``INBOX/NAME`` holding ``images/``, ``poses.txt`` and optionally
``intrinsics.txt``, complete once its ``READY`` file exists (whoever drops the batch writes it
last). Ready batches are taken in arrival order (their READY file's time, then the name), each
through ``run`` with NAME as its batch name, then moved to ``INBOX/done/NAME``. A batch that is
bad input (``run`` raises InputError, having written nothing of it: ``queries add`` validates a
batch whole before it writes) moves to ``INBOX/failed/NAME`` with ``NAME.error.txt`` beside it,
and the next batch goes on. The images of a batch are kept in ``WS/queries/NAME/images`` (hard
links where the inbox is on the workspace's file system), where the workspace reads them again.

A batch stays in the inbox until its run has returned, and ``run`` resumes what a killed run left
(queries already ingested are skipped, each stage skips the work it has done), so a watcher
killed at any moment and started again ends in the state an uninterrupted one reaches: no batch
is lost or counted twice. SIGTERM lets the stage in progress finish and stops before the next;
the batch resumes at the next start. One watcher per workspace (a lock on ``WS/watch.lock``).
With ``release_every`` or ``release_when_changed`` a map version is released (releases.py)
after the batches that call for one; both are judged from the workspace (batches the current
version does not include, points changed since it), so they hold across restarts and for a
watcher started per batch.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from colmap_cd.colmap.workspace import Workspace
from colmap_cd.db.store import Store
from colmap_cd.errors import InputError
from colmap_cd.formats import validate_image_name
from colmap_cd.options import ExecutorOptions, Options, option, option_of
from colmap_cd.stages.queries import check_extraction
from colmap_cd.tools.run import BatchOptions, run_batch

log = logging.getLogger(__name__)

READY = "READY"
DONE, FAILED = "done", "failed"
QUERIES = "queries"  # WS/queries/NAME/images: the images of the batches watch ran


class StopRequested(Exception):
    """SIGTERM arrived: the stage in progress finished, the batch resumes at the next start."""


@dataclass
class WatchInbox(Options):
    inbox: Path = option(help="folder of batches: INBOX/NAME/{images/, poses.txt, intrinsics.txt}, complete once "
                         "INBOX/NAME/READY exists", positional=True, metavar="INBOX")


@dataclass
class WatchOptions(ExecutorOptions):
    once: bool = option(False, "process the ready batches and exit (for cron)")
    interval_s: float = option(10.0, "between looks at the inbox", unit="s", flag="--interval")
    config: Path | None = option(None, "run's options, a table per stage", metavar="FILE.toml")
    semantics: str | None = option(None, "detect's semantics for every batch", metavar="BACKEND")
    num_threads: int = option_of(BatchOptions, "num_threads")
    extraction_memory_gb: float = option_of(BatchOptions, "extraction_memory_gb")
    release_every: int = option(0, "release a map version after every N batches; 0: not by count", metavar="N")
    release_when_changed: float = option(0.0, "release when this share of the map's 3D points would change against "
                                         "the current version; 0: off", metavar="FRACTION")

    def check(self):
        check_extraction(self)
        self.require("interval_s", self.interval_s > 0, "must be positive")
        self.require("release_every", self.release_every >= 0, "must be at least 0")
        self.require("release_when_changed", 0 <= self.release_when_changed < 1, "must be in [0, 1)")


def ready_batches(inbox: Path) -> list[Path]:
    """The inbox's complete batches in arrival order (READY's modification time, then name)."""
    found = []
    for folder in inbox.iterdir():
        if folder.is_dir() and folder.name not in (DONE, FAILED) and not folder.name.startswith("."):
            ready = folder / READY
            if ready.is_file():
                found.append((ready.stat().st_mtime_ns, folder.name, folder))
    return [f for _, _, f in sorted(found)]


def _moved(folder: Path, to: Path) -> Path:
    """``folder`` renamed into ``to`` (a suffix .2, .3, ... when the name is taken)."""
    to.mkdir(exist_ok=True)
    target, n = to / folder.name, 1
    while target.exists():
        n += 1
        target = to / f"{folder.name}.{n}"
    os.rename(folder, target)
    return target


class _WatcherLock:
    """An exclusive flock on WS/watch.lock for the watcher's life (released by the kernel when
    the process dies, even killed)."""

    def __init__(self, ws: Workspace):
        self.path = ws.root / "watch.lock"

    def __enter__(self):
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise InputError("another watcher is running on this workspace", path=self.path) from None
        return self

    def __exit__(self, *exc):
        os.close(self.fd)


def watch(ws: Workspace, inbox: Path, options: WatchOptions, report=print) -> int:
    """Process the inbox's batches until SIGTERM (or, with ``once``, until none is ready);
    ``report`` gets one line per batch. Returns the number of batches done."""
    inbox = Path(inbox)
    if not inbox.is_dir():
        raise InputError("no such inbox folder", path=inbox)
    if not Path(ws.database).is_file():
        raise InputError("no such database", path=ws.database)
    stop = {"asked": False}

    def on_term(signum, frame):
        stop["asked"] = True
        log.info("SIGTERM: stopping once the stage in progress finishes")

    def check_stop(stage: str) -> None:
        if stop["asked"]:
            raise StopRequested(stage)

    done = 0
    with _WatcherLock(ws):
        previous = signal.signal(signal.SIGTERM, on_term)
        try:
            # A release a killed watcher owed is made first.
            if _release_due(ws, inbox, options):
                _release(ws, options, report)
            while not stop["asked"]:
                for folder in ready_batches(inbox):
                    if stop["asked"]:
                        break
                    if _process(ws, inbox, folder, options, check_stop, report):
                        done += 1
                        if _release_due(ws, inbox, options):
                            _release(ws, options, report)
                if options.once:
                    break
                deadline = time.monotonic() + options.interval_s
                while not stop["asked"] and time.monotonic() < deadline:
                    time.sleep(min(0.5, options.interval_s))
        except StopRequested as e:
            report(f"stopped by SIGTERM before {e.args[0]}; the batch resumes at the next start")
        finally:
            signal.signal(signal.SIGTERM, previous)
    return done


def _process(ws: Workspace, inbox: Path, folder: Path, options: WatchOptions, check_stop, report) -> bool:
    """Run one batch; True when it is done (moved to done/), False when it failed (failed/)."""
    started = time.perf_counter()
    try:
        name = validate_image_name(folder.name, str(inbox))
        intrinsics = folder / "intrinsics.txt"
        result = run_batch(ws, BatchOptions(images=_kept_images(ws, folder), poses=folder / "poses.txt",
                                            intrinsics=intrinsics if intrinsics.is_file() else None, batch=name,
                                            config=options.config, semantics=options.semantics,
                                            num_threads=options.num_threads,
                                            extraction_memory_gb=options.extraction_memory_gb,
                                            num_workers=options.num_workers, executor=options.executor,
                                            scheduler=options.scheduler, progress=options.progress),
                           before_stage=check_stop)
    except InputError as e:
        shutil.rmtree(ws.root / QUERIES / folder.name, ignore_errors=True)
        target = _moved(folder, inbox / FAILED)
        # The error names the batch's files where they were; they are in failed/ now.
        message = str(e).replace(f"{folder}{os.sep}", f"{target}{os.sep}")
        (target.parent / f"{target.name}.error.txt").write_text(f"{message}\n")
        report(f"{folder.name}: failed ({message}) -> {target}")
        return False
    _moved(folder, inbox / DONE)
    s = result["summary"]
    report(f"{folder.name}: {s['queries_in_batch']} queries, {s['aligned_in_batch']} pairs aligned, "
           f"{s['points_changed']} points changed, {time.perf_counter() - started:.0f} s")
    return True


def _kept_images(ws: Workspace, folder: Path) -> Path:
    """``WS/queries/NAME/images``: the batch's images linked (copied across file systems) into the
    workspace, which reads queries again from the folder they were added from (aggregate, a
    later pair of an earlier query) after the batch has left the inbox. Written beside and
    renamed, so it is there whole or not at all."""
    kept = ws.root / QUERIES / folder.name / "images"
    if kept.is_dir():
        return kept
    source = folder / "images"
    if not source.is_dir():
        raise InputError("no such image folder", path=source)
    partial = kept.parent.parent / f".{folder.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(source, partial / "images", copy_function=_link_or_copy)
    os.rename(partial, kept.parent)
    return kept


def _link_or_copy(source: str, target: str) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def _release_due(ws: Workspace, inbox: Path, options: WatchOptions) -> bool:
    """Whether a release is due: ``release_every`` finished batches (in the workspace, out of the
    inbox) that the current version does not include, or ``release_when_changed`` of the map's
    points changed since it. Counted from the store, so a watcher per batch (cron) counts too."""
    from colmap_cd.tools.releases import pending_change_fraction, unreleased_batches
    if not (options.release_every or options.release_when_changed):
        return False
    with Store(ws.database, readonly=True) as store:
        if store.schema_version() is None:  # nothing run yet
            return False
    if options.release_every:
        in_progress = {f.name for f in ready_batches(inbox)}
        if len([b for b in unreleased_batches(ws) if b not in in_progress]) >= options.release_every:
            return True
    if options.release_when_changed:
        return pending_change_fraction(ws) >= options.release_when_changed
    return False


def _release(ws: Workspace, options: WatchOptions, report) -> None:
    from colmap_cd.tools import releases
    c = releases.main(ws, releases.ReleaseOptions(progress=options.progress))
    if c.get("nothing_changed"):
        report(f"release: the map has not changed since version {c['current']}")
    else:
        report(f"release: version {c['version']}, {c['points3D_removed']} 3D points removed, "
               f"{c['points3D_added']} added")
