"""Worker processes that may die: a pool that tells which task a dead worker was running.

``concurrent.futures.ProcessPoolExecutor`` answers the death of one worker (a segmentation
fault or an abort in native code: a torch kernel, open3d, HDF5) by breaking the whole pool:
every running and pending task fails with ``BrokenProcessPool``, and nothing says which
task killed it. A study must lose only that task. :class:`SupervisedPool` gives each worker
one task at a time over its own pipe, so the parent always knows what a worker holds; when
a worker's process ends without answering, that task is reported as died (with the signal
or exit status), a fresh worker takes its place, and the other tasks go on.

Workers are spawned, ignore Ctrl-C (:mod:`hybridforce.interrupts`: the parent answers it
and stops them) and end by themselves when their parent is gone (a parent killed by
SIGKILL leaves no worker behind computing for nobody).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import wait

from hybridforce.environment import temporary_environment
from hybridforce.interrupts import ignore_interrupts, starting_workers, stop_processes

__all__ = ["SupervisedPool", "WorkerDied", "exit_description"]

logger = logging.getLogger(__name__)

#: Seconds between a worker's checks that its parent is still there.
_PARENT_POLL_S = 1.0


@dataclass(frozen=True)
class WorkerDied:
    """What :meth:`SupervisedPool.run` yields for a task whose worker process ended.

    Attributes
    ----------
    exitcode : int or None
        The process's exit status; negative: killed by signal ``-exitcode``.
    reason : str
        One line, e.g. ``"the worker process died with SIGSEGV (segmentation fault)"``.
    """

    exitcode: int | None
    reason: str


def exit_description(exitcode: int | None) -> str:
    """``"died with SIGSEGV (segmentation fault)"``, ``"exited with status 3"``, ..."""
    if exitcode is None:
        return "vanished"
    if exitcode < 0:
        try:
            sig = signal.Signals(-exitcode)
        except ValueError:
            return f"died with signal {-exitcode}"
        text = signal.strsignal(sig) or ""
        return f"died with {sig.name}" + (f" ({text.lower()})" if text else "")
    return f"exited with status {exitcode}"


class _RemoteError(Exception):
    """An exception of a task that could not be sent back as it was."""


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(_PARENT_POLL_S)
        if os.getppid() != parent:
            os._exit(70)  # EX_SOFTWARE: orphaned, nobody waits for the result


def _worker_main(conn, parent: int) -> None:
    """Worker loop: take ``(fn, args)``, answer ``("ok", result)`` or ``("error", exc)``."""
    ignore_interrupts()
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True,
                     name="parent-watch").start()
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        fn, args = task
        try:
            answer = ("ok", fn(*args))
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
            answer = ("error", exc, traceback.format_exc())
        try:
            conn.send(answer)
        except Exception as exc:  # noqa: BLE001 - an unpicklable result or exception
            conn.send(("error", _RemoteError(f"{type(exc).__name__}: {exc}"), ""))


class _Worker:
    def __init__(self, ctx, environment: dict[str, str]):
        self.conn, child = ctx.Pipe()
        with temporary_environment(environment), starting_workers("spawn"):
            self.process = ctx.Process(target=_worker_main, args=(child, os.getpid()),
                                       daemon=True, name="hybridforce-worker")
            self.process.start()
        child.close()
        self.task: int | None = None

    def give(self, i: int, fn: Callable, args: tuple) -> None:
        self.task = i
        self.conn.send((fn, args))


class SupervisedPool:
    """A pool of ``workers`` spawned processes that survives the death of one.

    Parameters
    ----------
    workers : int
        Processes working at once.
    environment : dict of str, optional
        Environment variables the workers start with (e.g. OpenMP thread counts, read by
        native libraries when they load).
    """

    def __init__(self, workers: int, environment: dict[str, str] | None = None):
        if int(workers) < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = int(workers)
        self.environment = dict(environment or {})
        self._ctx = multiprocessing.get_context("spawn")
        self._idle: list[_Worker] = []

    def _give(self, i: int, fn: Callable, args: tuple) -> _Worker:
        """Hand task ``i`` to an idle worker that is still alive, else to a new one."""
        while self._idle:
            worker = self._idle.pop()
            if worker.process.is_alive():
                try:
                    worker.give(i, fn, args)
                    return worker
                except (OSError, ValueError):   # it died between the check and the send
                    pass
            worker.process.join(1.0)
            worker.conn.close()
        worker = _Worker(self._ctx, self.environment)
        worker.give(i, fn, args)
        return worker

    def run(self, fn: Callable, tasks: list[tuple]) -> Iterator[tuple[int, object]]:
        """Run ``fn(*args)`` for every ``args`` of ``tasks``; yield ``(i, result)`` as they
        finish, with a :class:`WorkerDied` as the result of a task whose worker died.

        An exception raised by a task is raised here (the others are stopped first).
        """
        pending = list(range(len(tasks)))[::-1]
        busy: list[_Worker] = []
        try:
            while pending or busy:
                while pending and len(busy) < self.workers:
                    i = pending.pop()
                    busy.append(self._give(i, fn, tasks[i]))
                ready = wait([w.conn for w in busy] + [w.process.sentinel for w in busy])
                for worker in list(busy):
                    answered = worker.conn in ready
                    if not answered and worker.process.sentinel not in ready:
                        continue
                    i = worker.task
                    try:
                        answer = worker.conn.recv() if answered or worker.conn.poll() \
                            else None
                    except (EOFError, OSError):
                        answer = None
                    busy.remove(worker)
                    if answer is None:             # the process ended without answering
                        worker.process.join(5.0)
                        code = worker.process.exitcode
                        worker.conn.close()
                        yield i, WorkerDied(code, f"the worker process {exit_description(code)}")
                        continue
                    worker.task = None
                    self._idle.append(worker)
                    if answer[0] == "error":
                        exc, text = answer[1], answer[2]
                        if text:
                            logger.debug("task %d failed in its worker:\n%s", i, text)
                        raise exc
                    yield i, answer[1]
        except BaseException:
            self._stop(busy)
            raise

    def _stop(self, busy: list[_Worker]) -> None:
        """Stop the workers that run tasks now (Ctrl-C, an error): terminate, then kill."""
        stop_processes([w.process for w in busy])
        for w in busy:
            w.conn.close()

    def close(self) -> None:
        """Ask the idle workers to end, and make sure they do."""
        workers, self._idle = self._idle, []
        for w in workers:
            try:
                w.conn.send(None)
            except (OSError, ValueError):
                pass
        deadline = time.monotonic() + 5.0
        for w in workers:
            w.process.join(max(0.0, deadline - time.monotonic()))
        stop_processes([w.process for w in workers], timeout=1.0)
        for w in workers:
            w.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
