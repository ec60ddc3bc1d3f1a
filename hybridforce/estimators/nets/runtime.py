"""Where and how the networks run: device choice, determinism, mixed precision, CPU tuning.

CPU lessons applied here (measured on a 2-core Xeon with AVX-512 and AMX):

- glibc returns large activation buffers to the operating system on every pass, and the
  page faults on re-allocation cost about half the CPU time of a 64³ network.
  :func:`tune_cpu_allocator` keeps freed memory in the process (``mallopt``), at a higher
  peak memory; set ``HYBRIDFORCE_MALLOPT=0`` to leave the allocator alone.
- ``channels_last(_3d)`` memory layout: measured here with SIAMCNN at 64³, batch 1, it
  speeds CPU inference 1.6× with two threads but slows it 1.35× with one, and it slows the
  single-path DIFFCNN; so inference uses it on CPU only for Siamese networks with more than
  one thread (:func:`inference_memory_format`). Training uses the layout measured fastest
  per architecture and precision (:data:`CPU_TRAINING_PLAN`). Either only where the layout
  has been seen to compute correctly on the CPU that runs
  (:func:`~.layout_check.channels_last_works`): on an AMD EPYC with AVX2 the 2D
  channels-last gradients corrupt the heap, so the SURFCNNs train in the default layout
  there. ``memory_format="contiguous"`` or ``"channels_last"`` overrides the choice.
- bfloat16 autocast on CPUs with AMX-BF16 or AVX512-BF16 (:func:`cpu_bf16_support`)
  trains the 3D networks 1.4–2.1× faster; the 2D networks do not gain
  (:func:`resolve_precision`). Inference stays float32, so that predictions do not depend
  on the CPU: at 32³ and batch 1 bfloat16 was no faster (SIAMCNN 11.1 vs 10.5 ms, one
  thread); at 64³ it was (channels-last: SIAMCNN 67 vs 88 ms, DIFFCNN− 29 vs 66 ms), at
  about 1 % relative error of the outputs.
- ``torch.set_num_threads``: one thread is nearly as fast as two for batch-1 inference.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import logging
import os
from dataclasses import dataclass

import torch

from hybridforce.errors import InputError

__all__ = ["resolve_device", "deterministic", "autocast", "make_grad_scaler",
           "tune_cpu_allocator", "inference_memory_format", "num_threads", "seed_everything",
           "synchronize", "cpu_bf16_support", "resolve_precision", "CPUTrainingPlan",
           "CPU_TRAINING_PLAN", "training_memory_format", "channels_last_format",
           "memory_format_name", "PRECISIONS", "MEMORY_FORMATS", "check_memory_format"]

#: Values of the ``precision`` parameter of :class:`~.estimator.CNNForceEstimator`.
PRECISIONS = ("auto", "float32", "bfloat16")
#: Values of its ``memory_format`` parameter: the measured, checked choice or a fixed layout.
MEMORY_FORMATS = ("auto", "contiguous", "channels_last")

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
    """Set torch's CPU thread count to ``n`` inside the block (None: leave it), at most one
    thread per CPU available (more only add memory: 100,000 threads crash the process)."""
    from hybridforce.environment import available_cpus

    previous = torch.get_num_threads()
    if n is not None:
        cpus = available_cpus()
        if int(n) > cpus:
            logger.warning("n_threads: %d asked for, %d CPUs available: using %d", n, cpus,
                           cpus)
        torch.set_num_threads(max(1, min(int(n), cpus)))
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


@dataclass(frozen=True)
class CPUTrainingPlan:
    """What trains one architecture fastest on a CPU (measured, see :data:`CPU_TRAINING_PLAN`).

    Attributes
    ----------
    bf16_faster : bool
        bfloat16 autocast beats float32 on a CPU with native bfloat16 instructions.
    channels_last : frozenset of str
        The precisions (``"float32"``, ``"bfloat16"``) under which training in the
        channels-last memory layout beats the default layout.
    """

    bf16_faster: bool
    channels_last: frozenset


#: Architecture -> :class:`CPUTrainingPlan`. Measured on a 2-core Xeon with AMX-BF16 (torch
#: 2.13, oneDNN), paper layout (width 16), 32³, batch 8, one thread, median CPU time of a
#: training step over 6 interleaved rounds (float32 default layout = 1):
#:
#: ============== ============ ============ ========== =============
#: architecture   float32 + CL bfloat16     bf16 + CL  chosen
#: ============== ============ ============ ========== =============
#: siamcnn        1.59×        1.59×        2.09×      bf16, CL
#: diffcnn_minus  0.89×        1.23×        1.41×      bf16, CL
#: diffcnn_plus   0.92×        1.34×        1.53×      bf16, CL
#: surfcnn_mip    1.17×        1.00×        1.16×      float32, CL
#: surfcnn_depth  1.17×        0.97×        1.04×      float32, CL
#: ============== ============ ============ ========== =============
#:
#: The choice is a fixed table rather than a timing at fit time, so that one seed gives one
#: set of weights whatever the machine's load. The 2D networks are too small for bfloat16
#: to pay: their steps are bound by memory traffic, not by arithmetic.
CPU_TRAINING_PLAN: dict[str, CPUTrainingPlan] = {
    "siamcnn": CPUTrainingPlan(True, frozenset({"float32", "bfloat16"})),
    "diffcnn_minus": CPUTrainingPlan(True, frozenset({"bfloat16"})),
    "diffcnn_plus": CPUTrainingPlan(True, frozenset({"bfloat16"})),
    "surfcnn_mip": CPUTrainingPlan(False, frozenset({"float32", "bfloat16"})),
    "surfcnn_depth": CPUTrainingPlan(False, frozenset({"float32", "bfloat16"})),
}


def channels_last_format(spatial_dims: int) -> torch.memory_format:
    """``channels_last_3d`` for 3D networks, ``channels_last`` for 2D ones."""
    return torch.channels_last_3d if spatial_dims == 3 else torch.channels_last


def _channels_last_safe(spatial_dims: int, device: torch.device) -> bool:
    """CUDA kernels are taken as they are; on a CPU, the machine's own self-check decides."""
    if device.type != "cpu":
        return True
    from hybridforce.estimators.nets.layout_check import channels_last_works

    return channels_last_works(int(spatial_dims))


