"""Dense 3D optical flow between a reference and a deformed OCT volume.

The default method is a coarse-to-fine, iterative Lucas–Kanade flow with warping, written in
torch so that the same code runs on a CPU or a GPU:

1. both volumes are pre-smoothed (Gaussian, ``presmooth_sigma``) and reduced to a pyramid
   by 2 × 2 × 2 averaging;
2. on each level, from coarse to fine, the deformed volume is warped by the current field
   (trilinear ``grid_sample``) and the Gauss–Newton update ``T du = G * (∇R (R − D∘(p+u)))``
   is solved voxel-wise, where ``T = G * (∇R ∇Rᵀ) + λI`` is the Gaussian-windowed structure
   tensor of the reference (fixed per level, so it is inverted once);
3. after each update the field is regularised by normalised convolution with a confidence
   map: the smallest eigenvalue of the structure tensor (is there texture to follow?) times
   the signal level of both volumes (air and the tool's shadow carry none). Voxels without
   confidence take the field of their confident neighbours.

Separable Gaussian filters are applied as three small matrix products (one per axis), which
is several times faster than ``conv3d`` on a CPU.

Convention (ARCHITECTURE.md): the result ``u`` of shape ``(3, Z, Y, X)``, components
``(uz, uy, ux)`` in voxels, satisfies ``reference(p) ≈ deformed(p + u(p))``. The scikit-image
backends (``method="skimage_ilk"``, ``"skimage_tvl1"``) return the same convention: their
flow warps the moving image onto the reference, components in array-axis order.
"""

from __future__ import annotations

import logging
from functools import lru_cache

import numpy as np

from hybridforce.errors import InputError, look_up_option
from hybridforce.features._validation import check_pair

__all__ = ["FLOW_METHODS", "optical_flow_3d", "flow_confidence"]

logger = logging.getLogger(__name__)

#: Names accepted by ``optical_flow_3d(method=...)``.
FLOW_METHODS = ("hybridforce", "skimage_ilk", "skimage_tvl1")

_DEFAULTS = {
    "levels": 3,
    "iterations": (4, 3, 2),
    "window_sigma": 4.0,
    "smoothing_sigma": 1.0,
    "fill_sigma": 4.0,
    "presmooth_sigma": 0.8,
    "regularization": 0.02,
    "signal_floor": 0.05,
    "texture_floor": 0.1,
    "max_step": 1.0,
    "robust_scale": 0.05,
}
_MIN_COARSE = 4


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
        For ``"hybridforce"``: ``levels`` (3; pyramid levels, coarsest edge ≥ 4 voxels),
        ``iterations`` (3; Gauss–Newton steps per level, an int or one per level from
        coarse to fine), ``window_sigma`` (1.5 voxels; Lucas–Kanade Gaussian window),
        ``smoothing_sigma`` (1.0; regularisation of the field), ``fill_sigma`` (4.0; reach
        of the fill of unconfident voxels), ``presmooth_sigma`` (0.8), ``regularization``
        (0.02; Tikhonov weight relative to the mean structure-tensor trace),
        ``signal_floor`` (0.05; intensity below which a voxel carries no signal),
        ``texture_floor`` (0.1; structure-tensor eigenvalue, relative to its mean, at which
        texture counts as half-confident), ``max_step`` (1.0 voxel per update).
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
        options = _resolve_params(params)
        min_size = _MIN_COARSE * 2 ** (options["levels"] - 1)
        ref, dfm = check_pair(reference, deformed)
        if min(ref.shape) < min_size:
            raise InputError(
                f"volume shape {ref.shape} is too small for a {options['levels']}-level "
                f"pyramid: need at least {min_size} voxels along every axis (or pass a "
                f"smaller levels=...)")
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

    options = _resolve_params(params)
    ref, dfm = check_pair(reference, reference if deformed is None else deformed)
    r = _presmooth(torch.from_numpy(ref), options["presmooth_sigma"])
    d = _presmooth(torch.from_numpy(dfm), options["presmooth_sigma"])
    level = _LevelTensor(r, options)
    conf = level.texture_confidence * _signal_confidence(r, d, options, level.window)
    return conf.numpy().astype(np.float32)


# --- parameters -------------------------------------------------------------------------------
def _resolve_params(params: dict) -> dict:
    options = dict(_DEFAULTS)
    for key, value in params.items():
        look_up_option(key, _DEFAULTS, what="optical_flow_3d parameter")
        options[key] = value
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
    for key in ("window_sigma", "smoothing_sigma", "fill_sigma", "presmooth_sigma",
                "regularization", "signal_floor", "texture_floor", "max_step", "robust_scale"):
        value = float(options[key])
        if not np.isfinite(value) or value < 0:
            raise InputError(f"{key} must be a non-negative number, got {options[key]!r}")
        options[key] = value
    if options["window_sigma"] <= 0:
        raise InputError(f"window_sigma must be positive, got {options['window_sigma']!r}")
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


def _gaussian_matrices(shape, sigma: float, like):
    import torch

    return [torch.from_numpy(_gaussian_matrix_np(int(n), float(sigma))).to(like.device)
            for n in shape]


