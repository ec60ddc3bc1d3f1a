"""A global translation between two volumes by phase correlation, to start the flow from.

Lucas–Kanade steps only converge from within about a speckle size of the solution; a
volume that moved as a whole by more than that (a probe or sample shift) is found instead
from the peak of the normalised cross-power spectrum of the two volumes (Hann-windowed,
mean removed), refined to sub-voxel by a parabola through the peak and its neighbours on
each axis. The flow keeps the shift only where it lowers the residual energy (so a pair
whose tissue mostly stays put is started from zero, as before).
"""

from __future__ import annotations

import numpy as np

__all__ = ["phase_correlation_shift"]


def phase_correlation_shift(reference, deformed):
    """Shift ``s`` (3,) voxels with ``reference(p) ≈ deformed(p + s)``, torch tensors in.

    Parameters
    ----------
    reference, deformed : torch.Tensor of shape (Z, Y, X)

    Returns
    -------
    torch.Tensor of shape (3,), float32 (on the inputs' device)
    """
    import torch

    shape = reference.shape
    window = None
    for axis, n in enumerate(shape):
        w = torch.hann_window(n, periodic=False, dtype=torch.float32, device=reference.device)
        view = [1, 1, 1]
        view[axis] = n
        window = w.reshape(view) if window is None else window * w.reshape(view)
    a = torch.fft.rfftn((reference - reference.mean()) * window)
    b = torch.fft.rfftn((deformed - deformed.mean()) * window)
    cross = torch.conj(a) * b
    cross = cross / cross.abs().clamp_min(1e-12)
    corr = torch.fft.irfftn(cross, s=shape)
    peak = int(torch.argmax(corr))
    index = np.unravel_index(peak, shape)
    shift = []
    for axis, (i, n) in enumerate(zip(index, shape)):
        def at(k, axis=axis, n=n):
            idx = list(index)
            idx[axis] = k % n
            return float(corr[tuple(idx)])

        c0, cm, cp = at(i), at(i - 1), at(i + 1)
        denom = cm - 2.0 * c0 + cp
        frac = 0.5 * (cm - cp) / denom if denom < 0 else 0.0
        s = i + float(np.clip(frac, -0.5, 0.5))
        shift.append(s - n if s > n / 2 else s)
    return torch.tensor(shift, dtype=torch.float32, device=reference.device)
