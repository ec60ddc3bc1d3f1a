"""Minimal reproduction (torch alone) of a heap corruption in the CPU build of torch.

The gradient of a strided 1×1 ``Conv2d`` with fewer than 8 input channels, computed in the
``channels_last`` memory layout, corrupts the heap on an AMD EPYC (family 25, AVX2, no
AVX-512) with torch 2.13.0+cpu: ``free(): invalid next size``, ``corrupted size vs.
prev_size`` or a segmentation fault within a few steps, every run. The same layer in the
default layout, with 8 or more input channels, with stride 1, or as a ``Conv3d`` in
``channels_last_3d`` computes correct gradients there; on a 2-core Xeon with AVX-512 and
AMX the 2D case ran too. The 2D networks of hybridforce (SURFCNN) have such a layer in
their first residual block's shortcut at small widths, which is why the channels-last
layout is used only where :mod:`hybridforce.estimators.nets.layout_check` has seen it work
on the machine that runs.

Run it for an upstream report (exit 0 and "ok" where the kernel is sound)::

    python scripts/repro_channels_last_conv2d.py            # channels_last: aborts on AVX2
    python scripts/repro_channels_last_conv2d.py contiguous # the default layout: ok
"""

import sys

import torch

layout = torch.contiguous_format if sys.argv[1:] == ["contiguous"] else torch.channels_last
torch.set_num_threads(1)
torch.manual_seed(0)
conv = torch.nn.Conv2d(2, 2, kernel_size=1, stride=2, bias=False).to(memory_format=layout)
for _ in range(20):
    x = torch.rand(8, 2, 16, 16).contiguous(memory_format=layout).requires_grad_(True)
    conv(x).sum().backward()
print("ok", torch.__version__, torch.backends.mkldnn.is_available())
