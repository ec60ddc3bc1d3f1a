"""Where and how the networks run: device choice, determinism, mixed precision, CPU tuning.

CPU lessons applied here (measured on a 2-core Xeon with AVX-512 and AMX):

- glibc returns large activation buffers to the operating system on every pass, and the
  page faults on re-allocation cost about half the CPU time of a 64³ network.
  :func:`tune_cpu_allocator` keeps freed memory in the process (``mallopt``), at a higher
  peak memory; set ``HYBRIDFORCE_MALLOPT=0`` to leave the allocator alone.
- ``channels_last(_3d)`` memory layout: measured here with SIAMCNN at 64³, batch 1, it
  speeds CPU inference 1.6× with two threads but slows it 1.35× with one, and it slows the
  single-path DIFFCNN; so inference uses it on CPU only for Siamese networks with more than
  one thread (:func:`inference_memory_format`). Training
  keeps the default layout.
- ``torch.set_num_threads``: one thread is nearly as fast as two for batch-1 inference.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os

import torch

from hybridforce.errors import InputError

__all__ = ["resolve_device", "deterministic", "autocast", "make_grad_scaler",
           "tune_cpu_allocator", "inference_memory_format", "num_threads", "seed_everything",
           "synchronize"]

logger = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1  # glibc mallopt parameters (malloc.h)
_M_MMAP_MAX = -4
_allocator_tuned = False


def resolve_device(device: str | torch.device | None) -> torch.device:
    """``"auto"`` (or None) gives CUDA when available, else CPU; other names are checked.

    Raises
    ------
    InputError
        An unknown device name, or CUDA asked for on a machine without it.
    """
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"device {device!r}: expected 'auto', 'cpu', 'cuda' or "
                         "'cuda:N'") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r}: CUDA is not available on this machine "
                         "(use device='auto' or 'cpu')")
    if resolved.type not in ("cpu", "cuda"):
        raise InputError(f"device {device!r}: only 'cpu' and 'cuda' are supported")
    return resolved


def seed_everything(seed: int) -> torch.Generator:
    """Seed torch's global generators and return a CPU generator for data shuffling."""
    torch.manual_seed(int(seed))
    return torch.Generator().manual_seed(int(seed))


@contextlib.contextmanager
def num_threads(n: int | None):
    """Set torch's CPU thread count to ``n`` inside the block (None: leave it)."""
    previous = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@contextlib.contextmanager
def deterministic(device: torch.device):
    """Use deterministic algorithms on CPU inside the block (restored afterwards).

    On CUDA, speed wins: cuDNN autotuning is switched on instead, so GPU runs with one seed
    agree closely but not bit for bit.
    """
    if device.type != "cpu":
        previous = torch.backends.cudnn.benchmark
        torch.backends.cudnn.benchmark = True
        try:
            yield
        finally:
            torch.backends.cudnn.benchmark = previous
        return
    enabled = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(enabled, warn_only=warn_only)


def _amp_dtype() -> torch.dtype:
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def autocast(device: torch.device, enabled: bool):
    """Mixed precision on CUDA (bfloat16 where supported, else float16); a no-op on CPU."""
    if enabled and device.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=_amp_dtype())
    return contextlib.nullcontext()


def make_grad_scaler(device: torch.device, enabled: bool):
    """A gradient scaler where float16 autocast needs one, else None."""
    if enabled and device.type == "cuda" and _amp_dtype() == torch.float16:
        return torch.amp.GradScaler("cuda")
    return None


def inference_memory_format(spatial_dims: int, device: torch.device,
                            siamese: bool = True) -> torch.memory_format:
    """The faster layout for inference: channels-last for Siamese networks on a
    multi-threaded CPU, else the default.

    Measured at batch 1 with two threads (network only): SIAMCNN 23.5 → 18.4 ms at 64³ and
    4.0 → 3.4 ms at 32³ with channels-last, but DIFFCNN− 27.2 → 32.5 ms and 4.0 → 4.4 ms —
    the Siamese paths run as a batch of two, which the channels-last kernels split across
    threads; a single path of batch one does not gain.
    """
    if device.type == "cpu" and siamese and torch.get_num_threads() > 1:
        return torch.channels_last_3d if spatial_dims == 3 else torch.channels_last
    return torch.contiguous_format


def synchronize(device: torch.device) -> None:
    """Wait for queued CUDA work (for timing); nothing on CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def tune_cpu_allocator() -> bool:
    """Keep freed memory in the process instead of returning it to the OS (glibc only).

    Called once per process before CPU work; ``HYBRIDFORCE_MALLOPT=0`` disables it.
    Returns whether the allocator was tuned.
    """
    global _allocator_tuned
    if _allocator_tuned:
        return True
    if os.environ.get("HYBRIDFORCE_MALLOPT", "1") == "0":
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        logger.debug("mallopt unavailable; CPU allocator left as it is")
        return False
    ok = mallopt(_M_MMAP_MAX, 0) == 1 and mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1
    _allocator_tuned = ok
    logger.debug("glibc allocator tuned for CNN workloads: %s", ok)
    return ok
