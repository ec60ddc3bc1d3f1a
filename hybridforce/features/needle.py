"""Pose features of a needle tip in real OCT volumes (the 3DOCT 6-DoF needle-pose data).

The volumes (Z, Y, X) show a bevelled hypodermic needle held by a hexapod: from above, the
metal rim of the bevel (shallow) and, through the bevel's opening, the inside of the lumen
(deeper). The device adds two saturated reflection bands at fixed depth rows
(:data:`~hybridforce.data.importers.NEEDLE_POSES_ARTEFACT_BANDS`) and a scanner artefact:
on odd lines of the first lateral axis (Y) every depth is about 2.75 rows (16 µm)
shallower than on even lines (:data:`ODD_LINE_SHIFT_ROWS`).

Pure functions, each ``f(volume or depth layers, *, spacing_mm, ...) -> values``:

- :func:`needle_depth_layers` — the first rising edges of every A-scan below the artefact
  bands (sub-voxel, odd lines corrected): the needle's surfaces as depth maps;
- :func:`needle_points` — those surfaces as points (x, y, z) in mm;
- :func:`needle_geometry_descriptors` — centroid, second moments, principal axes, plane of
  each layer, quadrics of the bevel's rim and of the lumen, the tip, the outline;
- :func:`needle_moment_descriptors` — moments up to third order of the bright voxels;
- :func:`register_needle` — open3d point-to-plane ICP of a needle onto a reference needle;
- :func:`registration_descriptors` — the ICP transform as numbers (translation, rotation);
- :func:`artefact_descriptors` — intensity statistics of the artefact bands, which follow
  the slow drift of the set-up (the only image content that does).

:class:`NeedlePoseFeatures` wraps them as a scikit-learn transformer with the face of
:mod:`hybridforce.features.transformers`: ``X`` of shape ``(n, 2, Z, Y, X)`` (reference,
volume) to ``(n, k)`` float64 with :meth:`~NeedlePoseFeatures.get_feature_names_out`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin

from hybridforce.data.importers import NEEDLE_POSES_ARTEFACT_BANDS, NEEDLE_POSES_NATIVE_ROWS
from hybridforce.errors import InputError, look_up_option
from hybridforce.features._validation import (
    check_pair,
    check_pairs_input,
    check_volume,
)
from hybridforce.features.cache import pair_feature_matrix
from hybridforce.features.surfaces import SurfaceRegistration
from hybridforce.grid import check_spacing

__all__ = ["ODD_LINE_SHIFT_ROWS", "ODD_LINE_SHIFT_Y_VOX", "NEEDLE_FAMILIES",
           "needle_depth_layers", "needle_points", "needle_geometry_descriptors",
           "needle_moment_descriptors", "principal_axes", "AXIS_ORIENTATION",
           "register_needle", "NeedleRegistration", "registration_descriptors",
           "artefact_descriptors", "NeedlePoseFeatures"]

logger = logging.getLogger(__name__)

#: Odd lines of Y image every depth this many rows (of 512) shallower than even lines ...
ODD_LINE_SHIFT_ROWS = 3.07
#: ... and this many Y voxels lower (odd line y images y - 0.68). Both measured on the 1,000
#: shared volumes: the residual of an odd line against the mean of its two even
#: neighbours is -3.32 - 0.78 s rows, of an even line +2.81 + 0.59 s (s: the local depth
#: slope along Y, rows per line; robust regression over 100 volumes).
ODD_LINE_SHIFT_Y_VOX = -0.68
#: The faint third reflection line of the device (native rows), used by the drift statistics.
_FAINT_LINE_ROWS = (133, 135)
_MARGIN_ROWS = 2       # rows kept clear below the second artefact band (native rows)


def _native_scale(n_rows: int) -> float:
    return n_rows / NEEDLE_POSES_NATIVE_ROWS


def first_needle_row(n_rows: int) -> int:
    """First depth row below the artefact bands on a grid of ``n_rows`` rows."""
    stop = max(b for _, b in NEEDLE_POSES_ARTEFACT_BANDS) + _MARGIN_ROWS
    return int(np.ceil(stop * _native_scale(n_rows)))


# --- the needle's surfaces -----------------------------------------------------------------------
def needle_depth_layers(volume, *, threshold: float = 0.5, n_layers: int = 2,
                        min_run: int = 3, correct_odd_lines: bool = True) -> np.ndarray:
    """Depths of the first rising edges of every A-scan below the artefact bands.

    An edge is where the intensity climbs through ``threshold`` into a run of at least
    ``min_run`` voxels at or above it (the needle's reflections are several rows thick;
    speckle above the threshold is shorter). Its depth is interpolated linearly between
    the last voxel below and the first at or above the threshold.

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)
        Intensities in [0, 1].
    threshold : float
        Intensity of the needle's edge (0.5 = 128 / 255).
    n_layers : int
        Edges kept per A-scan, from the top.
    min_run : int
        Shortest run of bright voxels (rows) that counts as a surface.
    correct_odd_lines : bool
        Add :data:`ODD_LINE_SHIFT_ROWS` (scaled to the grid) to the depths of odd Y lines.

    Returns
    -------
    ndarray of shape (n_layers, Y, X), float64
        Depth in rows (0 = first row), NaN where an A-scan has fewer edges.
    """
    vol = check_volume(volume, min_size=1)
    nz = vol.shape[0]
    top = first_needle_row(nz)
    if nz - top < min_run + 1:
        raise InputError(f"volume of {nz} rows is too shallow for the needle features (the "
                         f"artefact bands end at row {top})")
    a = vol[top:]
    bright = a >= threshold
    run = bright.copy()
    for k in range(1, int(min_run)):
        run[:-k] &= bright[k:]
    run[len(run) - (int(min_run) - 1):] = False
    above = np.zeros_like(bright)
    above[1:] = bright[:-1]
    zz, yy, xx = np.nonzero(run & ~above)
    order = np.lexsort((zz, xx, yy))
    zz, yy, xx = zz[order], yy[order], xx[order]
    column = yy * vol.shape[2] + xx
    new = np.r_[True, column[1:] != column[:-1]]
    start = np.maximum.accumulate(np.where(new, np.arange(len(column)), 0))
    rank = np.arange(len(column)) - start
    keep = rank < int(n_layers)
    zz, yy, xx, rank = zz[keep], yy[keep], xx[keep], rank[keep]
    below = a[np.maximum(zz - 1, 0), yy, xx]
    at = a[zz, yy, xx]
    frac = np.clip((threshold - below) / np.maximum(at - below, 1e-6), 0.0, 1.0)
    depth = top + zz - 1.0 + np.where(zz > 0, frac, 1.0)
    if correct_odd_lines:
        depth = depth + np.where(yy % 2 == 1, ODD_LINE_SHIFT_ROWS * _native_scale(nz), 0.0)
    layers = np.full((int(n_layers), *vol.shape[1:]), np.nan)
    layers[rank, yy, xx] = depth
    return layers


def needle_points(layers, spacing_mm, *, correct_odd_lines: bool = True) -> tuple[np.ndarray,
                                                                                   np.ndarray]:
    """The needle's surface points in millimetres.

    Parameters
    ----------
    layers : ndarray of shape (K, Y, X)
        Depths in rows (:func:`needle_depth_layers`).
    spacing_mm : (dz, dy, dx)
    correct_odd_lines : bool
        Place odd Y lines :data:`ODD_LINE_SHIFT_Y_VOX` voxels off their index.

    Returns
    -------
    points : ndarray of shape (n, 3)
        Columns x, y, z in mm (z the depth), voxel centres at index * spacing.
    layer : ndarray of shape (n,), int
        Which layer (edge rank) each point comes from.
    """
    layers = np.asarray(layers, dtype=np.float64)
    if layers.ndim != 3:
        raise InputError(f"depth layers must have shape (K, Y, X), got {layers.shape}")
    dz, dy, dx = check_spacing(spacing_mm)
    k, yy, xx = np.nonzero(np.isfinite(layers))
    y = yy + (np.where(yy % 2 == 1, ODD_LINE_SHIFT_Y_VOX, 0.0) if correct_odd_lines else 0.0)
    points = np.stack([xx * dx, y * dy, layers[k, yy, xx] * dz], axis=1)
    return points, k


# --- geometry ------------------------------------------------------------------------------------
_LAYER_NAMES = ("n_points", "centroid_x_mm", "centroid_y_mm", "centroid_z_mm", "slope_zx",
                "slope_zy", "cov_xx_mm2", "cov_xy_mm2", "cov_yy_mm2", "cov_xz_mm2",
                "cov_yz_mm2", "cov_zz_mm2")
_FOOTPRINT_NAMES = ("n_ascans", "centroid_x_mm", "centroid_y_mm", "cov_xx_mm2", "cov_xy_mm2",
                    "cov_yy_mm2", "axis_angle_rad", "tip_x_mm", "tip_y_mm")
_SURFACE_NAMES = ("c0_mm", "cx", "cy", "cxx_per_mm", "cxy_per_mm", "cyy_per_mm", "rms_mm",
                  "n_ascans")
_OUTLINE_NAMES = ("left_slope", "left_x_mm", "right_slope", "right_x_mm", "last_row_y_mm",
                  "first_row_y_mm")
_SURFACE_JUMP_MM = 0.047      # neighbouring A-scans on one surface differ by less (8 rows)
_TIP_POINTS = 5


#: Directions of the needle in the volumes of this data set (x, y, z): along the shaft
#: towards the tip, across it, down the beam. Each principal axis is signed to point along
#: its direction (over the 1,000 shared volumes no axis comes closer than 80 degrees to
#: flipping).
AXIS_ORIENTATION = ((0.4, 0.9, 0.2), (0.9, -0.4, 0.0), (0.0, 0.0, 1.0))
_AXES_NAMES = tuple(f"axis{k}_{c}" for k in (1, 2, 3) for c in "xyz") + tuple(
    f"std{k}_mm" for k in (1, 2, 3))
_AXES_SETS = ("surface", "upper", "lower")


def geometry_feature_names() -> list[str]:
    """Names of :func:`needle_geometry_descriptors`' values, in order."""
    names = [f"footprint_{n}" for n in _FOOTPRINT_NAMES]
    names += [f"layer{k}_{n}" for k in (0, 1) for n in _LAYER_NAMES]
    names += [f"{s}_surface_{n}" for s in ("upper", "lower") for n in _SURFACE_NAMES]
    names += [f"outline_{n}" for n in _OUTLINE_NAMES]
    names += [f"{s}_points_{n}" for s in _AXES_SETS for n in _AXES_NAMES]
    return names


