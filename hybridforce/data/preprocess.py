"""Volume preprocessing: bringing volumes onto the working grid.

The paper downsamples its raw 128 × 128 × 512 volumes (Y, X, Z) to a 64³ working grid; the
simulator renders at raw resolution and block-averages the same way.

The checks of a working grid's shape live in :mod:`hybridforce.grid`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["block_average", "resample_volume"]

def block_average(volume: np.ndarray, factors) -> np.ndarray:
    """Average non-overlapping blocks of ``factors`` voxels.

    Parameters
    ----------
    volume : ndarray of shape (..., Z, Y, X)
        Leading axes (e.g. displacement components) are kept.
    factors : tuple of 3 int
        Block size along (Z, Y, X); each must divide the corresponding size.

    Returns
    -------
    ndarray of shape (..., Z // fz, Y // fy, X // fx), float32
    """
    volume = np.asarray(volume, dtype=np.float32)
    fz, fy, fx = (int(f) for f in factors)
    *lead, z, y, x = volume.shape
    if z % fz or y % fy or x % fx:
        raise ValueError(f"block factors {factors} do not divide the volume shape "
                         f"{volume.shape[-3:]}")
    if (fz, fy, fx) == (1, 1, 1):
        return volume
    v = volume.reshape(*lead, z // fz, fz, y // fy, fy, x // fx, fx)
    return v.mean(axis=(-5, -3, -1))


def resample_volume(volume: np.ndarray, shape, *, order: int = 1) -> np.ndarray:
    """Resample a (Z, Y, X) volume to ``shape``: block averaging where the factors are
    integers, spline interpolation (scipy.ndimage.zoom, ``order``) otherwise.

    Returns
    -------
    ndarray of shape ``shape``, float32
    """
    volume = np.asarray(volume, dtype=np.float32)
    if volume.ndim != 3:
        raise ValueError(f"expected a volume of shape (Z, Y, X), got {volume.shape}")
    shape = tuple(int(s) for s in shape)
    if shape == volume.shape:
        return volume
    if all(a % b == 0 for a, b in zip(volume.shape, shape)):
        return block_average(volume, [a // b for a, b in zip(volume.shape, shape)])
    from scipy.ndimage import zoom

    out = zoom(volume, [b / a for a, b in zip(volume.shape, shape)], order=order,
               mode="nearest", grid_mode=True)
    return out.astype(np.float32)
