"""Analytic displacement fields with exact ground truth, written independently of the simulator.

Every field is a function of the physical material point ``X`` (mm, arrays ``z, y, x`` of
any common shape, z the depth below the tissue surface) returning ``(uz, uy, ux)`` in mm,
so it can be evaluated anywhere: the deformed volume is rendered by sampling the texture at
the inverse map (:func:`inverse_map`), never by warping a grid of samples.

- :class:`Translation` — a constant vector;
- :class:`Affine` — a rotation about a tilted axis through a centre, with a small
  anisotropic stretch;
- :class:`HalfSpaceLoad` — a normal load P (Boussinesq) plus a tangential load Q (Cerruti)
  on an elastic half-space, in the closed form of the point load evaluated at a depth
  ``z + c`` below the load point: the field of a point load acting a distance ``c`` above
  the surface, i.e. a load spread over a region about ``c`` wide, smooth everywhere in the
  material. Above the surface (z < 0) the field of the surface (z = 0) is used, so air moves
  with the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Translation", "Affine", "HalfSpaceLoad", "inverse_map"]


@dataclass(frozen=True)
class Translation:
    """``u(X) = t`` everywhere; ``t`` (tz, ty, tx) in mm."""

    t_mm: tuple[float, float, float]

    def __call__(self, z, y, x):
        return tuple(np.full(np.shape(z), v, dtype=np.float64) for v in self.t_mm)


@dataclass(frozen=True)
class Affine:
    """``u(X) = (S R − I)(X − c)``: rotation R by ``angle_deg`` about the unit ``axis``
    (z, y, x) through ``centre_mm``, then the stretch S = diag(``stretch``)."""

    angle_deg: float
    axis: tuple[float, float, float]
    centre_mm: tuple[float, float, float]
    stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def matrix(self) -> np.ndarray:
        """The 3 × 3 map ``S R − I`` in (z, y, x) order."""
        n = np.asarray(self.axis, dtype=np.float64)
        n = n / np.linalg.norm(n)
        a = np.deg2rad(self.angle_deg)
        cross = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
        rotation = np.eye(3) + np.sin(a) * cross + (1 - np.cos(a)) * cross @ cross
        return np.diag(self.stretch) @ rotation - np.eye(3)

    def __call__(self, z, y, x):
        m = self.matrix()
        d = [np.asarray(v, np.float64) - c for v, c in zip((z, y, x), self.centre_mm)]
        return tuple(m[i, 0] * d[0] + m[i, 1] * d[1] + m[i, 2] * d[2] for i in range(3))


@dataclass(frozen=True)
class HalfSpaceLoad:
    """Boussinesq (normal ``normal``) plus Cerruti (tangential ``tangential`` along the
    lateral direction ``direction_deg`` from +x towards +y) point loads at the surface
    point ``(y0, x0)`` mm, evaluated at depth ``z + c_mm``; loads in units of ``4πG`` (mm²),
    so ``u`` is in mm. Poisson's ratio ``poisson``."""

    normal: float
    tangential: float
    direction_deg: float
    centre_yx_mm: tuple[float, float]
    c_mm: float
    poisson: float = 0.45

    def __call__(self, z, y, x):
        nu = self.poisson
        zz = np.maximum(np.asarray(z, np.float64), 0.0) + self.c_mm
        yy = np.asarray(y, np.float64) - self.centre_yx_mm[0]
        xx = np.asarray(x, np.float64) - self.centre_yx_mm[1]
        phi = np.deg2rad(self.direction_deg)
        tx, ty = np.cos(phi), np.sin(phi)
        # rotate so that the tangential load acts along +x'
        xr = tx * xx + ty * yy
        yr = -ty * xx + tx * yy
        rho = np.sqrt(xr ** 2 + yr ** 2 + zz ** 2)
        rz = rho + zz
        p, q = self.normal, self.tangential
        # Boussinesq, normal load p
        uxp = p * (xr * zz / rho ** 3 - (1 - 2 * nu) * xr / (rho * rz))
        uyp = p * (yr * zz / rho ** 3 - (1 - 2 * nu) * yr / (rho * rz))
        uzp = p * (zz ** 2 / rho ** 3 + 2 * (1 - nu) / rho)
        # Cerruti, tangential load q along x'
        uxq = q * (1 / rho + xr ** 2 / rho ** 3
                   + (1 - 2 * nu) * (1 / rz - xr ** 2 / (rho * rz ** 2)))
        uyq = q * (xr * yr / rho ** 3 - (1 - 2 * nu) * xr * yr / (rho * rz ** 2))
        uzq = q * (xr * zz / rho ** 3 + (1 - 2 * nu) * xr / (rho * rz))
        ux_r, uy_r = uxp + uxq, uyp + uyq
        return uzp + uzq, tx * uy_r + ty * ux_r, tx * ux_r - ty * uy_r


def inverse_map(field, z, y, x, *, iterations: int = 60, tol_mm: float = 1e-7):
    """Material points ``X`` with ``X + u(X) = q`` for the deformed-grid points ``q``.

    Fixed-point iteration ``X ← q − u(X)``, which converges where the field's Jacobian has
    a norm below one (every field of the suite; checked on the returned points).

    Parameters
    ----------
    field : callable
        ``field(z, y, x) -> (uz, uy, ux)`` in mm.
    z, y, x : ndarray
        Coordinates (mm) of the deformed-grid points q.

    Returns
    -------
    tuple of 3 ndarray
        ``(Z, Y, X)`` material coordinates in mm.

    Raises
    ------
    RuntimeError
        The iteration did not converge (a field that folds).
    """
    q = [np.asarray(v, np.float64) for v in (z, y, x)]
    pts = [v.copy() for v in q]
    for _ in range(iterations):
        u = field(*pts)
        new = [qi - ui for qi, ui in zip(q, u)]
        change = max(float(np.abs(n - p).max()) for n, p in zip(new, pts))
        pts = new
        if change < tol_mm:
            break
    u = field(*pts)
    residual = max(float(np.abs(p + ui - qi).max()) for p, ui, qi in zip(pts, u, q))
    if residual > 1e3 * tol_mm + 1e-6:
        raise RuntimeError(f"inverse map did not converge (residual {residual:.2g} mm)")
    return tuple(pts)