def principal_axes(points, *, weights=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid, principal axes and the spread along them of a point set.

    Parameters
    ----------
    points : ndarray of shape (n, 3)
        x, y, z in mm.
    weights : ndarray of shape (n,), optional
        Non-negative weights (e.g. intensities).

    Returns
    -------
    centroid : ndarray of shape (3,)
    axes : ndarray of shape (3, 3)
        Unit axes as rows, longest spread first, each signed along
        :data:`AXIS_ORIENTATION`.
    std_mm : ndarray of shape (3,)
        Standard deviation of the points along each axis.
    """
    points = np.asarray(points, dtype=np.float64)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=np.float64)
    centroid = (w[:, None] * points).sum(axis=0) / w.sum()
    d = points - centroid
    cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0) / w.sum()
    values, vectors = np.linalg.eigh(cov)
    axes = vectors[:, ::-1].T.copy()
    signs = np.sign(np.einsum("ij,ij->i", axes, np.asarray(AXIS_ORIENTATION)))
    axes *= np.where(signs == 0, 1.0, signs)[:, None]
    return centroid, axes, np.sqrt(np.maximum(values[::-1], 0.0))


def _axes_descriptors(points) -> np.ndarray:
    if len(points) < 10:
        return np.full(len(_AXES_NAMES), np.nan)
    _, axes, std = principal_axes(points)
    return np.r_[axes.ravel(), std]


def _layer_descriptors(points: np.ndarray) -> np.ndarray:
    if len(points) < 6:
        return np.full(len(_LAYER_NAMES), np.nan)
    x, y, z = points.T
    centred = np.c_[np.ones(len(x)), x - x.mean(), y - y.mean()]
    slope = np.linalg.lstsq(centred, z, rcond=None)[0][1:]       # z = c + sx x + sy y
    c = np.cov(points.T)
    return np.r_[len(x), points.mean(axis=0), slope,
                 c[0, 0], c[0, 1], c[1, 1], c[0, 2], c[1, 2], c[2, 2]]


def _footprint_descriptors(xy: np.ndarray) -> np.ndarray:
    if len(xy) < 6:
        return np.full(len(_FOOTPRINT_NAMES), np.nan)
    centre = xy.mean(axis=0)
    c = np.cov(xy.T)
    _, vectors = np.linalg.eigh(c)
    axis = vectors[:, 1] * np.sign(vectors[1, 1] or 1.0)       # long axis, towards +y
    along = (xy - centre) @ axis
    tip = xy[np.argsort(along)[-_TIP_POINTS:]].mean(axis=0)
    return np.r_[len(xy), centre, c[0, 0], c[0, 1], c[1, 1], np.arctan2(axis[0], axis[1]),
                 tip]


def _surface_labels(depth: np.ndarray, jump: float) -> np.ndarray:
    """Connected regions of a depth map (4-neighbours closer than ``jump`` rows), largest
    two first; -1 elsewhere."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    ny, nx = depth.shape
    index = np.arange(ny * nx).reshape(ny, nx)
    rows, cols = [], []
    for a, b, da, db in ((index[:, :-1], index[:, 1:], depth[:, :-1], depth[:, 1:]),
                         (index[:-1], index[1:], depth[:-1], depth[1:])):
        link = np.isfinite(da) & np.isfinite(db) & (np.abs(da - db) < jump)
        rows.append(a[link])
        cols.append(b[link])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(ny * nx, ny * nx))
    _, label = connected_components(graph, directed=False)
    label = label.reshape(ny, nx)
    label[~np.isfinite(depth)] = -1
    ids, counts = np.unique(label[label >= 0], return_counts=True)
    out = np.full(depth.shape, -1)
    for rank, region in enumerate(ids[np.argsort(-counts, kind="stable")][:2]):
        out[label == region] = rank
    return out


