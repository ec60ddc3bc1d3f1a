"""The reference side of the 3D flow, precomputed once and reused for many deformed volumes.

:class:`FlowReference` holds what depends on the reference volume alone — its pyramid, the
gradients, the inverse windowed structure tensor and the texture confidence of every level,
the filter matrices and the warper — so that flowing a stream of deformed volumes against
one reference (:meth:`FlowReference.flow`) pays only for the per-frame part: the deformed
volume's pyramid, the warps and the Gauss–Newton updates.

The method (levels from :func:`plan_pyramid`; parameters :class:`FlowParameters`):

0. start from the volumes' global translation (phase correlation on the second-finest
   level, :mod:`~hybridforce.features.flow_global`) where it fits better than zero motion;
1. per level, coarse to fine, warp the deformed level by the current field
   (:class:`VolumeWarper`, trilinear) and solve the Gauss–Newton update
   ``T du = G * (w g (R − D∘(p+u)))`` node-wise, ``T = G * (w_R g gᵀ) + λI``, with ``g`` the
   mean of the reference's and the warped volume's gradients (symmetric: converges from
   farther away than the reference's gradient alone), ``G`` a Gaussian window isotropic in
   millimetres, ``w`` the confidence (texture × signal of both volumes: air and the tool's
   shadow carry none), ``w_R`` the reference's signal weight; clamp the step per axis;
2. keep a step only where it lowers the windowed residual energy (a per-node trust
   region), then regularise the field by normalised convolution with the confidence;
3. a coarse level whose texture averaged away (fine speckle) takes no steps;
4. at the end of a level, unconfident nodes take the field of their confident
   neighbourhood, and the field is interpolated to the next finer grid.

The field of a level lives on a coarser grid than its data (:func:`_field_level`): the
window sums decimate onto it, which costs a fraction of full-resolution sums at the same
accuracy (the window is wider than the field's node spacing).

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
    decimating_window_matrices,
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
#: Largest disagreement (voxels of the finer level, any axis) of the global shifts of two
#: pyramid levels for the shift to start the flow.
_SHIFT_AGREEMENT = 1.0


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
        self.params = FlowParameters.from_mapping(params).resolved_for(self.spacing_mm)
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
            self.signal_floor = _signal_floor(r, self.plan[0], p)
            self.levels = []
            for index, level in enumerate(self.plan):
                if level.kernel != (1, 1, 1):
                    r = _pool(r, level.kernel, p.pyramid_sigma)
                floor = self.levels[0].mean_trace if self.levels else 0.0
                gradient = p.gradient if index >= p.fine_reference_levels else "reference"
                field = (_field_level(self.plan, index) if index < p.half_resolution_levels
                         else None)
                self.levels.append(_ReferenceLevel(r, level, p, floor, gradient, field,
                                                   self.signal_floor, index))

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
            units = self.levels[-1].shape  # the grid whose voxels the field is counted in
            confidence = None
            for index in range(len(self.plan) - 1, -1, -1):  # coarse to fine
                ref_level = self.levels[index]
                if flow is None:
                    flow = torch.zeros((3, *ref_level.field_shape), dtype=torch.float32,
                                       device=self.device)
                else:
                    flow = _to_grid(flow, units, ref_level.field_shape, ref_level.shape)
                units = ref_level.shape
                n_iter = self.iterations[len(self.plan) - 1 - index]
                if ref_level.mean_trace < self.params.level_texture * self.levels[0].mean_trace:
                    n_iter = 0  # its texture averaged away: steps would follow noise
                flow, confidence = ref_level.refine(pyramid[index], flow, n_iter,
                                                    fill=index > 0 or n_iter > 0,
                                                    final_check=index > 0 or n_iter == 0)
            flow = ref_level.to_data(flow)
            flow = torch.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0)
            out = flow.cpu().numpy().astype(np.float32, copy=False)
            if return_confidence:
                return out, confidence.cpu().numpy().astype(np.float32, copy=False)
            return out


    def _initial_flow(self, pyramid):
        """The coarsest level's start: the phase-correlation shift of the second-finest
        level (:mod:`~hybridforce.features.flow_global`) where the next coarser level's
        shift agrees with it (within ``_SHIFT_AGREEMENT`` of its voxels on every axis: a
        peak of the correlation that the coarser grid does not see is an artefact of the
        volume's edges, not a motion) and it lowers the residual energy, else zero."""
        import torch

        index = min(1, len(self.levels) - 1)
        level = self.levels[index]
        shift = phase_correlation_shift(level.r, pyramid[index])
        if index + 1 < len(self.levels):
            coarser = self.levels[index + 1]
            check = phase_correlation_shift(coarser.r, pyramid[index + 1])
            ratio = torch.tensor([n / c for n, c in zip(level.shape, coarser.shape)],
                                 dtype=torch.float32, device=shift.device)
            if float((shift - check * ratio).abs().max()) > _SHIFT_AGREEMENT:
                return None
        field = shift[:, None, None, None].expand(3, *level.shape)
        if level.global_energy(pyramid[index], field) >= level.global_energy(
                pyramid[index], None):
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


def _bright_end(volume: np.ndarray) -> float:
    """99th percentile of the intensities (of every 7th voxel: fast, plenty of samples)."""
    sample = volume.ravel()[::7]
    k = int(0.99 * (sample.size - 1))
    return float(np.partition(sample, k)[k])


def _signal_floor(reference, level, p: FlowParameters) -> tuple[float, float]:
    """The intensities under which a voxel carries no signal, ``p.signal_floor`` times a
    bright end: (for the reference's weight, which averages the intensity over the window
    of ``smoothing_sigma``) of the averaged reference, and (for the warped volume's weight,
    voxel by voxel) of the reference itself. Each intensity is so compared with the bright
    end on its own scale: a thin bright structure (a tool's surface a few voxels thick) is
    signal, not averaged below a floor set by its unaveraged peak."""
    if p.signal_floor <= 0:
        return 0.0, 0.0
    voxel = p.signal_floor * max(_bright_end(reference.cpu().numpy()), 1e-6)
    if p.smoothing_sigma <= 0:
        return voxel, voxel
    mats = window_matrices(tuple(reference.shape),
                           level.voxels(p.smoothing_sigma, p.window_anisotropy), reference,
                           False)
    averaged = apply_separable(reference[None], mats)[0]
    return p.signal_floor * max(_bright_end(averaged.cpu().numpy()), 1e-6), voxel


def _field_level(plan, index):
    """The grid a level's field lives on: the next coarser level, and further ones while
    they only coarsen axes finer than this level's coarsest voxel edge (an OCT grid's
    oversampled axial axis), so the field's voxels stay about as fine as the level's
    coarsest edge. None for the coarsest level."""
    if index + 1 >= len(plan):
        return None
    top = max(plan[index].spacing)
    j = index + 1
    while j + 1 < len(plan) and max(plan[j + 1].spacing) <= np.sqrt(2.0) * top:
        j += 1
    return plan[j]


def _pool(volume, kernel, sigma: float):
    """Anti-aliased halving: Gaussian blur of ``sigma`` voxels along the halved axes, then
    the average of each ``kernel`` block."""
    import torch.nn.functional as F

    if sigma > 0:
        mats = gaussian_matrices(volume.shape, [sigma if k > 1 else 0.0 for k in kernel],
                                 volume)
        volume = apply_separable(volume[None], mats)[0]
    kz, ky, kx = kernel
    if kz > 1:  # along Z as a mean over a reshape: many times faster than avg_pool3d there
        nz = volume.shape[0] // kz
        volume = volume[:nz * kz].reshape(nz, kz, *volume.shape[1:]).mean(1)
    if ky > 1 or kx > 1:
        volume = F.avg_pool3d(volume[None, None], (1, ky, kx))[0, 0]
    return volume


def _to_grid(flow, units, grid, new_units):
    """A field counted in voxels of grid ``units`` resampled onto ``grid`` and counted in
    voxels of grid ``new_units``."""
    import torch

    if tuple(flow.shape[1:]) != tuple(grid):
        flow = apply_separable(flow, resample_matrices(grid, flow.shape[1:], flow))
    ratio = torch.tensor([n / o for n, o in zip(new_units, units)], device=flow.device,
                         dtype=torch.float32)
    return flow * ratio[:, None, None, None]


class _ReferenceLevel:
    """Everything one pyramid level needs from the reference (see the module docstring).

    The level's data live on its grid ``shape``; its field lives on ``field_shape``: the
    same grid, or on the finest ``half_resolution_levels`` levels a coarser level's grid
    (:func:`_field_level`; the window sums then decimate onto it, which saves most of the
    level's cost). Fields are counted in voxels of ``shape``.
    """

    def __init__(self, r, level, p: FlowParameters, trace_floor: float = 0.0,
                 gradient: str = "symmetric", coarser=None,
                 signal_floor: tuple[float, float] = (0.0, 0.0),
                 level_index: int = 0):
        import torch

        self.r = r
        self.shape = tuple(r.shape)
        self.params = p
        self.gradient_kind = gradient
        self.trust = p.trust_region and level_index >= p.trust_free_levels
        fast = p.fast_sums
        def voxels(length):
            return level.voxels(length, p.window_anisotropy)

        window = voxels(p.window_sigma)
        if coarser is None:
            self.field_shape, self.factors = self.shape, (1, 1, 1)
            self.window = window_matrices(self.shape, window, r, fast)
            field_voxels = voxels
        else:
            self.field_shape = coarser.shape
            self.factors = tuple(int(round(c / f)) for c, f in zip(coarser.spacing,
                                                                   level.spacing))
            self.window = decimating_window_matrices(self.field_shape, self.shape,
                                                     self.factors, window, r, fast)

            def field_voxels(length):
                return tuple(v / k for v, k in zip(voxels(length), self.factors))
        self.smooth = (window_matrices(self.field_shape, field_voxels(p.smoothing_sigma), r,
                                       fast) if p.smoothing_sigma > 0 else None)
        self.fill = (window_matrices(self.field_shape, field_voxels(p.fill_sigma), r, fast)
                     if p.fill_sigma > 0 else None)
        self._to_data = resample_matrices(self.shape, self.field_shape, r)
        signal_mats = (window_matrices(self.shape, voxels(p.smoothing_sigma), r, fast)
                       if p.smoothing_sigma > 0 else [None] * 3)
        self.signal_floor = signal_floor          # (averaged, voxel): see _signal_floor
        self.reference_weight = _signal_weight(r, signal_floor[0], signal_mats)
        self.max_step = torch.tensor(level.voxels(p.max_step), dtype=torch.float32,
                                     device=r.device)[:, None, None, None]
        self.warp = VolumeWarper(self.shape, r.device)
        self._tensor(r, self.reference_weight, p, trace_floor)

    def to_data(self, field):
        """A field on ``field_shape`` interpolated onto the data grid."""
        return apply_separable(field, self._to_data) if self.field_shape != self.shape \
            else field

    def to_field(self, volume):
        """A data-grid map (Z, Y, X) averaged onto the field grid."""
        return volume if self.field_shape == self.shape else _pool(volume, self.factors, 0.0)

    def _tensor(self, r, weight, p, trace_floor):
        """Gradient of the reference, its tensor's inverse and the texture confidence.

        The Tikhonov weight is relative to the larger of this level's mean tensor trace and
        ``trace_floor`` (the finest level's): a coarse level whose texture averaged away
        takes small steps instead of amplifying noise.
        """
        import torch

        self.gradient = torch.stack(_gradient(r))
        # with gradient="symmetric_axial" and the signal-weighted tensor the lateral entries
        # (yy, xx, yx) of every step's tensor are the reference's: window-summed once here
        self.lateral_sums = None
        if self.gradient_kind == "symmetric_axial" and p.tensor_weight == "signal":
            _, gy, gx = self.gradient
            self.lateral_sums = apply_separable(torch.stack([gy * gy, gx * gx, gy * gx])
                                                * weight, self.window)
        inverse, lam_min, self.mean_trace = _inverse_tensor(self.gradient, weight, self.window,
                                                            p.regularization, trace_floor)
        self.trace_floor = max(self.mean_trace, trace_floor)
        self.inverse = inverse
        scale = p.texture_floor * float(lam_min.mean())
        texture = lam_min / (lam_min + scale) if scale > 0 else torch.ones_like(lam_min)
        self.texture_field = texture
        self.texture_confidence = self.to_data(texture[None])[0].clamp(0.0, 1.0)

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
            self.reference_weight, _signal_weight(warped, self.signal_floor[1], None))

    def global_energy(self, d, flow) -> float:
        """Signal-weighted mean squared residual of ``d`` warped by ``flow`` (data grid;
        None = zero motion, no warp)."""
        residual = self.r - (d if flow is None else self.warp(d, flow.contiguous())[0])
        return float((self.reference_weight * residual * residual).mean())

    def refine(self, d, flow, n_iter: int, fill: bool = True, final_check: bool = True):
        """``n_iter`` Gauss–Newton steps on deformed level ``d`` for a field on
        ``field_shape``; returns the field and the data-grid confidence.

        A trust region per field node: a step that raises the windowed residual energy of
        a node is undone there, that node skips the next step and its later steps are
        halved, so a level whose texture is too weak to follow cannot drift. The energy,
        the tensor and the right-hand side of a step come from one window sum.
        Without ``final_check`` the last step is not evaluated (no warp after it; the
        confidence is the one before it): the finest level saves a full-resolution pass.
        """
        import torch

        previous = None
        scale = torch.ones(self.field_shape, dtype=torch.float32, device=self.r.device)
        for step in range(n_iter + 1):
            warped, inside = self.warp(d, self.to_data(flow))
            confidence = self._confidence(warped)
            if step == n_iter and not self.trust:
                break                     # the final warp gave the confidence; no energy
            residual = self.r - warped
            energy, sums = self._window_sums(inside, warped, residual, confidence,
                                             with_step=step < n_iter)
            keep = None
            if previous is not None and self.trust:
                worse = energy > previous[1]
                flow = torch.where(worse, previous[0], flow)
                energy = torch.where(worse, previous[1], energy)
                scale = torch.where(worse, 0.5 * scale, scale)
                keep = (~worse).to(scale.dtype)
            if step == n_iter:
                break
            previous = (flow, energy)
            flow = self._update(flow, sums, confidence,
                                scale if keep is None else scale * keep)
            if step == n_iter - 1 and not final_check:
                break
        if fill and self.fill is not None:
            field_confidence = self.to_field(confidence)
            flow = _fill(flow, field_confidence, self.fill)
        return flow, confidence

    def _window_sums(self, inside, warped, residual, confidence, with_step: bool):
        """Window sums on the field grid: the residual energy (None without the trust
        region), and with a step the structure tensor's six entries (zz, yy, xx, zy, zx,
        yx; none when the reference's tensor is used) followed by the right-hand side.

        With ``gradient="symmetric_axial"`` and the signal-weighted tensor the lateral
        gradient is the reference's, so the tensor's lateral entries (yy, xx, yx) are the
        reference's own window sums, computed once (``lateral_sums``); a step sums
        only the axial gradient's products and the right-hand side.
        """
        import torch

        p = self.params
        wr = self.reference_weight
        kind = self.gradient_kind
        lateral = self.lateral_sums
        n_step = 0 if not with_step else (3 if kind == "reference" else
                                          6 if lateral is not None else 9)
        n_energy = 1 if self.trust else 0
        if n_step + n_energy == 0:
            return None, None
        out = torch.empty((n_energy + n_step, *self.shape), dtype=residual.dtype,
                          device=residual.device)
        if n_energy:
            torch.mul(wr * residual, residual, out=out[0])
        if with_step:
            weight = confidence * inside
            if p.robust_scale > 0:
                weight = weight / (1.0 + (residual / p.robust_scale) ** 2)
            gradient = self.gradient
            tensor = out[n_energy:n_energy + n_step - 3]
            wt = weight if p.tensor_weight == "confidence" else wr
            if lateral is not None:
                gz = torch.gradient(warped, dim=0)[0] if warped.shape[0] > 1 else \
                    torch.zeros_like(warped)
                gz = gz.add_(gradient[0]).mul_(0.5)
                gradient = torch.cat([gz[None], gradient[1:]])
                wz = gz * wt
                torch.mul(wz, gz, out=tensor[0])
                torch.mul(wz, gradient[1], out=tensor[1])
                torch.mul(wz, gradient[2], out=tensor[2])
            elif kind != "reference":
                gradient = torch.stack(_gradient(warped))
                if kind == "symmetric":
                    gradient = gradient.add_(self.gradient).mul_(0.5)
                elif kind == "symmetric_axial":
                    gradient[0].add_(self.gradient[0]).mul_(0.5)
                    gradient[1:] = self.gradient[1:]
                gz, gy, gx = gradient
                wz, wy = gz * wt, gy * wt
                torch.mul(wz, gz, out=tensor[0])
                torch.mul(wy, gy, out=tensor[1])
                torch.mul(gx * wt, gx, out=tensor[2])
                torch.mul(wz, gy, out=tensor[3])
                torch.mul(wz, gx, out=tensor[4])
                torch.mul(wy, gx, out=tensor[5])
            torch.mul(gradient, weight * residual, out=out[-3:])
        sums = apply_separable(out, self.window)
        energy = sums[0] if n_energy else None
        if not with_step:
            return energy, None
        step = sums[n_energy:]
        if lateral is not None:   # (zz, zy, zx) + the reference's (yy, xx, yx)
            step = torch.stack([step[0], lateral[0], lateral[1], step[1], step[2],
                                lateral[2], *step[3:]])
        return energy, step

    def _update(self, flow, sums, confidence, scale):
        """The field after one regularised Gauss–Newton step from the window sums."""
        import torch

        p = self.params
        if self.gradient_kind != "reference":
            inverse = _invert(sums[:6], p.regularization, self.trace_floor)[0]
            rhs = sums[6:]
        else:
            inverse, rhs = self.inverse, sums
        update = self._solve(inverse, rhs)
        update = torch.maximum(torch.minimum(update, self.max_step), -self.max_step)
        flow = flow + scale * update
        if self.smooth is not None:
            flow = _normalised_convolution(flow, self.to_field(confidence), self.smooth)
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
    sums = apply_separable(products, window)
    # mean over the voxels with signal: background does not dilute a level's texture
    mean_trace = float((sums[0] + sums[1] + sums[2]).mean()) / max(float(weight.mean()),
                                                                  1e-12)
    inverse, lam_min = _invert(sums, regularization, max(mean_trace, trace_floor))
    return inverse, lam_min, mean_trace


