"""The spacing-aware pyramid of the 3D flow: which axes each step halves.

Each step halves the axes whose voxels are finer than the coarsest one by more than √2, or
every axis when the voxels are (nearly) cubic, and never an axis that would fall below
``min_coarse`` voxels. An OCT grid with 4:1 finer axial sampling is thus first halved
along Z only until its voxels are nearly cubic, then along every axis; an isotropic grid is
halved along every axis from the start.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PyramidLevel", "plan_pyramid"]


@dataclass(frozen=True)
class PyramidLevel:
    """One level: grid ``shape`` (Z, Y, X), voxel ``spacing`` (relative units) and the
    averaging ``kernel`` (z, y, x) that made it from the next finer level."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    kernel: tuple[int, int, int]

    def voxels(self, length: float, anisotropy: float = 1.0) -> tuple[float, float, float]:
        """A length in units of this level's coarsest voxel edge, in voxels per axis.

        Along an axis whose voxels are ``r`` times finer than the coarsest it spans
        ``length · r**anisotropy`` voxels: 1 = the same millimetres on every axis, 0 = the
        same number of voxels, in between a compromise (fine axial sampling resolves
        finer axial detail than the lateral one).
        """
        top = max(self.spacing)
        return tuple(float(length) * (top / s) ** anisotropy for s in self.spacing)


def plan_pyramid(shape, spacing, levels: int | None, min_coarse: int, max_levels: int):
    """Levels from the finest (the input grid) to the coarsest.

    Parameters
    ----------
    shape : tuple of 3 int
    spacing : tuple of 3 float
        Voxel size per axis (any unit).
    levels : int or None
        Exact number of levels (None: as many as the halving rule allows, ≤ ``max_levels``).
    min_coarse, max_levels : int

    Returns
    -------
    list of PyramidLevel, finest first; fewer than ``levels`` when the grid is too small
    (the caller reports that).
    """
    plan = [PyramidLevel(tuple(int(n) for n in shape), tuple(float(s) for s in spacing),
                         (1, 1, 1))]
    target = max_levels if levels is None else levels
    while len(plan) < target:
        last = plan[-1]
        room = [n // 2 >= min_coarse for n in last.shape]
        top = max(s for s, ok in zip(last.spacing, room) if ok) if any(room) else None
        if top is None:
            break
        finer = [ok and s * np.sqrt(2.0) < top for s, ok in zip(last.spacing, room)]
        halve = finer if any(finer) else room
        kernel = tuple(2 if h else 1 for h in halve)
        plan.append(PyramidLevel(tuple(n // k for n, k in zip(last.shape, kernel)),
                                 tuple(s * k for s, k in zip(last.spacing, kernel)), kernel))
    return plan
