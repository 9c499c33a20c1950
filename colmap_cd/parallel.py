"""Running a stage's per-pair work over processes, writing results in batches.

Workers are forked (the parent's imports and read-only state come along), each initialised once
with its own resources (a read-only database connection, one BLAS thread); results stream back
in any order and are handed to ``write`` every ``write_batch`` results, each call one
transaction in the caller, so an interrupted run keeps what was written.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
from dataclasses import asdict
from typing import Callable

from tqdm import tqdm

log = logging.getLogger(__name__)

MIN_ITEMS_FOR_POOL = 4


def run_batched(items: list, task: Callable, init: Callable, init_args: tuple, write: Callable[[list], None],
                num_workers: int = 0, write_batch: int = 64, desc: str = "", progress: bool = True,
                chunksize: int = 2, cleanup: Callable[[], None] | None = None) -> None:
    """Apply ``task`` to every item and pass the results, in lists of up to ``write_batch``,
    to ``write``.

    ``init(*init_args, single_threaded)`` prepares a worker (in this process when one worker is
    enough or there are few items); ``cleanup()`` then releases this process's worker state.
    """
    num_workers = num_workers or os.cpu_count() or 1
    use_pool = num_workers > 1 and len(items) >= MIN_ITEMS_FOR_POOL
    buffer, pool = [], None
    bar = tqdm(total=len(items), desc=desc, unit="pair", disable=not progress)
    try:
        if use_pool:
            pool = multiprocessing.get_context("fork").Pool(num_workers, initializer=init,
                                                            initargs=(*init_args, True))
            results = pool.imap_unordered(task, items, chunksize=chunksize)
        else:
            init(*init_args, False)
            results = map(task, items)
        for result in results:
            buffer.append(result)
            bar.update(1)
            if len(buffer) >= write_batch:
                write(buffer)
                buffer = []
        if buffer:
            write(buffer)
        if pool is not None:
            pool.close()
            pool.join()
            pool = None
    finally:
        bar.close()
        if pool is not None:  # an error or an interrupt: stop the workers
            pool.terminate()
        if cleanup is not None:
            cleanup()


def result_options(options) -> dict:
    """A stage's options dataclass as recorded in cd_runs: JSON-ready, without the fields
    marked ``metadata={"runtime": True}`` (they do not change results)."""
    runtime = {f for f, spec in options.__dataclass_fields__.items() if spec.metadata.get("runtime")}
    out = {k: v for k, v in asdict(options).items() if k not in runtime}
    return json.loads(json.dumps(out))  # tuples become lists, as they read back from cd_runs


def redo_if_options_changed(store, stage: str, options, reset: Callable[[], int]) -> None:
    """When the stage's last run (in cd_runs) had other result options, ``reset()`` sends its
    pairs back to be done again (one transaction) and returns how many."""
    recorded = store.last_run_options(stage)
    if recorded is not None and recorded != options.result_options():
        with store.transaction():
            count = reset()
        log.info("%s options changed since the last run: %d pairs will be done again", stage, count)


def release_worker(state: dict) -> None:
    """Close a worker's database connection and forget its state."""
    if "store" in state:
        state["store"].close()
    state.clear()
