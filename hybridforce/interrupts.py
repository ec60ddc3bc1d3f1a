"""Worker processes that Ctrl-C does not reach: the parent alone answers an interrupt.

A terminal sends SIGINT to its whole process group. Workers that took it would each raise
KeyboardInterrupt wherever they were (printing a ``Process ForkPoolWorker-N`` traceback),
and one that died holding a lock of its pool's queues (reading a task, sending a result)
would hang the parent's shutdown for good. So workers ignore SIGINT from the start:

- :func:`starting_workers` holds SIGINT off while they start (forked children inherit this
  thread's blocked signal mask; spawned ones inherit an ignored SIGINT, not the mask), and an
  interrupt that comes meanwhile reaches this process when the block ends;
- :func:`ignore_interrupts`, their initializer, ignores it for good and unblocks it.

The parent, on KeyboardInterrupt (or any error), stops its workers within a bounded time
(:func:`stop_pool`, :func:`stop_executor`: terminate, then kill what is left) and re-raises,
so the command line prints its one line. Nothing a worker was computing is kept: every
result is written by the parent (simulations) or atomically by the cell (studies).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator

__all__ = ["ignore_interrupts", "starting_workers", "worker_pool", "stop_pool",
           "stop_executor", "stop_processes", "recording_interrupts", "interrupted",
           "raise_if_interrupted"]

logger = logging.getLogger(__name__)

#: Seconds a pool or its workers get to stop once interrupted, before they are killed.
STOP_TIMEOUT_S = 5.0

_SIGMASK = hasattr(signal, "pthread_sigmask")


_INTERRUPTED = threading.Event()


def _record_and_raise(signum, frame):
    _INTERRUPTED.set()
    raise KeyboardInterrupt


@contextlib.contextmanager
def recording_interrupts() -> Iterator[None]:
    """Ctrl-C raises KeyboardInterrupt as usual inside the block, and is also recorded.

    A KeyboardInterrupt that lands in a finaliser (``__del__``, a weakref callback) is
    swallowed by Python, so the command would go on as if nothing happened; the record lets
    long loops stop at their next step (:func:`raise_if_interrupted`) and the command line
    report the interrupt instead of success (:func:`interrupted`). Python would also print
    it ("Exception ignored in: <function WeakValueDictionary...remove>" and a traceback);
    inside the block such a recorded interrupt is not printed (``sys.unraisablehook``), so
    that Ctrl-C ends a command with its one line only.
    """
    _INTERRUPTED.clear()
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is signal.SIG_IGN:   # e.g. a background job
        yield
        return
    previous = signal.signal(signal.SIGINT, _record_and_raise)
    previous_hook = sys.unraisablehook

    def quiet_recorded_interrupt(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and _INTERRUPTED.is_set():
            return                             # recorded: the next safe point stops
        previous_hook(unraisable)

    sys.unraisablehook = quiet_recorded_interrupt
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = previous_hook


def interrupted() -> bool:
    """Whether Ctrl-C came since :func:`recording_interrupts` began."""
    return _INTERRUPTED.is_set()


def raise_if_interrupted() -> None:
    """A safe point of a long loop: raise KeyboardInterrupt if Ctrl-C came (and was lost)."""
    if _INTERRUPTED.is_set():
        raise KeyboardInterrupt


def ignore_interrupts(initializer: Callable | None = None, *args) -> None:
    """Initializer of a worker process: ignore SIGINT, then run ``initializer(*args)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if _SIGMASK:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if initializer is not None:
        initializer(*args)


@contextlib.contextmanager
def starting_workers(method: str = "fork") -> Iterator[None]:
    """A block that starts worker processes (of start ``method``) without them taking SIGINT
    before :func:`ignore_interrupts` runs in them.

    SIGINT is blocked in this thread (``fork`` children inherit the mask; an interrupt in
    the meantime is delivered here when the block ends). ``spawn`` and ``forkserver``
    children do not inherit the mask, so for them SIGINT is also ignored during the block
    (an ignored disposition survives ``exec``). Outside the main thread (where signal
    handlers cannot change) only the workers' initializer protects them.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    ignore = method != "fork"
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if _SIGMASK else None
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN) if ignore else None
    try:
        yield
    finally:
        if ignore:
            signal.signal(signal.SIGINT, handler)
        if blocked is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)   # a pending SIGINT lands here


@contextlib.contextmanager
def worker_pool(ctx, processes: int, initializer: Callable | None = None,
                initargs: tuple = ()):
    """``with ctx.Pool(processes, initializer, initargs) as pool``, with workers that ignore
    SIGINT; on any exception (Ctrl-C included) the pool is stopped by :func:`stop_pool`
    before the exception goes on."""
    pool = None
    try:
        with starting_workers(ctx.get_start_method()):
            pool = ctx.Pool(processes, initializer=ignore_interrupts,
                            initargs=(initializer, *initargs))
        yield pool
    except BaseException:
        if pool is not None:
            stop_pool(pool)
        raise
    pool.terminate()


def stop_pool(pool, timeout: float = STOP_TIMEOUT_S) -> None:
    """Terminate a ``multiprocessing`` pool, waiting at most ``timeout`` seconds, then kill
    its workers that are left.

    ``Pool.terminate`` can block for good when a worker died holding a queue lock (killed
    while sending a result); it runs in a daemon thread here so that the caller goes on.
    """
    workers = list(getattr(pool, "_pool", None) or [])   # the pool's processes, as started
    stopper = threading.Thread(target=pool.terminate, name="pool-terminate", daemon=True)
    stopper.start()
    stopper.join(timeout)
    if stopper.is_alive():
        logger.debug("worker pool did not terminate within %.0f s: killing its workers",
                     timeout)
    stop_processes(workers + list(getattr(pool, "_pool", None) or []), timeout=1.0)


def stop_executor(executor, timeout: float = STOP_TIMEOUT_S) -> None:
    """Shut a ``concurrent.futures.ProcessPoolExecutor`` down without waiting for the cells
    that run: cancel the pending ones, terminate (then kill) the workers."""
    processes = list((getattr(executor, "_processes", None) or {}).values())
    executor.shutdown(wait=False, cancel_futures=True)
    stop_processes(processes, timeout)


def stop_processes(processes, timeout: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM the processes that are alive, reap them within ``timeout`` seconds in all, and
    SIGKILL those left."""
    alive = [p for p in dict.fromkeys(processes) if p.is_alive()]
    for p in alive:
        with contextlib.suppress(OSError, ValueError):
            p.terminate()
    deadline = time.monotonic() + timeout
    for p in alive:
        with contextlib.suppress(OSError, ValueError, AssertionError):
            p.join(max(0.0, deadline - time.monotonic()))
    for p in alive:
        with contextlib.suppress(OSError, ValueError, AssertionError):
            if p.is_alive():
                p.kill()
                p.join(1.0)
