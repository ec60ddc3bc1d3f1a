"""Tissue surfaces from OCT volumes: argmax-depth maps and maximum-intensity projections.

These are the 2D inputs of the paper's SURFCNN variants and the basis of the surface
descriptors and the open3d surface registration.
"""

from __future__ import annotations

import numpy as np

__all__ = ["max_intensity_projection", "surface_depth_map"]


def _check_volume(volume) -> np.ndarray:
    volume = np.asarray(volume)
    if volume.ndim != 3:
        raise ValueError(f"expected a volume of shape (Z, Y, X), got shape {volume.shape}")
    return volume


def max_intensity_projection(volume) -> np.ndarray:
    """Maximum intensity along Z.

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)

    Returns
    -------
    ndarray of shape (Y, X), float32
    """
    return _check_volume(volume).max(axis=0).astype(np.float32)


def surface_depth_map(volume, *, subvoxel: bool = True) -> np.ndarray:
    """Depth of the brightest voxel along Z (the surface, or the tool where it shadows).

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)
    subvoxel : bool
        Refine the argmax by fitting a parabola through it and its two neighbours.

    Returns
    -------
    ndarray of shape (Y, X), float32
        Depth in voxels along Z (0 = first row).
    """
    volume = _check_volume(volume).astype(np.float32, copy=False)
    z = np.argmax(volume, axis=0)
    if not subvoxel:
        return z.astype(np.float32)
    nz = volume.shape[0]
    zc = np.clip(z, 1, nz - 2)
    yy, xx = np.indices(z.shape)
    a = volume[zc - 1, yy, xx]
    b = volume[zc, yy, xx]
    c = volume[zc + 1, yy, xx]
    denom = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(denom < 0, 0.5 * (a - c) / denom, 0.0)
    offset = np.clip(offset, -0.5, 0.5)
    interior = (z >= 1) & (z <= nz - 2)
    return np.where(interior, zc + offset, z).astype(np.float32)
