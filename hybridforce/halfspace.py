"""Linear elastic half-space under surface loads: the Boussinesq–Cerruti Green's functions.

Two forms of the same theory (Johnson, *Contact Mechanics*, §2.2–3.2):

* :func:`point_load_displacement` — the closed-form field of a point force
  (P normal, Qx and Qy tangential) at the origin of a half-space ``z >= 0``;
* :func:`traction_displacement` — the field of distributed surface tractions (a contact
  pressure and shear), computed per depth slice in lateral Fourier space, which is
  exact for the periodic extension of the zero-padded load.

With f̃(k) = ∫ f e^{−ik·x} d²x, k = |k| and G the shear modulus, a pressure p gives::

    ũz = p̃ e^{−kz} [2(1−ν) + kz] / (2Gk)
    ũα = i kα p̃ e^{−kz} [(1−2ν) − kz] / (2Gk²)

and a shear traction qx::

    ũx = q̃ e^{−kz} [2 − (kx²/k²)(2ν + kz)] / (2Gk)
    ũy = −q̃ kx ky e^{−kz} (2ν + kz) / (2Gk³)
    ũz = −i kx q̃ e^{−kz} [(1−2ν) + kz] / (2Gk²)

(qy: x and y swapped).

Units everywhere: lengths in mm, forces in N, tractions and moduli in Pa, displacements in
mm. z grows into the material, so a pressing load gives ``uz > 0``. The simulator
(:mod:`hybridforce.sim`) and the load inversion (:mod:`hybridforce.features.inversion`)
share these functions.
"""

from __future__ import annotations

import numpy as np
import scipy.fft

__all__ = ["shear_modulus", "point_load_displacement", "traction_displacement",
           "bonded_base_taper"]

_PA_TO_N_PER_MM2 = 1e-6


def shear_modulus(E: float, nu: float) -> float:
    """G = E / (2 (1 + ν)), same unit as ``E``."""
    return E / (2.0 * (1.0 + nu))


def point_load_displacement(x, y, z, P, Qx, Qy, E, nu):
    """Displacement of an elastic half-space under a point force at the origin.

    Boussinesq (normal force P) plus Cerruti (tangential forces Qx, Qy); with
    ρ = √(x² + y² + z²) and G = E / (2(1 + ν)), for P::

        ux = P/(4πG) [xz/ρ³ − (1−2ν) x/(ρ(ρ+z))]
        uz = P/(4πG) [z²/ρ³ + 2(1−ν)/ρ]

    and for Qx::

        ux = Qx/(4πG) [1/ρ + x²/ρ³ + (1−2ν)(1/(ρ+z) − x²/(ρ(ρ+z)²))]
        uy = Qx/(4πG) [xy/ρ³ − (1−2ν) xy/(ρ(ρ+z)²)]
        uz = Qx/(4πG) [xz/ρ³ + (1−2ν) x/(ρ(ρ+z))]

    (Qy: swap x and y). The field is singular at the load point.

    Parameters
    ----------
    x, y, z : array_like, broadcastable
        Position in mm; z >= 0 is the depth into the material.
    P : float or array_like
        Normal force in N, positive pressing into the material (+z).
    Qx, Qy : float or array_like
        Tangential forces in N along +x and +y.
    E : float
        Young's modulus in Pa.
    nu : float
        Poisson's ratio, in [0, 0.5].

    Returns
    -------
    ux, uy, uz : ndarray
        Displacement components in mm, broadcast to the common shape of the inputs
        (ordered like the coordinates x, y, z).
    """
    x, y, z = (np.asarray(v, dtype=np.float64) for v in (x, y, z))
    G = shear_modulus(E, nu) * _PA_TO_N_PER_MM2
    rho = np.sqrt(x * x + y * y + z * z)
    rz = rho + z
    c = 1.0 / (4.0 * np.pi * G)
    m = 1.0 - 2.0 * nu
    with np.errstate(divide="ignore", invalid="ignore"):
        r3 = rho ** 3
        # Boussinesq (normal force)
        ux = P * c * (x * z / r3 - m * x / (rho * rz))
        uy = P * c * (y * z / r3 - m * y / (rho * rz))
        uz = P * c * (z * z / r3 + 2.0 * (1.0 - nu) / rho)
        # Cerruti (tangential force along x)
        ux = ux + Qx * c * (1.0 / rho + x * x / r3 + m * (1.0 / rz - x * x / (rho * rz ** 2)))
        uy = uy + Qx * c * (x * y / r3 - m * x * y / (rho * rz ** 2))
        uz = uz + Qx * c * (x * z / r3 + m * x / (rho * rz))
        # Cerruti (tangential force along y): x and y swapped
        ux = ux + Qy * c * (x * y / r3 - m * x * y / (rho * rz ** 2))
        uy = uy + Qy * c * (1.0 / rho + y * y / r3 + m * (1.0 / rz - y * y / (rho * rz ** 2)))
        uz = uz + Qy * c * (y * z / r3 + m * y / (rho * rz))
    return ux, uy, uz