def _quadric(x, y, z) -> np.ndarray:
    """Robust fit z = c0 + cx x + cy y + cxx x^2 + cxy x y + cyy y^2; coefficients, rms."""
    design = np.c_[np.ones_like(x), x, y, x * x, x * y, y * y]
    keep = np.ones(len(z), bool)
    for _ in range(3):                      # refit without residuals beyond 3 robust sigma
        coef = np.linalg.lstsq(design[keep], z[keep], rcond=None)[0]
        residual = z - design @ coef
        sigma = 1.4826 * np.median(np.abs(residual[keep])) + 1e-9
        keep = np.abs(residual) < 3.0 * sigma
    return np.r_[coef, np.sqrt(np.mean(residual[keep] ** 2))]


def _upper_and_lower(depth, spacing) -> list[np.ndarray]:
    """Masks of the upper (rim) and lower (lumen) regions of the first-edge map, or []."""
    labels = _surface_labels(depth, _SURFACE_JUMP_MM / spacing[0])
    regions = [labels == k for k in (0, 1) if (labels == k).sum() >= 6]
    if len(regions) < 2:
        return []
    return sorted(regions, key=lambda m: np.mean(depth[m]))


def _surface_descriptors(depth, regions, spacing, centre_vox) -> np.ndarray:
    """Quadrics of the upper (rim) and lower (lumen) surfaces of the first-edge map."""
    dz, dy, dx = spacing
    out = np.full(2 * len(_SURFACE_NAMES), np.nan)
    for k, region in enumerate(regions):
        yy, xx = np.nonzero(region)
        fit = _quadric((xx - centre_vox[1]) * dx, (yy - centre_vox[0]) * dy, depth[region] * dz)
        n = len(_SURFACE_NAMES)
        out[k * n:(k + 1) * n] = np.r_[fit, region.sum()]
    return out


