"""``hybridforce bench cnn``: size, latency and training speed of the paper's networks.

For every architecture (paper layout, ``width=16``) and grid size, on one device:

- ``params``: trainable parameters;
- ``latency_ms_median``, ``latency_ms_p95``: one estimate (batch 1) through
  :meth:`CNNForceEstimator.predict`, from the numpy pair to the force in newtons, input
  preparation and host-device copies included;
- ``train_pairs_per_s``: optimisation steps on batches already on the device (the model's
  own throughput; the data pipeline is not timed). Batch 8 on CPU, 64 on CUDA, with the
  mixed precision that ``fit`` uses there.

Every record carries ``device`` (``"cpu"`` or ``"cuda"``), ``device_name`` and the batch
size. CPU figures depend heavily on machine load: compare records of one run.
"""

from __future__ import annotations

import logging
import platform
import time

import numpy as np
import torch

from hybridforce.bench.records import record
from hybridforce.estimators.nets import runtime
from hybridforce.estimators.nets.architectures import ARCHITECTURES, prepare_input
from hybridforce.estimators.nets.estimator import CNNForceEstimator, _train_batch
from hybridforce.progress import progress
from hybridforce.timing import time_calls

__all__ = ["run"]

logger = logging.getLogger(__name__)

_DEFAULTS = {  # device type -> (latency repeats, training steps, training batch size)
    "cpu": (10, 3, 8),
    "cuda": (100, 20, 64),
}


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return platform.processor() or platform.machine()


def _latency_ms(est: CNNForceEstimator, pair: np.ndarray, repeats: int) -> np.ndarray:
    # warm-up: allocator, cuDNN autotuning, lazy initialisation
    return time_calls(lambda: est.predict(pair, batch_size=1), repeats, warmup=3)


def _train_pairs_per_s(est: CNNForceEstimator, name: str, size: int, steps: int,
                       batch_size: int, device: torch.device) -> float:
    rng = np.random.default_rng(0)
    pairs = rng.random((batch_size, 2, size, size, size), dtype=np.float32)
    x = torch.from_numpy(prepare_input(name, pairs)).to(device)
    y = torch.rand(batch_size, 3, generator=torch.Generator().manual_seed(0)).to(device)
    network = est.network_
    network.train()
    optimizer = torch.optim.Adam(network.parameters(), lr=est.learning_rate)
    scaler = runtime.make_grad_scaler(device, est.mixed_precision)
    _train_batch(network, optimizer, scaler, x, y, device, est.mixed_precision)  # warm-up
    runtime.synchronize(device)
    start = time.perf_counter()
    for _ in range(steps):
        _train_batch(network, optimizer, scaler, x, y, device, est.mixed_precision)
    runtime.synchronize(device)
    elapsed = time.perf_counter() - start
    network.eval()
    return steps * batch_size / elapsed


def run(sizes=(32, 64), repeats=None, device=None) -> list[dict]:
    """Benchmark records for every architecture and grid edge in ``sizes``.

    Parameters
    ----------
    sizes : sequence of int
        Edges of the cubic working grid (the paper's is 64).
    repeats : int, optional
        Batch-1 predictions timed per case (default: 10 on CPU, 100 on CUDA); the number of
        timed training steps is a fifth of it, at least 2 (default: 3 on CPU, 20 on CUDA).
    device : str, optional
        ``"cpu"`` or ``"cuda"``; None or ``"auto"`` runs on the CPU and, when present, on
        CUDA too.

    Returns
    -------
    list of dict
        Records as described in the module docstring.
    """
    if device is None or device == "auto":
        devices = [torch.device("cpu")] + ([torch.device("cuda")]
                                           if torch.cuda.is_available() else [])
    else:
        devices = [runtime.resolve_device(device)]
    records = []
    for dev in devices:
        records += _run_on(dev, [int(s) for s in sizes], repeats)
    return records


def _run_on(device: torch.device, sizes: list[int], repeats: int | None) -> list[dict]:
    n_latency, n_steps, batch_size = _DEFAULTS[device.type]
    if repeats is not None:
        n_latency, n_steps = int(repeats), max(2, int(repeats) // 5)
    if device.type == "cpu":
        runtime.tune_cpu_allocator()
    extra = {"device": device.type, "device_name": _device_name(device)}
    records = []
    cases = [(name, size) for size in sizes for name in ARCHITECTURES]
    with runtime.deterministic(device):
        for name, size in progress(cases, total=len(cases), desc=f"bench cnn ({device.type})"):
            torch.manual_seed(0)
            est = CNNForceEstimator(name, device=str(device))
            est._build((size, size, size), device)
            est.network_.eval()
            pair = np.random.default_rng(1).random((1, 2, size, size, size),
                                                   dtype=np.float32)
            latency = _latency_ms(est, pair, n_latency)
            throughput = _train_pairs_per_s(est, name, size, n_steps, batch_size, device)
            records += [
                record(name, size, "params", est.n_parameters_, "count", **extra),
                record(name, size, "latency_ms_median", np.median(latency), "ms",
                       batch_size=1, repeats=n_latency, **extra),
                record(name, size, "latency_ms_p95", np.percentile(latency, 95), "ms",
                       batch_size=1, repeats=n_latency, **extra),
                record(name, size, "train_pairs_per_s", throughput, "pairs/s",
                       batch_size=batch_size, steps=n_steps,
                       mixed_precision=bool(device.type == "cuda" and est.mixed_precision),
                       **extra),
            ]
            logger.info("%s %d³ on %s: %d params, %.1f ms, %.1f pairs/s", name, size,
                        device.type, est.n_parameters_, np.median(latency), throughput)
            del est
            if device.type == "cuda":
                torch.cuda.empty_cache()
    return records
