"""The environment record: what machine and which versions produced a result.

Benchmarks, studies and the report store it beside their figures, because timings are
only comparable on the same machine under the same load.
"""

from __future__ import annotations

import contextlib
import os
import platform
from datetime import UTC, datetime

__all__ = ["environment", "load_average", "available_cpus", "cpu_model",
           "temporary_environment"]


@contextlib.contextmanager
def temporary_environment(values: dict[str, str]):
    """Set environment variables for the duration of a block (processes started inside
    inherit them), then restore them as they were."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def cpu_model() -> str | None:
    """The CPU's model name (``/proc/cpuinfo``; None where there is none): timings and the
    kernels torch picks depend on it (AMD EPYC and Intel Xeon differ by 2x and in layout
    support)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    return value.strip()
    except OSError:
        pass
    return None


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the system has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def load_average() -> float | None:
    """The machine's 1-minute load average (None where the platform has none)."""
    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):  # pragma: no cover - not on every platform
        return None


def environment() -> dict:
    """Versions, CPU count, load and accelerator of this machine (JSON-ready)."""
    import numpy
    import scipy
    import sklearn

    from hybridforce import __version__

    env = {
        "time": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": available_cpus(),
        "load_avg": load_average(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "scikit-learn": sklearn.__version__,
    }
    import torch

    env["torch"] = torch.__version__
    env["torch_threads"] = torch.get_num_threads()
    env["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    env["hybridforce"] = __version__
    return env