def _outline_descriptors(footprint, spacing, centre_vox) -> np.ndarray:
    """Straight lines through the left and right edges of the footprint, row by row."""
    _, dy, dx = spacing
    rows = np.nonzero(footprint.any(axis=1))[0]
    if len(rows) < 3:
        return np.full(len(_OUTLINE_NAMES), np.nan)
    left = np.array([np.argmax(footprint[r]) for r in rows])
    right = np.array([footprint.shape[1] - 1 - np.argmax(footprint[r, ::-1]) for r in rows])
    y = (rows - centre_vox[0]) * dy
    fit_left = np.polyfit(y, (left - centre_vox[1]) * dx, 1)
    fit_right = np.polyfit(y, (right - centre_vox[1]) * dx, 1)
    return np.r_[fit_left, fit_right, y.max(), y.min()]


def needle_geometry_descriptors(layers, spacing_mm) -> np.ndarray:
    """Named geometry of the needle from its depth layers (:func:`geometry_feature_names`).

    - ``footprint_*``: the A-scans that hit the needle, as points (x, y) in mm: count,
      centroid, second moments, the long axis' angle from +Y (rad) and the tip (the mean
      of the 5 points farthest along it);
    - ``layer{0,1}_*``: the points of the first and second edges: count, centroid,
      least-squares plane slopes dz/dx and dz/dy, second moments (mm^2);
    - ``upper_surface_*``, ``lower_surface_*``: the first-edge depth map split into its
      two largest smooth regions (neighbours closer than 47 µm in depth), the bevel's metal
      rim and the lumen seen through its opening, each fitted by a robust quadric
      ``z = c0 + cx x + cy y + cxx x^2 + cxy x y + cyy y^2`` about the field's centre (mm);
    - ``outline_*``: lines ``x = a + b y`` through the left and right edges of the
      footprint, and the y of its last and first rows;
    - ``{surface,upper,lower}_points_*``: :func:`principal_axes` of all surface points and
      of the upper and lower regions: the three axes (unit vectors, x y z) and the spread
      along them (mm).

    Parameters
    ----------
    layers : ndarray of shape (K, Y, X), K >= 2
        Depths in rows (:func:`needle_depth_layers`, odd lines corrected).
    spacing_mm : (dz, dy, dx)

    Returns
    -------
    ndarray of shape (n_geometry,), float64; NaN where a part is missing.
    """
    layers = np.asarray(layers, dtype=np.float64)
    if layers.ndim != 3 or layers.shape[0] < 2:
        raise InputError(f"depth layers must have shape (K >= 2, Y, X), got {layers.shape}")
    spacing = check_spacing(spacing_mm)
    points, layer = needle_points(layers, spacing)
    footprint = np.isfinite(layers[0])
    centre = ((layers.shape[1] - 1) / 2.0, (layers.shape[2] - 1) / 2.0)
    parts = [_footprint_descriptors(points[layer == 0, :2])]
    parts += [_layer_descriptors(points[layer == k]) for k in (0, 1)]
    regions = _upper_and_lower(layers[0], spacing)
    parts.append(_surface_descriptors(layers[0], regions, spacing, centre))
    parts.append(_outline_descriptors(footprint, spacing, centre))
    first = points[layer == 0]
    yy, xx = np.nonzero(footprint)                   # the order of needle_points' layer 0
    parts.append(_axes_descriptors(points))
    for region in regions or [np.zeros_like(footprint)] * 2:
        parts.append(_axes_descriptors(first[region[yy, xx]]))
    return np.concatenate(parts)


