"""Boussinesq–Cerruti inversion: the surface load that best explains a measured flow.

A tool pressing on a linear elastic half-space with a force (Qx, Qy, P) produces the
closed-form displacement of Boussinesq (normal P) and Cerruti (tangential Qx, Qy) —
:func:`hybridforce.halfspace.point_load_displacement`. The field is linear in the load,
so with the load point fixed, the load that best explains a measured displacement field is a
weighted linear least-squares problem with three unknowns (plus a rigid translation that
absorbs global motion of the sample). Spreading the load over a Hertz contact disk of radius
``a`` (pressure ∝ √(1 − r²/a²)) removes the point singularity close to the tool.

The modulus is unknown from images alone, so the inversion assumes a nominal modulus
``modulus_pa``: the estimate is the force scaled by ``modulus_pa / E_true``, an
interpretable feature that a linear estimator calibrates.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from hybridforce.errors import InputError
from hybridforce.grid import check_spacing
from hybridforce.halfspace import point_load_displacement

__all__ = ["LoadEstimate", "boussinesq_inversion", "load_basis"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoadEstimate:
    """Result of :func:`boussinesq_inversion`.

    Attributes
    ----------
    force : ndarray of shape (3,)
        (Fx, Fy, Fz) = (Qx, Qy, P) in N at the nominal modulus; Fz > 0 presses in.
    translation_mm : ndarray of shape (3,)
        Rigid translation (uz, uy, ux) in mm fitted alongside the load.
    center_mm : ndarray of shape (3,)
        Load point (z, y, x) in mm in the volume frame.
    r2 : float
        Weighted fraction of the squared measured displacement that the model explains.
    n_points : int
        Voxels used in the fit.
    """

    force: np.ndarray
    translation_mm: np.ndarray
    center_mm: np.ndarray
    r2: float
    n_points: int


def load_basis(z, y, x, *, modulus_pa: float = 1.0e5, poisson: float = 0.45,
               contact_radius_mm: float = 0.0, n_rings: int = 2) -> np.ndarray:
    """Displacement (mm) per newton of Qx, Qy and P at points relative to the load point.

    Parameters
    ----------
    z, y, x : ndarray of shape (n,)
        Point positions in mm relative to the load point; z ≥ 0 is the depth.
    modulus_pa, poisson : float
        Nominal Young's modulus (Pa) and Poisson's ratio.
    contact_radius_mm : float
        0 for a point load, else the radius of a Hertz pressure disk the load is spread on.
    n_rings : int
        Quadrature rings of the disk.

    Returns
    -------
    ndarray of shape (3, 3, n)
        ``basis[k, c]``: component c (uz, uy, ux) of the field of unit load k (Qx, Qy, P).
    """
    offsets, weights = _hertz_quadrature(contact_radius_mm, n_rings)
    basis = np.zeros((3, 3, np.size(x)))
    for (oy, ox), w in zip(offsets, weights):
        xs, ys = x - ox, y - oy
        for k, (qx, qy, p) in enumerate(np.eye(3)):
            ux, uy, uz = point_load_displacement(xs, ys, z, p, qx, qy, modulus_pa, poisson)
            basis[k, 0] += w * uz
            basis[k, 1] += w * uy
            basis[k, 2] += w * ux
    return np.nan_to_num(basis, nan=0.0, posinf=0.0, neginf=0.0)


def _hertz_quadrature(radius: float, n_rings: int):
    """Points (y, x) and weights of a Hertz pressure disk, weights summing to 1."""
    if radius <= 0:
        return [(0.0, 0.0)], [1.0]
    points, weights = [(0.0, 0.0)], [1.0]
    for i in range(1, n_rings + 1):
        r = radius * i / (n_rings + 0.5)
        n = 6 * i
        pressure = np.sqrt(max(1.0 - (r / radius) ** 2, 0.0))
        for j in range(n):
            angle = 2 * np.pi * j / n
            points.append((r * np.sin(angle), r * np.cos(angle)))
            weights.append(pressure * i)  # ring area ∝ r
    weights = np.asarray(weights) / np.sum(weights)
    return points, list(weights)


def boussinesq_inversion(flow, spacing_mm, *, center=None, surface_depth=None, weights=None,
                         modulus_pa: float = 1.0e5, poisson: float = 0.45,
                         contact_radius_mm: float = 0.0, min_distance_mm: float = 0.3,
                         max_points: int = 4000, refine_center: bool = True,
                         seed: int = 0) -> LoadEstimate:
    """Least-squares point (or Hertz disk) load whose half-space field explains ``flow``.

    Parameters
    ----------
    flow : ndarray of shape (3, Z, Y, X)
        Displacement (uz, uy, ux) in voxels (:func:`~hybridforce.features.optical_flow_3d`).
    spacing_mm : (dz, dy, dx)
    center : (z, y, x) in voxels, optional
        Load point. By default the lateral position of the largest smoothed ``uz`` near the
        surface, at the surface depth there.
    surface_depth : ndarray of shape (Y, X), optional
        Reference surface depth in voxels; voxels above it are left out and depth is
        measured from the load point's depth. Default: a flat surface at the load point.
    weights : ndarray of shape (Z, Y, X), optional
        Per-voxel weights, e.g. the flow confidence.
    modulus_pa, poisson : float
        Nominal modulus (Pa) and Poisson's ratio of the half-space.
    contact_radius_mm : float
        0 for a point load, else the Hertz contact radius.
    min_distance_mm : float
        Voxels closer than this to the load point are left out (singularity, tool).
    max_points : int
        At most this many voxels (a random subset, ``seed``) enter the fit.
    refine_center : bool
        Also try the 8 lateral neighbours (one voxel away) of the load point and keep the
        best point-load fit (the disk load is then fitted at that point).

    Returns
    -------
    LoadEstimate
        A zero load with ``n_points=0`` (and a logged warning) when no voxel qualifies.
    """
    flow, spacing, surface_depth = _check_inputs(flow, spacing_mm, surface_depth)
    if center is None:
        center = _default_center(flow, surface_depth)
    center = np.asarray(center, dtype=np.float64)
    pos, measured, sample_w = _sample_voxels(flow, spacing, surface_depth, weights,
                                             max_points, seed)
    candidates = [center]
    if refine_center:
        candidates += [center + (0.0, dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                       if dy or dx]
    best = None
    for c in candidates:  # the load point by a point-load fit (cheap), then the disk
        fit = _fit_load(pos, measured, sample_w, c, spacing, modulus_pa, poisson, 0.0,
                        min_distance_mm)
        if fit is not None and (best is None or fit.r2 > best.r2):
            best = fit
    if best is not None and contact_radius_mm > 0:
        best = _fit_load(pos, measured, sample_w, best.center_mm / spacing, spacing,
                         modulus_pa, poisson, contact_radius_mm, min_distance_mm)
    if best is None:
        logger.warning("no voxel lies below and at least %g mm from the load point %s; "
                       "returning a zero load", min_distance_mm, center.tolist())
        return LoadEstimate(force=np.zeros(3), translation_mm=np.zeros(3),
                            center_mm=center * spacing, r2=0.0, n_points=0)
    return best


def _check_inputs(flow, spacing_mm, surface_depth):
    """The flow, the spacing as an array and the surface depth, checked (InputError)."""
    flow = np.asarray(flow)
    if flow.ndim != 4 or flow.shape[0] != 3:
        raise InputError(f"flow must have shape (3, Z, Y, X), got {flow.shape}")
    if not np.isfinite(flow).all():
        raise InputError("flow holds NaN or infinite values")
    spacing = np.asarray(check_spacing(spacing_mm))
    if surface_depth is not None:
        surface_depth = np.asarray(surface_depth, dtype=np.float64)
        if surface_depth.shape != flow.shape[2:]:
            raise InputError(f"surface_depth must have shape {flow.shape[2:]}, got "
                             f"{surface_depth.shape}")
    return flow, spacing, surface_depth


def _sample_voxels(flow, spacing, surface_depth, weights, max_points: int, seed: int):
    """Positions (voxels), measured displacements (mm, (3, n)) and weights of the voxels
    below the surface with positive weight (at most ``max_points``, drawn with ``seed``)."""
    shape = flow.shape[1:]
    zz, yy, xx = np.indices(shape)
    valid = np.ones(shape, bool)
    if surface_depth is not None:
        valid &= zz >= surface_depth[None]
    w = np.ones(shape) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != shape:
        raise InputError(f"weights must have shape {shape}, got {w.shape}")
    valid &= w > 0
    index = np.flatnonzero(valid)
    rng = np.random.default_rng(seed)
    if index.size > max_points:
        index = np.sort(rng.choice(index, max_points, replace=False))
    pos = np.stack([zz.ravel()[index], yy.ravel()[index], xx.ravel()[index]], axis=1)
    measured = (flow.reshape(3, -1)[:, index] * spacing[:, None])  # mm, (3, n)
    return pos, measured, w.ravel()[index]


def _default_center(flow, surface_depth):
    from scipy.ndimage import median_filter, uniform_filter

    uz = flow[0]
    nz = uz.shape[0]
    if surface_depth is None:
        top = uz[: max(nz // 3, 1)].mean(axis=0)
        z0 = 0.0
    else:
        zi = np.clip(np.round(surface_depth).astype(int) + 2, 0, nz - 1)
        top = np.take_along_axis(uz, zi[None], axis=0)[0]
    top = uniform_filter(top, 3, mode="nearest")
    iy, ix = np.unravel_index(int(np.argmax(top)), top.shape)
    if surface_depth is not None:  # robust to a stray bright voxel in that A-scan
        z0 = float(median_filter(surface_depth, size=5, mode="nearest")[iy, ix])
    return (z0, float(iy), float(ix))


def _fit_load(pos, measured, sample_w, center, spacing, modulus_pa, poisson, radius,
              min_distance):
    rel = (pos - center[None]) * spacing[None]  # mm (z, y, x)
    depth = rel[:, 0]
    dist = np.linalg.norm(rel, axis=1)
    keep = (depth > 0) & (dist >= min_distance)
    if keep.sum() < 12:
        return None
    z, y, x = rel[keep].T
    basis = load_basis(z, y, x, modulus_pa=modulus_pa, poisson=poisson,
                       contact_radius_mm=radius)  # (3 loads, 3 comps, n)
    n = z.size
    w = sample_w[keep]
    m = measured[:, keep]
    # weighted normal equations of m_c ≈ Σ_k f_k basis[k, c] + t_c, unknowns (f, t)
    gram = np.zeros((6, 6))
    rhs = np.zeros(6)
    wb = basis * w[None, None]
    gram[:3, :3] = np.einsum("kcn,lcn->kl", wb, basis)
    gram[:3, 3:] = wb.sum(axis=2)
    gram[3:, :3] = gram[:3, 3:].T
    gram[3:, 3:] = np.eye(3) * w.sum()
    rhs[:3] = np.einsum("kcn,cn->k", wb, m)
    rhs[3:] = (m * w[None]).sum(axis=1)
    coef = np.linalg.lstsq(gram, rhs, rcond=None)[0]
    total = float((m * m * w[None]).sum()) + 1e-30
    residual = total - 2.0 * float(coef @ rhs) + float(coef @ gram @ coef)
    r2 = 1.0 - max(residual, 0.0) / total
    return LoadEstimate(force=coef[:3].copy(), translation_mm=coef[3:].copy(),
                        center_mm=center * spacing, r2=r2, n_points=int(n))
