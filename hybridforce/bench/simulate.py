"""``hybridforce bench simulate``: simulator throughput (pairs per second).

Measures :func:`~hybridforce.sim.simulate_dataset` end to end — planning, rendering in
worker processes, writing the HDF5 file — for the ``phantom`` preset without stored
displacement, on cubic working grids. Each reference is rendered once and shared by its
L = 20 samples, as in the acquisition protocol.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from hybridforce.bench.records import record
from hybridforce.sim.dataset import render_workers, simulate_dataset

__all__ = ["run"]

#: Pairs simulated per measurement at each grid edge (a few seconds each on 2 cores).
PAIRS = {16: 400, 32: 200, 64: 40, 128: 20}


def run(sizes=(32, 64), repeats=None, device=None) -> list[dict]:
    """Throughput of the phantom preset at each grid edge in ``sizes``.

    Parameters
    ----------
    sizes : sequence of int
        Edges of the cubic working grid.
    repeats : int, optional
        Measurements per size (default 3); the median is reported.
    device : ignored
        The simulator runs on CPU.

    Returns
    -------
    list of dict
        One ``pairs_per_s`` record per size (``repeats``, ``n_pairs``, ``workers``,
        ``all_values`` as extra fields).
    """
    repeats = 3 if repeats is None else max(1, int(repeats))
    records = []
    with tempfile.TemporaryDirectory(prefix="hybridforce-bench-sim-") as tmp:
        for size in sizes:
            size = int(size)
            n = PAIRS.get(size, max(20, int(40 * (64 / size) ** 3)))
            rates = []
            for r in range(repeats):
                path = Path(tmp) / f"phantom-{size}-{r}.h5"
                start = time.perf_counter()
                simulate_dataset(path, preset="phantom", n_pairs=n, shape=(size,) * 3, seed=r)
                rates.append(n / (time.perf_counter() - start))
                path.unlink()
            records.append(record("phantom", size, "pairs_per_s", statistics.median(rates),
                                  "pairs/s", repeats=repeats, n_pairs=n,
                                  workers=render_workers(None, n), all_values=rates))
    return records