# --- moments of the needle's bright voxels ----------------------------------------------------
_THIRD_ORDER = tuple((a, b, c) for a in range(3) for b in range(a, 3) for c in range(b, 3))


def moment_feature_names() -> list[str]:
    """Names of :func:`needle_moment_descriptors`' values."""
    names = ["voxels_n", "voxels_centroid_x_mm", "voxels_centroid_y_mm", "voxels_centroid_z_mm"]
    names += [f"voxels_{n}" for n in _AXES_NAMES]
    names += [f"voxels_m3_{'uvw'[a]}{'uvw'[b]}{'uvw'[c]}_mm3" for a, b, c in _THIRD_ORDER]
    names += [f"weighted_centroid_{c}_mm" for c in "xyz"]
    names += [f"weighted_cov_{'xyz'[i]}{'xyz'[j]}_mm2" for i in range(3) for j in range(i, 3)]
    return names


def _voxel_points(volume, spacing, threshold):
    """Voxels at or above ``threshold`` below the bands, odd lines corrected: (points mm,
    intensities)."""
    nz = volume.shape[0]
    top = first_needle_row(nz)
    zz, yy, xx = np.nonzero(volume[top:] >= threshold)
    odd = yy % 2 == 1
    z = zz + top + np.where(odd, ODD_LINE_SHIFT_ROWS * _native_scale(nz), 0.0)
    y = yy + np.where(odd, ODD_LINE_SHIFT_Y_VOX, 0.0)
    dz, dy, dx = spacing
    return np.stack([xx * dx, y * dy, z * dz], axis=1), volume[top:][zz, yy, xx]


