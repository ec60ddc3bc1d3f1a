"""``hybridforce bench NAME``: one JSON object of benchmark records.

Each benchmark is a module of this package with a public ``run(sizes, repeats, device,
**options)`` returning records (:mod:`~hybridforce.bench.records`); :func:`run_benchmark`
adds the environment and the common envelope::

    {"benchmark": NAME, "environment": {...}, "records": [...]}

============ ================================================= ==========================
name         what                                              module (``bench.<name>``)
============ ================================================= ==========================
simulate     simulator throughput                              ``simulate``
flow         3D flow accuracy and speed against scikit-image   ``flow``
estimators   ridge and GP fit time, latency, accuracy          ``estimators``
cnn          the paper's networks: size, latency, training     ``cnn``
stream       per-frame latency of live estimation              ``stream``
============ ================================================= ==========================

``sizes`` are always edges of cubic working grids; the estimators benchmark, which has no
grid, takes its training-set sizes as ``samples``.
"""

from __future__ import annotations

from collections.abc import Callable

from hybridforce.bench.records import format_benchmark, record
from hybridforce.environment import environment
from hybridforce.errors import look_up_option

__all__ = ["BENCHMARKS", "run_benchmark", "format_benchmark", "record"]


def _simulate() -> Callable:
    from hybridforce.bench.simulate import run

    return run


def _flow() -> Callable:
    from hybridforce.bench.flow import run

    return run


def _estimators() -> Callable:
    from hybridforce.bench.estimators import run

    return run


def _cnn() -> Callable:
    from hybridforce.bench.cnn import run

    return run


def _stream() -> Callable:
    from hybridforce.bench.stream import run

    return run


#: Benchmark name -> loader of its ``run`` function (imported on use).
BENCHMARKS: dict[str, Callable[[], Callable]] = {
    "simulate": _simulate, "flow": _flow, "estimators": _estimators, "cnn": _cnn,
    "stream": _stream,
}


def run_benchmark(name: str, *, sizes=None, repeats=None, device=None, **options) -> dict:
    """Run benchmark ``name`` and return the JSON-ready envelope with its records.

    Parameters
    ----------
    name : str
        A key of :data:`BENCHMARKS`.
    sizes : sequence of int, optional
        Edges of the cubic working grids (default 32 and 64).
    repeats : int, optional
        Timing repeats (default: the benchmark's).
    device : str, optional
        Torch device (``cpu``, ``cuda``) of the benchmarks that use one.
    **options
        Options of one benchmark (``samples`` for ``estimators``).
    """
    name = look_up_option(name, BENCHMARKS, what="benchmark")
    if device is not None:
        from hybridforce.estimators.nets.runtime import resolve_device

        resolve_device(device)  # InputError for an unknown or unavailable device
    sizes = [int(s) for s in sizes] if sizes else [32, 64]
    records = BENCHMARKS[name]()(sizes=sizes, repeats=repeats, device=device, **options)
    return {"benchmark": name, "environment": environment(), "records": records}
