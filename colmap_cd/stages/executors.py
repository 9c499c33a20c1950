"""The executors that run work units: ``LocalExecutor``, a pool of forked processes on this
machine, and ``DaskExecutor``, the workers of a dask.distributed cluster. Each owns the state its
workers keep between units (``WorkerState``, built by a picklable factory in each worker process,
or each dask worker thread), and yields ``task(state, item)`` for every item to the one process
that writes: the stages (``StageContext.map``), and report, localize and synth.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import uuid
from dataclasses import dataclass
from functools import partial
from typing import Callable, Iterator

from threadpoolctl import threadpool_limits
from tqdm import tqdm

from colmap_cd.colmap.workspace import forget_inherited_locks
from colmap_cd.errors import InputError
from colmap_cd.kernel.preload import wait_for_preload

MIN_ITEMS_FOR_POOL = 4
PR_SET_PDEATHSIG = 1  # prctl(2)
DASK_CONNECT_TIMEOUT = "10s"
DASK_UNITS_IN_FLIGHT_PER_THREAD = 4  # submitted ahead of the results: bounds the driver's memory


class WorkerState:
    """What a worker keeps between work units (a read-only connection, caches). Built by a
    stage's picklable factory in each worker process; ``close`` releases it."""

    def close(self) -> None:
        store = getattr(self, "store", None)
        if store is not None:
            store.close()


def executor_for(options) -> "LocalExecutor | DaskExecutor":
    """The executor options name (``executor``, ``num_workers``, ``scheduler`` of StageOptions)."""
    if options.executor == "dask":
        return DaskExecutor(options.scheduler)
    return LocalExecutor(options.num_workers)


class LocalExecutor:
    """Forked processes on this machine (the parent's imports and read-only state come along),
    ``num_workers`` of them (0: every core); with one worker, or few items, this process."""

    def __init__(self, num_workers: int = 0):
        self.num_workers = num_workers or os.cpu_count() or 1

    def map(self, items: list, task: Callable, make_state: Callable[[], WorkerState], progress: bool = True,
            unit: str = "item", desc: str = "", chunksize: int = 2) -> Iterator:
        """Yield ``task(state, item)`` for every item, in any order, with a progress bar."""
        use_pool = self.num_workers > 1 and len(items) >= MIN_ITEMS_FOR_POOL
        pool, slot = None, None
        bar = tqdm(total=len(items), desc=desc, unit=unit, disable=not progress)
        try:
            if use_pool:
                wait_for_preload()
                key = uuid.uuid4().hex
                pool = multiprocessing.get_context("fork").Pool(
                    self.num_workers, initializer=_start_pool_worker, initargs=(key, task, make_state, os.getpid()))
                results = pool.imap_unordered(partial(_run_pool_unit, key), items, chunksize=chunksize)
            else:
                slot = _WorkerSlot.start(task, make_state, single_threaded=False)
                results = map(slot.run, items)
            for result in results:
                bar.update(1)
                yield result
            if pool is not None:
                pool.close()
                pool.join()
                pool = None
        finally:
            bar.close()
            if pool is not None:  # an error or an interrupt: stop the workers
                pool.terminate()
            if slot is not None:
                slot.close()


@dataclass
class _WorkerSlot:
    """One map()'s task and the state a worker built for it (or the error building it raised,
    raised from each work unit instead: an initialiser that raises makes a pool start new
    workers for ever), with the BLAS limiter kept for the worker's life."""

    task: Callable
    state: WorkerState | Exception
    limiter: object = None

    @classmethod
    def start(cls, task: Callable, make_state: Callable[[], WorkerState], single_threaded: bool) -> "_WorkerSlot":
        # One BLAS thread per process when the processes already use every core (the limiter
        # restores the old limits when collected).
        limiter = threadpool_limits(1) if single_threaded else None
        try:
            state = make_state()
        except Exception as e:  # noqa: BLE001
            state = e
        return cls(task, state, limiter)

    def run(self, item):
        if isinstance(self.state, Exception):
            raise self.state
        return self.task(self.state, item)

    def close(self) -> None:
        if isinstance(self.state, WorkerState):
            self.state.close()


