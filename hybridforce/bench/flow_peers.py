"""Peer 3D flow methods, each called as ``f(reference, deformed) -> (3, Z, Y, X)`` float32.

All return the displacement on the reference grid in the project's convention
``reference(p) ≈ deformed(p + u(p))``, components (uz, uy, ux) in voxels. None of them is
told the voxel spacing (they work on the voxel grid, as their users call them).

- ``skimage_ilk`` — :func:`skimage.registration.optical_flow_ilk`, radius 7;
- ``skimage_tvl1`` — :func:`skimage.registration.optical_flow_tvl1`, defaults;
- ``sitk_demons`` — SimpleITK fast symmetric forces demons, a 3-level pyramid (shrink 4, 2,
  1), 30 iterations per level, field smoothing std 1 voxel (the ``bench`` extra);
- ``opencv_farneback`` — OpenCV's 2D Farnebäck flow on every (Z, X) slice (giving uz, ux)
  and every (Z, Y) slice (uz, uy), uz averaged: a per-slice peer, not a 3D method.
"""

from __future__ import annotations

import importlib.util

import numpy as np

__all__ = ["PEERS", "peer_available"]


def skimage_ilk(reference, deformed):
    from skimage.registration import optical_flow_ilk

    return np.asarray(optical_flow_ilk(reference, deformed, radius=7), np.float32)


def skimage_tvl1(reference, deformed):
    from skimage.registration import optical_flow_tvl1

    return np.asarray(optical_flow_tvl1(reference, deformed), np.float32)


def sitk_demons(reference, deformed, shrink=(4, 2, 1), iterations=30, std=1.0):
    import SimpleITK as sitk

    fixed = sitk.GetImageFromArray(np.asarray(reference, np.float32))
    moving = sitk.GetImageFromArray(np.asarray(deformed, np.float32))
    field = None
    for factor in shrink:
        f = sitk.Shrink(fixed, [factor] * 3) if factor > 1 else fixed
        m = sitk.Shrink(moving, [factor] * 3) if factor > 1 else moving
        demons = sitk.FastSymmetricForcesDemonsRegistrationFilter()
        demons.SetNumberOfIterations(int(iterations))
        demons.SetStandardDeviations(float(std) * factor)
        if field is None:
            field = demons.Execute(f, m)
        else:
            start = sitk.Resample(field, f, sitk.Transform(), sitk.sitkLinear, 0.0,
                                  field.GetPixelID())
            field = demons.Execute(f, m, start)
    # physical units of unit spacing = voxels; index order (x, y, z) -> (z, y, x)
    array = sitk.GetArrayFromImage(field)  # (Z, Y, X, 3) with components (x, y, z)
    return np.ascontiguousarray(np.moveaxis(array[..., ::-1], -1, 0), dtype=np.float32)


def opencv_farneback(reference, deformed):
    import cv2

    def to_8bit(v):  # Farnebäck takes 8-bit single-channel images
        return np.clip(np.asarray(v, np.float64) * 255.0 + 0.5, 0, 255).astype(np.uint8)

    ref, dfm = to_8bit(reference), to_8bit(deformed)
    nz, ny, nx = ref.shape
    flow = np.zeros((3, nz, ny, nx), np.float32)
    uz_count = np.zeros((nz, ny, nx), np.float32)
    options = dict(pyr_scale=0.5, levels=3, winsize=9, iterations=3, poly_n=5,
                   poly_sigma=1.1, flags=0)
    for j in range(ny):  # (Z, X) slices: cv2's (rows, cols) = (z, x), flow (dx, dz)
        f = cv2.calcOpticalFlowFarneback(np.ascontiguousarray(ref[:, j, :]),
                                         np.ascontiguousarray(dfm[:, j, :]), None, **options)
        flow[2, :, j, :] = f[..., 0]
        flow[0, :, j, :] += f[..., 1]
        uz_count[:, j, :] += 1
    for k in range(nx):  # (Z, Y) slices: flow (dy, dz)
        f = cv2.calcOpticalFlowFarneback(np.ascontiguousarray(ref[:, :, k]),
                                         np.ascontiguousarray(dfm[:, :, k]), None, **options)
        flow[1, :, :, k] = f[..., 0]
        flow[0, :, :, k] += f[..., 1]
        uz_count[:, :, k] += 1
    flow[0] /= uz_count
    return flow


#: Peer name -> ``f(reference, deformed)``.
PEERS = {"skimage_ilk": skimage_ilk, "skimage_tvl1": skimage_tvl1,
         "sitk_demons": sitk_demons, "opencv_farneback": opencv_farneback}


def peer_available(name: str) -> bool:
    """Whether the peer's backend imports here (SimpleITK is an optional extra)."""
    module = {"sitk_demons": "SimpleITK", "opencv_farneback": "cv2"}.get(name, "skimage")
    return importlib.util.find_spec(module) is not None