def check_memory_format(memory_format: str, spatial_dims: int, device: torch.device) -> None:
    """Refuse ``memory_format="channels_last"`` where the layout fails this CPU's self-check.

    Raises
    ------
    InputError
        The layout is forced and does not compute correctly here (it would crash the
        process or give wrong gradients).
    """
    if memory_format == "channels_last" and not _channels_last_safe(spatial_dims, device):
        from hybridforce.estimators.nets.layout_check import cpu_signature

        raise InputError(f"memory_format 'channels_last': the {spatial_dims}D channels-last "
                         "kernels failed this CPU's self-check "
                         f"({cpu_signature().split(' | ')[1] or 'this CPU'}); use 'auto' or "
                         "'contiguous'")


def training_memory_format(architecture: str, spatial_dims: int, device: torch.device,
                           precision: str, memory_format: str = "auto") -> torch.memory_format:
    """The memory layout that trains ``architecture``.

    ``memory_format="auto"``: the layout measured fastest (:data:`CPU_TRAINING_PLAN`),
    channels-last only where it passes this CPU's self-check; on CUDA the default layout
    (not measured here). ``"contiguous"`` / ``"channels_last"``: that layout (the latter
    refused by :func:`check_memory_format` where the self-check fails).
    """
    if memory_format == "contiguous":
        return torch.contiguous_format
    if memory_format == "channels_last":
        check_memory_format(memory_format, spatial_dims, device)
        return channels_last_format(spatial_dims)
    plan = CPU_TRAINING_PLAN.get(architecture)
    if device.type == "cpu" and plan is not None and precision in plan.channels_last \
            and _channels_last_safe(spatial_dims, device):
        return channels_last_format(spatial_dims)
    return torch.contiguous_format


def memory_format_name(fmt: torch.memory_format) -> str:
    """``"channels_last"`` for either channels-last layout, else ``"contiguous"``."""
    return "contiguous" if fmt == torch.contiguous_format else "channels_last"


