"""Named, physically meaningful descriptors of a deformation and of a surface indentation.

Each family is a pure function returning a float64 vector whose entries are named, in
order, by a module-level tuple (``FLOW_FEATURE_NAMES``, ``SURFACE_FEATURE_NAMES``,
``INVERSION_FEATURE_NAMES``). Units are part of the names. Regions:

- *tissue*: voxels at least one voxel below the reference surface and, when a confidence map
  is given, with confidence ≥ 0.5 (not air, not the tool's shadow);
- *contact*: tissue voxels whose displacement magnitude is at least a quarter of the
  largest one (the 99.5th percentile, robust to outliers);
- *depth bands*: tissue depth below the reference surface, in mm (``DEPTH_BANDS_MM``).
"""

from __future__ import annotations

import numpy as np

from hybridforce.features.inversion import boussinesq_inversion
from hybridforce.features.surfaces import (
    indentation_map,
    register_surfaces,
    surface_depth_map,
    tool_shadow_mask,
)
from hybridforce.grid import check_spacing

__all__ = ["DEPTH_BANDS_MM", "FLOW_FEATURE_NAMES", "SURFACE_FEATURE_NAMES",
           "INVERSION_FEATURE_NAMES", "flow_descriptors", "surface_descriptors",
           "inversion_descriptors", "SurfaceAnalysis", "analyse_surfaces", "tissue_mask"]

#: Depth bands (mm below the reference surface) of the band statistics.
DEPTH_BANDS_MM = ((0.0, 0.3), (0.3, 0.8), (0.8, np.inf))

_C = ("uz", "uy", "ux")
_A = ("z", "y", "x")

FLOW_FEATURE_NAMES = (
    *(f"flow_contact_mean_{c}_mm" for c in _C),
    *(f"flow_contact_std_{c}_mm" for c in _C),
    "flow_contact_volume_mm3",
    *(f"flow_band{b}_mean_{c}_mm" for b in range(len(DEPTH_BANDS_MM)) for c in _C),
    "flow_indentation_depth_mm",
    "flow_displaced_volume_mm3",
    *(f"flow_integral_{c}_mm4" for c in _C),
    *(f"flow_centroid_{a}_mm" for a in _A),
    *(f"flow_moment_{c}_{a}_mm5" for c in _C for a in _A),
    "flow_divergence_mean",
    "flow_divergence_p01",
    "flow_shear_zy_mean",
    "flow_shear_zx_mean",
    "flow_shear_yx_mean",
    "flow_shear_magnitude_mean",
    "flow_shear_magnitude_p99",
)

SURFACE_FEATURE_NAMES = (
    "surf_max_depression_mm",
    "surf_depression_volume_mm3",
    "surf_depressed_area_mm2",
    "surf_tool_area_mm2",
    "surf_rim_depression_mm",
    "surf_depression_offset_y_mm",
    "surf_depression_offset_x_mm",
    "surf_depression_moment_y_mm4",
    "surf_depression_moment_x_mm4",
    "surf_tilt_y_deg",
    "surf_tilt_x_deg",
    "surf_rigid_tz_mm",
    "surf_rigid_rx_deg",
    "surf_rigid_ry_deg",
    "surf_icp_fitness",
)

INVERSION_FEATURE_NAMES = (
    "inv_fx_N",
    "inv_fy_N",
    "inv_fz_N",
    "inv_force_norm_N",
    "inv_r2",
    "inv_center_y_mm",
    "inv_center_x_mm",
    "inv_translation_uz_mm",
    "inv_translation_uy_mm",
    "inv_translation_ux_mm",
)


def tissue_mask(shape, surface_depth=None, confidence=None) -> np.ndarray:
    """Boolean (Z, Y, X) mask of tissue voxels (see the module docstring)."""
    nz = shape[0]
    mask = np.ones(shape, bool)
    if surface_depth is not None:
        z = np.arange(nz, dtype=np.float32)[:, None, None]
        mask &= z >= np.asarray(surface_depth, dtype=np.float32)[None] + 1.0
    if confidence is not None:
        confident = mask & (np.asarray(confidence) >= 0.5)
        if confident.any():
            mask = confident
    return mask


