"""``volume(p + u(p))``: trilinear warping of a volume by a displacement field.

On a CPU the warp runs as two OpenCV ``remap`` calls on the volume laid out as one tall 2D
image (the Z slices stacked along the rows): for every voxel the lateral (y, x) bilinear
lookups are done in the two slices that bracket ``z + uz``, and the two are blended along z
in float32. This is the trilinear interpolation with border values, about ten times faster
than ``torch.nn.functional.grid_sample`` on a CPU (OpenCV quantises the lateral bilinear
weights to 1/32 voxel; the axial weight is exact). Tall stacks beyond OpenCV's image size
and other devices use ``grid_sample``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["VolumeWarper"]

_CV_MAX_ROWS = 32000


class VolumeWarper:
    """Warps volumes of one grid ``shape`` (Z, Y, X) on ``device``."""

    def __init__(self, shape, device):
        import torch

        self.shape = tuple(int(n) for n in shape)
        self.device = torch.device(device)
        nz, ny, nx = self.shape
        self.use_cv = (self.device.type == "cpu" and nz * ny < _CV_MAX_ROWS and nz >= 2
                       and _has_cv2())
        f32 = dict(dtype=torch.float32, device=self.device)
        self.coords = [torch.arange(n, **f32).reshape(s) for n, s in
                       zip(self.shape, ((-1, 1, 1), (1, -1, 1), (1, 1, -1)))]
        if not self.use_cv:
            scale = [2.0 / max(n - 1, 1) for n in self.shape]
            axes = [torch.arange(n, **f32) * s - 1.0 for n, s in zip(self.shape, scale)]
            zz, yy, xx = torch.meshgrid(*axes, indexing="ij")
            self.grid = torch.stack([xx, yy, zz], dim=-1)[None]
            self.scale = scale

    def __call__(self, volume, flow):
        """``volume(p + flow(p))`` (Z, Y, X) for ``flow`` (3, Z, Y, X) in voxels, and the
        mask (float, 1 inside) of the voxels whose target ``p + flow(p)`` lies in the grid."""
        import torch

        targets = [c + f for c, f in zip(self.coords, flow)]
        if self.use_cv:
            # the clamped targets serve the lookups and, compared with the targets, the mask
            clamped = [t.clamp(0.0, n - 1.0) for t, n in zip(targets, self.shape)]
            inside = clamped[0] == targets[0]
            inside &= clamped[1] == targets[1]
            inside &= clamped[2] == targets[2]
            return self._warp_cv(volume, clamped), inside.to(flow.dtype)
        inside = None
        for t, n in zip(targets, self.shape):
            ok = (t >= 0) & (t <= n - 1)
            inside = ok if inside is None else inside & ok
        inside = inside.to(flow.dtype)
        import torch.nn.functional as F

        s = self.scale
        offset = torch.stack([flow[2] * s[2], flow[1] * s[1], flow[0] * s[0]], dim=-1)
        return F.grid_sample(volume[None, None], self.grid + offset, mode="bilinear",
                             padding_mode="border", align_corners=True)[0, 0], inside

    def _warp_cv(self, volume, targets):
        """The lookups of ``targets`` (z, y, x), already clamped into the grid."""
        import cv2
        import torch

        nz, ny, nx = self.shape
        z, y, x = targets
        z0 = z.floor().clamp_(max=nz - 2)
        a = z - z0
        rows0 = z0.mul_(ny).add_(y).numpy().reshape(nz * ny, nx)
        cols = x.expand(nz, ny, nx).contiguous().numpy().reshape(nz * ny, nx)
        image = np.ascontiguousarray(volume.numpy()).reshape(nz * ny, nx)
        low = cv2.remap(image, cols, rows0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        high = cv2.remap(image, cols, rows0 + np.float32(ny), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        low = torch.from_numpy(low).reshape(nz, ny, nx)
        high = torch.from_numpy(high).reshape(nz, ny, nx)
        return high.sub_(low).mul_(a).add_(low)


def _has_cv2() -> bool:
    try:
        import cv2  # noqa: F401
    except ImportError:
        return False
    return True