def needle_moment_descriptors(volume, spacing_mm, *, threshold: float = 0.5) -> np.ndarray:
    """Moments of the needle's bright voxels (:func:`moment_feature_names`).

    Every voxel below the artefact bands at or above ``threshold`` is a point (odd lines
    placed as in :func:`needle_points`): their number, centroid, :func:`principal_axes`
    and the ten third-order central moments in the principal frame (u, v, w along the
    axes; the needle's asymmetries, e.g. the bevel's side); then the intensity-weighted
    centroid and covariance of the voxels at or above ``threshold / 2``.

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)
    spacing_mm : (dz, dy, dx)
    threshold : float

    Returns
    -------
    ndarray of shape (35,)
    """
    vol = check_volume(volume)
    spacing = check_spacing(spacing_mm)
    points, _ = _voxel_points(vol, spacing, threshold)
    n_out = len(moment_feature_names())
    if len(points) < 10:
        return np.full(n_out, np.nan)
    centroid, axes, std = principal_axes(points)
    q = (points - centroid) @ axes.T
    third = [np.mean(q[:, a] * q[:, b] * q[:, c]) for a, b, c in _THIRD_ORDER]
    faint, intensity = _voxel_points(vol, spacing, threshold / 2.0)
    weighted, _, _ = principal_axes(faint, weights=intensity)
    d = faint - weighted
    cov = (intensity[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / intensity.sum()
    return np.r_[len(points), centroid, axes.ravel(), std, third, weighted,
                 cov[np.triu_indices(3)]]


# --- rigid registration --------------------------------------------------------------------------
@dataclass(frozen=True)
class NeedleRegistration(SurfaceRegistration):
    """Result of :func:`register_needle`: the fields of
    :class:`~hybridforce.features.surfaces.SurfaceRegistration` (``transformation`` maps the
    volume's needle points onto the reference needle, mm; ``n_points``: points of the
    volume's needle), with the rotation as a full rotation vector rather than small angles
    (needle tilts reach several degrees)."""

    @property
    def rotation_deg(self) -> np.ndarray:
        """Rotation vector (axis times angle) in degrees, components about x, y, z."""
        from scipy.spatial.transform import Rotation

        return np.degrees(Rotation.from_matrix(self.transformation[:3, :3]).as_rotvec())


def _cloud(points: np.ndarray, normal_radius_mm: float):
    from hybridforce.features.surfaces import _open3d

    o3d = _open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius_mm,
                                                                max_nn=30))
    cloud.orient_normals_to_align_with_direction([0.0, 0.0, -1.0])   # towards the beam
    return cloud


def register_needle(reference_points, points, *, max_distance_mm: float = 0.15,
                    kernel_scale_mm: float = 0.03, normal_radius_mm: float = 0.2,
                    max_iterations: int = 60) -> NeedleRegistration:
    """Point-to-plane ICP (open3d, Tukey loss) of a needle onto the reference needle.

    The start aligns the centroids; normals come from the 30 nearest points within
    ``normal_radius_mm``.

    Parameters
    ----------
    reference_points, points : ndarray of shape (n, 3)
        Needle points x, y, z in mm (:func:`needle_points`).
    max_distance_mm : float
        Correspondence reach.
    kernel_scale_mm : float
        Scale of the Tukey loss.
    normal_radius_mm : float
    max_iterations : int

    Returns
    -------
    NeedleRegistration
    """
    from hybridforce.features.surfaces import _open3d

    reference_points = np.asarray(reference_points, dtype=np.float64)
    points = np.asarray(points, dtype=np.float64)
    for name, p in (("reference", reference_points), ("volume", points)):
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 6:
            raise InputError(f"the {name} needle has {len(p)} surface points (shape "
                             f"{p.shape}); need at least 6 to register")
    reg = _open3d().pipelines.registration
    start = np.eye(4)
    start[:3, 3] = reference_points.mean(axis=0) - points.mean(axis=0)
    result = reg.registration_icp(
        _cloud(points, normal_radius_mm), _cloud(reference_points, normal_radius_mm),
        float(max_distance_mm), start,
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=float(kernel_scale_mm))),
        reg.ICPConvergenceCriteria(max_iteration=int(max_iterations)))
    return NeedleRegistration(np.asarray(result.transformation, dtype=np.float64),
                              float(result.fitness), float(result.inlier_rmse), len(points))


REGISTRATION_FEATURE_NAMES = ("icp_tx_mm", "icp_ty_mm", "icp_tz_mm", "icp_rx_deg",
                              "icp_ry_deg", "icp_rz_deg", "icp_fitness", "icp_rmse_mm")


