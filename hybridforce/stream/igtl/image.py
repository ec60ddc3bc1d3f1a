"""OpenIGTLink IMAGE messages as (Z, Y, X) volumes with their voxel spacing, and back.

An IMAGE message carries a grid of ``(size_i, size_j, size_k)`` voxels, i varying fastest
in memory, and a 3 × 4 matrix whose columns are the world vectors of one step along i, j
and k (their lengths are the voxel spacing in mm, their directions the orientation) and
the world position of the grid's centre. pyigtl unpacks the voxels as an array of axes
``(k, j, i)``.

Axes: by default (``axes="kji"``) the IGTL axes map onto ours as

====  ============  ==================  ===================================
ours  IGTL          spacing             what a sender should put there
====  ============  ==================  ===================================
Z     k (slowest)   dz = ‖matrix[:, 2]‖  the axial (beam) direction, into the tissue
Y     j             dy = ‖matrix[:, 1]‖  the slow lateral scan (B-scans)
X     i (fastest)   dx = ‖matrix[:, 0]‖  the fast lateral scan (A-scans)
====  ============  ==================  ===================================

so pyigtl's array *is* our volume, and (Fx, Fy, Fz) are along i, j, k. A sender that keeps
each A-scan contiguous (depth fastest, as OCT hardware writes it: i = depth, j = fast
scan, k = slow scan) names its axes with ``axes="ikj"``: the three letters are the IGTL
axes that become our Z, Y and X. The orientation and origin are not used: the force is
estimated in the volume's own frame.

Scalar types: ``uint8`` and ``uint16`` (scaled to [0, 1] by the type's maximum, as OCT
intensities are log-compressed), ``float32`` and ``float64`` (taken as they are), either
byte order. Signed integers, multi-component (vector) images and subvolumes are refused.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np

from hybridforce.grid import check_spacing
from hybridforce.stream.igtl.wire import IgtlMessage, MessageError
from hybridforce.stream.protocol import volume_to_float32

__all__ = ["ALLOWED_SCALAR_TYPES", "ImageVolume", "decode_image", "image_message",
           "check_axes"]

#: IGTL scalar type codes accepted in an IMAGE message.
ALLOWED_SCALAR_TYPES = {3: "uint8", 5: "uint16", 10: "float32", 11: "float64"}
_SCALAR_NAMES = {2: "int8", 3: "uint8", 4: "int16", 5: "uint16", 6: "int32", 7: "uint32",
                 10: "float32", 11: "float64"}
_IMAGE_HEADER = struct.Struct(">HBBBB")
_IMAGE_HEADER_BYTES = 72
_ARRAY_AXIS = {"k": 0, "j": 1, "i": 2}      # pyigtl's array is (k, j, i)
_MATRIX_COLUMN = {"i": 0, "j": 1, "k": 2}   # ijk_to_world columns


def check_axes(axes: str) -> str:
    """``axes`` if it is a permutation of ``"ijk"`` (the IGTL axes of our Z, Y, X)."""
    if not isinstance(axes, str) or sorted(axes) != ["i", "j", "k"]:
        raise ValueError(f"axes {axes!r}: expected the IGTL axes of Z, Y, X as a permutation "
                         "of 'ijk' (default 'kji')")
    return axes


class ImageVolume:
    """A received volume: ``volume`` (Z, Y, X) float32, ``spacing_mm`` (dz, dy, dx), the
    message's ``timestamp`` (s, 0.0 if unset), ``device`` name and ``metadata`` dict."""

    __slots__ = ("volume", "spacing_mm", "timestamp", "device", "metadata")

    def __init__(self, volume, spacing_mm, timestamp, device, metadata):
        self.volume = volume
        self.spacing_mm = spacing_mm
        self.timestamp = timestamp
        self.device = device
        self.metadata = metadata


def _check_image_header(message: IgtlMessage) -> None:
    """Refuse what pyigtl would misread: unknown or signed types, vector images."""
    body = message.body
    offset = 0
    if message.header["header_version"] > 1:
        if len(body) < 12:
            raise MessageError("IMAGE body shorter than its extended header")
        offset = struct.unpack_from(">H", body, 0)[0]
    if len(body) < offset + _IMAGE_HEADER_BYTES:
        raise MessageError(f"IMAGE body of {len(body)} bytes is shorter than its image header")
    _, components, scalar, endian, _ = _IMAGE_HEADER.unpack_from(body, offset)
    if scalar not in ALLOWED_SCALAR_TYPES:
        name = _SCALAR_NAMES.get(scalar, f"code {scalar}")
        raise MessageError(f"IMAGE scalar type {name} not accepted (accepted: "
                           f"{', '.join(ALLOWED_SCALAR_TYPES.values())})")
    if components != 1:
        raise MessageError(f"IMAGE of {components} components per voxel (expected 1)")
    if endian not in (1, 2):
        raise MessageError(f"IMAGE endianness code {endian} (expected 1 or 2)")


