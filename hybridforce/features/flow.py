"""Dense 3D optical flow between a reference and a deformed OCT volume.

The default method (``"hybridforce"``) is a coarse-to-fine, iterative Lucas–Kanade flow
with warping and a confidence-weighted regularisation of the field, written in torch so the
same code runs on a CPU or a GPU (:mod:`hybridforce.features.flow_reference` describes the
steps). Its pyramid, windows, regularisation and step limits follow the physical voxel size
(``spacing_mm``): a step halves the axes whose voxels are finer than the coarsest one by more
than √2, or every axis when the voxels are nearly cubic, and lengths are given in units of
a level's coarsest voxel edge (:class:`~hybridforce.features.FlowParameters`), so windows
are isotropic in millimetres. Without a spacing the voxels are taken as cubic.

To flow many deformed volumes against one reference (a stream, or the L deformations of
one reference in a data set), prepare the reference once with
:class:`~hybridforce.features.FlowReference`: its pyramid and structure tensors are reused.

The defaults were chosen by measurement on the generalisation suite
(``hybridforce.bench.flow_generalisation``: analytic fields with exact truth on complex
speckle and real needle volumes) and on simulator pairs and sequences (``hybridforce bench
flow``, the streaming study). On cubic voxels the Gauss–Newton steps use the symmetric
gradient and a per-node trust region (best on texture that moves with the material); where
the axial voxels are finer than the lateral ones (OCT) the lateral gradient is the
reference's alone and there is no trust region (the simulator's lateral texture changes
under deformation, and the symmetric lateral gradient lost the lateral displacement's
correlation with the force there).

Convention (the README's): the result ``u`` of shape ``(3, Z, Y, X)``, components
``(uz, uy, ux)`` in voxels, satisfies ``reference(p) ≈ deformed(p + u(p))``. The scikit-image
backends (``method="skimage_ilk"``, ``"skimage_tvl1"``) return the same convention.
"""

from __future__ import annotations

import numpy as np

from hybridforce.errors import InputError, look_up_option
from hybridforce.features._validation import check_pair
from hybridforce.features.flow_parameters import FlowParameters, check_flow_spacing
from hybridforce.features.flow_reference import FlowReference

__all__ = ["FLOW_METHODS", "optical_flow_3d", "flow_confidence", "FlowParameters",
           "FlowReference"]

#: Names accepted by ``optical_flow_3d(method=...)``.
FLOW_METHODS = ("hybridforce", "skimage_ilk", "skimage_tvl1")


def optical_flow_3d(reference, deformed, *, spacing_mm=None, params=None,
                    method: str = "hybridforce", device=None, return_confidence: bool = False):
    """Dense displacement field that maps the reference onto the deformed volume.

    Parameters
    ----------
    reference, deformed : ndarray of shape (Z, Y, X)
        Log-compressed intensities in [0, 1] (any finite real values are accepted).
    spacing_mm : (dz, dy, dx), optional
        Voxel size in mm; None = cubic voxels. Only the ratios matter to the flow.
    params : FlowParameters or mapping, optional
        For ``"hybridforce"``: :class:`~hybridforce.features.FlowParameters` (a mapping is
        converted by :meth:`FlowParameters.from_mapping`). For the scikit-image backends:
        keyword arguments of :func:`skimage.registration.optical_flow_ilk` (default
        ``radius=7``) / ``optical_flow_tvl1``.
    method : {"hybridforce", "skimage_ilk", "skimage_tvl1"}
    device : str or torch.device, optional
        Where to compute (``"cpu"`` default, ``"cuda"``); ``"hybridforce"`` only.
    return_confidence : bool
        Also return the confidence map in [0, 1] (the scikit-image backends give ones).

    Returns
    -------
    flow : ndarray of shape (3, Z, Y, X), float32
        ``(uz, uy, ux)`` in voxels, ``reference(p) ≈ deformed(p + flow[:, p])``.
    confidence : ndarray of shape (Z, Y, X), float32
        Only with ``return_confidence=True``.

    Raises
    ------
    InputError (a ValueError)
        Shapes differ, arrays are not 3D, voxels are NaN or infinite, ``spacing_mm`` does
        not have three finite positive entries, the volume is smaller than the pyramid, or
        an unknown method or parameter is given.
    """
    method = look_up_option(method, FLOW_METHODS, what="flow method")
    if method == "hybridforce":
        ref, dfm = check_pair(reference, deformed)
        prepared = FlowReference(ref, spacing_mm=spacing_mm, params=params, device=device)
        return prepared.flow(dfm, return_confidence=return_confidence)
    ref, dfm = check_pair(reference, deformed, min_size=2)
    check_flow_spacing(spacing_mm, ref.ndim)
    flow = _skimage_flow(method, ref, dfm, params)
    if return_confidence:
        return flow, np.ones(ref.shape, dtype=np.float32)
    return flow


def flow_confidence(reference, deformed=None, *, spacing_mm=None, params=None) -> np.ndarray:
    """Confidence in [0, 1] that a voxel's flow is measured rather than filled in.

    The product of a texture term (smallest eigenvalue of the windowed structure tensor of
    the reference, relative to its mean) and a signal term (intensity of both volumes above
    ``signal_floor``), at full resolution and zero displacement.

    Parameters
    ----------
    reference : ndarray of shape (Z, Y, X)
    deformed : ndarray of shape (Z, Y, X), optional
        Also require signal in the (unwarped) deformed volume, e.g. to exclude the shadow.
    spacing_mm, params
        As in :func:`optical_flow_3d`.

    Returns
    -------
    ndarray of shape (Z, Y, X), float32
    """
    import torch

    ref, dfm = check_pair(reference, reference if deformed is None else deformed)
    prepared = FlowReference(ref, spacing_mm=spacing_mm, params=params)
    finest = prepared.levels[0]
    with torch.no_grad():
        conf = finest._confidence(torch.from_numpy(dfm))
    return conf.numpy().astype(np.float32)


def _skimage_flow(method: str, reference: np.ndarray, deformed: np.ndarray, params):
    from skimage.registration import optical_flow_ilk, optical_flow_tvl1

    if params is not None and not isinstance(params, dict):
        raise InputError(f"parameters of {method} must be a mapping of keyword arguments, got "
                         f"{params!r}")
    params = dict(params or {})
    if method == "skimage_ilk":
        flow = optical_flow_ilk(reference, deformed, **{"radius": 7, **params})
    else:
        flow = optical_flow_tvl1(reference, deformed, **params)
    return np.asarray(flow, dtype=np.float32)
