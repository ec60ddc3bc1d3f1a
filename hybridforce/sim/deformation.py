"""The deformation of a region under the tool, as seen by the scanner.

From a contact's tractions the Boussinesq–Cerruti field (:mod:`.elasticity`) gives the
physical displacement of every material point, tapered to zero at the bonded base;
material that linear theory would push into the tool is projected back onto its surface.
The scanner measures optical path length, so what an ideal optical flow recovers — and
what the simulator stores as ground truth — is the *apparent* displacement: laterally the
physical one, axially ``Δℓ = n Δz − (n − 1) Δz_surf`` (points under an indented surface
appear to rise by (n − 1) times the surface depression, as the air path above them
shortens).

All fields live on the reference grid, in voxels, ordered (uz, uy, ux), Lagrangian:
``reference(p) ≈ deformed(p + U(p))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridforce.halfspace import bonded_base_taper, traction_displacement
from hybridforce.sim.contact import Contact, contact_tractions
from hybridforce.sim.interpolate import sample_surface, sample_volume
from hybridforce.sim.material import MaterialRegion
from hybridforce.sim.tool import Tool

__all__ = ["Deformation", "deform_region", "invert_displacement"]


@dataclass
class Deformation:
    """The deformed state of a region.

    Attributes
    ----------
    displacement : ndarray of shape (3, Z, Y, X), float32
        Apparent displacement (uz, uy, ux) in voxels on the reference grid.
    strain : ndarray of shape (Z, Y, X), float32
        Magnitude of the physical displacement gradient (Frobenius norm), dimensionless.
    """

    displacement: np.ndarray
    strain: np.ndarray


def deform_region(region: MaterialRegion, contact: Contact, centre_yx_mm, *, tool: Tool,
                  tip_centre_mm, pad: int = 2) -> Deformation:
    """Apparent displacement and strain of ``region`` under ``contact``.

    Parameters
    ----------
    region : MaterialRegion
    contact : Contact
        Forces and contact radius (:func:`~hybridforce.sim.contact.sphere_contact`).
    centre_yx_mm : tuple of 2 float
        Contact centre on the undeformed surface (material frame), mm.
    tool : Tool
    tip_centre_mm : array_like of shape (3,)
        Centre (x, y, z) of the tip sphere in the deformed state, mm (z from window top).
    pad : int
        Lateral zero padding of the Fourier solution.
    """
    grid, mat = region.grid, region.material
    nz, ny, nx = grid.shape
    dz, dy, dx = grid.spacing_mm
    n = mat.refractive_index
    if contact.radius_mm <= 0:
        zeros = np.zeros((3, nz, ny, nx), dtype=np.float32)
        return Deformation(zeros, np.zeros(grid.shape, dtype=np.float32))
    y_mm, x_mm = grid.lateral_mm()
    E, nu = mat.youngs_modulus_pa, mat.poisson_ratio
    p, qx, qy = contact_tractions(contact, centre_yx_mm, y_mm, x_mm, E, nu,
                                  thickness_mm=mat.thickness_mm)
    depth = region.depth_below_surface_mm()[:, 0, 0]
    first = int(np.searchsorted(depth, 0.0))               # first voxel row in tissue
    depths = np.concatenate([[0.0], depth[first:]])
    u = traction_displacement(p, qx, qy, (dy, dx), depths, E, nu, pad=pad,
                              thickness_mm=mat.thickness_mm)
    u *= bonded_base_taper(depths, mat.thickness_mm).astype(np.float32)[None, :, None, None]
    # kinematic constraint: the surface under the tip's centre sinks by exactly dn
    centre_uz = float(sample_surface(u[0, 0], np.array(
        [[centre_yx_mm[0] / dy - 0.5], [centre_yx_mm[1] / dx - 0.5]], dtype=np.float32))[0])
    if centre_uz > 0:
        u *= np.float32(contact.depth_mm / centre_uz)
    surface_uz = u[0, 0].copy()                             # surface depression (Y, X), mm
    # rows in air move with the surface (their "displacement" is an extrapolation)
    rows = np.concatenate([np.zeros(first, dtype=np.int64), np.arange(1, len(depths))])
    u = u[:, rows]                                          # (3, Z, Y, X) physical mm
    zeta = np.clip(depth, 0.0, None).astype(np.float32)[:, None, None]

    # no material inside the tool: lift the surface onto the tip where it would enter it
    centre = np.asarray(tip_centre_mm, dtype=np.float64)
    r2 = (y_mm[:, None] - centre[1]) ** 2 + (x_mm[None, :] - centre[0]) ** 2
    lower = np.where(r2 < tool.radius_mm ** 2,
                     centre[2] + np.sqrt(np.clip(tool.radius_mm ** 2 - r2, 0, None)), -np.inf)
    lift = np.clip(lower - (region.surface_mm + surface_uz), 0.0, None).astype(np.float32)
    if lift.any():
        decay = np.exp(-zeta / np.float32(max(contact.radius_mm, 1e-3)))
        u[0] += lift[None] * decay
    h = surface_uz + lift

    # strain of the physical field
    grads = []
    for comp in u:
        grads.extend(np.gradient(comp, dz / n, dy, dx))
    strain = np.sqrt(sum(g * g for g in grads)).astype(np.float32)

    # apparent displacement in voxels: OPL change of each point, lateral shift
    iy = np.arange(ny, dtype=np.float32)[None, :, None]
    ix = np.arange(nx, dtype=np.float32)[None, None, :]
    uy_v = u[1] / np.float32(dy)
    ux_v = u[2] / np.float32(dx)
    h_at = sample_surface(h, np.stack([iy + uy_v, ix + ux_v]))   # surface above each point
    uz_v = (np.float32(n) * u[0] - np.float32(n - 1.0) * h_at) / np.float32(dz)
    in_air = (depth < 0)[:, None, None]
    uz_v = np.where(in_air, h_at / np.float32(dz), uz_v)
    return Deformation(np.stack([uz_v, uy_v, ux_v]).astype(np.float32), strain)


def invert_displacement(displacement: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Material coordinates behind every deformed-grid voxel: solve X + U(X) = x.

    Starts from X = x − U(x) and takes Newton steps along z (where the displacement and
    its gradient are large: ``∂Uz/∂z`` is sampled alongside U, floored at 0.3) and
    fixed-point steps laterally (small, smooth displacements), each step clipped to
    ±4 voxels. Three iterations leave a residual below 0.05 voxel in 99 % of the voxels;
    the rest lie under the tool, in its shadow, where the lifted material folds.

    Parameters
    ----------
    displacement : ndarray of shape (3, Z, Y, X)
        Lagrangian displacement U in voxels on the reference grid.
    iterations : int
        Total iterations (the initial guess counts as one).

    Returns
    -------
    ndarray of shape (3, Z, Y, X), float32
        Reference-grid coordinates (z, y, x) of the material imaged at each voxel.
    """
    grid = np.indices(displacement.shape[1:], dtype=np.float32)
    coords = grid - displacement
    if iterations <= 1:
        return coords
    slope = np.gradient(displacement[0], axis=0) + np.float32(1.0)
    fields = np.concatenate([displacement, slope[None]]).astype(np.float32)
    for _ in range(int(iterations) - 1):
        sampled = sample_volume(fields, coords)
        residual = coords + sampled[:3] - grid
        residual[0] /= np.maximum(sampled[3], np.float32(0.3))
        coords -= np.clip(residual, -4.0, 4.0)
    return coords