def _metadata(message: IgtlMessage, meta: dict) -> dict:
    """The keys hybridforce reads from v2 metadata: ``reference``, ``force_N``."""
    out = {}
    if "reference" in meta:
        value = str(meta["reference"]).strip().lower()
        if value not in ("1", "0", "true", "false", "yes", "no"):
            raise MessageError(f"IMAGE metadata 'reference' {meta['reference']!r} (expected "
                               "true or false)")
        out["reference"] = value in ("1", "true", "yes")
    if "force_N" in meta:
        try:
            force = json.loads(meta["force_N"])
            ok = (isinstance(force, list) and len(force) == 3
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                          and math.isfinite(v) for v in force))
        except (TypeError, ValueError, OverflowError, RecursionError):
            ok = False
        if not ok:
            shown = repr(meta["force_N"])
            shown = shown if len(shown) <= 80 else shown[:80] + "..."
            raise MessageError(f"IMAGE metadata 'force_N' {shown} (expected a JSON list of "
                               "three finite numbers, N)")
        out["force_N"] = np.asarray(force, dtype=np.float64)
    return out


def decode_image(message: IgtlMessage, axes: str = "kji") -> ImageVolume:
    """Unpack an IMAGE message (with pyigtl) into a (Z, Y, X) float32 volume.

    Raises
    ------
    MessageError
        Not an IMAGE, a scalar type outside :data:`ALLOWED_SCALAR_TYPES`, a vector image,
        a subvolume, a body whose size does not match the grid, a matrix without a finite
        positive spacing along every axis, or metadata keys of the wrong form.
    """
    from pyigtl import ImageMessage

    if message.type != "IMAGE":
        raise MessageError(f"expected an IMAGE message, got {message.type}")
    _check_image_header(message)
    image = ImageMessage()
    try:
        image.unpack(message.header, bytes(message.body))
    except Exception as exc:  # noqa: BLE001 - pyigtl raises many kinds on a bad body
        raise MessageError(f"malformed IMAGE from {message.device!r}: "
                           f"{type(exc).__name__}: {exc}") from None
    voxels = np.asarray(image.image)
    if voxels.ndim != 3:
        raise MessageError(f"IMAGE of shape {voxels.shape} (expected one component, 3 axes)")
    matrix = np.asarray(image.ijk_to_world_matrix, dtype=np.float64)
    try:
        steps = {a: float(np.linalg.norm(matrix[:3, c])) for a, c in _MATRIX_COLUMN.items()}
        spacing = check_spacing([steps[a] for a in axes], what="IMAGE voxel spacing")
    except ValueError as exc:
        raise MessageError(f"IMAGE from {message.device!r}: {exc}") from None
    volume = np.transpose(voxels, [_ARRAY_AXIS[a] for a in axes])
    return ImageVolume(volume_to_float32(volume), spacing, float(image.timestamp),
                       image.device_name, _metadata(message, image.metadata))


def image_message(volume, spacing_mm, *, t: float | None = None, device: str = "Image",
                  axes: str = "kji", reference: bool = False, force_N=None):
    """A pyigtl ``ImageMessage`` of a (Z, Y, X) volume, as a sender would build it.

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)
        uint8, uint16, float32 or float64.
    spacing_mm : (dz, dy, dx)
        Voxel spacing in mm, written as the lengths of the matrix columns.
    t : float, optional
        Timestamp in seconds (default: now).
    device : str
        Device name (at most 20 characters).
    axes : str
        The IGTL axes of Z, Y, X (see the module docstring).
    reference, force_N : optional
        Written as v2 metadata (``reference``: ``"true"``; ``force_N``: a JSON list, N).
    """
    from pyigtl import ImageMessage

    axes = check_axes(axes)
    volume = np.asarray(volume)
    volume = volume.astype(volume.dtype.newbyteorder("="), copy=False)  # pyigtl packs native
    spacing = check_spacing(spacing_mm)
    # our axis n is IGTL axis axes[n]; pyigtl wants the array as (k, j, i)
    voxels = np.ascontiguousarray(np.transpose(volume, np.argsort([_ARRAY_AXIS[a]
                                                                   for a in axes])))
    matrix = np.eye(4)
    for a, step in zip(axes, spacing):
        matrix[:3, _MATRIX_COLUMN[a]] *= step
    message = ImageMessage(voxels, ijk_to_world_matrix=matrix, timestamp=t,
                           device_name=device)
    if reference or force_N is not None:
        message.header_version = 2
        if reference:
            message.metadata["reference"] = "true"
        if force_N is not None:
            message.metadata["force_N"] = json.dumps(
                [float(v) for v in np.asarray(force_N).reshape(3)])
    return message
