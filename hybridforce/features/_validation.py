"""Input checks shared by the feature functions and transformers."""

from __future__ import annotations

import numpy as np

from hybridforce.errors import InputError

__all__ = ["check_volume", "check_pair", "check_pairs_input"]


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
