"""Trilinear sampling of voxel fields at arbitrary points (the simulator's hot loop).

Uses :func:`torch.nn.functional.grid_sample`, several times faster on CPU than
:func:`scipy.ndimage.map_coordinates` for multi-channel fields, with one thread so that
dataset workers run side by side.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sample_volume", "sample_surface"]


def _torch():
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    return torch


def _normalised(coords, sizes):
    """Voxel coordinates → grid_sample's [-1, 1] (align_corners=True), last axis x, y, z."""
    parts = [np.float32(2.0 / max(s - 1, 1)) * c - np.float32(1.0)
             for c, s in zip(coords, sizes)]
    return np.stack(parts[::-1], axis=-1)


def sample_volume(fields: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Sample fields at points given in voxel coordinates, trilinearly (border clamped).

    Parameters
    ----------
    fields : ndarray of shape (C, Z, Y, X), float32
    coords : ndarray of shape (3, ...), float32
        (z, y, x) voxel coordinates of the sample points.

    Returns
    -------
    ndarray of shape (C, ...), float32
    """
    torch = _torch()
    fields = np.ascontiguousarray(fields, dtype=np.float32)
    c, *sizes = fields.shape
    tail = coords.shape[1:]
    grid = _normalised(coords.reshape(3, -1), sizes).reshape(1, 1, 1, -1, 3)
    out = torch.nn.functional.grid_sample(
        torch.from_numpy(fields)[None], torch.from_numpy(np.ascontiguousarray(grid)),
        mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, 0, 0].numpy().reshape(c, *tail)


def sample_surface(field2d: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """Bilinear sampling of a (Y, X) map at (y, x) voxel coordinates ``coords`` (2, ...)."""
    torch = _torch()
    field2d = np.ascontiguousarray(field2d, dtype=np.float32)
    tail = coords.shape[1:]
    grid = _normalised(coords.reshape(2, -1), field2d.shape).reshape(1, 1, -1, 2)
    out = torch.nn.functional.grid_sample(
        torch.from_numpy(field2d)[None, None], torch.from_numpy(np.ascontiguousarray(grid)),
        mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, 0, 0].numpy().reshape(tail)
