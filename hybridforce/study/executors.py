"""Where the cells of a study run: this process, a local process pool, or a dask cluster.

A *cell* is the unit of work of a study: a chunk of samples of one feature configuration,
or one pipeline × repeat (fit, predict, evaluate, save). A cell is a picklable function of
a plain-dict spec that writes its outputs atomically and returns a small JSON-ready dict,
so any executor can run it and the same spec gives the same numbers anywhere: every cell
limits torch and BLAS to ``threads_per_worker`` threads, whichever process it lands in.

``local`` runs cells in spawned worker processes (:class:`~.supervised_pool.SupervisedPool`),
so that a cell that dies in native code (a segmentation fault, an abort) fails alone: the
executor hands its spec to ``on_death`` and goes on with a fresh worker. ``isolate: false``
with one worker runs cells in this process, in order (for debugging; a crash then ends the
study). ``dask`` submits cells to a
``dask.distributed.Client`` at the scheduler address from the YAML or ``--scheduler``, or to a
``LocalCluster`` of worker processes started for the study. Cluster workers must see the
study's files (data set, output folder) at the same paths: a shared file system.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from hybridforce.environment import temporary_environment
from hybridforce.interrupts import starting_workers
from hybridforce.progress import progress
from hybridforce.study.supervised_pool import SupervisedPool, WorkerDied

__all__ = ["Executor", "LocalExecutor", "DaskExecutor", "make_executor", "limit_threads",
           "local_workers", "EXECUTORS", "CellDiedError"]

logger = logging.getLogger(__name__)


@contextmanager
def limit_threads(threads: int):
    """Run a block with ``threads`` torch, open3d and BLAS/OpenMP threads, then restore them."""
    import open3d  # parallelises with TBB, which no environment variable limits
    import torch
    from threadpoolctl import threadpool_limits

    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    open3d.utility.set_max_threads(int(threads))
    try:
        with threadpool_limits(limits=int(threads)):
            yield
    finally:
        torch.set_num_threads(before)
        open3d.utility.set_max_threads(0)


class _Collector(logging.Handler):
    """Keeps the formatted log records of a cell run in a worker process."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.lines: list[tuple[int, str]] = []
        self.setFormatter(logging.Formatter("%(name)s: %(message)s"))

    def emit(self, record):
        self.lines.append((record.levelno, self.format(record)))


_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _run_cell(fn: Callable[[dict], dict], spec: dict, threads: int,
              capture: bool = False) -> dict:
    """Run one cell with limited threads; in a worker, return its log lines too."""
    if not capture:
        with limit_threads(threads):
            return fn(spec)
    # libraries that load later in this worker (open3d's OpenMP) read these at load time;
    # threadpool_limits covers the ones already loaded
    for var in _THREAD_VARIABLES:
        os.environ[var] = str(int(threads))
    root = logging.getLogger("hybridforce")
    collector = _Collector()
    root.addHandler(collector)
    level = root.level
    root.setLevel(logging.INFO)
    try:
        with limit_threads(threads):
            result = fn(spec)
    finally:
        root.removeHandler(collector)
        root.setLevel(level)
    return {**result, "_log": collector.lines}


class CellDiedError(RuntimeError):
    """A cell's worker process died and the caller gave no ``on_death`` to record it."""


def _died(on_death: Callable[[dict, str], dict] | None, spec: dict, reason: str) -> dict:
    """The result standing for a cell whose worker died (``on_death(spec, reason)``)."""
    logger.error("a cell's worker died: %s", reason)
    if on_death is None:
        raise CellDiedError(reason)
    return on_death(spec, reason)


def _replay(result: dict) -> dict:
    """Re-emit a worker's log lines here (into study.log) and drop them from the result."""
    for level, line in result.pop("_log", []):
        logger.log(level, "[worker] %s", line)
    return result


