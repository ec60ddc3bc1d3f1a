"""``hybridforce bench NAME``: one JSON object of benchmark records.

Each benchmark lives beside the code it measures, as ``run(sizes, repeats, device)`` in a
``benchmark`` module returning a list of records ``{"name", "size", "metric", "value",
"unit", ...}`` (extra keys such as ``device`` are allowed). This module adds the
environment and the common envelope::

    {"benchmark": NAME, "environment": {...}, "records": [...]}
"""

from __future__ import annotations

import importlib
import os
import platform
from datetime import UTC, datetime

from hybridforce.errors import look_up_option

__all__ = ["BENCHMARKS", "run_benchmark", "environment", "format_benchmark", "record"]

#: Benchmark name -> module holding its ``run`` function.
BENCHMARKS = {
    "simulate": "hybridforce.sim.benchmark",
    "flow": "hybridforce.features.benchmark",
    "estimators": "hybridforce.estimators.benchmark",
    "cnn": "hybridforce.estimators.nets.benchmark",
    "stream": "hybridforce.stream.benchmark",
}


def record(name: str, size: int, metric: str, value: float, unit: str, **extra) -> dict:
    """One benchmark figure in the common record format."""
    return {"name": name, "size": int(size), "metric": metric, "value": float(value),
            "unit": unit, **extra}


def environment() -> dict:
    """Versions, CPU count and accelerator of this machine, for benchmark and study records."""
    import numpy
    import scipy
    import sklearn

    env = {
        "time": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "scikit-learn": sklearn.__version__,
    }
    try:
        import torch

        env["torch"] = torch.__version__
        env["torch_threads"] = torch.get_num_threads()
        env["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:  # pragma: no cover - torch is a dependency
        env["torch"] = None
    from hybridforce import __version__

    env["hybridforce"] = __version__
    return env


def run_benchmark(name: str, *, sizes=None, repeats=None, device=None) -> dict:
    """Run benchmark ``name`` and return the JSON-ready envelope with its records."""
    name = look_up_option(name, BENCHMARKS, what="benchmark")
    if device is not None:
        from hybridforce.estimators.nets.runtime import resolve_device

        resolve_device(device)  # InputError for an unknown or unavailable device
    module = importlib.import_module(BENCHMARKS[name])
    sizes = list(sizes) if sizes else [32, 64]
    records = module.run(sizes=sizes, repeats=repeats, device=device)
    return {"benchmark": name, "environment": environment(), "records": records}


def format_benchmark(result: dict) -> str:
    """A plain-text table of a benchmark result."""
    lines = [f"benchmark {result['benchmark']}"]
    for r in result["records"]:
        lines.append(f"  {r['name']:<16} {r['size']:>4}  {r['metric']:<24} "
                     f"{r['value']:>12.4g} {r['unit']}")
    return "\n".join(lines)
