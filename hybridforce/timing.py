"""Wall-clock timing of repeated calls: the one timing loop of studies and benchmarks.

Timings on shared machines are noisy; report medians and high percentiles, compare figures
measured in the same run, and keep a yardstick beside them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

__all__ = ["time_calls", "time_each", "summarise_ms"]


def time_calls(function: Callable[[], Any], repeats: int, *, warmup: int = 1) -> np.ndarray:
    """Milliseconds of ``repeats`` calls of ``function()`` after ``warmup`` untimed calls.

    Returns
    -------
    ndarray of shape (repeats,)
    """
    for _ in range(max(int(warmup), 0)):
        function()
    times = np.empty(max(int(repeats), 0))
    for i in range(len(times)):
        start = time.perf_counter()
        function()
        times[i] = (time.perf_counter() - start) * 1e3
    return times


def time_each(function: Callable[[Any], Any], items: Iterable, *,
              warmup: int = 1) -> np.ndarray:
    """Milliseconds of ``function(item)`` for every item; the first ``warmup`` items are
    also called once untimed beforehand (lazy imports, allocations).

    Returns
    -------
    ndarray of shape (n_items,)
    """
    items = list(items)
    for item in items[:max(int(warmup), 0)]:
        function(item)
    times = np.empty(len(items))
    for i, item in enumerate(items):
        start = time.perf_counter()
        function(item)
        times[i] = (time.perf_counter() - start) * 1e3
    return times


def summarise_ms(times_ms) -> dict:
    """``{"median", "p95", "max", "n"}`` of timings in ms (None entries when empty)."""
    times_ms = np.asarray(times_ms, dtype=np.float64)
    if times_ms.size == 0:
        return {"median": None, "p95": None, "max": None, "n": 0}
    return {"median": float(np.median(times_ms)), "p95": float(np.percentile(times_ms, 95)),
            "max": float(times_ms.max()), "n": int(times_ms.size)}
