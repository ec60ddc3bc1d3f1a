"""Dense 3D optical flow between a reference and a deformed OCT volume.

The default method is a coarse-to-fine, iterative Lucas–Kanade flow with warping, written in
torch so that the same code runs on a CPU or a GPU:

1. both volumes are optionally pre-smoothed (Gaussian, ``presmooth_sigma``, off by
   default) and reduced to a pyramid by averaging pairs of voxels along Z at every step and
   along Y, X only from step
   ``lateral_from`` on (2 on a 64² or finer lateral grid, else never): an indenting tool
   moves tissue by up to 10–25 axial voxels (41.6 µm each at 64³) but rarely by more than
   one or two lateral ones (156 µm), and the steep lateral fall-off of the axial
   displacement next to the tool is lost by lateral averaging on the fine levels;
2. on each level, from coarse to fine, the deformed volume is warped by the current field
   (trilinear ``grid_sample``) and the Gauss–Newton update ``T du = G * (w ∇R (R − D∘(p+u)))``
   is solved voxel-wise, where ``T = G * (w ∇R ∇Rᵀ) + λI`` is the windowed structure tensor
   of the reference (anisotropic Gaussian window ``G``, fixed per level, so it is inverted
   once) and ``w`` a robust (Lorentzian) weight of the residual times the confidence;
3. after each update the field is regularised by normalised convolution with a confidence
   map: a texture term (smallest eigenvalue of the structure tensor, relative to its mean)
   times the signal level of both volumes (air and the tool's shadow carry none). At the end
   of a level, voxels without confidence take the field of their confident neighbours;
4. the finest ``axial_levels`` (1) levels only refine uz (a 1D Lucas–Kanade along Z, the
   direction of the finest sampling), weighted by the confidence, which keeps sub-voxel
   axial precision at a fraction of the cost of a full 3D level.

Separable Gaussian filters are applied as three small matrix products (one per axis), which
is several times faster than ``conv3d`` on a CPU; the window sums run in bfloat16 where that
is faster (CPUs with AMX), with float32 accumulation. On a CPU the flow uses torch's
intra-op thread setting unless ``threads`` says otherwise: on an idle 2-core machine two
threads are about 15 % faster at 64³ than one, but on a busy machine, or with several
workers per machine, oversubscribed threads are many times slower, so parallel callers (the
study executors) limit each worker to one thread.

The defaults were chosen by measurement on simulator pairs (``hybridforce bench flow``).

Convention (the README's): the result ``u`` of shape ``(3, Z, Y, X)``, components
``(uz, uy, ux)`` in voxels, satisfies ``reference(p) ≈ deformed(p + u(p))``. The scikit-image
backends (``method="skimage_ilk"``, ``"skimage_tvl1"``) return the same convention: their
flow warps the moving image onto the reference, components in array-axis order.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from functools import lru_cache

import numpy as np

from hybridforce.errors import InputError, look_up_option
from hybridforce.features._validation import check_pair

__all__ = ["FLOW_METHODS", "optical_flow_3d", "flow_confidence"]

logger = logging.getLogger(__name__)

#: Names accepted by ``optical_flow_3d(method=...)``.
FLOW_METHODS = ("hybridforce", "skimage_ilk", "skimage_tvl1")

_DEFAULTS = {
    "levels": None,
    "iterations": (4, 4, 3, 1),
    "window_sigma": (3.0, 1.5, 1.5),
    "smoothing_sigma": (0.0, 1.0, 1.0),
    "fill_sigma": 4.0,
    "presmooth_sigma": 0.0,
    "regularization": 0.02,
    "signal_floor": 0.12,
    "texture_floor": 0.1,
    "max_step": 2.0,
    "robust_scale": 0.05,
    "pyramid_axes": "z",
    "lateral_from": "auto",
    "axial_levels": 1,
    "fast_sums": True,
    "threads": None,
}
_MIN_COARSE = 4
_MAX_AUTO_LEVELS = 4
_MIN_AUTO_COARSE = 8
_MIN_LATERAL_HALVING = 64


def optical_flow_3d(reference, deformed, *, method: str = "hybridforce",
                    return_confidence: bool = False, device=None, **params):
    """Dense displacement field that maps the reference onto the deformed volume.

    Parameters
    ----------
    reference, deformed : ndarray of shape (Z, Y, X)
        Log-compressed intensities in [0, 1] (any finite real values are accepted).
    method : {"hybridforce", "skimage_ilk", "skimage_tvl1"}
        Our pyramidal Lucas–Kanade flow, or a scikit-image backend for comparison.
    return_confidence : bool
        Also return the confidence map in [0, 1] (``"hybridforce"`` only; the
        scikit-image backends give a map of ones).
    device : str or torch.device, optional
        Where to compute (``"cpu"`` default, ``"cuda"``); ``"hybridforce"`` only.
    **params
        For ``"hybridforce"``: ``levels`` (default: as many as keep the coarsest grid at
        ≥ 8 voxels along the halved axes, at most 4), ``iterations`` (Gauss–Newton steps per
        level from coarse to fine, default ``(4, 4, 3, 1)``, the last ones for fewer
        levels), ``window_sigma`` (``(3, 1.5, 1.5)`` voxels (z, y, x); Lucas–Kanade window),
        ``smoothing_sigma`` (``(0, 1, 1)``; regularisation of the field after each step),
        ``fill_sigma`` (4; reach of the fill of unconfident voxels), ``presmooth_sigma``
        (0: none; a Gaussian blur in voxels before the pyramid — it erases the lateral
        texture that carries the tangential displacement: 0.8 doubled the lateral
        end-point error and the tangential force error on simulated data),
        ``regularization`` (0.02; Tikhonov weight relative to the mean tensor trace),
        ``signal_floor`` (0.12; intensity under which a voxel carries no signal),
        ``texture_floor`` (0.1; tensor eigenvalue, relative to its mean, at which texture
        counts as half-confident), ``robust_scale`` (0.05; residual scale of the Lorentzian
        weight, 0 = least squares), ``max_step`` (2 voxels per update), ``pyramid_axes``
        (``"z"`` or ``"zyx"``), ``lateral_from`` (the pyramid step, counted from the
        finest grid, from which Y and X are halved too; None = never; default ``"auto"``: 2
        when Y and X have at least 64 voxels, else None), ``axial_levels`` (1;
        finest levels that only refine uz, by confidence-weighted steps on the field of the
        coarser levels),
        ``fast_sums`` (True; bfloat16 window and regularisation sums where faster),
        ``threads`` (None = torch's current setting; else the torch intra-op threads on a
        CPU during the call: one thread is robust on a shared machine, where many small
        parallel regions stall).
        For the scikit-image backends: keyword arguments of
        :func:`skimage.registration.optical_flow_ilk` / ``optical_flow_tvl1``.

    Returns
    -------
    flow : ndarray of shape (3, Z, Y, X), float32
        ``(uz, uy, ux)`` in voxels, ``reference(p) ≈ deformed(p + flow[:, p])``.
    confidence : ndarray of shape (Z, Y, X), float32
        Only with ``return_confidence=True``.

    Raises
    ------
    InputError
        Shapes differ, arrays are not 3D, voxels are NaN or infinite, the volume is smaller
        than the pyramid, or an unknown method or parameter is given.
    """
    method = look_up_option(method, FLOW_METHODS, what="flow method")
    if method == "hybridforce":
        ref, dfm = check_pair(reference, deformed)
        options = _resolve_params(params, ref.shape)
        factors = np.prod(_pyramid_kernels(options), axis=0) if options["levels"] > 1 \
            else np.ones(3, int)
        min_shape = tuple(int(_MIN_COARSE * f) for f in factors)
        if any(n < m for n, m in zip(ref.shape, min_shape)):
            raise InputError(
                f"volume shape {ref.shape} is too small for a {options['levels']}-level "
                f"pyramid: need at least {min_shape} voxels (Z, Y, X) (or pass a smaller "
                f"levels=...)")
        with _torch_threads(options["threads"], device):
            flow, confidence = _lucas_kanade_pyramid(ref, dfm, options, device)
    else:
        ref, dfm = check_pair(reference, deformed, min_size=2)
        flow = _skimage_flow(method, ref, dfm, params)
        confidence = np.ones(ref.shape, dtype=np.float32)
    if return_confidence:
        return flow, confidence
    return flow


def flow_confidence(reference, deformed=None, **params) -> np.ndarray:
    """Confidence in [0, 1] that a voxel's flow is measured rather than filled in.

    The product of a texture term (smallest eigenvalue of the windowed structure tensor of
    the pre-smoothed reference, relative to its mean) and a signal term (smoothed intensity
    of both volumes above ``signal_floor``), at full resolution.

    Parameters
    ----------
    reference : ndarray of shape (Z, Y, X)
    deformed : ndarray of shape (Z, Y, X), optional
        Also require signal in the (unwarped) deformed volume, e.g. to exclude the shadow.
    **params
        ``window_sigma``, ``presmooth_sigma``, ``signal_floor``, ``texture_floor`` as in
        :func:`optical_flow_3d`.

    Returns
    -------
    ndarray of shape (Z, Y, X), float32
    """
    import torch

    ref, dfm = check_pair(reference, reference if deformed is None else deformed)
    options = _resolve_params(params, ref.shape)
    r = _presmooth(torch.from_numpy(ref), options["presmooth_sigma"])
    d = _presmooth(torch.from_numpy(dfm), options["presmooth_sigma"])
    level = _LevelTensor(r, options)
    mats = _gaussian_matrices(r.shape, options["smoothing_sigma"], r)
    conf = level.texture_confidence * _signal_weight(torch.minimum(r, d), options, mats)
    return conf.numpy().astype(np.float32)


@contextmanager
def _torch_threads(threads, device):
    """Run with ``threads`` torch intra-op threads on a CPU, restoring the setting after."""
    import torch

    on_cpu = device is None or torch.device(device).type == "cpu"
    old = torch.get_num_threads()
    if threads is None or not on_cpu or threads == old:
        yield
        return
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(old)


# --- parameters -------------------------------------------------------------------------------
def _auto_levels(shape, options) -> int:
    """Most levels (at most 4) whose coarsest grid keeps ≥ 8 voxels along every halved axis.

    Coarser grids hold the surface and the tissue below it in a voxel or two, where the
    flow becomes unstable near the borders.
    """
    if shape is None:
        return _MAX_AUTO_LEVELS
    for levels in range(_MAX_AUTO_LEVELS, 1, -1):
        kernels = _pyramid_kernels({**options, "levels": levels})
        factors = np.prod(kernels, axis=0)
        coarse = [n / f for n, f in zip(shape, factors)]
        if all(c >= _MIN_AUTO_COARSE for c, f in zip(coarse, factors) if f > 1):
            return levels
    return 1


def _resolve_params(params: dict, shape=None) -> dict:
    options = dict(_DEFAULTS)
    for key, value in params.items():
        look_up_option(key, _DEFAULTS, what="optical_flow_3d parameter")
        options[key] = value
    lateral_from = options["lateral_from"]
    if isinstance(lateral_from, str) and lateral_from == "auto":
        # lateral halving pays on fine lateral grids only: at 32² the fall-off of the axial
        # displacement beside the tool spans too few columns
        lateral_from = 2 if shape is not None and min(shape[1:]) >= _MIN_LATERAL_HALVING \
            else None
        options["lateral_from"] = lateral_from
    if lateral_from is not None and (not isinstance(lateral_from, (int, np.integer))
                                     or lateral_from < 1):
        raise InputError(f"lateral_from must be a positive pyramid step or None, got "
                         f"{lateral_from!r}")
    axes = str(options["pyramid_axes"])
    if axes not in ("zyx", "z"):
        raise InputError(f"pyramid_axes must be 'zyx' (halve every axis per level) or 'z' "
                         f"(only the axial one), got {axes!r}")
    if options["levels"] is None:
        options["levels"] = _auto_levels(shape, options)
    levels = options["levels"]
    if not isinstance(levels, (int, np.integer)) or levels < 1:
        raise InputError(f"levels must be a positive integer, got {levels!r}")
    iterations = options["iterations"]
    if "iterations" not in params and levels != len(_DEFAULTS["iterations"]):
        default = list(_DEFAULTS["iterations"])
        iterations = [default[0]] * max(levels - len(default), 0) + default[-levels:]
    if np.ndim(iterations) == 0:
        iterations = [int(iterations)] * int(levels)
    iterations = [int(i) for i in iterations]
    if len(iterations) != levels or min(iterations) < 0:
        raise InputError(f"iterations must be a non-negative int or one per level "
                         f"({levels}), got {options['iterations']!r}")
    options["iterations"] = iterations
    for key in ("window_sigma", "smoothing_sigma", "fill_sigma"):
        value = np.broadcast_to(np.asarray(options[key], dtype=np.float64), (3,))
        if not np.isfinite(value).all() or (value < 0).any():
            raise InputError(f"{key} must be a non-negative number or three of them "
                             f"(z, y, x), got {options[key]!r}")
        options[key] = tuple(float(v) for v in value)
    if min(options["window_sigma"]) <= 0:
        raise InputError(f"window_sigma must be positive, got {params.get('window_sigma')!r}")
    options["fast_sums"] = bool(options["fast_sums"])
    threads = options["threads"]
    if threads is not None and (not isinstance(threads, (int, np.integer)) or threads < 1):
        raise InputError(f"threads must be a positive integer or None, got {threads!r}")
    options["axial_levels"] = int(options["axial_levels"])
    if not 0 <= options["axial_levels"] <= levels:
        raise InputError(f"axial_levels must lie in [0, levels={levels}], got "
                         f"{options['axial_levels']!r}")
    for key in ("presmooth_sigma", "regularization", "signal_floor", "texture_floor",
                "max_step", "robust_scale"):
        value = float(options[key])
        if not np.isfinite(value) or value < 0:
            raise InputError(f"{key} must be a non-negative number, got {options[key]!r}")
        options[key] = value
    return options


# --- separable Gaussian filtering as matrix products -----------------------------------------
@lru_cache(maxsize=64)
def _gaussian_matrix_np(n: int, sigma: float) -> np.ndarray:
    """(n, n) row-normalised Gaussian smoothing matrix (boundary: renormalised window)."""
    if sigma <= 0:
        return np.eye(n, dtype=np.float32)
    i = np.arange(n, dtype=np.float64)
    d = i[:, None] - i[None, :]
    k = np.exp(-0.5 * (d / sigma) ** 2)
    k[np.abs(d) > 4.0 * sigma + 0.5] = 0.0
    return (k / k.sum(axis=1, keepdims=True)).astype(np.float32)


def _gaussian_matrices(shape, sigma, like):
    """Per-axis smoothing matrices; ``sigma`` a number or one per axis (z, y, x)."""
    import torch

    sigmas = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (3,))
    return [torch.from_numpy(_gaussian_matrix_np(int(n), float(s))).to(like.device)
            if s > 0 else None for n, s in zip(shape, sigmas)]


@lru_cache(maxsize=4)
def _bfloat16_is_faster(device_type: str) -> bool:
    """Whether bfloat16 matrix products beat float32 here (AMX / tensor cores) by 1.5×."""
    import time

    import torch

    if device_type != "cpu":
        return False
    x = torch.rand(3, 64, 64, 64)
    k = torch.rand(64, 64)
    timings = []
    for dtype in (torch.float32, torch.bfloat16):
        xd, kd = x.to(dtype), k.to(dtype)
        xd @ kd
        start = time.perf_counter()
        for _ in range(5):
            xd @ kd
        timings.append(time.perf_counter() - start)
    faster = timings[1] * 1.5 < timings[0]
    logger.debug("bfloat16 window sums: %s (float32 %.2f ms, bfloat16 %.2f ms)", faster,
                 timings[0] * 200, timings[1] * 200)
    return faster


def _window_mats(shape, sigma, like, fast: bool):
    """Window matrices, in bfloat16 when ``fast`` and that is faster on this device."""
    import torch

    mats = _gaussian_matrices(shape, sigma, like)
    if fast and _bfloat16_is_faster(like.device.type):
        mats = [None if m is None else m.to(torch.bfloat16) for m in mats]
    return mats


def _smooth(x, mats):
    """Separable smoothing of ``x`` (C, Z, Y, X) with per-axis matrices (Kz, Ky, Kx).

    An axis whose matrix is None is left alone. With bfloat16 matrices the products run in
    bfloat16 (float32 accumulation) and the result is float32.
    """
    kz, ky, kx = mats
    low = next((m.dtype for m in mats if m is not None), x.dtype)
    if low != x.dtype:
        return _smooth(x.to(low), mats).to(x.dtype)
    c, nz, ny, nx = x.shape
    if kx is not None:
        x = x @ kx.T
    if ky is not None:
        x = ky @ x
    if kz is not None:
        x = (kz @ x.reshape(c, nz, ny * nx)).reshape(c, nz, ny, nx)
    return x


def _presmooth(volume, sigma: float):
    if sigma <= 0:
        return volume
    return _smooth(volume[None], _gaussian_matrices(volume.shape, sigma, volume))[0]


# --- one pyramid level ------------------------------------------------------------------------
class _LevelTensor:
    """Gradients, inverse windowed structure tensor and texture confidence of one level.

    With ``axial=True`` only the axial component is solved for (a 1D Lucas–Kanade along
    Z): the tensor reduces to ``G * (w gz²) + λ``.
    """

    def __init__(self, reference, options, weight=None, axial=False):
        import torch

        self.shape = tuple(reference.shape)
        self.axial = axial
        self.window = _window_mats(self.shape, options["window_sigma"], reference,
                                   options["fast_sums"])
        if axial:
            gz = torch.gradient(reference, dim=0)[0]
            self.gradient = gz[None]
            t = _smooth((gz * gz * (1.0 if weight is None else weight))[None], self.window)[0]
            lam = options["regularization"] * float(t.mean()) + 1e-12
            self.inverse = 1.0 / (t + lam)
            scale = options["texture_floor"] * float(t.mean())
            self.texture_confidence = (t / (t + scale) if scale > 0 else torch.ones_like(t))
            return
        gz, gy, gx = torch.gradient(reference)
        self.gradient = torch.stack([gz, gy, gx])
        products = torch.stack([gz * gz, gy * gy, gx * gx, gz * gy, gz * gx, gy * gx])
        if weight is not None:
            products = products * weight
        t = _smooth(products, self.window)
        a, b, c, d, e, f = t  # zz, yy, xx, zy, zx, yx
        trace = a + b + c
        mean_trace = float(trace.mean()) + 1e-12
        lam = options["regularization"] * mean_trace / 3.0
        a, b, c = a + lam, b + lam, c + lam
        # adjugate of [[a, d, e], [d, b, f], [e, f, c]]
        c00 = b * c - f * f
        c01 = e * f - d * c
        c02 = d * f - b * e
        c11 = a * c - e * e
        c12 = d * e - a * f
        c22 = a * b - d * d
        det = a * c00 + d * c01 + e * c02
        inv_det = 1.0 / det.clamp_min(1e-30)
        self.inverse = torch.stack([c00, c11, c22, c01, c02, c12]) * inv_det
        # det / (sum of principal 2x2 minors) = 1 / sum(1/λi): within a factor 3 of λmin
        lam_min = (det / (c00 + c11 + c22).clamp_min(1e-30)).clamp_min(0.0)
        scale = options["texture_floor"] * float(lam_min.mean())
        self.texture_confidence = (lam_min / (lam_min + scale) if scale > 0
                                   else torch.ones_like(lam_min))

    def solve(self, rhs):
        """Update (3, Z, Y, X) from the windowed right-hand side (3 or 1, Z, Y, X)."""
        import torch

        if self.axial:
            update = torch.zeros((3, *self.shape), dtype=rhs.dtype, device=rhs.device)
            update[0] = self.inverse * rhs[0]
            return update
        i00, i11, i22, i01, i02, i12 = self.inverse
        bz, by, bx = rhs
        return torch.stack([i00 * bz + i01 * by + i02 * bx,
                            i01 * bz + i11 * by + i12 * bx,
                            i02 * bz + i12 * by + i22 * bx])


def _signal_weight(volume, options, mats):
    """Ramp from 0 at ``signal_floor`` to 1 at twice it, on the locally averaged intensity."""
    import torch

    floor = options["signal_floor"]
    if floor <= 0:
        return torch.ones_like(volume)
    level = volume if mats is None else _smooth(volume[None], mats)[0]
    return ((level - floor) / floor).clamp(0.0, 1.0)


def _base_grid(shape, device):
    """Normalised sampling grid of ``grid_sample`` (1, Z, Y, X, 3) ordered (x, y, z), and the
    scale (z, y, x) from voxels to normalised units."""
    import torch

    scale = [2.0 / max(n - 1, 1) for n in shape]
    axes = [torch.arange(n, dtype=torch.float32, device=device) * s - 1.0
            for n, s in zip(shape, scale)]
    zz, yy, xx = torch.meshgrid(*axes, indexing="ij")
    return torch.stack([xx, yy, zz], dim=-1)[None], scale


def _warp(volume, flow, grid, scale):
    """``volume(p + flow(p))``, trilinear, border values outside."""
    import torch
    import torch.nn.functional as F

    offset = torch.stack([flow[2] * scale[2], flow[1] * scale[1], flow[0] * scale[0]], dim=-1)
    return F.grid_sample(volume[None, None], grid + offset, mode="bilinear",
                         padding_mode="border", align_corners=True)[0, 0]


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
    weighted = _smooth(flow * confidence, mats)
    weight = _smooth(confidence[None], mats)
    return weighted / (weight + eps)


def _lucas_kanade_pyramid(reference: np.ndarray, deformed: np.ndarray, options, device):
    import torch
    import torch.nn.functional as F

    device = torch.device(device or "cpu")
    with torch.no_grad():
        r = _presmooth(torch.from_numpy(reference).to(device), options["presmooth_sigma"])
        d = _presmooth(torch.from_numpy(deformed).to(device), options["presmooth_sigma"])
        pyramid = [(r, d)]
        for kernel in _pyramid_kernels(options):
            r, d = (F.avg_pool3d(v[None, None], kernel)[0, 0] for v in pyramid[-1])
            pyramid.append((r, d))
        pyramid.reverse()  # coarse to fine

        flow = None
        confidence = None
        for level, ((r, d), n_iter) in enumerate(zip(pyramid, options["iterations"])):
            shape = tuple(r.shape)
            if flow is None:
                flow = torch.zeros((3, *shape), dtype=torch.float32, device=device)
            else:
                flow, confidence = _upsample(flow, confidence, shape)
                if n_iter == 0:  # this level only refines the grid
                    continue
            axial = level >= len(pyramid) - options["axial_levels"]
            flow, confidence = _refine_level(r, d, flow, n_iter, options, axial=axial)
            logger.debug("flow level %d %s: |u|max %.3f", level, shape,
                         float(flow.abs().max()))
        flow = torch.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0)
        return (flow.cpu().numpy().astype(np.float32, copy=False),
                confidence.cpu().numpy().astype(np.float32, copy=False))


def _pyramid_kernels(options) -> list[tuple[int, int, int]]:
    """Averaging factors (z, y, x) of each pyramid step, from the finest grid down."""
    kernels = []
    for step in range(1, options["levels"]):
        lateral = options["pyramid_axes"] == "zyx" or (
            options["lateral_from"] is not None and step >= options["lateral_from"])
        kernels.append((2, 2, 2) if lateral else (2, 1, 1))
    return kernels


def _upsample(flow, confidence, shape):
    """Flow (scaled to the new voxel size) and confidence on the next finer grid."""
    import torch
    import torch.nn.functional as F

    ratio = torch.tensor([n / o for n, o in zip(shape, flow.shape[1:])], device=flow.device,
                         dtype=torch.float32)
    flow = F.interpolate(flow[None], size=shape, mode="trilinear",
                         align_corners=False)[0] * ratio[:, None, None, None]
    if confidence is not None:
        confidence = F.interpolate(confidence[None, None], size=shape, mode="trilinear",
                                   align_corners=False)[0, 0]
    return flow, confidence


def _refine_level(r, d, flow, n_iter, options, axial=False):
    """Gauss–Newton iterations of one pyramid level, then the fill of unconfident voxels.

    An ``axial`` level only refines uz, by confidence-weighted steps on the field that the
    coarser levels already regularised and filled (no smoothing, no fill of its own).
    """
    import torch

    shape = tuple(r.shape)
    device = r.device
    smooth_mats = _window_mats(shape, options["smoothing_sigma"], r, options["fast_sums"])
    reference_weight = _signal_weight(r, options, None if axial else smooth_mats)
    tensor = _LevelTensor(r, options, reference_weight, axial=axial)
    grid, scale = _base_grid(shape, device)
    upper = [float(n - 1) for n in shape]
    confidence = None
    for _ in range(n_iter):
        warped = _warp(d, flow, grid, scale)
        confidence = tensor.texture_confidence * torch.minimum(
            reference_weight, _signal_weight(warped, options, None))
        residual = r - warped
        weight = confidence * _inside(flow, upper)
        if options["robust_scale"] > 0:
            weight = weight / (1.0 + (residual / options["robust_scale"]) ** 2)
        rhs = _smooth(tensor.gradient * (weight * residual), tensor.window)
        if axial:
            step = tensor.inverse * rhs[0]
            if options["max_step"] > 0:
                step = step.clamp(-options["max_step"], options["max_step"])
            flow = flow.clone()
            flow[0] += confidence * step
            continue
        update = tensor.solve(rhs)
        if options["max_step"] > 0:
            update = update.clamp(-options["max_step"], options["max_step"])
        flow = _normalised_convolution(flow + update, confidence, smooth_mats)
    if confidence is None:
        warped = _warp(d, flow, grid, scale)
        confidence = tensor.texture_confidence * torch.minimum(
            reference_weight, _signal_weight(warped, options, None))
    if axial:
        return flow, confidence
    # the fill only matters where confidence is low, so its sums may be bfloat16
    fill_mats = _window_mats(shape, options["fill_sigma"], r, options["fast_sums"])
    return _fill(flow, confidence, fill_mats), confidence


def _fill(flow, confidence, fill_mats):
    """Keep confident voxels, replace unconfident ones by their confident neighbourhood."""
    far = _normalised_convolution(flow, confidence, fill_mats)
    return confidence * flow + (1.0 - confidence) * far


# --- scikit-image backends --------------------------------------------------------------------
def _skimage_flow(method: str, reference: np.ndarray, deformed: np.ndarray, params):
    from skimage.registration import optical_flow_ilk, optical_flow_tvl1

    if method == "skimage_ilk":
        kwargs = {"radius": 7, **params}
        flow = optical_flow_ilk(reference, deformed, **kwargs)
    else:
        flow = optical_flow_tvl1(reference, deformed, **params)
    return np.asarray(flow, dtype=np.float32)
