"""Bottleneck residual networks, 2D or 3D, with one path or two weight-shared paths.

The layout follows Gessert et al. (IJCARS 2018): an initial 3×3(×3) convolution, then
``n_blocks`` bottleneck residual blocks (1×1 reduce, 3×3 with stride 2 where space is
halved, 1×1 expand; batch norm before every ReLU; a projection shortcut where the shape
changes), global average pooling and a fully connected layer to (Fx, Fy, Fz).

A Siamese network runs the reference and the deformed input through the same initial
convolution and first ``concat_after`` blocks (one parameter set, both inputs in one
batch), concatenates the two feature maps along channels and continues in one path.

Where space halves and channels double (``width`` is the initial convolution's channels):

- in the paths, blocks 0, 2, 4, ... halve space and double channels; the others keep both;
- the first block after the concatenation halves space and keeps the (doubled) channels;
  after it, again every second block halves space and doubles channels.

A single-path network has the same layout, its first block after the concatenation point
doubling the channels itself. The defaults (``width=16``, ``n_blocks=9``,
``concat_after=5``) give the paper's layout: 1.67 M parameters for SIAMCNN, a 64³ input
reduced to 2³ × 512 features before pooling.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Bottleneck", "ForceResNet", "block_plan", "count_parameters"]

_BOTTLENECK_REDUCTION = 4


def _layers(spatial_dims: int):
    if spatial_dims == 3:
        return nn.Conv3d, nn.BatchNorm3d
    if spatial_dims == 2:
        return nn.Conv2d, nn.BatchNorm2d
    raise ValueError(f"spatial_dims must be 2 or 3, got {spatial_dims}")


class Bottleneck(nn.Module):
    """Residual block ``relu(bn(conv1(relu(bn(conv3(relu(bn(conv1(x)))))))) + shortcut(x))``.

    Parameters
    ----------
    in_channels, out_channels : int
    stride : {1, 2}
        Stride of the 3×3 convolution (2 halves every spatial size, rounding up).
    spatial_dims : {2, 3}
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1,
                 spatial_dims: int = 3):
        super().__init__()
        conv, norm = _layers(spatial_dims)
        mid = max(out_channels // _BOTTLENECK_REDUCTION, 1)
        self.reduce = nn.Sequential(conv(in_channels, mid, 1, bias=False), norm(mid),
                                    nn.ReLU(inplace=True))
        self.spatial = nn.Sequential(conv(mid, mid, 3, stride=stride, padding=1, bias=False),
                                     norm(mid), nn.ReLU(inplace=True))
        self.expand = nn.Sequential(conv(mid, out_channels, 1, bias=False), norm(out_channels))
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                conv(in_channels, out_channels, 1, stride=stride, bias=False),
                norm(out_channels))
        else:
            self.shortcut = nn.Identity()
        self.relu = nn.ReLU(inplace=True)
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.stride != 1 and 1 in x.shape[2:]:
            # A strided 3×3 convolution over a grid one voxel wide: oneDNN's bfloat16
            # weight gradient for it is garbage (uninitialised memory; seen with torch
            # 2.13 on AMX CPUs, every channel count, 2D and 3D). The block is this small
            # only on the last, one-voxel grids, so it runs in float32 at no cost.
            with torch.autocast(device_type=x.device.type, enabled=False):
                return self._forward(x.float())
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.expand(self.spatial(self.reduce(x))) + self.shortcut(x))


def block_plan(width: int, n_blocks: int, concat_after: int, siamese: bool
               ) -> list[tuple[int, int, int]]:
    """``(in_channels, out_channels, stride)`` of every residual block (module docstring)."""
    if width < 1 or n_blocks < 1 or not 0 <= concat_after <= n_blocks:
        raise ValueError(f"need width >= 1, n_blocks >= 1 and 0 <= concat_after <= n_blocks, "
                         f"got {width}, {n_blocks}, {concat_after}")
    plan = []
    channels = width
    for i in range(n_blocks):
        if i < concat_after:
            stride = 2 if i % 2 == 0 else 1
            out = channels * stride
            plan.append((channels, out, stride))
        else:
            j = i - concat_after
            stride = 2 if j % 2 == 0 else 1
            if j == 0:
                in_ch = 2 * channels if siamese else channels
                out = 2 * channels
                plan.append((in_ch, out, stride))
            else:
                out = channels * stride
                plan.append((channels, out, stride))
        channels = out
    return plan


class ForceResNet(nn.Module):
    """Bottleneck ResNet regressing three force components (module docstring).

    Parameters
    ----------
    spatial_dims : {2, 3}
    siamese : bool
        Input ``(B, 2, *spatial)`` through two weight-shared paths; otherwise one path on
        an input ``(B, 1, *spatial)``.
    width : int
        Channels of the initial convolution.
    n_blocks : int
        Residual blocks in all (paths and common trunk).
    concat_after : int
        Blocks in each Siamese path before the channel concatenation (0: concatenate right
        after the initial convolution).
    n_outputs : int
        Regression outputs (3: Fx, Fy, Fz).
    """

    def __init__(self, spatial_dims: int = 3, siamese: bool = True, width: int = 16,
                 n_blocks: int = 9, concat_after: int = 5, n_outputs: int = 3):
        super().__init__()
        conv, norm = _layers(spatial_dims)
        self.spatial_dims = spatial_dims
        self.siamese = siamese
        plan = block_plan(width, n_blocks, concat_after, siamese)
        blocks = [Bottleneck(i, o, s, spatial_dims) for i, o, s in plan]
        stem = nn.Sequential(conv(1, width, 3, padding=1, bias=False), norm(width),
                             nn.ReLU(inplace=True))
        #: Shared by both inputs of a Siamese network: initial convolution and path blocks.
        self.path = nn.Sequential(stem, *blocks[:concat_after])
        #: After the concatenation point.
        self.trunk = nn.Sequential(*blocks[concat_after:])
        out_channels = plan[-1][1]
        if siamese and concat_after == n_blocks:  # concatenated features go straight to pooling
            out_channels *= 2
        self.head = nn.Linear(out_channels, n_outputs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Forces (scaled units) of shape ``(B, n_outputs)`` for ``x`` of ``(B, C, *spatial)``."""
        if self.siamese:
            b = x.shape[0]
            both = torch.cat([x[:, 0:1], x[:, 1:2]], dim=0)  # (2B, 1, ...): one shared pass
            features = self.path(both)
            x = torch.cat([features[:b], features[b:]], dim=1)
        else:
            x = self.path(x)
        x = self.trunk(x)
        # Global average pooling and the regression head in float32, also under autocast:
        # a bfloat16 output would round the forces to about 0.4 % of their range.
        with torch.autocast(device_type=x.device.type, enabled=False):
            x = torch.flatten(x.float(), 2).mean(dim=2)
            return self.head(x)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
