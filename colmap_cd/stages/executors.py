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
import multiprocessing.connection
import os
import pickle
import signal
import sys
import threading
import traceback
import uuid
from dataclasses import dataclass
from typing import Callable, Iterator

from threadpoolctl import threadpool_limits
from tqdm import tqdm

from colmap_cd.colmap.workspace import forget_inherited_locks
from colmap_cd.errors import InputError, WorkerDiedError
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
                pool = _ForkedPool(self.num_workers, task, make_state)
                results = pool.map_unordered([items[i:i + chunksize] for i in range(0, len(items), chunksize)])
            else:
                slot = _WorkerSlot.start(task, make_state, single_threaded=False)
                results = map(slot.run, items)
            for result in results:
                bar.update(1)
                yield result
            if pool is not None:
                pool.close()
                pool = None
        finally:
            bar.close()
            if pool is not None:  # an error or an interrupt: stop the workers
                pool.terminate()
            if slot is not None:
                slot.close()


class _ForkedPool:
    """Worker processes forked from this one, each with its own task queue and result pipe, so
    that a worker that dies (the out-of-memory killer, an abort in a library) is seen at once and
    holds no lock another process waits for: multiprocessing's Pool replaces a dead worker and
    waits for ever for the chunk it held, and its terminate() waits for the shared queue's lock
    the dead worker may hold."""

    def __init__(self, num_workers: int, task: Callable, make_state: Callable[[], WorkerState]):
        context = multiprocessing.get_context("fork")
        self.workers: list[_Worker] = []
        try:
            for _ in range(num_workers):
                tasks = context.Queue()
                results, results_in_child = context.Pipe(duplex=False)
                process = context.Process(target=_serve, daemon=True,
                                          args=(tasks, results_in_child, task, make_state, os.getpid()))
                process.start()
                results_in_child.close()
                self.workers.append(_Worker(process, tasks, results))
        except BaseException:  # no fork left (out of memory), or an interrupt: no worker stays behind
            self.terminate()
            raise

    def map_unordered(self, chunks: list[list]) -> Iterator:
        """The results of every chunk's items, a chunk at a time as workers finish them; the first
        error of a work unit is raised after the results before it in its chunk, and a worker
        that ends raises WorkerDiedError."""
        waiting = iter(chunks)
        left = len(chunks)

        def feed(worker: _Worker) -> None:
            # Two chunks ahead while there are enough for every worker: a worker then has its next
            # chunk while this process writes; one at the end, so that no worker holds a chunk
            # another one, idle, could run.
            nonlocal left
            while worker.in_flight < (2 if left > len(self.workers) else 1) and left:
                # Pickled here: the queue's feeder thread would drop a chunk it cannot pickle, and
                # this process would wait for its results for ever.
                worker.tasks.put(pickle.dumps(next(waiting), pickle.HIGHEST_PROTOCOL))
                worker.in_flight += 1
                left -= 1

        for worker in self.workers:
            feed(worker)
        by_handle = {h: w for w in self.workers for h in (w.results, w.process.sentinel)}
        while any(w.in_flight for w in self.workers):
            busy = [h for w in self.workers if w.in_flight for h in (w.results, w.process.sentinel)]
            for handle in multiprocessing.connection.wait(busy):
                worker = by_handle[handle]
                if worker.in_flight == 0 or (handle is worker.process.sentinel and worker.results.poll()):
                    continue  # already read, or its result is read through its pipe
                try:
                    results, error = worker.results.recv()
                except EOFError:
                    raise WorkerDiedError(_how_it_died(worker.process)) from None
                worker.in_flight -= 1
                feed(worker)
                yield from results
                if error is not None:
                    raise error[0] from _RemoteTraceback(error[1])

    def close(self) -> None:
        """Let the workers finish (they close their states) and reap them."""
        for worker in self.workers:
            worker.tasks.put(None)
        for worker in self.workers:
            worker.process.join()
            worker.close()

    def terminate(self) -> None:
        """Stop the workers now (SIGTERM) and reap them."""
        for worker in self.workers:
            worker.process.terminate()
        for worker in self.workers:
            worker.process.join()
            worker.tasks.cancel_join_thread()  # what was still to send goes with the worker
            worker.close()


@dataclass
class _Worker:
    process: multiprocessing.Process
    tasks: object  # multiprocessing Queue: pickled chunks (lists of items), None to stop
    results: multiprocessing.connection.Connection  # (results, None or (error, its traceback))
    in_flight: int = 0

    def close(self) -> None:
        self.tasks.close()
        self.results.close()


class _RemoteTraceback(Exception):
    """The traceback of an error in a worker process, as the cause of the error raised here."""

    def __str__(self) -> str:
        return self.args[0]


def _how_it_died(process: multiprocessing.Process) -> str:
    process.join()
    how = (f"was killed by {signal.Signals(-process.exitcode).name}" if process.exitcode < 0
           else f"exited with status {process.exitcode}")
    return f"a worker process {how} in the middle of its work (out of memory? fewer --workers need less)"


@dataclass
class _WorkerSlot:
    """One map()'s task and the state a worker built for it (or the error building it raised,
    raised from each work unit instead, so that it reaches the driver as a unit's error would),
    with the BLAS limiter kept for the worker's life."""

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


def _serve(tasks, results, task: Callable, make_state: Callable[[], WorkerState], parent_pid: int) -> None:
    """A pool's worker process: runs the chunks of ``tasks`` and sends each one's results (and the
    first error of its units, with its traceback) through ``results``, until None comes."""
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
    slot = _WorkerSlot.start(task, make_state, single_threaded=True)
    try:
        while (pickled := tasks.get()) is not None:
            chunk = pickle.loads(pickled)
            done, error = [], None
            try:
                for item in chunk:
                    done.append(slot.run(item))
            except Exception as e:  # noqa: BLE001 - raised again in the driver
                error = (_picklable(e), traceback.format_exc())
            try:
                results.send((done, error))
            except (pickle.PicklingError, TypeError, AttributeError) as e:
                results.send(([], (RuntimeError(f"a work unit's result cannot be sent back: {e}"),
                                   traceback.format_exc())))
    finally:
        slot.close()


def _picklable(error: Exception) -> Exception:
    """The error itself when it crosses processes whole, else a RuntimeError that names it."""
    try:
        pickle.loads(pickle.dumps(error))
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(error).__name__}: {error}")
    return error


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
        from distributed.client import FutureCancelledError
        from distributed.scheduler import KilledWorker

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
                try:
                    results = future.result()
                except KilledWorker as e:  # the scheduler gave up after allowed-failures deaths
                    last = getattr(e.last_worker, "address", e.last_worker)
                    raise WorkerDiedError(f"the dask workers running one work unit died {e.allowed_failures + 1} "
                                          f"times, the last {last} (out of memory? their logs say)") from None
                except FutureCancelledError as e:  # e.g. the workers holding the scattered task died
                    raise WorkerDiedError(f"dask cancelled a work unit ({e.reason}): did its workers die? "
                                          "their logs say") from None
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
