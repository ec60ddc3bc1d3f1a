"""The indenting tool: a rigid, opaque shaft ending in a hemispherical tip.

Pose convention: the tool's axis, pointing from the shaft into the tip (the direction in
which it pushes), is ``Rz(θz) Ry(θy) Rx(θx) ẑ`` with ẑ the beam direction (into the
tissue); the tip travels a distance d along that axis from first touch. The tool is
3D-printed plastic: opaque, with a bright specular/diffuse reflection where the beam
first meets it, and nothing below (shadow). Units: mm and degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Tool", "tool_axis", "cast_rays"]


@dataclass(frozen=True)
class Tool:
    """Geometry of the tool's tip piece.

    Parameters
    ----------
    radius_mm : float
        Radius of the hemispherical tip and of the shaft (0.5–2 mm).
    shaft_length_mm : float
        Length of the cylindrical shaft above the tip's centre, closed by a flat face: the
        tip piece sits on a slender holder (not drawn) that reaches it from the side, so
        that the beam meets the tip piece's face inside the imaging window and argmax
        returns the tool there, as in the paper's images [E].
    """

    radius_mm: float = 1.0
    shaft_length_mm: float = 0.3


def tool_axis(theta_x_deg: float, theta_y_deg: float, theta_z_deg: float) -> np.ndarray:
    """Unit pushing direction (x, y, z) of the tool for the pose angles (degrees)."""
    ax, ay, az = np.deg2rad([theta_x_deg, theta_y_deg, theta_z_deg])
    v = np.array([0.0, -np.sin(ax), np.cos(ax)])                          # Rx ẑ
    v = np.array([v[0] * np.cos(ay) + v[2] * np.sin(ay), v[1],
                  -v[0] * np.sin(ay) + v[2] * np.cos(ay)])                # Ry
    v = np.array([v[0] * np.cos(az) - v[1] * np.sin(az),
                  v[0] * np.sin(az) + v[1] * np.cos(az), v[2]])          # Rz
    return v / np.linalg.norm(v)


def _hemisphere_hit(ox, oy, centre, radius, axis):
    """Depth where vertical rays at (ox, oy) first meet the tip's hemisphere (the half of
    the sphere ahead of its centre along ``axis``; inf if they miss it)."""
    dx, dy = ox - centre[0], oy - centre[1]
    h = radius * radius - dx * dx - dy * dy
    root = np.sqrt(np.clip(h, 0, None))
    best = np.full(np.shape(ox), np.inf)
    for z in (centre[2] - root, centre[2] + root):      # entry first, then exit
        ahead = dx * axis[0] + dy * axis[1] + (z - centre[2]) * axis[2] >= 0
        best = np.where((h >= 0) & ahead & ~np.isfinite(best), z, best)
    return best


def _cylinder_hit(ox, oy, base, top, radius):
    """Depth where vertical rays first enter a finite cylinder with flat caps."""
    ba = top - base
    baba = float(ba @ ba)
    rd = np.array([0.0, 0.0, 1.0])
    bard = float(ba @ rd)
    # ray origin far above the window: o = (ox, oy, z0)
    z0 = -100.0
    ocx, ocy, ocz = ox - base[0], oy - base[1], z0 - base[2]
    baoc = ba[0] * ocx + ba[1] * ocy + ba[2] * ocz
    k2 = baba - bard * bard
    k1 = baba * ocz - baoc * bard
    k0 = baba * (ocx * ocx + ocy * ocy + ocz * ocz) - baoc * baoc - radius * radius * baba
    best = np.full(np.shape(ox), np.inf)
    if k2 > 1e-12:
        h = k1 * k1 - k2 * k0
        t = (-k1 - np.sqrt(np.clip(h, 0, None))) / k2
        y = baoc + t * bard
        body = (h >= 0) & (y > 0) & (y < baba)
        best = np.where(body, z0 + t, best)
    if abs(bard) > 1e-12:
        for cap_y in (0.0, baba):
            t = (cap_y - baoc) / bard
            px, py, pz = ocx, ocy, ocz + t
            cx, cy, cz = (ba * (cap_y / baba))
            r2 = (px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2
            best = np.where((r2 <= radius * radius) & (z0 + t < best), z0 + t, best)
    return best


def cast_rays(tool: Tool, tip_centre_mm, axis, y_mm, x_mm, *, subrays: int = 1):
    """Where the beam of each A-scan meets the tool, and how much of it is blocked.

    Parameters
    ----------
    tool : Tool
    tip_centre_mm : array_like of shape (3,)
        Centre (x, y, z) of the tip's sphere; z is the depth from the window top (mm;
        the tool lies in air, so this is also its OPL).
    axis : ndarray of shape (3,)
        Pushing direction from :func:`tool_axis`; the shaft extends opposite to it.
    y_mm, x_mm : ndarray of shape (Y,), (X,)
        A-scan positions (voxel centres).
    subrays : int
        Rays per voxel edge; a voxel's beam coverage is the fraction of its rays that hit.

    Returns
    -------
    depth_mm : ndarray of shape (Y, X)
        Mean first-hit depth of the covering rays (inf where no ray hits).
    coverage : ndarray of shape (Y, X)
        Fraction of the voxel's beam blocked by the tool, in [0, 1].
    """
    centre = np.asarray(tip_centre_mm, dtype=np.float64)
    top = centre - tool.shaft_length_mm * np.asarray(axis, dtype=np.float64)
    s = max(1, int(subrays))
    dy = float(y_mm[1] - y_mm[0]) if len(y_mm) > 1 else 0.0
    dx = float(x_mm[1] - x_mm[0]) if len(x_mm) > 1 else 0.0
    off = (np.arange(s) + 0.5) / s - 0.5
    ys = (np.asarray(y_mm)[:, None] + off * dy).reshape(-1)
    xs = (np.asarray(x_mm)[:, None] + off * dx).reshape(-1)
    oy, ox = np.meshgrid(ys, xs, indexing="ij")
    hit = np.minimum(_hemisphere_hit(ox, oy, centre, tool.radius_mm, axis),
                     _cylinder_hit(ox, oy, centre, top, tool.radius_mm))
    ny, nx = len(y_mm), len(x_mm)
    hit = hit.reshape(ny, s, nx, s)
    covered = np.isfinite(hit)
    coverage = covered.mean(axis=(1, 3))
    with np.errstate(invalid="ignore"):
        depth = np.where(covered, hit, 0.0).sum(axis=(1, 3)) / covered.sum(axis=(1, 3))
    depth = np.where(coverage > 0, depth, np.inf)
    return depth, coverage
