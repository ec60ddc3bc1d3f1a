"""Sampling geometry of the simulated OCT (Thorlabs Telesto I, as in Gessert et al. 2018).

The field of view is 10 × 10 mm laterally and 2.66 mm axially in optical path length
(OPL). The scanner's raw grid is 512 × 128 × 128 (Z, Y, X): lateral pitch 78.1 µm, axial
5.2 µm OPL. Volumes are rendered either directly on the working grid (default 64³) or at
raw resolution and block-averaged (:func:`hybridforce.data.preprocess.block_average`).

Coordinates: voxel centres lie at ``(i + 0.5) * spacing`` from the window's corner; z is
the OPL depth from the top of the imaging window, y and x are lateral, all in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridforce.errors import InputError
from hybridforce.grid import check_grid_shape

__all__ = ["FOV_MM", "RAW_SHAPE", "WORKING_SHAPE", "Grid"]

#: Field of view (Z in OPL, Y, X) in mm.
FOV_MM = (2.66, 10.0, 10.0)
#: Raw scanner grid (Z, Y, X).
RAW_SHAPE = (512, 128, 128)
#: Default working grid (Z, Y, X).
WORKING_SHAPE = (64, 64, 64)


@dataclass(frozen=True)
class Grid:
    """A regular image grid over a field of view.

    Parameters
    ----------
    shape : tuple of 3 int
        Voxels (Z, Y, X); every size at least
        :data:`~hybridforce.grid.MIN_GRID_EDGE` (4).
    fov_mm : tuple of 3 float
        Extent (Z in OPL, Y, X) in mm; default the scanner's :data:`FOV_MM`.
    """

    shape: tuple[int, int, int]
    fov_mm: tuple[float, float, float] = FOV_MM

    def __post_init__(self):
        shape = check_grid_shape(self.shape, what="grid shape")
        if len(self.fov_mm) != 3 or min(self.fov_mm) <= 0:
            raise InputError(f"field of view must be three positive lengths in mm, got "
                             f"{self.fov_mm}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "fov_mm", tuple(float(f) for f in self.fov_mm))

    @property
    def spacing_mm(self) -> tuple[float, float, float]:
        """Voxel size (dz in OPL, dy, dx) in mm."""
        return tuple(f / s for f, s in zip(self.fov_mm, self.shape))

    @property
    def raw_pitch_mm(self) -> tuple[float, float, float]:
        """Sampling pitch of the scanner's raw grid (dz OPL, dy, dx) in mm."""
        return tuple(f / s for f, s in zip(FOV_MM, RAW_SHAPE))

    @property
    def speckle_cells_per_voxel(self) -> int:
        """K, the number of independent speckle realisations one voxel averages.

        Neighbouring raw A-scans (78 µm apart, beam 15 µm) and raw axial samples (5.2 µm
        OPL, about one coherence length) see independent speckle, so a voxel of this grid
        averages the product of its size over the raw pitch along each axis (at least 1).
        """
        k = 1
        for s, p in zip(self.spacing_mm, self.raw_pitch_mm):
            k *= max(1, int(round(s / p)))
        return k

    def lateral_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Voxel-centre coordinates (y of shape (Y,), x of shape (X,)) in mm."""
        _, dy, dx = self.spacing_mm
        return ((np.arange(self.shape[1]) + 0.5) * dy, (np.arange(self.shape[2]) + 0.5) * dx)

    def depth_mm(self) -> np.ndarray:
        """OPL depth of the voxel centres, shape (Z,), mm."""
        return (np.arange(self.shape[0]) + 0.5) * self.spacing_mm[0]

    def block_factors(self, working_shape) -> tuple[int, int, int]:
        """Integer factors that block-average this grid onto ``working_shape``."""
        factors = []
        for s, w in zip(self.shape, working_shape):
            if s % int(w):
                raise InputError(f"working grid {tuple(working_shape)} does not divide the "
                                 f"render grid {self.shape}")
            factors.append(s // int(w))
        return tuple(factors)