def _invert(sums, regularization, trace):
    """Inverse (6 unique entries) of the windowed tensor ``sums`` (zz, yy, xx, zy, zx, yx)
    plus λI, λ = ``regularization`` × ``trace`` / 3, and its smallest-eigenvalue proxy."""
    import torch

    a, b, c, d, e, f = sums
    lam = regularization * (trace + 1e-12) / 3.0
    a, b, c = a + lam, b + lam, c + lam
    c00, c01, c02 = b * c - f * f, e * f - d * c, d * f - b * e
    c11, c12, c22 = a * c - e * e, d * e - a * f, a * b - d * d
    det = a * c00 + d * c01 + e * c02
    inverse = torch.stack([c00, c11, c22, c01, c02, c12]) / det.clamp_min(1e-30)
    # det / (sum of principal 2x2 minors) = 1 / sum(1/λi): within a factor 3 of λmin
    lam_min = (det / (c00 + c11 + c22).clamp_min(1e-30)).clamp_min(0.0)
    return inverse, lam_min


def _signal_weight(volume, floor: float, mats):
    """Ramp from 0 at ``floor`` to 1 at twice it, on the (locally averaged) intensity."""
    import torch

    if floor <= 0:
        return torch.ones_like(volume)
    level = volume if mats is None else apply_separable(volume[None], mats)[0]
    return ((level - floor) / floor).clamp(0.0, 1.0)


def _normalised_convolution(flow, confidence, mats, eps=1e-6):
    """Confidence-weighted Gaussian average of the field; a node with no confident
    neighbour (a window sum of the confidence ≪ ``eps``) keeps its own value."""
    import torch

    sums = apply_separable(torch.cat([flow * confidence, confidence[None]]), mats)
    return (sums[:3] + eps * flow) / (sums[3:] + eps)


def _fill(flow, confidence, mats):
    """Keep confident nodes, replace unconfident ones by their confident neighbourhood."""
    far = _normalised_convolution(flow, confidence, mats)
    return confidence * flow + (1.0 - confidence) * far