@functools.lru_cache(maxsize=1)
def cpu_bf16_support() -> str | None:
    """The CPU's native bfloat16 matrix instructions: ``"amx_bf16"``, ``"avx512_bf16"`` or None.

    Asks torch (``torch.cpu._is_amx_tile_supported`` / ``_is_avx512_bf16_supported``) and
    falls back to the flags of ``/proc/cpuinfo``. Without them, bfloat16 arithmetic on the
    CPU is emulated and slower than float32.
    """
    flags: set[str] = set()
    try:
        if torch.cpu._is_amx_tile_supported():
            flags.add("amx_bf16")
        if torch.cpu._is_avx512_bf16_supported():
            flags.add("avx512_bf16")
    except AttributeError:
        try:
            with open("/proc/cpuinfo") as f:
                for line in f:
                    if line.startswith("flags"):
                        flags.update(line.split(":", 1)[1].split())
                        break
        except OSError:
            pass
    for name in ("amx_bf16", "avx512_bf16"):
        if name in flags:
            return name
    return None


def resolve_precision(precision: str, device: torch.device, architecture: str,
                      mixed_precision: bool = True) -> str:
    """The arithmetic that training uses: ``"float32"``, ``"bfloat16"`` or ``"float16"``.

    Parameters
    ----------
    precision : {"auto", "float32", "bfloat16"}
        ``"auto"``: on CUDA, bfloat16 autocast where the GPU supports it, else float16 with
        gradient scaling; on a CPU, bfloat16 autocast where the CPU has native bfloat16
        instructions (:func:`cpu_bf16_support`) and the architecture was measured faster with
        it (:data:`CPU_TRAINING_PLAN`), else float32.
    device : torch.device
    architecture : str
    mixed_precision : bool
        False forces float32 (whatever ``precision`` says).
    """
    if not mixed_precision or precision == "float32":
        return "float32"
    if precision == "bfloat16":
        if device.type == "cpu" and cpu_bf16_support() is None:
            logger.warning("this CPU has no native bfloat16 instructions: bfloat16 training "
                           "is emulated and slower than float32")
        return "bfloat16"
    if device.type == "cuda":
        return "bfloat16" if _amp_dtype() == torch.bfloat16 else "float16"
    plan = CPU_TRAINING_PLAN.get(architecture)
    if plan is not None and plan.bf16_faster and cpu_bf16_support() is not None:
        return "bfloat16"
    return "float32"


def autocast(device: torch.device, precision: str):
    """Autocast to ``precision`` (``"bfloat16"``/``"float16"``) on ``device``; float32: none.

    Under autocast the convolutions run in the lower precision; the parameters, their
    gradients and the optimizer state stay float32, and the network computes its pooled
    features, its head and (in the caller) the loss in float32.
    """
    if precision == "float32":
        return contextlib.nullcontext()
    dtype = {"bfloat16": torch.bfloat16, "float16": torch.float16}[precision]
    return torch.autocast(device_type=device.type, dtype=dtype)


def make_grad_scaler(device: torch.device, precision: str):
    """A gradient scaler where float16 autocast needs one, else None."""
    if precision == "float16" and device.type == "cuda":
        return torch.amp.GradScaler("cuda")
    return None


def inference_memory_format(spatial_dims: int, device: torch.device,
                            siamese: bool = True, memory_format: str = "auto"
                            ) -> torch.memory_format:
    """The faster layout for inference: channels-last for Siamese networks on a
    multi-threaded CPU (where it passes this CPU's self-check), else the default.

    Measured at batch 1 with two threads (network only): SIAMCNN 23.5 → 18.4 ms at 64³ and
    4.0 → 3.4 ms at 32³ with channels-last, but DIFFCNN− 27.2 → 32.5 ms and 4.0 → 4.4 ms —
    the Siamese paths run as a batch of two, which the channels-last kernels split across
    threads; a single path of batch one does not gain. ``memory_format`` other than
    ``"auto"`` fixes the layout, as for training.
    """
    if memory_format == "contiguous":
        return torch.contiguous_format
    if memory_format == "channels_last":
        check_memory_format(memory_format, spatial_dims, device)
        return channels_last_format(spatial_dims)
    if device.type == "cpu" and siamese and torch.get_num_threads() > 1 \
            and _channels_last_safe(spatial_dims, device):
        return channels_last_format(spatial_dims)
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
