"""Input checks shared by the feature functions and transformers."""

from __future__ import annotations

import math
import os
from numbers import Real
from pathlib import Path

import numpy as np

from hybridforce.errors import InputError

__all__ = ["check_volume", "check_pair", "check_pairs_input", "check_number",
           "check_torch_device", "check_cache_dir"]


def check_volume(volume, *, name: str = "volume", min_size: int = 1) -> np.ndarray:
    """Return ``volume`` as a finite float32 array of shape (Z, Y, X), else raise InputError."""
    array = np.asarray(volume)
    if array.ndim != 3:
        raise InputError(f"{name} must be a volume of shape (Z, Y, X), got an array of "
                         f"shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise InputError(f"{name} must hold real numbers, got dtype {array.dtype}")
    if min(array.shape) < min_size:
        raise InputError(f"{name} of shape {array.shape} is too small: need at least "
                         f"{min_size} voxels along every axis")
    array = array.astype(np.float32, copy=False)
    if not np.isfinite(array).all():
        bad = int(np.count_nonzero(~np.isfinite(array)))
        raise InputError(f"{name} holds {bad} NaN or infinite voxel(s); expected finite "
                         f"intensities")
    return array


def check_pair(reference, deformed, *, min_size: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Validate a (reference, deformed) pair of equal-shape volumes."""
    ref = np.asarray(reference)
    dfm = np.asarray(deformed)
    if ref.shape != dfm.shape:
        raise InputError(f"reference and deformed volumes must have the same shape, got "
                         f"{ref.shape} and {dfm.shape}")
    return (check_volume(ref, name="reference", min_size=min_size),
            check_volume(dfm, name="deformed", min_size=min_size))


def check_pairs_input(X) -> tuple[int, tuple[int, int, int]]:
    """Check that ``X`` looks like ``(n, 2, Z, Y, X)``; return n and the volume shape.

    ``X`` is a :class:`~hybridforce.data.container.PairArray` or an ndarray; volumes are not
    read here (a PairArray is lazy), only the shape is checked.
    """
    shape = tuple(getattr(X, "shape", np.shape(X)))
    if len(shape) != 5 or shape[1] != 2:
        raise InputError(f"X must have shape (n_pairs, 2, Z, Y, X) with channel 0 the "
                         f"reference and 1 the deformed volume, got shape {shape}")
    return int(shape[0]), (int(shape[2]), int(shape[3]), int(shape[4]))


def check_number(name: str, value, low: float, high: float, closed_low: bool = True) -> float:
    """``value`` as a float in ``[low, high]`` (``(low, high]`` unless ``closed_low``), else
    InputError naming parameter ``name``."""
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value) \
        and (value >= low if closed_low else value > low) and value <= high
    if not ok:
        bracket = "[" if closed_low else "("
        raise InputError(f"parameter {name!r} must be a finite number in {bracket}{low:g}, "
                         f"{high:g}], got {value!r}")
    return float(value)


def check_torch_device(device) -> None:
    """None, or a torch device name this machine has (``"cpu"``, ``"cuda"``, ``"cuda:N"``)."""
    if device is None:
        return
    import torch

    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"device {device!r}: expected 'cpu', 'cuda' or 'cuda:N'") from None
    if resolved.type not in ("cpu", "cuda"):
        raise InputError(f"device {device!r}: only 'cpu' and 'cuda' are supported")
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r}: CUDA is not available on this machine "
                         "(leave device out, or use 'cpu')")


def check_cache_dir(cache_dir) -> None:
    """None, or a folder that exists or can be created (its nearest existing parent is a
    writable folder)."""
    if cache_dir is None:
        return
    if not isinstance(cache_dir, (str, os.PathLike)):
        raise InputError(f"cache_dir must be a folder path, got {cache_dir!r}")
    path = Path(cache_dir).absolute()
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"cache_dir {str(cache_dir)!r}: {existing} is not a writable folder")
