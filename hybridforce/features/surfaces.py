"""Tissue surfaces from OCT volumes: depth maps, projections, point clouds, registration.

- :func:`surface_depth_map` and :func:`max_intensity_projection` — the 2D inputs of the
  paper's SURFCNN variants;
- :func:`surface_points` / :func:`surface_point_cloud` — the surface in millimetres
  (columns x, y, z; z the depth) with normals, as an open3d point cloud;
- :func:`tool_shadow_mask` — the A-scans the opaque tool hides;
- :func:`register_surfaces` — point-to-plane ICP (open3d, robust Tukey / Huber kernel) of
  the deformed surface onto the reference away from the tool, removing global rigid motion;
- :func:`indentation_map` — the residual depth difference after that registration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridforce.errors import InputError, look_up_option
from hybridforce.features._validation import check_volume
from hybridforce.grid import check_spacing

__all__ = ["max_intensity_projection", "surface_depth_map", "surface_points",
           "surface_point_cloud", "tool_shadow_mask", "register_surfaces",
           "SurfaceRegistration", "indentation_map"]


def _check_volume(volume) -> np.ndarray:
    return check_volume(volume)


def max_intensity_projection(volume) -> np.ndarray:
    """Maximum intensity along Z.

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)

    Returns
    -------
    ndarray of shape (Y, X), float32
    """
    return _check_volume(volume).max(axis=0).astype(np.float32)


def surface_depth_map(volume, *, subvoxel: bool = True) -> np.ndarray:
    """Depth of the brightest voxel along Z (the surface, or the tool where it shadows).

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)
    subvoxel : bool
        Refine the argmax by fitting a parabola through it and its two neighbours.

    Returns
    -------
    ndarray of shape (Y, X), float32
        Depth in voxels along Z (0 = first row).
    """
    volume = _check_volume(volume).astype(np.float32, copy=False)
    z = np.argmax(volume, axis=0)
    nz = volume.shape[0]
    if not subvoxel or nz < 3:  # a parabola needs the argmax and two neighbours
        return z.astype(np.float32)
    zc = np.clip(z, 1, nz - 2)
    yy, xx = np.indices(z.shape)
    a = volume[zc - 1, yy, xx]
    b = volume[zc, yy, xx]
    c = volume[zc + 1, yy, xx]
    denom = a - 2.0 * b + c
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where(denom < 0, 0.5 * (a - c) / denom, 0.0)
    offset = np.clip(offset, -0.5, 0.5)
    interior = (z >= 1) & (z <= nz - 2)
    return np.where(interior, zc + offset, z).astype(np.float32)


# --- the surface as a point cloud and its rigid registration -----------------------------------
@dataclass(frozen=True)
class SurfaceRegistration:
    """Result of :func:`register_surfaces`.

    Attributes
    ----------
    transformation : ndarray of shape (4, 4)
        Rigid motion, in mm, that maps deformed-surface points (x, y, z) onto the reference.
    fitness : float
        Fraction of the deformed points that found a reference point within reach.
    inlier_rmse_mm : float
        Root-mean-square point-to-plane distance of those points.
    n_points : int
        Number of deformed-surface points used (away from the tool).
    """

    transformation: np.ndarray
    fitness: float
    inlier_rmse_mm: float
    n_points: int

    @property
    def translation_mm(self) -> np.ndarray:
        """(tx, ty, tz) in mm."""
        return self.transformation[:3, 3].copy()

    @property
    def rotation_deg(self) -> np.ndarray:
        """Small-angle rotations (about x, about y, about z) in degrees."""
        r = self.transformation[:3, :3]
        return np.degrees([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0


def _open3d():
    import open3d  # a dependency, imported on first use (it is slow to import)

    return open3d


def _check_depth_map(depth, name="depth map") -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise InputError(f"{name} must have shape (Y, X), got shape {depth.shape}")
    if not np.isfinite(depth).all():
        raise InputError(f"{name} holds NaN or infinite values")
    return depth


def surface_points(depth_map, spacing_mm, *, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Surface points and their normals in millimetres.

    Parameters
    ----------
    depth_map : ndarray of shape (Y, X)
        Surface depth in voxels along Z (see :func:`surface_depth_map`).
    spacing_mm : (dz, dy, dx)
    mask : ndarray of bool, shape (Y, X), optional
        Pixels to keep (default all).

    Returns
    -------
    points, normals : ndarray of shape (n, 3)
        Columns (x, y, z) in mm, z the depth; unit normals pointing into the tissue (+z),
        from the gradient of the height field.
    """
    depth = _check_depth_map(depth_map)
    dz, dy, dx = check_spacing(spacing_mm)
    height = depth * dz
    yy, xx = np.indices(depth.shape, dtype=np.float64)
    gy, gx = np.gradient(height, dy, dx)
    normals = np.stack([-gx, -gy, np.ones_like(height)], axis=-1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    points = np.stack([xx * dx, yy * dy, height], axis=-1)
    keep = np.ones(depth.shape, bool) if mask is None else np.asarray(mask, bool)
    return points[keep], normals[keep]


def surface_point_cloud(depth_map, spacing_mm, *, mask=None):
    """The surface as an ``open3d.geometry.PointCloud`` (mm) with normals.

    Parameters and coordinates as in :func:`surface_points`.
    """
    o3d = _open3d()
    points, normals = surface_points(depth_map, spacing_mm, mask=mask)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def tool_shadow_mask(reference, deformed, *, signal_ratio: float = 0.5,
                     margin_vox: float = 2.0) -> np.ndarray:
    """A-scans of the deformed volume that the opaque tool hides from the beam.

    Below the tool there is no tissue signal, only the noise floor, so the mean intensity
    of an A-scan below the reference surface drops far under the reference's.

    Parameters
    ----------
    reference, deformed : ndarray of shape (Z, Y, X)
        Log-compressed intensities.
    signal_ratio : float
        An A-scan is shadowed when its mean deformed intensity below the reference surface
        (plus ``margin_vox``) is below ``signal_ratio`` times the reference's.
    margin_vox : float

    Returns
    -------
    ndarray of bool, shape (Y, X)
    """
    ref = check_volume(reference, name="reference")
    dfm = check_volume(deformed, name="deformed")
    if ref.shape != dfm.shape:
        raise InputError(f"reference and deformed volumes must have the same shape, got "
                         f"{ref.shape} and {dfm.shape}")
    surface = surface_depth_map(ref)
    z = np.arange(ref.shape[0], dtype=np.float32)[:, None, None]
    below = z > surface[None] + margin_vox
    count = below.sum(axis=0)
    has_tissue = count > 0
    count = np.maximum(count, 1)
    ref_level = (ref * below).sum(axis=0) / count
    dfm_level = (dfm * below).sum(axis=0) / count
    return has_tissue & (dfm_level < signal_ratio * ref_level)


#: Robust losses of the point-to-plane ICP.
ICP_KERNELS = ("tukey", "huber", "cauchy", "none")
_KERNELS = ICP_KERNELS


def register_surfaces(reference_depth, deformed_depth, spacing_mm, *, exclude=None,
                      kernel: str = "tukey", kernel_scale_mm: float | None = None,
                      max_distance_mm: float | None = None,
                      max_iterations: int = 30) -> SurfaceRegistration:
    """Rigid motion of the deformed surface onto the reference, away from the tool.

    Point-to-plane ICP (open3d) with a robust kernel, from the identity.

    Parameters
    ----------
    reference_depth, deformed_depth : ndarray of shape (Y, X)
        Depth maps in voxels.
    spacing_mm : (dz, dy, dx)
    exclude : ndarray of bool, shape (Y, X), optional
        Deformed-surface pixels to leave out (the tool and the indentation around it).
    kernel : {"tukey", "huber", "cauchy", "none"}
        Robust loss of the point-to-plane residuals.
    kernel_scale_mm : float, optional
        Scale of the robust loss (default 2 dz).
    max_distance_mm : float, optional
        Correspondence reach (default max(3 dy, 3 dx, 10 dz)).
    max_iterations : int

    Returns
    -------
    SurfaceRegistration
    """
    o3d = _open3d()
    kernel = look_up_option(kernel, _KERNELS, what="robust kernel")
    dz, dy, dx = check_spacing(spacing_mm)
    keep = None if exclude is None else ~np.asarray(exclude, bool)
    source = surface_point_cloud(deformed_depth, spacing_mm, mask=keep)
    target = surface_point_cloud(reference_depth, spacing_mm)
    n_points = len(source.points)
    if n_points < 6:
        raise InputError(f"only {n_points} surface points are left away from the tool; "
                         f"need at least 6 to register the surfaces")
    scale = 2.0 * dz if kernel_scale_mm is None else float(kernel_scale_mm)
    reach = max(3 * dy, 3 * dx, 10 * dz) if max_distance_mm is None else float(max_distance_mm)
    reg = o3d.pipelines.registration
    loss = {"tukey": lambda: reg.TukeyLoss(k=scale), "huber": lambda: reg.HuberLoss(k=scale),
            "cauchy": lambda: reg.CauchyLoss(k=scale), "none": lambda: reg.L2Loss()}[kernel]()
    result = reg.registration_icp(
        source, target, reach, np.eye(4), reg.TransformationEstimationPointToPlane(loss),
        reg.ICPConvergenceCriteria(max_iteration=int(max_iterations)))
    return SurfaceRegistration(np.asarray(result.transformation, dtype=np.float64),
                               float(result.fitness), float(result.inlier_rmse), n_points)


def indentation_map(reference_depth, deformed_depth, spacing_mm, transformation=None):
    """Depth of the deformed surface below the reference one, after rigid registration (mm).

    Parameters
    ----------
    reference_depth, deformed_depth : ndarray of shape (Y, X)
        Depth maps in voxels.
    spacing_mm : (dz, dy, dx)
    transformation : ndarray of shape (4, 4), optional
        Rigid motion (mm) of deformed-surface points onto the reference, e.g.
        ``register_surfaces(...).transformation``; default identity.

    Returns
    -------
    ndarray of shape (Y, X), float32
        Positive where the surface is pressed in. Under the tool's shadow the value is the
        (negative) height of the tool above the reference surface.
    """
    from scipy.ndimage import map_coordinates

    ref = _check_depth_map(reference_depth, "reference depth map")
    dfm = _check_depth_map(deformed_depth, "deformed depth map")
    if ref.shape != dfm.shape:
        raise InputError(f"depth maps differ in shape: {ref.shape} and {dfm.shape}")
    dz, dy, dx = check_spacing(spacing_mm)
    t = np.eye(4) if transformation is None else np.asarray(transformation, dtype=np.float64)
    if t.shape != (4, 4) or not np.isfinite(t).all():
        raise InputError(f"transformation must be a finite (4, 4) matrix, got shape {t.shape}")
    yy, xx = np.indices(ref.shape, dtype=np.float64)
    grid = np.stack([xx * dx, yy * dy, ref * dz], axis=-1)
    # deformed point whose registered image lands on this reference pixel (near-identity T)
    inverse = np.linalg.inv(t)
    source = grid @ inverse[:3, :3].T + inverse[:3, 3]
    depth_at = map_coordinates(dfm, [source[..., 1] / dy, source[..., 0] / dx], order=1,
                               mode="nearest")
    moved = np.stack([source[..., 0], source[..., 1], depth_at * dz], axis=-1)
    registered_z = moved @ t[2, :3] + t[2, 3]
    return (registered_z - ref * dz).astype(np.float32)
