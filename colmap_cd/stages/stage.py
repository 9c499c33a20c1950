"""The shape every stage shares: typed options, one recorded run, declared invalidation and the
work units mapped over an executor (executors.py).

A stage is a module with a ``main(ws, options)`` that calls ``run_stage`` with a body. The body
gets a ``StageContext``: the open store, the model's headers (and the whole model on first
use), the options, the run's counts (recorded in cd_runs whether the run finishes or fails) and
``ctx.map`` to run work units (pairs or images) on the options' executor (a local process pool,
or a dask.distributed cluster), results written by this process in batches, one transaction
each. Workers open the workspace read-only (on a dask cluster of several machines, at the same
path on a shared filesystem).

Results depend on the stages before them (``registry.STAGES``). A run with other options or
inputs than the results in the database were computed with replaces them: it computes beside
them, in a staging database of its own (``WS/database.db.<stage>-staging``), and swaps its
results in, clearing what depends on the old ones, in one transaction when it finishes. A run
that fails, is interrupted or killed leaves the previous results whole; the next run with the
same options resumes from its staging database. A run with the same options adds to the
results in place (a new batch's pairs), a batch of work units per transaction.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import sqlite3
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable

from colmap_cd import registry
from colmap_cd.colmap.map_geometry import ModelHeaders
from colmap_cd.colmap.sift_view import stage_model_dir
from colmap_cd.colmap.workspace import Workspace, open_workspace, read_model, workspace_lock
from colmap_cd.db.staging import (
    adopt_staging,
    create_staging,
    open_staged,
    set_staging_value,
    staging_attached,
    staging_header,
)
from colmap_cd.db.store import RESETS, RESULT_SETS, Store, utc_now
from colmap_cd.errors import InputError, MissingStageError
from colmap_cd.options import StageOptions
from colmap_cd.registry import downstream
from colmap_cd.stages.executors import WorkerState, executor_for

log = logging.getLogger(__name__)


def invalidate(store: Store, stage: str, count: bool = True) -> int:
    """Clear the results of ``stage`` and of everything downstream (inside the caller's
    transaction); returns how many work units of ``stage`` itself were sent back. ``count``:
    record it in cd_meta.invalidations, which stages that redo everything read as an input."""
    cleared = {}
    for name in reversed(downstream(stage)):
        s = registry.spec(name)
        cleared[name] = store.clear_result_sets(s.results, s.resets)
        store.set_results_options(name, None)
    if count:
        store.count_invalidation()  # stages that redo everything see that their results went
    return cleared[stage]


def rows_digest(rows) -> str:
    """A short digest of rows (a stage's inputs summarised by SQL), for its identity."""
    h = hashlib.sha1()
    for row in rows:
        h.update(repr(row).encode())
    return h.hexdigest()[:16]


def staging_path(ws: Workspace, stage: str) -> Path:
    return ws.database.with_name(f"{ws.database.name}.{stage}-staging")


def _staged_tables(stage: str) -> tuple[dict[str, list], list[str]]:
    """What a staging database for ``stage`` holds: {table: conditions of the rows the run
    replaces (its own and downstream results)} and the resets to apply, downstream first."""
    tables, resets = {}, []
    for name in reversed(downstream(stage)):
        s = registry.spec(name)
        for result in s.results:
            table, where = RESULT_SETS[result]
            tables.setdefault(table, []).append(where)
        for reset in s.resets:
            tables.setdefault(RESETS[reset][0], [])
            resets.append(reset)
    return tables, resets


@dataclass
class StageContext:
    ws: Workspace
    store: Store
    headers: ModelHeaders  # the map model's registered images, cameras and point count
    options: StageOptions
    counts: dict = field(default_factory=dict)
    spec: registry.StageSpec | None = None  # None for a stage outside the registry (tests)
    _model: object = None

    _input_model: object = None

    @property
    def model(self):
        """The map's pycolmap Reconstruction whose points2D the map keypoints the stages read
        index (the SIFT view's model when the map has one, sift_view.py), read on first use:
        stages that need only the headers never pay for it (2.2 GB on a city's map)."""
        if self._model is None:
            self._model = read_model(stage_model_dir(self.ws, self.store))
        return self._model

    @property
    def input_model(self):
        """The workspace's own model (ws.sparse), what export and releases filter: ``model``
        itself without a SIFT view."""
        if not self.store.has_sift_view():
            return self.model
        if self._input_model is None:
            self._input_model = read_model(self.ws.sparse)
        return self._input_model

    def map_units(self, items: list, *worker_args) -> None:
        """Run the stage's declared work units (``registry.StageSpec``): ``task(worker, item)``
        for every item, each worker a ``worker(*worker_args)``, and ``write(ctx, store, results)``
        for the results."""
        module, s = self.spec.load(), self.spec
        write = getattr(module, s.write)
        self.map(items, getattr(module, s.task), partial(getattr(module, s.worker), *worker_args),
                 lambda store, results: write(self, store, results), s.unit, s.name, s.chunksize)

    def map(self, items: list, task: Callable, make_state: Callable[[], WorkerState],
            write: Callable[[Store, list], None], unit: str = "pair", desc: str = "",
            chunksize: int = 2) -> None:
        """Apply ``task(state, item)`` to every item on the options' executor and hand the results to
        ``write(store, results)``, ``write_batch`` at a time, each call one transaction."""
        o = self.options
        buffer = []

        def flush():
            with self.store.transaction():
                write(self.store, buffer)
            buffer.clear()

        # closing(): a write that raises stops the workers at once, not when collected.
        mapped = executor_for(o).map(items, task, make_state, o.progress, unit, desc, chunksize)
        with contextlib.closing(mapped) as results:
            for result in results:
                buffer.append(result)
                if len(buffer) >= o.write_batch:
                    flush()
        if buffer:
            flush()


def run_stage(ws: Workspace, stage: str, options: StageOptions, body: Callable[[StageContext], None],
              identity: dict | Callable[[Store], dict] | None = None, skip_unchanged: bool = False) -> dict:
    """Open the workspace, check that the stages it requires have results, record the run, run
    ``body(ctx)`` and record how it ended (``finished``, or ``failed`` when it raised); returns
    the run's counts.

    identity: what else decides the results besides the options (a model file's content hash,
    a digest of the inputs), recorded with them; a callable gets the open store. When the
    results in the database were computed with other options or identity, and the stage
    replaces results (``registry``), ``body`` works on a staging database and its results are
    swapped in when it returns. skip_unchanged: for stages that redo everything each time, do
    nothing when the last finished run recorded the same options and identity (counts
    ``{"skipped": True}``).
    """
    with workspace_lock(ws):
        return _run_stage(ws, stage, options, body, identity, skip_unchanged)


def require_stage(store: Store, by: str, needed: str) -> None:
    """A MissingStageError when the stage ``needed`` (of the registry) has no results: what
    ``by`` names (a command, or what it was asked for) needs them. Every "run X first" is this."""
    if store.results_options(registry.spec(needed).name) is None:
        cleared = store.last_finished_run_options(needed) is not None
        raise MissingStageError(f"{by} needs the results of {needed}, and there are none"
                                + (" (a later run upstream replaced them)" if cleared else "")
                                + f"; run 'colmap-cd {needed}' first", path=store.path)


def require_results(store: Store, stage: str) -> None:
    """A MissingStageError naming the first stage ``stage`` requires that has no results."""
    for name in registry.spec(stage).requires if stage in registry.BY_NAME else ():
        require_stage(store, stage, name)


def _run_stage(ws, stage, options, body, identity, skip_unchanged) -> dict:
    store, headers = open_workspace(ws, full_model=False)
    staged = None
    try:
        with store.transaction():
            cut_off = store.fail_cut_off_runs(utc_now())
        if cut_off:
            log.warning("%d earlier stage %s cut off (killed, or the machine stopped): recorded as failed; "
                        "this run does the rest", cut_off, "runs were" if cut_off > 1 else "run was")
        require_results(store, stage)

        def identity_now() -> dict:
            return {**options.result_options(), **((identity(store) if callable(identity) else identity) or {})}

        recorded = identity_now()
        if skip_unchanged and store.last_finished_run_options(stage) == recorded:
            log.info("%s: nothing changed since its last run", stage)
            return {"skipped": True}
        spec = registry.BY_NAME.get(stage)
        current = store.results_options(stage) if spec is not None else None
        replacing = spec is not None and spec.replaces and current is not None and current != recorded
        path = staging_path(ws, stage)
        with store.transaction():
            run_id = store.start_run(stage, recorded, utc_now())
            if spec is not None and not replacing and current is None:
                store.set_results_options(stage, recorded)
        if replacing:
            staged = _open_staging(store, ws, stage, recorded, run_id, path)
        else:
            path.unlink(missing_ok=True)  # a staged run that committed, or options gone back
        ctx = StageContext(ws, staged or store, headers, options, spec=spec)
        try:
            body(ctx)
            if staged is not None:
                staged.close()
                staged = None
                with staging_attached(store, path), store.transaction():
                    # Counted only when something depends on it: its own new results are no new input.
                    invalidate(store, stage, count=len(downstream(stage)) > 1)
                    adopt_staging(store, spec.results, spec.resets)
                    store.set_results_options(stage, identity_now())
                    store.finish_run(run_id, utc_now(), ctx.counts)
                path.unlink(missing_ok=True)
                return ctx.counts
        except InputError as e:
            if staged is not None:  # bad input: nothing to resume
                staged.close()
                staged = None
                path.unlink(missing_ok=True)
            with store.transaction():
                _record_added_results(store, spec, replacing, identity_now)
                store.finish_run(run_id, utc_now(), {**ctx.counts, "error": str(e)}, status="failed")
            raise
        except BaseException:
            try:
                with store.transaction():
                    _record_added_results(store, spec, replacing, identity_now)
                    store.finish_run(run_id, utc_now(), ctx.counts, status="failed")
            except sqlite3.OperationalError as e:  # a full disk: the next run records it cut off
                log.info("%s: the failed run could not be recorded (%s)", stage, e)
            raise
        with store.transaction():
            _record_added_results(store, spec, replacing, identity_now)
            store.finish_run(run_id, utc_now(), ctx.counts)
        return ctx.counts
    finally:
        if staged is not None:
            staged.close()
        store.close()


def _record_added_results(store: Store, spec, replacing: bool, identity_now: Callable[[], dict]) -> None:
    """After a run that added to the results in place (finished or not): record what they are
    computed with now, for an identity that depends on them (the label maps of the detected
    pairs' images)."""
    if spec is not None and spec.replaces and not replacing:
        store.set_results_options(spec.name, identity_now())


def _open_staging(store: Store, ws: Workspace, stage: str, recorded: dict, run_id: int, path: Path) -> Store:
    """The staged store of a run that replaces results: the staging database a cut-off run
    with the same options left (when nothing ran since), or a new one."""
    header = staging_header(path)
    last_other = store.previous_run_id(run_id)
    if header is not None and header.get("stage") == stage and header.get("options") == recorded \
            and header.get("run_id") == last_other:
        log.info("%s: resuming the replacement of its results that an earlier run began", stage)
    else:
        log.info("%s options or inputs changed since its results were computed: they are computed again beside "
                 "the old ones, which stay until this run finishes (and what depends on them)", stage)
        path.unlink(missing_ok=True)
        tables, resets = _staged_tables(stage)
        create_staging(store, path, tables, resets, {"stage": stage, "options": recorded, "run_id": run_id})
    staged = open_staged(path, ws.database)
    set_staging_value(staged, "run_id", run_id)
    return staged