class Executor:
    """Runs cells; :meth:`run` yields ``(spec index, result)`` as cells finish.

    A cell whose worker process dies (native code crashed, the process was killed) yields
    ``on_death(spec, reason)`` as its result, ``reason`` a line such as "the worker
    process died with SIGSEGV (segmentation fault)"; without ``on_death`` it raises
    :class:`CellDiedError`.
    """

    kind = "base"

    def __init__(self, threads_per_worker: int = 1):
        self.threads_per_worker = int(threads_per_worker)

    def run(self, fn: Callable[[dict], dict], specs: list[dict], *, desc: str = "",
            on_death: Callable[[dict, str], dict] | None = None
            ) -> Iterator[tuple[int, dict]]:
        raise NotImplementedError

    def close(self) -> None:
        """Release workers (a no-op for executors without any)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def describe(self) -> dict:
        return {"kind": self.kind, "threads_per_worker": self.threads_per_worker}


class LocalExecutor(Executor):
    """Spawned worker processes that may die alone, or this process (``isolate=False`` with
    one worker)."""

    kind = "local"

    def __init__(self, workers: int = 1, threads_per_worker: int = 1, isolate: bool = True):
        super().__init__(threads_per_worker)
        self.workers = int(workers)
        self.isolate = bool(isolate) or self.workers > 1
        self._pool = None

    def _get_pool(self) -> SupervisedPool:
        if self._pool is None:
            # workers start with the thread counts in their environment: OpenMP libraries
            # read them once, when the worker first loads them
            self._pool = SupervisedPool(self.workers, {var: str(self.threads_per_worker)
                                                       for var in _THREAD_VARIABLES})
        return self._pool

    def run(self, fn, specs, *, desc="", on_death=None):
        if not self.isolate:
            for i, spec in progress(enumerate(specs), total=len(specs), desc=desc):
                yield i, _run_cell(fn, spec, self.threads_per_worker)
            return
        if not specs:
            return
        tasks = [(fn, spec, self.threads_per_worker, True) for spec in specs]
        for i, result in progress(self._get_pool().run(_run_cell, tasks), total=len(specs),
                                  desc=desc):
            if isinstance(result, WorkerDied):
                yield i, _died(on_death, specs[i], result.reason)
            else:
                yield i, _replay(result)

    def close(self):
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def describe(self):
        return {**super().describe(), "workers": self.workers, "isolate": self.isolate}


class DaskExecutor(Executor):
    """Cells on a ``dask.distributed`` cluster (a local one when no scheduler is given)."""

    kind = "dask"

    def __init__(self, scheduler: str | None = None, workers: int = 1,
                 threads_per_worker: int = 1):
        super().__init__(threads_per_worker)
        self.scheduler = scheduler
        self.workers = int(workers)
        self._client = None
        self._cluster = None

    def _get_client(self):
        if self._client is None:
            import dask
            from dask.distributed import Client, LocalCluster

            if self.scheduler:
                logger.info("connecting to dask scheduler %s", self.scheduler)
                try:
                    self._client = Client(self.scheduler, timeout="20s")
                except (OSError, ValueError) as exc:  # ValueError: a malformed address
                    from hybridforce.errors import InputError

                    raise InputError(f"executor.scheduler: cannot reach dask scheduler "
                                     f"{self.scheduler!r} ({exc})") from None
            else:
                logger.info("starting a local dask cluster of %d worker processes",
                            self.workers)
                # its worker processes ignore Ctrl-C (the interrupt closes the cluster)
                # its scheduler, workers and dashboard listen on loopback only; a cell whose
                # worker dies is retried once on another worker, then reported (KilledWorker)
                with temporary_environment({var: str(self.threads_per_worker)
                                   for var in _THREAD_VARIABLES}), starting_workers("spawn"), \
                        dask.config.set({"distributed.scheduler.allowed-failures": 1}):
                    self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                                 processes=True, host="127.0.0.1",
                                                 dashboard_address="127.0.0.1:0")
                self._client = Client(self._cluster)
        return self._client

    def run(self, fn, specs, *, desc="", on_death=None):
        if not specs:
            return
        from dask.distributed import as_completed as dask_completed
        from distributed.scheduler import KilledWorker

        client = self._get_client()
        stamp = time.time_ns()
        futures = [client.submit(_run_cell, fn, spec, self.threads_per_worker, True,
                                 pure=False, key=f"{desc or 'cell'}-{i}-{stamp}")
                   for i, spec in enumerate(specs)]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in progress(dask_completed(futures), total=len(futures), desc=desc):
                i = index[fut.key]
                try:
                    result = fut.result()
                except KilledWorker as exc:   # its workers died running it, every retry
                    yield i, _died(on_death, specs[i], f"the dask workers died running it "
                                   f"({exc})")
                    continue
                yield i, _replay(result)
        except BaseException:
            client.cancel(futures)
            raise

    def close(self):
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def describe(self):
        return {**super().describe(), "workers": self.workers, "scheduler": self.scheduler}


EXECUTORS = {"local": LocalExecutor, "dask": DaskExecutor}


def local_workers(workers: int) -> int:
    """Worker processes to start on this machine: ``workers``, at most one per CPU available.

    Every worker imports torch and holds its cell's data; more of them than CPUs only adds
    memory (a YAML asking for 1,000 workers would otherwise start 1,000 processes).
    """
    from hybridforce.environment import available_cpus

    available = available_cpus()
    if workers > available:
        logger.warning("executor.workers: %d asked for, %d CPUs available: starting %d",
                       workers, available, available)
    return max(1, min(int(workers), available))


def make_executor(spec, *, kind: str | None = None, scheduler: str | None = None) -> Executor:
    """The executor of an :class:`~.schema.ExecutorSpec`, with command-line overrides.

    ``scheduler`` implies ``kind="dask"``. Workers started on this machine (a local pool, a
    local dask cluster) are capped by :func:`local_workers`.
    """
    from hybridforce.errors import look_up_option

    kind = kind or ("dask" if scheduler else spec.kind)
    look_up_option(kind, EXECUTORS, what="executor")
    if kind == "dask":
        address = scheduler or spec.scheduler
        workers = spec.workers if address else local_workers(spec.workers)
        return DaskExecutor(address, workers, spec.threads_per_worker)
    return LocalExecutor(local_workers(spec.workers), spec.threads_per_worker,
                         getattr(spec, "isolate", True))
