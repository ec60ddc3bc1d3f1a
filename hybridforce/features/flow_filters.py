"""Separable linear filters of the flow as matrix products, one matrix per axis.

Gaussian smoothing and linear resampling of ``(C, Z, Y, X)`` tensors are applied as three
small matrix products (one per axis), several times faster than ``conv3d`` on a CPU. The
window sums may run in bfloat16 where that is faster (CPUs with AMX, checked once per
device type), with float32 accumulation.
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

__all__ = ["gaussian_matrices", "window_matrices", "decimating_window_matrices",
           "resample_matrices", "apply_separable", "bfloat16_is_faster"]

logger = logging.getLogger(__name__)


@lru_cache(maxsize=128)
def _gaussian_matrix_np(n: int, sigma: float) -> np.ndarray:
    """(n, n) row-normalised Gaussian smoothing matrix (boundary: renormalised window)."""
    if sigma <= 0:
        return np.eye(n, dtype=np.float32)
    i = np.arange(n, dtype=np.float64)
    d = i[:, None] - i[None, :]
    k = np.exp(-0.5 * (d / sigma) ** 2)
    k[np.abs(d) > 4.0 * sigma + 0.5] = 0.0
    return (k / k.sum(axis=1, keepdims=True)).astype(np.float32)


@lru_cache(maxsize=128)
def _decimating_gaussian_np(n_out: int, n_in: int, factor: int, sigma: float) -> np.ndarray:
    """(n_out, n_in) Gaussian window sums centred on the cells of a grid ``factor`` times
    coarser (centres ``factor·i + (factor − 1)/2``), rows normalised."""
    if factor == 1 and n_out == n_in:
        return _gaussian_matrix_np(n_in, sigma)
    centres = factor * np.arange(n_out, dtype=np.float64) + (factor - 1) / 2.0
    d = centres[:, None] - np.arange(n_in, dtype=np.float64)[None, :]
    s = max(sigma, 0.5 * factor)
    k = np.exp(-0.5 * (d / s) ** 2)
    k[np.abs(d) > 4.0 * s + 0.5] = 0.0
    return (k / k.sum(axis=1, keepdims=True)).astype(np.float32)


@lru_cache(maxsize=128)
def _linear_resample_np(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) linear interpolation matrix, cell-centred (``align_corners=False``)."""
    src = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    src = np.clip(src, 0.0, n_in - 1.0)
    lo = np.minimum(np.floor(src).astype(int), max(n_in - 2, 0))
    frac = src - lo
    m = np.zeros((n_out, n_in), np.float32)
    m[np.arange(n_out), lo] = 1.0 - frac
    if n_in > 1:
        m[np.arange(n_out), lo + 1] += frac
    return m


def _to_device(matrix: np.ndarray, like):
    import torch

    return torch.from_numpy(matrix).to(like.device)


def gaussian_matrices(shape, sigma, like):
    """Per-axis smoothing matrices; ``sigma`` a number or one per axis (z, y, x) in voxels.

    An axis with ``sigma <= 0`` gets None (left alone).
    """
    sigmas = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (3,))
    return [_to_device(_gaussian_matrix_np(int(n), round(float(s), 6)), like)
            if s > 0 else None for n, s in zip(shape, sigmas)]


@lru_cache(maxsize=4)
def bfloat16_is_faster(device_type: str) -> bool:
    """Whether bfloat16 matrix products beat float32 here (AMX / tensor cores) by 1.5×."""
    import time

    import torch

    if device_type != "cpu":
        return False
    x = torch.rand(3, 64, 64, 64)
    k = torch.rand(64, 64)
    timings = []
    for dtype in (torch.float32, torch.bfloat16):
        xd, kd = x.to(dtype), k.to(dtype)
        xd @ kd
        start = time.perf_counter()
        for _ in range(5):
            xd @ kd
        timings.append(time.perf_counter() - start)
    faster = timings[1] * 1.5 < timings[0]
    logger.debug("bfloat16 window sums: %s (float32 %.2f ms, bfloat16 %.2f ms)", faster,
                 timings[0] * 200, timings[1] * 200)
    return faster


def window_matrices(shape, sigma, like, fast: bool):
    """Gaussian matrices, in bfloat16 when ``fast`` and that is faster on this device."""
    import torch

    mats = gaussian_matrices(shape, sigma, like)
    if fast and bfloat16_is_faster(like.device.type):
        mats = [None if m is None else m.to(torch.bfloat16) for m in mats]
    return mats


def decimating_window_matrices(shape_out, shape_in, factors, sigma, like, fast: bool):
    """Per-axis Gaussian window sums from a grid ``shape_in`` onto the ``factors`` times
    coarser grid ``shape_out`` (``sigma`` in input voxels, one per axis)."""
    import torch

    sigmas = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (3,))
    mats = [_to_device(_decimating_gaussian_np(int(o), int(i), int(f), round(float(s), 6)),
                       like) for o, i, f, s in zip(shape_out, shape_in, factors, sigmas)]
    if fast and bfloat16_is_faster(like.device.type):
        mats = [m.to(torch.bfloat16) for m in mats]
    return mats


def resample_matrices(shape_out, shape_in, like):
    """Per-axis linear interpolation matrices from ``shape_in`` to ``shape_out``."""
    return [None if o == i else _to_device(_linear_resample_np(int(o), int(i)), like)
            for o, i in zip(shape_out, shape_in)]


def apply_separable(x, mats):
    """``x`` (C, Z, Y, X) through per-axis matrices (Mz, My, Mx), each (n_out, n_in) or None.

    The axes that shrink most go first (fewest operations). With bfloat16 matrices the
    products run in bfloat16 and the result is float32.
    """
    low = next((m.dtype for m in mats if m is not None), x.dtype)
    if low != x.dtype:
        return apply_separable(x.to(low), mats).to(x.dtype)
    order = sorted((a for a in range(3) if mats[a] is not None),
                   key=lambda a: (mats[a].shape[0] / mats[a].shape[1], -a))
    for axis in order:
        m = mats[axis]
        c, nz, ny, nx = x.shape
        if axis == 2:
            x = x @ m.T
        elif axis == 1:
            x = m @ x
        else:
            x = (m @ x.reshape(c, nz, ny * nx)).reshape(c, m.shape[0], ny, nx)
    return x