def registration_descriptors(registration: NeedleRegistration) -> np.ndarray:
    """Translation (mm), rotation vector (degrees), fitness and rmse of a registration."""
    return np.r_[registration.translation_mm, registration.rotation_deg,
                 registration.fitness, registration.inlier_rmse_mm]


# --- the artefact bands: the set-up's drift ------------------------------------------------------
#: Native depth rows whose mean intensity, over even and over odd Y lines, make the drift
#: statistics: the edges and core of the second band (20-23), the first row of the first
#: band and the faint reflection line at row 134.
ARTEFACT_STATISTIC_ROWS = (0, 20, 21, 22, 23, 134)
_TRIM = 0.15     # fraction cut from each end of a row's values: the needle may enter a band


def artefact_feature_names() -> list[str]:
    """Names of :func:`artefact_descriptors`' values."""
    return [f"artefact_row{r}_{parity}" for parity in ("even", "odd")
            for r in ARTEFACT_STATISTIC_ROWS]


def artefact_descriptors(volume) -> np.ndarray:
    """Trimmed mean intensity of the artefact rows, over even and over odd Y lines.

    The bands are reflections inside the device, at fixed depths; their intensity drifts
    with the set-up over hours, as does the needle's apparent depth (the tz error of a
    geometry-only model correlates at r = -0.6 with rows 20-22), so these statistics let an
    estimator correct the drift from the image itself. The 15 % brightest and darkest
    values of each row are left out, so that a needle entering a band changes little.

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)
        Intensities in [0, 1], rows as stored (not zeroed: import with
        ``artefact_rows="keep"``).

    Returns
    -------
    ndarray of shape (12,)
        In :func:`artefact_feature_names` order, intensities in [0, 1].
    """
    from scipy.stats import trim_mean

    vol = check_volume(volume)
    scale = _native_scale(vol.shape[0])
    rows = [min(int(r * scale), vol.shape[0] - 1) for r in ARTEFACT_STATISTIC_ROWS]
    out = []
    for parity in (0, 1):
        lines = vol[rows, parity::2, :].reshape(len(rows), -1)
        out.append(trim_mean(lines, _TRIM, axis=1))
    return np.concatenate(out).astype(np.float64)


# --- the transformer -----------------------------------------------------------------------------
#: Feature families of :class:`NeedlePoseFeatures` and their names.
NEEDLE_FAMILIES = {
    "geometry": tuple(geometry_feature_names()),
    "moments": tuple(moment_feature_names()),
    "registration": REGISTRATION_FEATURE_NAMES,
    "artefact": tuple(artefact_feature_names()),
}


