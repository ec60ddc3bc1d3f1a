"""The supervised worker pool: a task whose worker dies in native code fails alone.

The crashing task sends its own process a real SIGSEGV (or SIGABRT, as glibc does on a
corrupted heap), exactly what a faulting torch kernel does; the pool must name that task,
give the signal, replace the worker and finish every other task.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from hybridforce.study.executors import CellDiedError, LocalExecutor
from hybridforce.study.supervised_pool import SupervisedPool, WorkerDied, exit_description


def _square_or_die(x: int, die_with: int | None = None) -> int:
    if die_with is not None:
        import resource

        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))   # no core file from the test
        os.kill(os.getpid(), die_with)
        time.sleep(10)
    return x * x


def _pid(_: int) -> int:
    return os.getpid()


def _raise(x: int) -> int:
    raise ValueError(f"bad task {x}")


@pytest.mark.parametrize("sig, workers", [(signal.SIGSEGV, 1), (signal.SIGABRT, 2),
                                          (signal.SIGKILL, 2)])
def test_a_dying_task_fails_alone_and_the_others_finish(sig, workers):
    tasks = [(0,), (1,), (2, int(sig)), (3,), (4,)]
    with SupervisedPool(workers) as pool:
        results = dict(pool.run(_square_or_die, tasks))
    assert sorted(results) == [0, 1, 2, 3, 4]
    died = results.pop(2)
    assert isinstance(died, WorkerDied) and died.exitcode == -int(sig)
    assert sig.name in died.reason
    assert results == {0: 0, 1: 1, 3: 9, 4: 16}


def test_a_worker_killed_while_idle_is_replaced():
    with SupervisedPool(1) as pool:
        (_, first), = pool.run(_pid, [(0,)])
        os.kill(first, signal.SIGKILL)
        time.sleep(0.5)
        (_, second), = pool.run(_pid, [(1,)])
    assert second != first and second != os.getpid()


def test_a_task_that_raises_is_raised_here():
    with SupervisedPool(2) as pool, pytest.raises(ValueError, match="bad task 1"):
        list(pool.run(_raise, [(1,)]))


def test_exit_descriptions_name_the_signal():
    assert exit_description(-signal.SIGSEGV).startswith("died with SIGSEGV (segmentation")
    assert exit_description(3) == "exited with status 3"


def _cell(spec: dict) -> dict:
    if spec.get("die"):
        import resource

        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        os.kill(os.getpid(), signal.SIGSEGV)
    return {"n": spec["n"], "pid": os.getpid()}


@pytest.mark.parametrize("workers", [1, 2])
def test_the_local_executor_isolates_cells_even_with_one_worker(workers):
    specs = [{"n": 0}, {"n": 1, "die": True}, {"n": 2}]
    with LocalExecutor(workers=workers) as executor:
        results = dict(executor.run(_cell, specs, on_death=lambda spec, why: {
            "n": spec["n"], "died": why}))
        assert results[1] == {"n": 1, "died": "the worker process died with SIGSEGV "
                                              "(segmentation fault)"}
        assert [results[i]["n"] for i in (0, 2)] == [0, 2]
        assert {results[i]["pid"] for i in (0, 2)}.isdisjoint({os.getpid()})
        with pytest.raises(CellDiedError, match="SIGSEGV"):
            list(executor.run(_cell, [{"n": 3, "die": True}]))
