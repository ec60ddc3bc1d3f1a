"""The reference side of the 3D flow, precomputed once and reused for many deformed volumes.

:class:`FlowReference` holds what depends on the reference volume alone — its pyramid, the
gradients, the inverse windowed structure tensor and the texture confidence of every level,
the filter matrices and the warper — so that flowing a stream of deformed volumes against
one reference (:meth:`FlowReference.flow`) pays only for the per-frame part: the deformed
volume's pyramid, the warps and the Gauss–Newton updates.

The method, per level from coarse to fine (levels from :func:`plan_pyramid`):

1. warp the deformed level by the current field (:class:`VolumeWarper`, trilinear);
2. solve the Gauss–Newton update ``T du = G * (w ∇R (R − D∘(p+u)))`` voxel-wise, where
   ``T = G * (w_R ∇R ∇Rᵀ) + λI`` is the windowed structure tensor of the reference (Gaussian
   window ``G`` isotropic in millimetres), ``w`` the confidence times a Lorentzian weight of
   the residual, ``w_R`` the reference's signal weight; clamp the step per axis;
3. regularise the field by normalised convolution with the confidence (texture term — the
   smallest tensor eigenvalue relative to its mean — times the signal of both volumes: air
   and the tool's shadow carry none);
4. at the end of the level, voxels without confidence take the field of their confident
   neighbourhood, and the field is interpolated to the next finer grid.

Convention: ``reference(p) ≈ deformed(p + u(p))``, ``u`` (uz, uy, ux) in voxels.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager

import numpy as np

from hybridforce.errors import InputError
from hybridforce.features._validation import check_volume
from hybridforce.features.flow_filters import (
    apply_separable,
    gaussian_matrices,
    resample_matrices,
    window_matrices,
)
from hybridforce.features.flow_global import phase_correlation_shift
from hybridforce.features.flow_parameters import FlowParameters, check_flow_spacing
from hybridforce.features.flow_pyramid import plan_pyramid
from hybridforce.features.flow_warp import VolumeWarper

__all__ = ["FlowReference"]

logger = logging.getLogger(__name__)

_MIN_EDGE = 4


class FlowReference:
    """A reference volume prepared for :meth:`flow` against any number of deformed volumes.

    Parameters
    ----------
    reference : ndarray of shape (Z, Y, X)
        Log-compressed intensities in [0, 1] (any finite values are accepted).
    spacing_mm : (dz, dy, dx), optional
        Voxel size in mm; None = isotropic voxels.
    params : FlowParameters or mapping, optional
        See :class:`~hybridforce.features.FlowParameters`.
    device : str or torch.device, optional
        ``"cpu"`` (default) or ``"cuda"``.

    Raises
    ------
    InputError (a ValueError)
        A bad volume, spacing or parameter, or a volume too small for the requested levels.

    Examples
    --------
    >>> prepared = FlowReference(reference, spacing_mm=(0.04, 0.16, 0.16))  # doctest: +SKIP
    >>> u = prepared.flow(deformed)                                          # doctest: +SKIP
    """

    def __init__(self, reference, *, spacing_mm=None, params=None, device=None):
        import torch

        ref = check_volume(reference, name="reference")
        self.spacing_mm = check_flow_spacing(spacing_mm, ref.ndim)
        self.params = FlowParameters.from_mapping(params)
        self.device = torch.device(device or "cpu")
        p = self.params
        if min(ref.shape) < _MIN_EDGE:
            raise InputError(f"volume shape {ref.shape} is too small for a 1-level pyramid: "
                             f"need at least {_MIN_EDGE} voxels along every axis")
        self.plan = plan_pyramid(ref.shape, self.spacing_mm, p.levels, p.min_coarse,
                                 p.max_levels)
        if p.levels is not None and len(self.plan) < p.levels:
            raise InputError(f"volume shape {ref.shape} is too small for a {p.levels}-level "
                             f"pyramid with min_coarse={p.min_coarse} (it allows "
                             f"{len(self.plan)}); pass a smaller levels=...")
        self.shape = ref.shape
        self.iterations = p.iterations_for(len(self.plan))
        with torch_threads(p.threads, self.device), torch.no_grad():
            r = torch.from_numpy(ref).to(self.device)
            self.levels = []
            for level in self.plan:
                if level.kernel != (1, 1, 1):
                    r = _pool(r, level.kernel, p.pyramid_sigma)
                floor = self.levels[0].mean_trace if self.levels else 0.0
                gradient = p.gradient if len(self.levels) >= p.fine_reference_levels \
                    else "reference"
                self.levels.append(_ReferenceLevel(r, level, p, floor, gradient))

    def flow(self, deformed, *, return_confidence: bool = False):
        """Displacement ``(3, Z, Y, X)`` float32 with ``reference(p) ≈ deformed(p + u(p))``.

        Parameters
        ----------
        deformed : ndarray of shape (Z, Y, X)
            Same shape as the reference.
        return_confidence : bool
            Also return the confidence map (Z, Y, X) in [0, 1].
        """
        import torch

        dfm = check_volume(deformed, name="deformed")
        if dfm.shape != self.shape:
            raise InputError(f"reference and deformed volumes must have the same shape, got "
                             f"{self.shape} and {dfm.shape}")
        with torch_threads(self.params.threads, self.device), torch.no_grad():
            d = torch.from_numpy(dfm).to(self.device)
            pyramid = [d]
            for level in self.plan[1:]:
                pyramid.append(_pool(pyramid[-1], level.kernel, self.params.pyramid_sigma))
            flow = self._initial_flow(pyramid) if self.params.global_shift else None
            confidence = None
            for index in range(len(self.plan) - 1, -1, -1):  # coarse to fine
                ref_level = self.levels[index]
                if flow is None:
                    flow = torch.zeros((3, *ref_level.shape), dtype=torch.float32,
                                       device=self.device)
                elif flow.shape[1:] != ref_level.shape:
                    flow = _upsample(flow, ref_level.shape)
                n_iter = self.iterations[len(self.plan) - 1 - index]
                if ref_level.mean_trace < self.params.level_texture * self.levels[0].mean_trace:
                    n_iter = 0  # its texture averaged away: steps would follow noise
                flow, confidence = ref_level.refine(pyramid[index], flow, n_iter,
                                                    fill=index > 0 or n_iter > 0)
            flow = torch.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0)
            out = flow.cpu().numpy().astype(np.float32, copy=False)
            if return_confidence:
                return out, confidence.cpu().numpy().astype(np.float32, copy=False)
            return out


    def _initial_flow(self, pyramid):
        """The coarsest level's start: the phase-correlation shift of the finest level
        (:mod:`~hybridforce.features.flow_global`) where it lowers the residual energy
        there, else zero."""
        import torch

        index = 0
        level = self.levels[index]
        shift = phase_correlation_shift(level.r, pyramid[index])
        field = shift[:, None, None, None].expand(3, *level.shape)
        if level.global_energy(pyramid[index], field) >= level.global_energy(
                pyramid[index], torch.zeros_like(field)):
            return None
        coarse = self.levels[-1].shape
        ratio = torch.tensor([c / n for c, n in zip(coarse, level.shape)],
                             dtype=torch.float32, device=shift.device)
        return (shift * ratio)[:, None, None, None].expand(3, *coarse).contiguous()


@contextmanager
def torch_threads(threads, device):
    """Run with ``threads`` torch intra-op threads on a CPU, restoring the setting after."""
    import torch

    on_cpu = torch.device(device).type == "cpu"
    old = torch.get_num_threads()
    if threads is None or not on_cpu or threads == old:
        yield
        return
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _pool(volume, kernel, sigma: float):
    """Anti-aliased halving: Gaussian blur of ``sigma`` voxels along the halved axes, then
    the average of each ``kernel`` block."""
    import torch.nn.functional as F

    if sigma > 0:
        mats = gaussian_matrices(volume.shape, [sigma if k > 1 else 0.0 for k in kernel],
                                 volume)
        volume = apply_separable(volume[None], mats)[0]
    return F.avg_pool3d(volume[None, None], kernel)[0, 0]


def _upsample(flow, shape):
    """Flow on the next finer grid, scaled to its voxel size."""
    import torch

    old = flow.shape[1:]
    ratio = torch.tensor([n / o for n, o in zip(shape, old)], device=flow.device,
                         dtype=torch.float32)
    flow = apply_separable(flow, resample_matrices(shape, old, flow))
    return flow * ratio[:, None, None, None]


class _ReferenceLevel:
    """Everything one pyramid level needs from the reference (see the module docstring)."""

    def __init__(self, r, level, p: FlowParameters, trace_floor: float = 0.0,
                 gradient: str = "symmetric"):
        import torch

        self.r = r
        self.shape = tuple(r.shape)
        self.params = p
        self.gradient_kind = gradient
        fast = p.fast_sums
        self.window = window_matrices(self.shape, level.voxels(p.window_sigma), r, fast)
        self.smooth = (window_matrices(self.shape, level.voxels(p.smoothing_sigma), r, fast)
                       if p.smoothing_sigma > 0 else None)
        self.fill = (window_matrices(self.shape, level.voxels(p.fill_sigma), r, fast)
                     if p.fill_sigma > 0 else None)
        signal_mats = self.smooth or gaussian_matrices(self.shape, 0.0, r)
        self.reference_weight = _signal_weight(r, p.signal_floor, signal_mats)
        self.max_step = torch.tensor(level.voxels(p.max_step), dtype=torch.float32,
                                     device=r.device)[:, None, None, None]
        self.upper = [float(n - 1) for n in self.shape]
        self.warp = VolumeWarper(self.shape, r.device)
        self._tensor(r, self.reference_weight, p, trace_floor)

    def _tensor(self, r, weight, p, trace_floor):
        """Gradient of the reference, its tensor's mean trace and the texture confidence.

        The Tikhonov weight is relative to the larger of this level's mean tensor trace and
        ``trace_floor`` (the finest level's): a coarse level whose texture averaged away
        takes small steps instead of amplifying noise.
        """
        import torch

        self.gradient = torch.stack(_gradient(r))
        inverse, lam_min, self.mean_trace = _inverse_tensor(self.gradient, weight, self.window,
                                                            p.regularization, trace_floor)
        self.trace_floor = max(self.mean_trace, trace_floor)
        self.inverse = inverse
        scale = p.texture_floor * float(lam_min.mean())
        self.texture_confidence = (lam_min / (lam_min + scale) if scale > 0
                                   else torch.ones_like(lam_min))

    @staticmethod
    def _solve(inverse, rhs):
        import torch

        i00, i11, i22, i01, i02, i12 = inverse
        bz, by, bx = rhs
        return torch.stack([i00 * bz + i01 * by + i02 * bx,
                            i01 * bz + i11 * by + i12 * bx,
                            i02 * bz + i12 * by + i22 * bx])

    def _confidence(self, warped):
        import torch

        return self.texture_confidence * torch.minimum(
            self.reference_weight, _signal_weight(warped, self.params.signal_floor, None))

    def global_energy(self, d, flow) -> float:
        """Signal-weighted mean squared residual of ``d`` warped by ``flow``."""
        residual = self.r - self.warp(d, flow.contiguous())
        return float((self.reference_weight * residual * residual).mean())

    def refine(self, d, flow, n_iter: int, fill: bool = True):
        """``n_iter`` Gauss–Newton steps on deformed level ``d``; returns flow, confidence.

        A trust region per voxel: a step that raises the windowed residual energy of a
        voxel is undone there and that voxel's step scale halved, so a level whose texture
        is too weak to follow cannot drift.
        """
        import torch

        previous = None
        scale = None
        for step in range(n_iter + 1):
            warped = self.warp(d, flow)
            residual = self.r - warped
            energy = apply_separable((self.reference_weight * residual * residual)[None],
                                     self.window)[0]
            if previous is not None and self.params.trust_region:
                worse = energy > previous[3]
                if bool(worse.any()):
                    flow = torch.where(worse, previous[0], flow)
                    warped = torch.where(worse, previous[1], warped)
                    residual = torch.where(worse, previous[2], residual)
                    energy = torch.where(worse, previous[3], energy)
                    scale = torch.where(worse, 0.5 * scale, scale)
            confidence = self._confidence(warped)
            if step == n_iter:
                break
            if scale is None:
                scale = torch.ones_like(energy)
            previous = (flow, warped, residual, energy)
            flow = self._step(flow, warped, residual, confidence, scale)
        if fill and self.fill is not None:
            far = _normalised_convolution(flow, confidence, self.fill)
            flow = confidence * flow + (1.0 - confidence) * far
        return flow, confidence

    def _step(self, flow, warped, residual, confidence, scale):
        """One regularised Gauss–Newton update of the field."""
        import torch

        p = self.params
        weight = confidence * _inside(flow, self.upper)
        if p.robust_scale > 0:
            weight = weight / (1.0 + (residual / p.robust_scale) ** 2)
        gradient, inverse = self.gradient, self.inverse
        if self.gradient_kind != "reference":
            gradient = torch.stack(_gradient(warped))
            if self.gradient_kind == "symmetric":
                gradient = 0.5 * (gradient + self.gradient)
            inverse = _inverse_tensor(gradient, self.reference_weight, self.window,
                                      p.regularization, self.trace_floor)[0]
        rhs = apply_separable(gradient * (weight * residual), self.window)
        update = self._solve(inverse, rhs)
        update = torch.maximum(torch.minimum(update, self.max_step), -self.max_step)
        flow = flow + scale * update
        if self.smooth is not None:
            flow = _normalised_convolution(flow, confidence, self.smooth)
        return flow


def _gradient(volume):
    import torch

    if min(volume.shape) < 2:
        return (torch.zeros_like(volume),) * 3
    return torch.gradient(volume)


def _inverse_tensor(gradient, weight, window, regularization, trace_floor):
    """Inverse of the windowed structure tensor ``G * (w g gᵀ) + λI`` (6 unique entries),
    its smallest-eigenvalue proxy and the mean trace; λ = ``regularization`` × the larger
    of the mean trace and ``trace_floor``, over 3."""
    import torch

    gz, gy, gx = gradient
    products = torch.stack([gz * gz, gy * gy, gx * gx, gz * gy, gz * gx, gy * gx]) * weight
    a, b, c, d, e, f = apply_separable(products, window)  # zz, yy, xx, zy, zx, yx
    # mean over the voxels with signal: background does not dilute a level's texture
    mean_trace = float((a + b + c).mean()) / max(float(weight.mean()), 1e-12)
    lam = regularization * (max(mean_trace, trace_floor) + 1e-12) / 3.0
    a, b, c = a + lam, b + lam, c + lam
    c00, c01, c02 = b * c - f * f, e * f - d * c, d * f - b * e
    c11, c12, c22 = a * c - e * e, d * e - a * f, a * b - d * d
    det = a * c00 + d * c01 + e * c02
    inverse = torch.stack([c00, c11, c22, c01, c02, c12]) / det.clamp_min(1e-30)
    # det / (sum of principal 2x2 minors) = 1 / sum(1/λi): within a factor 3 of λmin
    lam_min = (det / (c00 + c11 + c22).clamp_min(1e-30)).clamp_min(0.0)
    return inverse, lam_min, mean_trace


def _signal_weight(volume, floor: float, mats):
    """Ramp from 0 at ``floor`` to 1 at twice it, on the (locally averaged) intensity."""
    import torch

    if floor <= 0:
        return torch.ones_like(volume)
    level = volume if mats is None else apply_separable(volume[None], mats)[0]
    return ((level - floor) / floor).clamp(0.0, 1.0)


def _inside(flow, upper):
    """1 where ``p + flow(p)`` lies inside the volume, else 0, shape (Z, Y, X)."""
    import torch

    inside = None
    for axis in range(3):
        n = flow.shape[axis + 1]
        shape = [1, 1, 1]
        shape[axis] = n
        coord = torch.arange(n, dtype=flow.dtype, device=flow.device).reshape(shape)
        target = coord + flow[axis]
        ok = (target >= 0) & (target <= upper[axis])
        inside = ok if inside is None else inside & ok
    return inside.to(flow.dtype)


def _normalised_convolution(flow, confidence, mats, eps=1e-6):
    weighted = apply_separable(flow * confidence, mats)
    weight = apply_separable(confidence[None], mats)
    return weighted / (weight + eps)