class NeedlePoseFeatures(TransformerMixin, BaseEstimator):
    """Needle pose descriptors of (reference, volume) pairs: ``(n, 2, Z, Y, X) -> (n, k)``.

    Channel 0 of each pair is the reference needle (the zero pose), channel 1 the volume
    whose pose is wanted. Families (in the order given):

    - ``"geometry"``: :func:`needle_geometry_descriptors` of the volume (91 values);
    - ``"moments"``: :func:`needle_moment_descriptors` of the volume (35 values);
    - ``"registration"``: :func:`register_needle` of the volume onto the reference, as
      :func:`registration_descriptors` (8 values); a fixed linear frame calibration of
      its translation and rotation (a ridge fitted on training pairs) is a training-light
      pose estimate of its own;
    - ``"artefact"``: :func:`artefact_descriptors` of the volume (12 values), the drift.

    ``fit`` is stateless (it checks ``X``). NaN marks a part that a volume lacks (e.g. no
    second surface); estimators need them imputed.

    Parameters
    ----------
    families : sequence of {"geometry", "moments", "registration", "artefact"}
    spacing_mm : (dz, dy, dx), optional
        Voxel size in mm; default: the dataset's (for a plain ndarray it is required).
        :data:`~hybridforce.data.importers.NEEDLE_POSES_MEASURED_SPACING_MM` puts the
        needle in true millimetres.
    threshold : float
        Intensity of the needle's edge (see :func:`needle_depth_layers`).
    min_run : int
        Shortest bright run (rows) that counts as a surface.
    max_distance_mm, kernel_scale_mm : float
        Reach and Tukey scale of the ICP (see :func:`register_needle`).
    cache_dir : str, optional
        Folder of a :class:`~hybridforce.features.FeatureCache`.
    """

    def __init__(self, *, families=("geometry", "moments", "registration", "artefact"),
                 spacing_mm=None,
                 threshold=0.5, min_run=3, max_distance_mm=0.15, kernel_scale_mm=0.03,
                 cache_dir=None):
        self.families = families
        self.spacing_mm = spacing_mm
        self.threshold = threshold
        self.min_run = min_run
        self.max_distance_mm = max_distance_mm
        self.kernel_scale_mm = kernel_scale_mm
        self.cache_dir = cache_dir

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.requires_fit = False
        tags.input_tags.two_d_array = False
        return tags

    def _families(self) -> tuple[str, ...]:
        families = (self.families,) if isinstance(self.families, str) else tuple(self.families)
        if not families:
            raise InputError("families must name at least one of "
                             f"{', '.join(map(repr, NEEDLE_FAMILIES))}")
        for family in families:
            look_up_option(family, NEEDLE_FAMILIES, what="needle feature family")
        return families

    def fit(self, X, y=None):
        """Check ``X`` (no state is learned); return self."""
        check_pairs_input(X)
        self.n_features_out_ = len(self.get_feature_names_out())
        return self

    def get_feature_names_out(self, input_features=None) -> np.ndarray:
        """Names of the output columns, units included."""
        return np.asarray([n for f in self._families() for n in NEEDLE_FAMILIES[f]],
                          dtype=object)

    def resolve_spacing(self, X) -> tuple[float, float, float]:
        """``spacing_mm``, else the spacing of ``X``'s dataset."""
        if self.spacing_mm is not None:
            return check_spacing(self.spacing_mm)
        dataset = getattr(X, "dataset", None)
        if dataset is None or getattr(dataset, "spacing_mm", None) is None:
            raise InputError("NeedlePoseFeatures needs spacing_mm for an array without a "
                             "dataset (the needle-pose volumes: NEEDLE_POSES_SPACING_MM)")
        return check_spacing(dataset.spacing_mm)

    def transform(self, X) -> np.ndarray:
        """Feature vectors of every pair.

        Parameters
        ----------
        X : PairArray or ndarray of shape (n_pairs, 2, Z, Y, X)

        Returns
        -------
        ndarray of shape (n_pairs, n_features), float64
        """
        check_pairs_input(X)
        families = self._families()
        spacing = self.resolve_spacing(X)
        reference = _ReferenceNeedle()
        return pair_feature_matrix(
            self, X, len(self.get_feature_names_out()), spacing,
            lambda i: self._pair_features(X[i], spacing, families, reference))

    def pair_features(self, pair, spacing_mm) -> np.ndarray:
        """Feature vector of one pair ``(2, Z, Y, X)`` (reference, volume)."""
        return self._pair_features(pair, check_spacing(spacing_mm), self._families(),
                                   _ReferenceNeedle())

    def _layers(self, volume):
        return needle_depth_layers(volume, threshold=self.threshold, min_run=self.min_run)

    def _pair_features(self, pair, spacing, families, reference) -> np.ndarray:
        pair = np.asarray(pair)
        if pair.ndim != 4 or pair.shape[0] != 2:
            raise InputError(f"a pair must have shape (2, Z, Y, X), got {pair.shape}")
        ref_volume, volume = check_pair(pair[0], pair[1])
        layers = self._layers(volume)
        parts = []
        for family in families:
            if family == "geometry":
                parts.append(needle_geometry_descriptors(layers, spacing))
            elif family == "moments":
                parts.append(needle_moment_descriptors(volume, spacing,
                                                       threshold=self.threshold))
            elif family == "registration":
                ref_points = reference.points(ref_volume, self._layers, spacing)
                registration = register_needle(
                    ref_points, needle_points(layers, spacing)[0],
                    max_distance_mm=self.max_distance_mm,
                    kernel_scale_mm=self.kernel_scale_mm)
                parts.append(registration_descriptors(registration))
            else:
                parts.append(artefact_descriptors(volume))
        return np.concatenate(parts)


class _ReferenceNeedle:
    """The reference's needle points, computed once while the reference stays the same."""

    def __init__(self):
        self._volume = None
        self._points = None

    def points(self, volume, layers_of, spacing) -> np.ndarray:
        if self._volume is None or self._volume.shape != volume.shape or \
                not np.array_equal(self._volume, volume):
            self._volume = np.array(volume, copy=True)
            self._points = needle_points(layers_of(volume), spacing)[0]
        return self._points
