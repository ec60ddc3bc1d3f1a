"""``hybridforce bench cnn``: size, latency and training speed of the paper's networks.

For every architecture (paper layout, ``width=16``) and grid size, on one device:

- ``params``: trainable parameters;
- ``latency_ms_median``, ``latency_ms_p95``: one estimate (batch 1) through
  :meth:`CNNForceEstimator.predict`, from the numpy pair to the force in newtons, input
  preparation and host-device copies included;
- ``train_pairs_per_s``: optimisation steps on batches already on the device (the model's
  own throughput; the data pipeline is not timed). Batch 8 on CPU, 64 on CUDA. One record
  per arithmetic, each with ``precision`` and ``memory_format``: the float32 reference
  (default memory layout, as PyTorch trains by default) and, where ``fit`` resolves
  ``precision="auto"`` to something else, the path ``fit`` takes (e.g. bfloat16 autocast in
  the channels-last layout on a CPU with AMX). The variants' steps are timed interleaved
  (one step of each in turn) and the median is taken, so that a change of machine load
  during the run hits them alike.

Every record carries ``device`` (``"cpu"`` or ``"cuda"``), ``device_name`` and the batch
size. CPU figures depend heavily on machine load: compare records of one run.
"""

from __future__ import annotations

import copy
import logging
import platform
import time

import numpy as np
import torch

from hybridforce.bench.records import record
from hybridforce.estimators.nets import runtime
from hybridforce.estimators.nets.architectures import ARCHITECTURES, prepare_input
from hybridforce.estimators.nets.estimator import CNNForceEstimator, train_step
from hybridforce.progress import progress
from hybridforce.timing import time_calls

__all__ = ["run"]

logger = logging.getLogger(__name__)

_DEFAULTS = {  # device type -> (latency repeats, training steps, training batch size)
    "cpu": (10, 5, 8),
    "cuda": (100, 20, 64),
}


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return platform.processor() or platform.machine()


def _latency_ms(est: CNNForceEstimator, pair: np.ndarray, repeats: int) -> np.ndarray:
    # warm-up: allocator, cuDNN autotuning, lazy initialisation
    return time_calls(lambda: est.predict(pair, batch_size=1), repeats, warmup=3)


def _training_variants(name: str, device: torch.device, mixed_precision: bool,
                       memory_format: str = "auto") -> list[tuple[str, torch.memory_format]]:
    """(precision, memory format) pairs to time: the float32 reference, then ``fit``'s path."""
    arch = ARCHITECTURES[name]
    variants = [("float32", torch.contiguous_format)]
    precision = runtime.resolve_precision("auto", device, name, mixed_precision)
    fmt = runtime.training_memory_format(name, arch.spatial_dims, device, precision,
                                         memory_format)
    if (precision, fmt) not in variants:
        variants.append((precision, fmt))
    return variants


def _train_pairs_per_s(est: CNNForceEstimator, name: str, size: int, steps: int,
                       batch_size: int, device: torch.device, variants) -> list[float]:
    """Training throughput (pairs/s) of each (precision, memory format) in ``variants``."""
    rng = np.random.default_rng(0)
    pairs = rng.random((batch_size, 2, size, size, size), dtype=np.float32)
    x = torch.from_numpy(prepare_input(name, pairs)).to(device)
    y = torch.rand(batch_size, 3, generator=torch.Generator().manual_seed(0)).to(device)
    runs = []
    for precision, fmt in variants:
        network = copy.deepcopy(est.network_).to(memory_format=fmt).train()
        optimizer = torch.optim.Adam(network.parameters(), lr=est.learning_rate)
        scaler = runtime.make_grad_scaler(device, precision)
        args = (network, optimizer, scaler, x, y, device, precision, fmt)
        train_step(*args)  # warm-up: allocator, oneDNN / cuDNN primitive caches
        runs.append(args)
    times = [[] for _ in runs]
    for _ in range(steps):
        for args, spent in zip(runs, times):
            runtime.synchronize(device)
            start = time.perf_counter()
            train_step(*args)
            runtime.synchronize(device)
            spent.append(time.perf_counter() - start)
    return [batch_size / float(np.median(t)) for t in times]


def run(sizes=(32, 64), repeats=None, device=None, memory_format="auto") -> list[dict]:
    """Benchmark records for every architecture and grid edge in ``sizes``.

    Parameters
    ----------
    sizes : sequence of int
        Edges of the cubic working grid (the paper's is 64).
    repeats : int, optional
        Batch-1 predictions timed per case (default: 10 on CPU, 100 on CUDA); the number of
        timed training steps per variant is a fifth of it, at least 2 (default: 5 on CPU,
        20 on CUDA).
    device : str, optional
        ``"cpu"`` or ``"cuda"``; None or ``"auto"`` runs on the CPU and, when present, on
        CUDA too.
    memory_format : {"auto", "contiguous", "channels_last"}
        The layout of ``fit``'s path and of the latency runs (``CNNForceEstimator``'s
        parameter): ``"auto"`` is what a study uses.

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
        records += _run_on(dev, [int(s) for s in sizes], repeats, memory_format)
    return records


def _run_on(device: torch.device, sizes: list[int], repeats: int | None,
            memory_format: str = "auto") -> list[dict]:
    n_latency, n_steps, batch_size = _DEFAULTS[device.type]
    if repeats is not None:
        n_latency, n_steps = int(repeats), max(2, int(repeats) // 5)
    if device.type == "cpu":
        runtime.tune_cpu_allocator()
    extra = {"device": device.type, "device_name": _device_name(device)}
    records = []
    cases = [(name, size) for size in sizes for name in ARCHITECTURES]
    for name in ARCHITECTURES:  # a forced layout this CPU fails: refused before any timing
        CNNForceEstimator(name, device=str(device), memory_format=memory_format
                          )._check_machine()
    with runtime.deterministic(device):
        for name, size in progress(cases, total=len(cases), desc=f"bench cnn ({device.type})"):
            torch.manual_seed(0)
            est = CNNForceEstimator(name, device=str(device), memory_format=memory_format)
            est.build((size, size, size), device)
            est.network_.eval()
            pair = np.random.default_rng(1).random((1, 2, size, size, size),
                                                   dtype=np.float32)
            latency = _latency_ms(est, pair, n_latency)
            variants = _training_variants(name, device, est.mixed_precision, memory_format)
            throughput = _train_pairs_per_s(est, name, size, n_steps, batch_size, device,
                                            variants)
            records += [
                record(name, size, "params", est.n_parameters_, "count", **extra),
                record(name, size, "latency_ms_median", np.median(latency), "ms",
                       batch_size=1, repeats=n_latency, **extra),
                record(name, size, "latency_ms_p95", np.percentile(latency, 95), "ms",
                       batch_size=1, repeats=n_latency, **extra),
            ]
            records += [
                record(name, size, "train_pairs_per_s", value, "pairs/s",
                       batch_size=batch_size, steps=n_steps, precision=precision,
                       memory_format=runtime.memory_format_name(fmt), **extra)
                for (precision, fmt), value in zip(variants, throughput)]
            logger.info("%s %d³ on %s: %d params, %.1f ms, %s pairs/s", name, size,
                        device.type, est.n_parameters_, np.median(latency),
                        ", ".join(f"{v:.1f} ({p})" for (p, _), v in zip(variants, throughput)))
            del est
            if device.type == "cuda":
                torch.cuda.empty_cache()
    return records
