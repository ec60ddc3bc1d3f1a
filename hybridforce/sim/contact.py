"""Contact mechanics of a rigid spherical tip on a soft layer.

Normal contact follows Sneddon's exact solution for a sphere (the contact radii here are
65–95 % of the tip radius, where Hertz's parabolic approximation over-predicts the force
by 5–20 %), corrected for a finite layer bonded to a rigid base (Dimitriadis et al.,
Biophys. J. 2002). Tangential contact follows Mindlin's stick solution, capped by Coulomb
friction. Units: mm, N, Pa.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["sneddon_contact_radius", "sneddon_force", "hertz_force", "dimitriadis_factor",
           "mindlin_tangential_force", "Contact", "sphere_contact", "contact_tractions"]

_PA_MM2_TO_N = 1e-6


def _reduced_modulus(E, nu):
    return E / (1.0 - nu * nu)


def sneddon_contact_radius(depth_mm, radius_mm):
    """Contact radius ``a`` of a rigid sphere pressed ``depth_mm`` into a half-space.

    Solves ``d = (a/2) ln((R + a)/(R − a))`` for ``0 <= a < R`` (bisection, vectorised).

    Parameters
    ----------
    depth_mm : float or ndarray
        Indentation depth d (mm); values <= 0 give a = 0.
    radius_mm : float
        Tip radius R (mm).

    Returns
    -------
    float or ndarray
        Contact radius in mm.
    """
    d = np.asarray(depth_mm, dtype=np.float64)
    R = float(radius_mm)
    lo = np.zeros_like(d)
    hi = np.full_like(d, R * (1.0 - 1e-12))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        f = 0.5 * mid * np.log((R + mid) / (R - mid))
        below = f < d
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    a = np.where(d > 0, 0.5 * (lo + hi), 0.0)
    return a if a.ndim else float(a)


def sneddon_force(depth_mm, radius_mm, E, nu):
    """Normal force (N) of a rigid sphere at depth d on an elastic half-space (Sneddon).

    ``F = (E*/2) [(a² + R²) ln((R + a)/(R − a)) − 2aR]`` with ``E* = E/(1 − ν²)`` and a from
    :func:`sneddon_contact_radius`.
    """
    a = np.asarray(sneddon_contact_radius(depth_mm, radius_mm))
    R = float(radius_mm)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = 0.5 * _reduced_modulus(E, nu) * ((a * a + R * R) * np.log((R + a) / (R - a))
                                             - 2.0 * a * R)
    f = np.where(a > 0, f, 0.0) * _PA_MM2_TO_N
    return f if f.ndim else float(f)


def hertz_force(depth_mm, radius_mm, E, nu):
    """Hertz's normal force (N): ``F = (4/3) E* √R d^{3/2}``."""
    d = np.clip(np.asarray(depth_mm, dtype=np.float64), 0.0, None)
    f = 4.0 / 3.0 * _reduced_modulus(E, nu) * np.sqrt(radius_mm) * d ** 1.5 * _PA_MM2_TO_N
    return f if f.ndim else float(f)


def dimitriadis_factor(depth_mm, radius_mm, thickness_mm):
    """Finite-thickness correction of a bonded, nearly incompressible layer.

    ``1 + 1.133χ + 1.283χ² + 0.769χ³ + 0.0975χ⁴`` with ``χ = √(R d)/h`` (Dimitriadis 2002);
    1 for an infinite layer.
    """
    if not np.isfinite(thickness_mm):
        return np.ones_like(np.asarray(depth_mm, dtype=np.float64)) + 0.0
    chi = np.sqrt(radius_mm * np.clip(depth_mm, 0.0, None)) / thickness_mm
    return 1.0 + 1.133 * chi + 1.283 * chi ** 2 + 0.769 * chi ** 3 + 0.0975 * chi ** 4


def mindlin_tangential_force(elastic_shift_mm, contact_radius_mm, normal_force_N, E, nu,
                             friction):
    """Tangential force of a stuck contact, capped by Coulomb slip.

    Mindlin: ``Ft = 8 G* a δt`` with ``G* = G/(2 − ν)`` for a rigid indenter; if
    ``|Ft| > μ Fn`` the contact slips and ``|Ft| = μ Fn``.

    Parameters
    ----------
    elastic_shift_mm : ndarray of shape (2,)
        Tangential displacement (δx, δy) of the tip relative to the stuck material, mm.
    contact_radius_mm, normal_force_N : float
    E, nu : float
        Young's modulus (Pa) and Poisson's ratio.
    friction : float
        Coulomb coefficient μ.

    Returns
    -------
    force : ndarray of shape (2,)
        (Ftx, Fty) in N, along the tip's motion.
    shift : ndarray of shape (2,)
        The elastic part of the shift that remains stuck (equal to the input unless the
        contact slips).
    slipping : bool
    """
    delta = np.asarray(elastic_shift_mm, dtype=np.float64).reshape(2)
    G = E / (2.0 * (1.0 + nu))
    stiffness = 8.0 * G / (2.0 - nu) * contact_radius_mm * _PA_MM2_TO_N   # N per mm
    force = stiffness * delta
    cap = friction * max(normal_force_N, 0.0)
    mag = float(np.hypot(*force))
    if mag > cap:
        scale = cap / mag if mag > 0 else 0.0
        return force * scale, delta * scale, True
    return force, delta, False