# In a pool's worker process: its slot for each map() it serves, by the map's key (a worker
# process serves one pool, and a pool one map).
_POOL_SLOTS: dict[str, _WorkerSlot] = {}


def _start_pool_worker(key: str, task: Callable, make_state: Callable[[], WorkerState], parent_pid: int) -> None:
    # pycolmap installs glog's failure handler, which prints a stack trace on SIGTERM; the
    # pool terminates its workers with SIGTERM after an error, and the user should see only
    # the error. Ctrl-C reaches the whole process group: the driver stops the pool, and a
    # worker would only print its own traceback.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    forget_inherited_locks()
    # The kernel kills this worker when its parent dies (Linux): a pool's workers would
    # otherwise go on with their queue after the driver was killed.
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the parent died before prctl
        os._exit(1)
    _POOL_SLOTS[key] = _WorkerSlot.start(task, make_state, single_threaded=True)


def _run_pool_unit(key: str, item):
    return _POOL_SLOTS[key].run(item)


@dataclass
class _DaskRun:
    """What every work unit of one map() shares, sent to each worker once."""

    key: str
    task: Callable
    make_state: Callable[[], WorkerState]


class DaskExecutor:
    """The workers of the dask.distributed cluster at ``scheduler``. A worker thread keeps one
    state per map(), built on its first work unit (dask runs several units at once in one worker
    process, one per thread); at most DASK_UNITS_IN_FLIGHT_PER_THREAD chunks per worker thread
    are submitted ahead of the results."""

    # In each worker process: (map key, thread id) -> state.
    _states: dict[tuple[str, int], WorkerState] = {}
    _states_lock = threading.Lock()

    def __init__(self, scheduler: str):
        self.scheduler = scheduler

    def map(self, items: list, task: Callable, make_state: Callable[[], WorkerState], progress: bool = True,
            unit: str = "item", desc: str = "", chunksize: int = 2) -> Iterator:
        """Yield ``task(state, item)`` for every item, in any order, computed on the cluster."""
        from distributed import Client, as_completed

        if not items:
            return
        try:
            client = Client(self.scheduler, timeout=DASK_CONNECT_TIMEOUT, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"--scheduler {self.scheduler}: no dask scheduler answers there ({e})") from None
        run = _DaskRun(uuid.uuid4().hex, task, make_state)
        chunks = iter([items[i:i + chunksize] for i in range(0, len(items), chunksize)])
        bar = tqdm(total=len(items), desc=desc, unit=unit, disable=not progress)
        try:
            threads = sum(client.nthreads().values())
            if not threads:
                raise InputError(f"--scheduler {self.scheduler}: the cluster has no workers")
            shared = client.scatter(run, broadcast=True)
            running = as_completed([client.submit(DaskExecutor._chunk, shared, chunk, pure=False)
                                    for _, chunk in zip(range(DASK_UNITS_IN_FLIGHT_PER_THREAD * threads), chunks)],
                                   loop=client.loop)
            for future in running:
                results = future.result()
                future.release()
                chunk = next(chunks, None)
                if chunk is not None:
                    running.add(client.submit(DaskExecutor._chunk, shared, chunk, pure=False))
                for result in results:
                    bar.update(1)
                    yield result
        finally:
            bar.close()
            with contextlib.suppress(Exception):  # the cluster may be what failed
                client.run(DaskExecutor._close_states, run.key)
            client.close()

    @staticmethod
    def _chunk(run: _DaskRun, chunk: list) -> list:
        slot = (run.key, threading.get_ident())
        state = DaskExecutor._states.get(slot)
        if state is None:
            state = run.make_state()
            with DaskExecutor._states_lock:
                DaskExecutor._states[slot] = state
        return [run.task(state, item) for item in chunk]

    @staticmethod
    def _close_states(key: str) -> None:
        with DaskExecutor._states_lock:
            states = [DaskExecutor._states.pop(slot) for slot in [s for s in DaskExecutor._states if s[0] == key]]
        for state in states:
            state.close()

    @staticmethod
    def states_left() -> int:
        """How many worker states this process holds (none once every map() ended)."""
        return len(DaskExecutor._states)