def flow_descriptors(flow, spacing_mm, *, surface_depth=None, confidence=None) -> np.ndarray:
    """Displacement, strain and moment statistics of a flow field.

    Parameters
    ----------
    flow : ndarray of shape (3, Z, Y, X)
        (uz, uy, ux) in voxels.
    spacing_mm : (dz, dy, dx)
    surface_depth : ndarray of shape (Y, X), optional
        Reference surface depth in voxels (default: the whole volume is tissue).
    confidence : ndarray of shape (Z, Y, X), optional
        Flow confidence; voxels below 0.5 are left out.

    Returns
    -------
    ndarray of shape (len(FLOW_FEATURE_NAMES),), float64
        In the order of :data:`FLOW_FEATURE_NAMES`; 0 where a region is empty.
    """
    spacing = np.asarray(check_spacing(spacing_mm))
    flow = np.asarray(flow, dtype=np.float32)
    shape = flow.shape[1:]
    tissue = tissue_mask(shape, surface_depth, confidence)
    # everything below is a sum over tissue voxels: crop to the tissue's depth range, with
    # one row more on each side for the central differences of the strain
    rows = np.flatnonzero(tissue.any(axis=(1, 2)))
    z0, z1 = ((max(int(rows[0]) - 1, 0), min(int(rows[-1]) + 2, shape[0])) if rows.size
              else (0, shape[0]))
    u = flow[:, z0:z1] * spacing[:, None, None, None].astype(np.float32)  # mm
    tissue = tissue[z0:z1]
    depth_mm = _depth_below_surface(shape, surface_depth)[z0:z1] * spacing[0]
    return np.asarray(_flow_statistics(u, tissue, depth_mm, spacing, z0), dtype=np.float64)


def _flow_statistics(u, tissue, depth_mm, spacing, z0: int) -> list[float]:
    """The values of :data:`FLOW_FEATURE_NAMES` on the cropped field ``u`` (mm)."""
    voxel_mm3 = float(np.prod(spacing))
    magnitude = np.sqrt(np.einsum("c...,c...->...", u, u))
    u_tissue = u[:, tissue]                                    # (3, n_tissue)
    if u_tissue.size:
        top = _percentile(magnitude[tissue], 99.5)
        contact = tissue & (magnitude >= 0.25 * top) if top > 0 else tissue
    else:
        contact = tissue
    uc = u[:, contact]
    out = list(uc.mean(axis=1, dtype=np.float64)) if uc.size else [0.0] * 3
    out += list(uc.std(axis=1, dtype=np.float64)) if uc.size else [0.0] * 3
    out.append(int(np.count_nonzero(contact)) * voxel_mm3)
    depth_tissue = depth_mm[tissue]
    band = sum((depth_tissue >= lo).astype(np.intp) for lo, _ in DEPTH_BANDS_MM[1:])
    n_bands = len(DEPTH_BANDS_MM)
    counts = np.bincount(band, minlength=n_bands)
    sums = np.stack([np.bincount(band, weights=u_tissue[c], minlength=n_bands)
                     for c in range(3)], axis=1)                       # (band, component)
    for b in range(n_bands):
        out += list(sums[b] / counts[b]) if counts[b] else [0.0] * 3
    out.append(_percentile(u_tissue[0], 99.5) if u_tissue.size else 0.0)
    top_band = tissue & (depth_mm >= DEPTH_BANDS_MM[0][0]) & (depth_mm < DEPTH_BANDS_MM[0][1])
    slices = np.flatnonzero(top_band.any(axis=(1, 2)))
    if slices.size:
        per_slice = np.where(top_band, u[0], 0.0).sum(axis=(1, 2), dtype=np.float64)[slices]
        out.append(float(per_slice.mean() * spacing[1] * spacing[2]))
    else:
        out.append(0.0)
    out += list(u_tissue.sum(axis=1, dtype=np.float64) * voxel_mm3)
    out += _centroid_and_moments(u, magnitude, contact, spacing, z0, voxel_mm3)
    out += _strain_statistics(u, spacing, contact)
    return out


def _percentile(values, q: float) -> float:
    """``numpy.percentile(values, q)`` (linear interpolation) by one partial sort."""
    values = np.asarray(values).reshape(-1)
    position = q / 100.0 * (values.size - 1)
    lo = int(np.floor(position))
    hi = min(lo + 1, values.size - 1)
    part = np.partition(values, [lo, hi])
    return float(part[lo] + (position - lo) * (float(part[hi]) - float(part[lo])))


def _marginals(volume) -> list[np.ndarray]:
    """Sums of a (Z, Y, X) array over all axes but one, for each axis (two passes)."""
    zy = volume.sum(axis=2, dtype=np.float64)
    return [zy.sum(axis=1), zy.sum(axis=0), volume.sum(axis=(0, 1), dtype=np.float64)]


def _centroid_and_moments(u, magnitude, contact, spacing, z0: int, voxel_mm3: float):
    """Contact centroid (mm, weighted by |u|) and first moments of each component about it."""
    coords = [(np.arange(n, dtype=np.float32) + (z0 if a == 0 else 0)) * s
              for a, (n, s) in enumerate(zip(contact.shape, spacing))]
    weight = np.where(contact, magnitude, np.float32(0.0))
    total = float(weight.sum(dtype=np.float64))
    centroid = ([float((m * coords[a]).sum() / total) for a, m in enumerate(_marginals(weight))]
                if total > 0 else [0.0, 0.0, 0.0])
    out = list(centroid)
    for c in range(3):
        for a, marginal in enumerate(_marginals(np.where(contact, u[c], np.float32(0.0)))):
            out.append(float((marginal * (coords[a] - centroid[a])).sum() * voxel_mm3))
    return out