def layer_factor(k_thickness) -> np.ndarray:
    """Surface compliance of a bonded incompressible layer relative to a half-space.

    ``Λ(kh) = (sinh 2kh − 2kh) / (cosh 2kh + 2(kh)² + 1)`` for wavenumber k and thickness
    h: 1 for kh ≫ 1 (the half-space), ~ (2/3)(kh)³ for kh ≪ 1, so that long wavelengths —
    the far field — are held by the rigid base.
    """
    x = np.clip(np.asarray(k_thickness, dtype=np.float64), 0.0, 300.0)
    return (np.sinh(2 * x) - 2 * x) / (np.cosh(2 * x) + 2 * x * x + 1.0)


def traction_displacement(pressure, shear_x, shear_y, spacing_yx_mm, depths_mm, E, nu, *,
                          thickness_mm: float = np.inf, pad: int = 2,
                          dtype=np.float32) -> np.ndarray:
    """Displacement under distributed surface tractions, per depth in Fourier space.

    The transforms are those of the module docstring. For a layer of finite
    ``thickness_mm`` bonded to a rigid base every component is multiplied by
    :func:`layer_factor` (exact for the surface normal response of an incompressible
    layer, an engineering estimate below the surface and for the tangential response) —
    the field then has zero mean and no k = 0 term, and decays beyond a few thicknesses.
    For a half-space (the default) the loads are zero-padded ``pad`` times laterally and
    the k = 0 term, undefined for a half-space, is dropped; the constant it carries is
    restored by matching, at each depth, the point of the padded period farthest from the
    load to the even part of the point-load field of the total force
    (:func:`point_load_displacement`), less the near-constant field that the periodic
    images add near the load (summed over a few rings of images); what remains is below
    1 % of the peak for a 1 mm contact in a 10 mm field of view at ``pad=2``.

    Parameters
    ----------
    pressure, shear_x, shear_y : ndarray of shape (Y, X)
        Surface tractions in Pa on a regular lateral grid: normal pressure (positive
        pressing into the material) and tangential tractions along +x and +y.
    spacing_yx_mm : tuple of 2 float
        Lateral grid spacing (dy, dx) in mm.
    depths_mm : array_like of shape (D,)
        Depths below the surface (mm, >= 0) at which to evaluate the field.
    E, nu : float
        Young's modulus in Pa and Poisson's ratio.
    thickness_mm : float
        Thickness of the layer above a bonded base (inf: half-space).
    pad : int
        Zero-padding factor of the lateral period (2–4).
    dtype : numpy dtype
        Output precision.

    Returns
    -------
    ndarray of shape (3, D, Y, X)
        Displacement (uz, uy, ux) in mm on the input lateral grid at each depth.
    """
    p, qx, qy = (np.asarray(v, dtype=np.float64) for v in (pressure, shear_x, shear_y))
    if p.ndim != 2 or p.shape != qx.shape or p.shape != qy.shape:
        raise ValueError("pressure and shear tractions must be 2D arrays of one shape")
    ny, nx = p.shape
    dy, dx = (float(s) for s in spacing_yx_mm)
    depths = np.asarray(depths_mm, dtype=np.float64).reshape(-1)
    pad = max(1, int(pad))
    my, mx = ny * pad, nx * pad
    G = shear_modulus(E, nu)
    area = dy * dx

    def ft(f):
        return (scipy.fft.rfft2(f, s=(my, mx), workers=1) * area).astype(np.complex64)

    pt, qxt, qyt = ft(p), ft(qx), ft(qy)
    ky = (2.0 * np.pi * np.fft.fftfreq(my, d=dy))[:, None]
    kx = (2.0 * np.pi * np.fft.rfftfreq(mx, d=dx))[None, :]
    uzt, uyt, uxt, k = _fourier_fields(pt, qxt, qyt, ky, kx, depths, G, nu)
    layered = np.isfinite(thickness_mm)
    if layered:
        lam = layer_factor(k * float(thickness_mm))
        uzt, uyt, uxt = uzt * lam, uyt * lam, uxt * lam
    out = np.empty((3, depths.size, ny, nx), dtype=dtype)
    iy, ix, off_y, off_x = _far_point_offsets(p, qx, qy, dy, dx, my, mx)
    force = np.array([p.sum(), qx.sum(), qy.sum()]) * area * _PA_TO_N_PER_MM2
    for c, ut in enumerate((uzt, uyt, uxt)):
        ut[:, 0, 0] = 0.0
        field = scipy.fft.irfft2(ut, s=(my, mx), workers=1) / area
        out[c] = field[:, :ny, :nx]
        if layered:
            continue
        # The dropped k = 0 constant only matters for the parts of the field that are even
        # about the load (uz of P, ux of Qx, uy of Qy); the odd parts average to zero.
        loads = [(force[0], 0.0, 0.0), (0.0, 0.0, force[2]), (0.0, force[1], 0.0)][c]
        even = point_load_displacement(off_x, off_y, depths, *loads, E, nu)[2 - c]
        images = _image_correction(loads, off_y, off_x, my * dy, mx * dx, depths, E, nu)[2 - c]
        out[c] += (even - field[:, iy, ix] - images)[:, None, None].astype(dtype)
    return out


