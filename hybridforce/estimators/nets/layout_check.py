"""Whether the channels-last memory layout computes correctly on this machine: a self-check.

The channels-last layouts (``channels_last`` for 2D, ``channels_last_3d`` for 3D networks)
make some networks faster on a CPU (:data:`~.runtime.CPU_TRAINING_PLAN`), but they run other
native kernels than the default layout, and those kernels differ by instruction set. On an
AMD EPYC (family 25, AVX2, no AVX-512) the CPU build of torch 2.13 corrupts the heap when it
computes the gradient of a strided 1×1 ``Conv2d`` with fewer than 8 input channels in
``channels_last`` (``free(): invalid next size``, then an abort or a segmentation fault;
``scripts/repro_channels_last_conv2d.py`` reproduces it with torch alone). The 2D networks
have such a layer in their first shortcut at small widths; the 3D kernels were correct there,
and on a Xeon with AVX-512 and AMX both were.

A layout that can abort the process is not chosen from a table measured elsewhere: each
machine shows it in a child process first (:func:`channels_last_works`). The child computes,
in both layouts, the gradients of the convolutions the networks are built from (1×1 and 3×3,
stride 1 and 2, 1 to 8 and 16 input channels) and of a small :class:`~.network.ForceResNet`
training step, and compares them. The layout counts as working only if the child exits
normally and every gradient agrees; a crash, a mismatch or a child that hangs all mean "no".
The verdict is kept per process and in a small JSON file keyed by the torch version, the CPU
and the check's version (``HYBRIDFORCE_CACHE_DIR``, default ``~/.cache/hybridforce``), so it
costs a few seconds once per machine.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import platform
import signal
import subprocess
import sys
from pathlib import Path

__all__ = ["channels_last_works", "probe_command", "run_probe", "cpu_signature",
           "cache_file", "CHECK_VERSION"]

logger = logging.getLogger(__name__)

#: Bumped whenever the probe changes, so that older verdicts are not reused.
CHECK_VERSION = 1
#: Seconds the child may take before it counts as hung.
PROBE_TIMEOUT_S = 180.0


def cpu_signature() -> str:
    """The CPU as the kernels see it: model name and instruction-set flags (``/proc/cpuinfo``),
    else :func:`platform.processor`."""
    model, flags = "", ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = " ".join(sorted(value.split()))
                if model and flags:
                    break
    except OSError:
        pass
    return f"{platform.machine()} | {model or platform.processor()} | {flags}"


def cache_file() -> Path:
    """Where verdicts are kept (``$HYBRIDFORCE_CACHE_DIR/layout-checks.json``)."""
    root = os.environ.get("HYBRIDFORCE_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "hybridforce")
    return Path(root) / "layout-checks.json"


def _cache_key(spatial_dims: int) -> str:
    import torch

    text = f"{CHECK_VERSION}|{torch.__version__}|{cpu_signature()}|{spatial_dims}d"
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _read_cache() -> dict:
    try:
        with open(cache_file()) as f:
            data = json.load(f)
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def _write_cache(key: str, verdict: dict) -> None:
    from hybridforce.atomic import atomic_write_json

    data = _read_cache()
    data[key] = verdict
    try:
        cache_file().parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(cache_file(), data)
    except OSError as exc:  # a read-only home: the check runs again in the next process
        logger.debug("layout check not cached (%s)", exc)


def probe_command(spatial_dims: int) -> list[str]:
    """The child process of the check for ``spatial_dims``-D networks."""
    return [sys.executable, "-c",
            "import sys; from hybridforce.estimators.nets import layout_check as m; "
            f"sys.exit(m._probe({int(spatial_dims)}))"]


def run_probe(command: list[str], timeout: float = PROBE_TIMEOUT_S) -> dict:
    """Run a probe child; returns ``{"works": bool, "reason": str}``.

    ``works`` only for exit status 0; a signal (an abort, a segmentation fault), another
    exit status or a timeout is the ``reason`` it does not.
    """
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout,
                              env=env, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return {"works": False, "reason": f"the check did not finish within {timeout:g} s"}
    except OSError as exc:
        return {"works": False, "reason": f"the check could not start ({exc})"}
    if done.returncode == 0:
        return {"works": True, "reason": "gradients agree with the default layout"}
    if done.returncode < 0:
        try:
            name = signal.Signals(-done.returncode).name
        except ValueError:
            name = f"signal {-done.returncode}"
        reason = f"the check died with {name}"
    else:
        reason = f"the check exited with status {done.returncode}"
    tail = (done.stdout + done.stderr).strip().splitlines()[-1:]
    return {"works": False, "reason": reason + (f" ({tail[0][:200]})" if tail else "")}


@functools.cache
def channels_last_works(spatial_dims: int) -> bool:
    """Whether ``spatial_dims``-D networks may use the channels-last layout on this CPU.

    Runs the check in a child process the first time on a machine (module docstring),
    then answers from the process's and the disk's memory of it.
    """
    key = _cache_key(spatial_dims)
    verdict = _read_cache().get(key)
    if not isinstance(verdict, dict) or not isinstance(verdict.get("works"), bool):
        logger.info("checking the channels-last layout of %dD convolutions on this CPU "
                    "(once per machine)", spatial_dims)
        verdict = run_probe(probe_command(spatial_dims))
        verdict["cpu"] = cpu_signature().split(" | ")[1]
        _write_cache(key, verdict)
    if not verdict["works"]:
        logger.info("channels-last layout not used for %dD networks on this CPU: %s",
                    spatial_dims, verdict.get("reason"))
    return verdict["works"]


# -- the child -------------------------------------------------------------------------------
def _gradients(module, x, layout):
    """Input and parameter gradients of ``sum(module(x)²)``, module and input in ``layout``."""
    import copy

    m = copy.deepcopy(module).to(memory_format=layout)
    xx = x.detach().clone().contiguous(memory_format=layout).requires_grad_(True)
    m(xx).square().sum().backward()
    return [xx.grad.contiguous()] + [p.grad.contiguous() for p in m.parameters()]


def _agree(a, b) -> bool:

    return all(float((u - v).abs().max()) <= 1e-3 * float(u.abs().max()) + 1e-12
               for u, v in zip(a, b))


def _probe(spatial_dims: int) -> int:
    """Child process: 0 when every gradient agrees across layouts, 3 at the first mismatch
    (a native fault ends the process before it returns)."""
    import torch

    from hybridforce.estimators.nets.network import ForceResNet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    conv = torch.nn.Conv2d if spatial_dims == 2 else torch.nn.Conv3d
    layout = torch.channels_last if spatial_dims == 2 else torch.channels_last_3d
    sizes = (8, 16) if spatial_dims == 2 else (8,)
    for channels in (1, 2, 3, 4, 6, 7, 8, 16):
        for kernel in (1, 3):
            for stride in (1, 2):
                for size in sizes:
                    layer = conv(channels, max(channels, 2), kernel, stride=stride,
                                 padding=kernel // 2, bias=False)
                    x = torch.rand((4, channels) + (size,) * spatial_dims)
                    if not _agree(_gradients(layer, x, torch.contiguous_format),
                                  _gradients(layer, x, layout)):
                        print(f"gradients differ: {spatial_dims}D conv {channels} channels, "
                              f"kernel {kernel}, stride {stride}, size {size}")
                        return 3
    for siamese in (True, False):
        # batch norm on running statistics: the convolution kernels of training, without
        # the ill-conditioned statistics of a tiny batch on one-voxel grids (whose rounding
        # differs by layout by several per cent)
        net = ForceResNet(spatial_dims=spatial_dims, siamese=siamese, width=4).eval()
        x = torch.rand((2, 2 if siamese else 1) + (16,) * spatial_dims)
        if not _agree(_gradients(net, x, torch.contiguous_format),
                      _gradients(net, x, layout)):
            print(f"gradients differ: {spatial_dims}D ForceResNet (siamese={siamese})")
            return 3
    print("ok")
    return 0