def _depth_below_surface(shape, surface_depth) -> np.ndarray:
    z = np.arange(shape[0], dtype=np.float32)[:, None, None]
    if surface_depth is None:
        return np.broadcast_to(z, shape)
    return z - np.asarray(surface_depth, dtype=np.float32)[None]


def _strain_statistics(u, spacing, region) -> list[float]:
    if not region.any():
        return [0.0] * 7
    # crop to the region's bounding box (plus one voxel) before differentiating
    box = tuple(slice(max(int(i.min()) - 1, 0), int(i.max()) + 2) for i in np.nonzero(region))
    u = u[(slice(None), *box)]
    region = region[box]
    grads = [np.gradient(u[c], *spacing) if min(u.shape[1:]) > 1 else
             [np.zeros(u.shape[1:])] * 3 for c in range(3)]  # grads[c][a] = du_c / dx_a
    divergence = (grads[0][0] + grads[1][1] + grads[2][2])[region]
    e_zy = 0.5 * (grads[0][1] + grads[1][0])[region]
    e_zx = 0.5 * (grads[0][2] + grads[2][0])[region]
    e_yx = 0.5 * (grads[1][2] + grads[2][1])[region]
    shear = np.sqrt(e_zy ** 2 + e_zx ** 2 + e_yx ** 2)
    return [float(divergence.mean()), _percentile(divergence, 1),
            float(e_zy.mean()), float(e_zx.mean()), float(e_yx.mean()),
            float(shear.mean()), _percentile(shear, 99)]


class SurfaceAnalysis:
    """Depth maps, tool shadow, registration and indentation of one pair (mm where noted).

    Attributes
    ----------
    reference_depth, deformed_depth : ndarray of shape (Y, X)
        Sub-voxel surface depth in voxels.
    shadow : ndarray of bool, shape (Y, X)
        Pixels where the tool hides the tissue.
    registration : SurfaceRegistration
    indentation_mm : ndarray of shape (Y, X)
        Residual depth difference after the rigid registration, positive pressed in.
    tool_center : tuple of float
        (y, x) in voxels: the shadow's centroid, else the deepest indentation.
    """

    def __init__(self, reference, deformed, spacing_mm, *, kernel="tukey",
                 moved_threshold_vox=2.0, exclusion_radius_mm=1.5):
        from scipy.ndimage import binary_dilation

        spacing = check_spacing(spacing_mm)
        self.spacing_mm = spacing
        self.reference_depth = surface_depth_map(reference)
        self.deformed_depth = surface_depth_map(deformed)
        self.shadow = tool_shadow_mask(reference, deformed)
        change = self.deformed_depth - self.reference_depth
        change -= np.median(change[~self.shadow]) if (~self.shadow).any() else 0.0
        moved = self.shadow | (np.abs(change) > moved_threshold_vox)
        ry = max(int(round(exclusion_radius_mm / spacing[1])), 0)
        rx = max(int(round(exclusion_radius_mm / spacing[2])), 0)
        yy, xx = np.mgrid[-ry:ry + 1, -rx:rx + 1]
        disk = (yy / max(ry, 1)) ** 2 + (xx / max(rx, 1)) ** 2 <= 1.0
        exclude = binary_dilation(moved, structure=disk) if moved.any() else moved
        if (~exclude).sum() < 0.2 * exclude.size:
            exclude = self.shadow
        self.registration = register_surfaces(self.reference_depth, self.deformed_depth,
                                              spacing, exclude=exclude, kernel=kernel)
        self.indentation_mm = indentation_map(self.reference_depth, self.deformed_depth,
                                              spacing, self.registration.transformation)
        self.excluded = exclude
        if self.shadow.any():
            iy, ix = np.nonzero(self.shadow)
            self.tool_center = (float(iy.mean()), float(ix.mean()))
        else:
            ind = np.where(self.shadow, -np.inf, self.indentation_mm)
            iy, ix = np.unravel_index(int(np.argmax(ind)), ind.shape)
            self.tool_center = (float(iy), float(ix))


def analyse_surfaces(reference, deformed, spacing_mm, **params) -> SurfaceAnalysis:
    """Run :class:`SurfaceAnalysis` (depth maps, shadow, ICP, indentation) on one pair."""
    return SurfaceAnalysis(reference, deformed, spacing_mm, **params)