def _fourier_fields(pt, qxt, qyt, ky, kx, depths, G: float, nu: float):
    """The transforms ``(ũz, ũy, ũx)`` of the pressure and shear fields at every depth, and
    ``k`` (float32); each line of the arithmetic is one of the formulas of the module
    docstring."""
    k2 = ky * ky + kx * kx
    k2[0, 0] = 1.0
    k = np.sqrt(k2)
    f32 = np.float32
    ky, kx, k, k2 = (v.astype(f32) for v in (ky, kx, k, k2))
    kz = k[None] * depths.astype(f32)[:, None, None]
    ckz = np.exp(-kz) / (f32(2.0 * G) * k)                         # e^{−kz}/(2Gk)
    a = f32(1.0 - 2.0 * nu)
    i_kx_k, i_ky_k = 1j * (kx / k).astype(f32), 1j * (ky / k).astype(f32)
    shear_z = i_kx_k * qxt + i_ky_k * qyt
    uzt = ckz * (pt * (f32(2.0 * (1.0 - nu)) + kz) - shear_z * (a + kz))
    common = (f32(2.0 * nu) + kz) / k2
    lateral_p = pt * (a - kz)
    uxt = ckz * (i_kx_k * lateral_p + qxt * (f32(2.0) - kx * kx * common)
                 - qyt * (kx * ky) * common)
    uyt = ckz * (i_ky_k * lateral_p + qyt * (f32(2.0) - ky * ky * common)
                 - qxt * (kx * ky) * common)
    return uzt, uyt, uxt, k


def _image_correction(loads, off_y, off_x, period_y, period_x, depths, E, nu, rings=4):
    """Σ over periodic images (≠ 0) of f(centre − R) − f(far point − R), per depth.

    The part of the periodic field that the images add near the load, relative to the far
    point where the constant is matched; summed over ``rings`` square rings of images
    (the dipole terms cancel in pairs, the rest falls off as 1/R³).
    """
    j = np.arange(-rings, rings + 1)
    jy, jx = np.meshgrid(j, j, indexing="ij")
    keep = (jy != 0) | (jx != 0)
    ry = (jy[keep] * period_y)[:, None]
    rx = (jx[keep] * period_x)[:, None]
    z = np.asarray(depths, dtype=np.float64)[None, :]
    near = point_load_displacement(-rx, -ry, z, *loads, E, nu)
    far = point_load_displacement(off_x - rx, off_y - ry, z, *loads, E, nu)
    return tuple((a - b).sum(axis=0) for a, b in zip(near, far))


def _far_point_offsets(p, qx, qy, dy, dx, my, mx):
    """Grid index of the point half a period away from the load centroid, and its offset."""
    weight = np.abs(p) + np.abs(qx) + np.abs(qy)
    total = weight.sum()
    ny, nx = p.shape
    if total > 0:
        yy, xx = np.indices((ny, nx))
        cy = float((weight * yy).sum() / total)
        cx = float((weight * xx).sum() / total)
    else:
        cy, cx = (ny - 1) / 2.0, (nx - 1) / 2.0
    iy = int(round(cy + my / 2.0)) % my
    ix = int(round(cx + mx / 2.0)) % mx
    off_y = ((iy - cy + my / 2.0) % my - my / 2.0) * dy
    off_x = ((ix - cx + mx / 2.0) % mx - mx / 2.0) * dx
    return iy, ix, off_y, off_x


def bonded_base_taper(depths_mm, thickness_mm) -> np.ndarray:
    """Weight that takes a half-space field to zero at a bonded base at ``thickness_mm``.

    ``w(z) = 1 − (z/h)²`` clipped to [0, 1]: one at the surface with zero slope, zero at
    the base. An engineering estimate that keeps the half-space field near the contact
    (where the image is informative) and honours the no-slip base.

    Returns
    -------
    ndarray of the shape of ``depths_mm``
    """
    z = np.asarray(depths_mm, dtype=np.float64)
    if not np.isfinite(thickness_mm):
        return np.ones_like(z)
    return np.clip(1.0 - (z / float(thickness_mm)) ** 2, 0.0, 1.0)
