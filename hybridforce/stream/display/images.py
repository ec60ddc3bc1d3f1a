"""The images the display shows of a volume: en-face projection and central B-scan, as PNG.

- en-face: the maximum-intensity projection along Z (the beam), an image of (Y, X) — the
  tissue surface seen from the probe;
- B-scan: the slice at the middle of Y, an image of (Z, X), depth growing downwards.

Grey levels stretch the 1st–99.5th percentile of the image to 0–255 (the volumes are
log-compressed intensities in [0, 1]; a fixed stretch would leave weak speckle black).
The PNG keeps one pixel per voxel: :func:`view_extent_mm` gives the physical height and
width so that the page scales it to the true aspect ratio.
"""

from __future__ import annotations

import numpy as np

__all__ = ["VIEWS", "view_image", "view_extent_mm", "to_png"]

#: The views the display serves.
VIEWS = ("enface", "bscan")


def view_image(volume: np.ndarray, view: str) -> np.ndarray:
    """The 2D image of ``view`` of a (Z, Y, X) volume: en-face (Y, X) or B-scan (Z, X)."""
    volume = np.asarray(volume)
    if volume.ndim != 3:
        raise ValueError(f"expected a (Z, Y, X) volume, got shape {volume.shape}")
    if view == "enface":
        return volume.max(axis=0)
    if view == "bscan":
        return volume[:, volume.shape[1] // 2, :]
    raise ValueError(f"unknown view {view!r} (valid: {', '.join(VIEWS)})")


def view_extent_mm(view: str, shape, spacing_mm) -> tuple[float, float] | None:
    """(height, width) in mm of ``view`` of a volume of ``shape`` (Z, Y, X) and
    ``spacing_mm`` (dz, dy, dx); None without a spacing."""
    if spacing_mm is None:
        return None
    (nz, ny, nx), (dz, dy, dx) = shape, spacing_mm
    return (ny * dy, nx * dx) if view == "enface" else (nz * dz, nx * dx)


def to_png(image: np.ndarray) -> bytes:
    """An 8-bit grey PNG of ``image`` (percentile stretch, see the module docstring)."""
    import cv2

    image = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0, posinf=0.0,
                          neginf=0.0)
    lo, hi = np.percentile(image, [1.0, 99.5]) if image.size else (0.0, 1.0)
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    grey = np.clip((image - lo) * scale, 0, 255).astype(np.uint8)
    ok, data = cv2.imencode(".png", grey)
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return data.tobytes()
