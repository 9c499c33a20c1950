"""The executors' own behaviour on small tasks: the local pool's forked workers give every result
once, a unit's error is raised in the driver after the results before it, a worker that dies or
an item that cannot be sent ends the map at once with no worker process left behind; on dask, a
unit whose workers die is the same WorkerDiedError."""

import multiprocessing
import os
import pickle
import signal
import time

import pytest

from colmap_cd.errors import InputError, WorkerDiedError
from colmap_cd.stages.executors import LocalExecutor, WorkerState


class _Counter(WorkerState):
    def __init__(self):
        self.pid = os.getpid()
        self.units = 0


def _square(state: _Counter, item):
    state.units += 1
    if item == "die":
        os.kill(os.getpid(), signal.SIGKILL)
    if item == "bad":
        raise InputError("item 'bad' is bad input")
    return item * item, state.pid, state.units


def _map(items, workers=2, chunksize=2):
    return LocalExecutor(workers).map(items, _square, _Counter, progress=False, chunksize=chunksize)


@pytest.fixture
def no_workers_left():
    """A check that every child process started since the test began has ended (other tests'
    clusters may still run)."""
    before = set(multiprocessing.active_children())

    def check(timeout=10.0) -> bool:
        deadline = time.monotonic() + timeout
        while set(multiprocessing.active_children()) - before and time.monotonic() < deadline:
            time.sleep(0.05)
        return not set(multiprocessing.active_children()) - before
    return check


def test_every_item_once_on_worker_processes_that_keep_their_state(no_workers_left):
    results = list(_map(list(range(40)), chunksize=3))
    assert sorted(r[0] for r in results) == [i * i for i in range(40)]
    pids = {r[1] for r in results}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2
    for pid in pids:  # each worker's state counted its own units, one state per worker
        assert sorted(r[2] for r in results if r[1] == pid) == list(range(1, sum(r[1] == pid for r in results) + 1))
    assert no_workers_left()


def test_a_units_error_reaches_the_driver_with_its_type_and_the_workers_stop(no_workers_left):
    items = [1, 2, 3, 4, 5, "bad", 7, 8, 9, 10]
    seen = []
    with pytest.raises(InputError, match="item 'bad' is bad input") as caught:
        for result in _map(items, chunksize=3):
            seen.append(result[0])
    assert {16, 25} <= set(seen)  # the units before the bad one in its chunk came first
    assert "_square" in str(caught.value.__cause__)  # the worker's traceback, as the cause
    assert no_workers_left()


def test_a_worker_that_dies_ends_the_map_at_once(no_workers_left):
    started = time.monotonic()
    with pytest.raises(WorkerDiedError, match="a worker process was killed by SIGKILL in the middle of its work"):
        list(_map([1, 2, 3, "die", 5, 6, 7, 8], chunksize=1))
    assert time.monotonic() - started < 30
    assert no_workers_left()


def test_an_item_that_cannot_be_sent_is_an_error_here_not_a_wait(no_workers_left):
    with pytest.raises((TypeError, AttributeError, pickle.PicklingError), match="pickle"):
        list(_map([1, 2, 3, lambda: None, 5, 6]))
    assert no_workers_left()


def test_a_map_left_unfinished_stops_its_workers(no_workers_left):
    results = _map(list(range(100)), chunksize=1)
    next(results)
    results.close()
    assert no_workers_left()


@pytest.mark.parametrize("workers, message", [
    (2, r"^the dask workers running one work unit died 1 times, the last tcp://"),
    # The only worker held the scattered task: whether the scheduler first sees the unit's death or
    # the lost task (a cancelled unit) varies from run to run.
    (1, r"^(the dask workers running one work unit died 1 times"
        r"|dask cancelled a work unit \(.*\): did its workers die\?)"),
])
def test_a_dask_unit_that_kills_its_workers_is_a_worker_died_error(workers, message):
    """On dask the scheduler runs a unit whose worker died on another one; once it gave up
    (allowed-failures, 0 here) the map raises WorkerDiedError as the local pool does."""
    dask = pytest.importorskip("dask")
    distributed = pytest.importorskip("distributed")
    from colmap_cd.stages.executors import DaskExecutor

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                     dashboard_address=None, silence_logs=50) as cluster:
        executor = DaskExecutor(cluster.scheduler_address)
        with pytest.raises(WorkerDiedError, match=message):
            list(executor.map([1, 2, "die", 4], _square, _Counter, progress=False, chunksize=1))
