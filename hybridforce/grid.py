"""The working grid: checks of volume shapes and voxel spacings, in one place.

A volume is ``(Z, Y, X)``; its voxel spacing is ``(dz, dy, dx)`` in millimetres per voxel,
dz in optical path length (as the image is). Features are computed in millimetres, so a
pipeline fitted on one spacing gives wrong numbers on another: :func:`same_spacing` is the
one comparison every consumer uses.

A working grid has at least :data:`MIN_GRID_EDGE` voxels along every axis
(:func:`check_grid_shape`): the optical flow's single-level Lucas–Kanade window and the
simulator's grid need four.

A voxel spacing lies in :data:`MIN_SPACING_MM` .. :data:`MAX_SPACING_MM` along every axis
(:func:`check_spacing`): 1 nm to 1 m per voxel spans every imaging device, from electron
microscopy to whole-body scans (OCT voxels are 1-100 µm), and a value outside it is a unit
error (metres or nanometres taken as millimetres) or a damaged file, which would otherwise
fail much later as an overflow in the features.
"""

from __future__ import annotations

import math
from numbers import Real

import numpy as np

from hybridforce.errors import InputError

__all__ = ["MIN_GRID_EDGE", "SPACING_RTOL", "MIN_SPACING_MM", "MAX_SPACING_MM",
           "check_spacing", "check_grid_shape",
           "same_spacing", "format_spacing"]

#: Fewest voxels along any axis of a working grid.
MIN_GRID_EDGE = 4
#: Relative tolerance within which two voxel spacings are the same.
SPACING_RTOL = 1e-3
#: Smallest voxel spacing along any axis, mm (1 nm).
MIN_SPACING_MM = 1e-6
#: Largest voxel spacing along any axis, mm (1 m).
MAX_SPACING_MM = 1e3


def check_spacing(spacing_mm, *, what: str = "spacing_mm") -> tuple[float, float, float]:
    """Return ``spacing_mm`` as ``(dz, dy, dx)`` floats in mm.

    Parameters
    ----------
    spacing_mm : sequence or ndarray of 3 numbers
        Voxel spacing in millimetres.
    what : str
        How the message names the value (a file and key, an option).

    Raises
    ------
    InputError
        (a ``ValueError``) Not three finite, positive real numbers (booleans are not
        numbers here), or one outside :data:`MIN_SPACING_MM` .. :data:`MAX_SPACING_MM`.
    """
    values = spacing_mm
    if isinstance(values, np.ndarray):
        values = values.reshape(-1).tolist()
    ok = (isinstance(values, (list, tuple)) and len(values) == 3
          and all(isinstance(v, Real) and not isinstance(v, bool) for v in values))
    if ok:
        values = tuple(_to_float(v) for v in values)
        ok = all(math.isfinite(v) and v > 0 for v in values)
    if not ok:
        raise InputError(f"{what} must be three finite positive numbers (dz, dy, dx) in mm, "
                         f"got {spacing_mm!r}")
    outside = [v for v in values if not MIN_SPACING_MM <= v <= MAX_SPACING_MM]
    if outside:
        raise InputError(f"{what} {format_spacing(values)}: {outside[0]:g} mm is outside the "
                         f"physical range {MIN_SPACING_MM:g} .. {MAX_SPACING_MM:g} mm per "
                         "voxel (1 nm .. 1 m); give the spacing in millimetres")
    return values


def _to_float(value) -> float:
    """``float(value)``; an integer beyond the float range (JSON, YAML) is infinite."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def same_spacing(a, b, rtol: float = SPACING_RTOL) -> bool:
    """Whether spacings ``a`` and ``b`` ``(dz, dy, dx)`` agree within ``rtol`` per axis."""
    a = np.asarray(a, dtype=np.float64).reshape(3)
    b = np.asarray(b, dtype=np.float64).reshape(3)
    return bool(np.all(np.abs(a - b) <= rtol * np.abs(b)))


def format_spacing(spacing) -> str:
    """``(dz, dy, dx) mm`` with five significant digits."""
    return "(" + ", ".join(f"{float(v):.5g}" for v in spacing) + ") mm"


def check_grid_shape(shape, *, what: str = "working grid") -> tuple[int, int, int]:
    """Return ``shape`` as three ints (Z, Y, X) of at least :data:`MIN_GRID_EDGE` voxels.

    Raises
    ------
    InputError
        Not three integer sizes, or one below :data:`MIN_GRID_EDGE`.
    """
    try:
        sizes = tuple(shape)
        ok = len(sizes) == 3 and all(
            isinstance(s, (int, float, np.integer, np.floating)) and not isinstance(s, bool)
            and float(s).is_integer() for s in sizes)
    except TypeError:
        ok = False
    if not ok:
        raise InputError(f"{what} must be three integer sizes (Z, Y, X), got {shape!r}")
    sizes = tuple(int(s) for s in sizes)
    if min(sizes) < MIN_GRID_EDGE:
        raise InputError(f"{what} {sizes} is too small: need at least {MIN_GRID_EDGE} voxels "
                         "along every axis (Z, Y, X) for the optical flow and the features")
    return sizes