def _smooth(x, mats):
    """Separable smoothing of ``x`` (C, Z, Y, X) with per-axis matrices (Kz, Ky, Kx)."""
    kz, ky, kx = mats
    c, nz, ny, nx = x.shape
    x = x @ kx.T
    x = ky @ x
    x = (kz @ x.reshape(c, nz, ny * nx)).reshape(c, nz, ny, nx)
    return x


def _presmooth(volume, sigma: float):
    if sigma <= 0:
        return volume
    return _smooth(volume[None], _gaussian_matrices(volume.shape, sigma, volume))[0]


# --- one pyramid level ------------------------------------------------------------------------
class _LevelTensor:
    """Gradients, inverse windowed structure tensor and texture confidence of one level."""

    def __init__(self, reference, options, weight=None):
        import torch

        self.shape = tuple(reference.shape)
        self.window = _gaussian_matrices(self.shape, options["window_sigma"], reference)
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
        i00, i11, i22, i01, i02, i12 = self.inverse
        bz, by, bx = rhs
        import torch

        return torch.stack([i00 * bz + i01 * by + i02 * bx,
                            i01 * bz + i11 * by + i12 * bx,
                            i02 * bz + i12 * by + i22 * bx])


def _signal_weight(volume, options, mats):
    """Ramp from 0 at ``signal_floor`` to 1 at twice it, on the locally averaged intensity."""
    import torch

    floor = options["signal_floor"]
    if floor <= 0:
        return torch.ones_like(volume)
    level = _smooth(volume[None], mats)[0]
    return ((level - floor) / floor).clamp(0.0, 1.0)


def _signal_confidence(reference, warped, options, mats):
    import torch

    return _signal_weight(torch.minimum(reference, warped), options, mats)


def _base_grid(shape, device):
    """Voxel coordinates (Z, Y, X, 3) ordered (z, y, x)."""
    import torch

    axes = [torch.arange(n, dtype=torch.float32, device=device) for n in shape]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def _warp(volume, flow, grid, scale):
    """``volume(p + flow(p))``, trilinear, border values outside."""
    import torch
    import torch.nn.functional as F

    coords = (grid + flow.permute(1, 2, 3, 0)) * scale - 1.0  # normalised, (z, y, x)
    coords = torch.flip(coords, dims=(-1,))  # grid_sample wants (x, y, z)
    return F.grid_sample(volume[None, None], coords[None], mode="bilinear",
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
        for _ in range(options["levels"] - 1):
            r, d = (F.avg_pool3d(v[None, None], 2)[0, 0] for v in pyramid[-1])
            pyramid.append((r, d))
        pyramid.reverse()  # coarse to fine

        flow = None
        for level, ((r, d), n_iter) in enumerate(zip(pyramid, options["iterations"])):
            shape = tuple(r.shape)
            if flow is None:
                flow = torch.zeros((3, *shape), dtype=torch.float32, device=device)
            else:
                ratio = torch.tensor([n / o for n, o in zip(shape, flow.shape[1:])],
                                     device=device, dtype=torch.float32)
                flow = F.interpolate(flow[None], size=shape, mode="trilinear",
                                     align_corners=False)[0] * ratio[:, None, None, None]
            window = _gaussian_matrices(shape, options["window_sigma"], r)
            reference_weight = _signal_weight(r, options, window)
            tensor = _LevelTensor(r, options, reference_weight)
            grid = _base_grid(shape, device)
            scale = torch.tensor([2.0 / max(n - 1, 1) for n in shape], device=device)
            upper = [float(n - 1) for n in shape]
            smooth_mats = _gaussian_matrices(shape, options["smoothing_sigma"], r)
            fill_mats = _gaussian_matrices(shape, options["fill_sigma"], r)
            confidence = None
            for _ in range(n_iter):
                warped = _warp(d, flow, grid, scale)
                confidence = tensor.texture_confidence * torch.minimum(
                    reference_weight, _signal_weight(warped, options, window))
                residual = r - warped
                weight = confidence * _inside(flow, upper)
                if options["robust_scale"] > 0:
                    weight = weight / (1.0 + (residual / options["robust_scale"]) ** 2)
                rhs = _smooth(tensor.gradient * (weight * residual), tensor.window)
                update = tensor.solve(rhs)
                if options["max_step"] > 0:
                    update = update.clamp(-options["max_step"], options["max_step"])
                flow = _normalised_convolution(flow + update, confidence, smooth_mats)
            if confidence is None:
                warped = _warp(d, flow, grid, scale)
                confidence = tensor.texture_confidence * torch.minimum(
                    reference_weight, _signal_weight(warped, options, window))
            flow = _fill(flow, confidence, fill_mats)
            logger.debug("flow level %d %s: |u|max %.3f", level, shape,
                         float(flow.abs().max()))
        flow = torch.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0)
        return (flow.cpu().numpy().astype(np.float32, copy=False),
                confidence.cpu().numpy().astype(np.float32, copy=False))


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