def surface_descriptors(analysis: SurfaceAnalysis) -> np.ndarray:
    """Depression, tool and registration descriptors of a :class:`SurfaceAnalysis`.

    Returns
    -------
    ndarray of shape (len(SURFACE_FEATURE_NAMES),), float64
    """
    dz, dy, dx = analysis.spacing_mm
    area = dy * dx
    ind = analysis.indentation_mm.astype(np.float64)
    valid = ~analysis.shadow
    far = ~analysis.excluded
    noise = 3.0 * 1.4826 * float(np.median(np.abs(ind[far] - np.median(ind[far])))) \
        if far.any() else 0.0
    noise = max(noise, 0.5 * dz)
    max_dep = float(ind[valid].max()) if valid.any() else 0.0
    pressed = valid & (ind > max(noise, 0.25 * max_dep))
    depression = np.where(pressed, ind, 0.0)
    volume = float(depression.sum() * area)
    cy, cx = analysis.tool_center
    yy, xx = np.indices(ind.shape, dtype=np.float64)
    oy, ox = (yy - cy) * dy, (xx - cx) * dx
    if volume > 0:
        offset_y = float((depression * oy).sum() * area / volume)
        offset_x = float((depression * ox).sum() * area / volume)
    else:
        offset_y = offset_x = 0.0
    moment_y = float((depression * oy).sum() * area)
    moment_x = float((depression * ox).sum() * area)
    tilt_y, tilt_x = _local_tilt(ind, valid, oy, ox)
    rim_depression = _rim_mean(ind, analysis.shadow)
    reg = analysis.registration
    rot = reg.rotation_deg
    return np.asarray([
        max_dep, volume, float(pressed.sum() * area), float(analysis.shadow.sum() * area),
        rim_depression, offset_y, offset_x, moment_y, moment_x, tilt_y, tilt_x,
        float(reg.translation_mm[2]), float(rot[0]), float(rot[1]), reg.fitness,
    ], dtype=np.float64)


def _rim_mean(ind, shadow, width=2):
    """Mean indentation in a ring ``width`` pixels wide around the shadow (0 without one)."""
    from scipy.ndimage import binary_dilation

    if not shadow.any():
        return 0.0
    rim = binary_dilation(shadow, iterations=width) & ~shadow
    return float(ind[rim].mean()) if rim.any() else 0.0


def _local_tilt(ind, valid, oy, ox, radius_mm=2.0):
    """Slope (degrees) of a plane fitted to the indentation within ``radius_mm`` of the tool."""
    near = valid & (np.hypot(oy, ox) <= radius_mm)
    if near.sum() < 3:
        return 0.0, 0.0
    a = np.stack([oy[near], ox[near], np.ones(int(near.sum()))], axis=1)
    coef, *_ = np.linalg.lstsq(a, ind[near], rcond=None)
    return float(np.degrees(np.arctan(coef[0]))), float(np.degrees(np.arctan(coef[1])))


def inversion_descriptors(flow, spacing_mm, *, surface_depth=None, confidence=None,
                          tool_center=None, **params) -> np.ndarray:
    """Boussinesq–Cerruti load estimate as a feature vector.

    Parameters
    ----------
    flow : ndarray of shape (3, Z, Y, X)
    spacing_mm : (dz, dy, dx)
    surface_depth : ndarray of shape (Y, X), optional
        Reference surface depth (voxels).
    confidence : ndarray of shape (Z, Y, X), optional
        Weights of the fit.
    tool_center : (y, x) in voxels, optional
        Lateral load point (e.g. :attr:`SurfaceAnalysis.tool_center`); default from the flow.
    **params
        Passed to :func:`~hybridforce.features.inversion.boussinesq_inversion`.

    Returns
    -------
    ndarray of shape (len(INVERSION_FEATURE_NAMES),), float64
    """
    center = None
    if tool_center is not None:
        cy, cx = tool_center
        z0 = 0.0
        if surface_depth is not None:  # the surface around the tool, not under it
            iy = int(np.clip(round(cy), 0, surface_depth.shape[0] - 1))
            ix = int(np.clip(round(cx), 0, surface_depth.shape[1] - 1))
            z0 = float(np.median(surface_depth[max(iy - 8, 0):iy + 9, max(ix - 8, 0):ix + 9]))
        center = (z0, float(cy), float(cx))
    weights = None if confidence is None else np.clip(confidence, 0.0, 1.0)
    est = boussinesq_inversion(flow, spacing_mm, center=center, surface_depth=surface_depth,
                               weights=weights, **params)
    f = est.force
    return np.asarray([f[0], f[1], f[2], float(np.linalg.norm(f)), est.r2,
                       est.center_mm[1], est.center_mm[2], *est.translation_mm],
                      dtype=np.float64)