@dataclass(frozen=True)
class Contact:
    """The state of one tip–tissue contact.

    Attributes
    ----------
    depth_mm : float
        Normal indentation dn (mm).
    radius_mm : float
        Contact radius a (mm), 0 without contact.
    normal_force_N : float
        Fn (N), including the finite-thickness correction.
    tangential_force_N : ndarray of shape (2,)
        (Ftx, Fty) in N.
    elastic_shift_mm : ndarray of shape (2,)
        Tangential displacement of the stuck contact (mm).
    slipping : bool
    """

    depth_mm: float
    radius_mm: float
    normal_force_N: float
    tangential_force_N: np.ndarray
    elastic_shift_mm: np.ndarray
    slipping: bool

    @property
    def force(self) -> np.ndarray:
        """Force of the tool on the tissue (Fx, Fy, Fz) in N (flat surface, normal +z)."""
        return np.array([self.tangential_force_N[0], self.tangential_force_N[1],
                         self.normal_force_N])


def sphere_contact(depth_mm, tangential_shift_mm, radius_mm, E, nu, *, thickness_mm=np.inf,
                   friction=0.5, normal_force_N=None) -> Contact:
    """Forces of a rigid sphere pressed ``depth_mm`` and sheared by ``tangential_shift_mm``.

    Parameters
    ----------
    depth_mm : float
        Normal indentation (mm); <= 0 means no contact.
    tangential_shift_mm : array_like of shape (2,)
        Tangential tip displacement relative to the stuck material (mm).
    radius_mm, E, nu : float
        Tip radius (mm), Young's modulus (Pa), Poisson's ratio.
    thickness_mm : float
        Layer thickness above a bonded base (mm).
    friction : float
        Coulomb coefficient.
    normal_force_N : float, optional
        Override of the elastic normal force (a viscoelastic protocol supplies its own).
    """
    if depth_mm <= 0:
        zero = np.zeros(2)
        return Contact(float(depth_mm), 0.0, 0.0, zero, zero, False)
    a = sneddon_contact_radius(depth_mm, radius_mm)
    if normal_force_N is None:
        normal_force_N = sneddon_force(depth_mm, radius_mm, E, nu) * float(
            dimitriadis_factor(depth_mm, radius_mm, thickness_mm))
    ft, shift, slipping = mindlin_tangential_force(tangential_shift_mm, a, normal_force_N, E,
                                                   nu, friction)
    return Contact(float(depth_mm), float(a), float(normal_force_N), ft, shift, slipping)


def contact_tractions(contact: Contact, centre_yx_mm, y_mm, x_mm, E, nu, *,
                      thickness_mm=np.inf):
    """Surface tractions of a contact on a lateral grid, for the displacement field.

    The pressure has Hertz's shape ``p0 √(1 − r²/a²)`` with ``p0 = 2E* dn/(πa)``, the value
    for which the half-space surface under the contact centre sinks by exactly dn; the
    shear has Mindlin's shape ``∝ (1 − r²/a²)^{−1/2}`` (regularised at the rim) and carries
    the elastic tangential shift. Both are renormalised on the grid so that pixelation of
    the disk does not change their resultants. On a layer of finite thickness the pressure
    is raised by the Dimitriadis factor (with χ = a/h), as the force is, so that the
    stiffer layer still sinks by about dn under the tip.

    Parameters
    ----------
    contact : Contact
    centre_yx_mm : tuple of 2 float
        Contact centre on the undeformed surface (mm).
    y_mm, x_mm : ndarray of shape (Y,), (X,)
        Lateral grid coordinates (mm).
    E, nu : float
    thickness_mm : float
        Layer thickness (inf: half-space).

    Returns
    -------
    pressure, shear_x, shear_y : ndarray of shape (Y, X)
        Tractions in Pa.
    """
    ny, nx = len(y_mm), len(x_mm)
    zeros = np.zeros((ny, nx))
    a = contact.radius_mm
    if a <= 0:
        return zeros, zeros.copy(), zeros.copy()
    dy = float(y_mm[1] - y_mm[0]) if ny > 1 else 1.0
    dx = float(x_mm[1] - x_mm[0]) if nx > 1 else 1.0
    # supersample the disk so that small contacts on coarse grids keep their shape
    s = int(np.clip(np.ceil(4 * max(dy, dx) / a), 1, 8))
    off = (np.arange(s) + 0.5) / s - 0.5
    yy = (y_mm[:, None] + off[None, :] * dy).reshape(-1)[:, None] - centre_yx_mm[0]
    xx = (x_mm[:, None] + off[None, :] * dx).reshape(-1)[None, :] - centre_yx_mm[1]
    rho2 = (yy * yy + xx * xx) / (a * a)
    inside = rho2 < 1.0
    shape_p = np.where(inside, np.sqrt(np.clip(1.0 - rho2, 0.0, None)), 0.0)
    shape_q = np.where(inside, 1.0 / np.sqrt(np.clip(1.0 - rho2, 0.05, None)), 0.0)
    shape_p = shape_p.reshape(ny, s, nx, s).mean(axis=(1, 3))
    shape_q = shape_q.reshape(ny, s, nx, s).mean(axis=(1, 3))
    area = dy * dx
    p0 = 2.0 * _reduced_modulus(E, nu) * contact.depth_mm / (np.pi * a)
    if np.isfinite(thickness_mm):
        p0 *= float(dimitriadis_factor(a * a, 1.0, thickness_mm))   # χ = a / h
    total_p = 2.0 / 3.0 * np.pi * a * a * p0                  # Pa·mm²
    pressure = shape_p * (total_p / max(shape_p.sum() * area, 1e-30))
    ft = np.asarray(contact.tangential_force_N) / _PA_MM2_TO_N  # Pa·mm²
    unit_q = shape_q / max(shape_q.sum() * area, 1e-30)
    return pressure, unit_q * ft[0], unit_q * ft[1]
