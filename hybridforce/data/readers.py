"""Volume readers: one function per file format, looked up by suffix.

Every reader returns ``(volume, spacing_mm)``: ``volume`` of shape ``(Z, Y, X)`` (Z the axial
beam direction, growing into the tissue), float32 intensities in [0, 1]; ``spacing_mm`` the
voxel size ``(dz, dy, dx)`` in millimetres, or None when the file does not carry it.

Axis order and intensity scaling per format:

``.npy``
    The array as stored, taken as ``(Z, Y, X)``.
``.npz``
    The array under ``data`` (else ``volume``, else the archive's only array), as
    ``(Z, Y, X)``; spacing from an optional ``spacing_mm`` entry of three floats.
``.nrrd``, ``.nhdr`` (pynrrd)
    Read in C order, so the NRRD's slowest axis is Z and its fastest X (a file written
    from a ``(Z, Y, X)`` C array by ``nrrd.write(..., index_order="C")``). Spacing from
    ``spacings`` or the norms of ``space directions``, in mm unless ``space units`` say
    ``um``/``µm``/``m``.
``.tif``, ``.tiff`` (tifffile)
    The page stack as tifffile returns it: pages along Z, each page ``(Y, X)``; no spacing
    (TIFF resolution tags are not reliable for OCT exports: pass the spacing explicitly).

Intensities: ``uint8`` is scaled by 1/255, other integer types by their type's maximum
(negative values clip to 0), floats are kept and clipped to [0, 1]; NaN or infinity is an
error. Leading singleton axes (a channel of one) are dropped.

Sizes: the data a ``.npy`` header (or a ``.npz`` member's) declares, shape x item size, is
checked against :data:`~hybridforce.limits.IMPORT_VOLUME_BYTES` and against the bytes the
file holds before anything is allocated, so a forged 128-byte header never asks for
gigabytes.

The optional backends (pynrrd, tifffile) are imported on first use and fail with an install
hint (``pip install hybridforce[io]``).
"""

from __future__ import annotations

import importlib
import logging
import math
import os
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hybridforce.errors import HybridforceError, InputError, nearest_name
from hybridforce.grid import check_spacing
from hybridforce.limits import IMPORT_VOLUME_BYTES, format_bytes

__all__ = ["READERS", "MissingBackendError", "register_reader", "reader_for", "read_volume",
           "to_unit_intensity", "volume_suffixes", "npy_header", "check_declared_npy",
           "npz_member"]

logger = logging.getLogger(__name__)

Reader = Callable[[Path], tuple[np.ndarray, tuple[float, float, float] | None]]

#: Reader functions by lower-case suffix (``".npy"``); see :func:`register_reader`.
READERS: dict[str, Reader] = {}


class MissingBackendError(HybridforceError, ImportError):
    """An optional dependency that a file format needs is not installed."""


def register_reader(*suffixes: str):
    """Decorator: register ``func(path) -> (volume, spacing_mm or None)`` for ``suffixes``."""

    def decorate(func: Reader) -> Reader:
        for suffix in suffixes:
            READERS[suffix.lower()] = func
        return func

    return decorate


def volume_suffixes() -> list[str]:
    """The suffixes that :func:`read_volume` can read, sorted."""
    return sorted(READERS)


def _backend(module: str, package: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingBackendError(
            f"reading this format needs the '{package}' package: "
            f"pip install {package}  (or: pip install hybridforce[io])") from None


def to_unit_intensity(array, *, what: str = "volume") -> np.ndarray:
    """Scale stored intensities to float32 in [0, 1] (see the module docstring).

    Parameters
    ----------
    array : ndarray
        Intensities of any integer, boolean or floating type.
    what : str
        Names the source in error messages (a file name).

    Returns
    -------
    ndarray, float32, same shape
    """
    array = np.asarray(array)
    if array.dtype == np.bool_:
        return array.astype(np.float32)
    if array.dtype == np.uint8:
        return array.astype(np.float32) * np.float32(1.0 / 255.0)
    if np.issubdtype(array.dtype, np.integer):
        top = float(np.iinfo(array.dtype).max)
        return np.clip(array.astype(np.float64) / top, 0.0, 1.0).astype(np.float32)
    if np.issubdtype(array.dtype, np.floating):
        volume = array.astype(np.float32)
        if not np.all(np.isfinite(volume)):
            raise InputError(f"{what}: intensities contain NaN or infinity")
        return np.clip(volume, 0.0, 1.0)
    raise InputError(f"{what}: intensities of type {array.dtype} cannot be read as a volume "
                     "(expected integers or floats)")


def _as_volume(array, path: Path) -> np.ndarray:
    array = np.asarray(array)
    while array.ndim > 3 and array.shape[0] == 1:
        array = array[0]
    if array.ndim != 3:
        raise InputError(f"{path}: expected a 3-D volume (Z, Y, X), got an array of shape "
                         f"{array.shape}")
    return to_unit_intensity(array, what=str(path))


def _spacing(values, path: Path, what: str):
    """A spacing entry of a file as ``(dz, dy, dx)`` mm; booleans and text are refused (a
    ``[True, True, True]`` would otherwise read as 1 mm)."""
    try:
        spacing = np.asarray(values)
        if spacing.dtype.kind not in "iuf":
            raise TypeError(spacing.dtype)
        spacing = spacing.astype(np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {what} must be three numbers, got {values!r}") from None
    return check_spacing(spacing, what=f"{path}: {what}")


def npy_header(fp) -> tuple[tuple[int, ...], np.dtype]:
    """``(shape, dtype)`` from the ``.npy`` header at the position of ``fp``, which is
    left at the first data byte; ValueError when it is not one."""
    version = np.lib.format.read_magic(fp)
    read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
            else np.lib.format.read_array_header_2_0)      # 2.0 and 3.0: 4-byte length
    shape, _, dtype = read(fp)
    return tuple(int(n) for n in shape), np.dtype(dtype)


def check_declared_npy(fp, available: int, subject: str) -> None:
    """Refuse a ``.npy`` stream whose header declares more data than the import volume
    limit allows, or than the ``available`` bytes that follow the header.

    Parameters
    ----------
    fp : binary file object
        Positioned at the start of the ``.npy`` data (its magic string).
    available : int
        Bytes of the stream from the start of ``fp``'s ``.npy`` data to its end.
    subject : str
        The file (and member) at fault; starts the message.

    Raises
    ------
    InputError
        The header is unreadable, declares more than
        :data:`~hybridforce.limits.IMPORT_VOLUME_BYTES`, or more than the stream holds.
    ValueError, EOFError
        From numpy, on a header it cannot parse (the callers turn them into InputError).
    """
    start = fp.tell()
    shape, dtype = npy_header(fp)
    declared = math.prod(shape) * dtype.itemsize
    sizes = " x ".join(str(n) for n in (*shape, dtype.itemsize))
    IMPORT_VOLUME_BYTES.check(declared, f"{subject}: header {sizes} B")
    holds = available - (fp.tell() - start)
    if declared > holds:
        raise InputError(f"{subject}: header {sizes} B declares {format_bytes(declared)} of "
                         f"data, the file holds {format_bytes(holds)}; it is truncated or "
                         "damaged")


@register_reader(".npy")
def read_npy(path: Path):
    """Read a ``.npy`` array as ``(Z, Y, X)``; no spacing."""
    try:
        with open(path, "rb") as fp:
            check_declared_npy(fp, os.fstat(fp.fileno()).st_size, str(path))
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable .npy file ({exc})") from None
    return _as_volume(array, path), None


def npz_member(archive, name: str, path: Path) -> np.ndarray:
    """``archive[name]`` of an open ``np.load`` archive, after checking what the member
    declares: its uncompressed size (a zip bomb's few bytes can claim gigabytes) and its
    ``.npy`` header, against :data:`~hybridforce.limits.IMPORT_VOLUME_BYTES`.

    Raises
    ------
    InputError
        A declared size over the limit, or a header that declares more than the member.
    """
    member = f"{name}.npy"
    if member in archive.zip.namelist():
        info = archive.zip.getinfo(member)
        IMPORT_VOLUME_BYTES.check(info.file_size, f"{path}: {member} (uncompressed, as the "
                                  "archive declares it)")
        with archive.zip.open(member) as fp:
            check_declared_npy(fp, info.file_size, f"{path}: {member}")
    return archive[name]


@register_reader(".npz")
def read_npz(path: Path):
    """Read the ``data`` (or ``volume``, or only) array of a ``.npz`` archive."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            names = list(archive.files)
            key = next((k for k in ("data", "volume") if k in names), None)
            if key is None and len(names) == 1:
                key = names[0]
            if key is None:
                raise InputError(f"{path}: no 'data' or 'volume' array among {names}")
            array = npz_member(archive, key, path)
            spacing = (_spacing(npz_member(archive, "spacing_mm", path), path,
                                "'spacing_mm'") if "spacing_mm" in names else None)
    except (OSError, ValueError, EOFError, AttributeError, zipfile.BadZipFile,
            zlib.error) as exc:        # AttributeError: a .npy renamed .npz is no archive
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable .npz archive ({exc})") from None
    return _as_volume(array, path), spacing


_LENGTH_UNITS_MM = {"mm": 1.0, "um": 1e-3, "µm": 1e-3, "micron": 1e-3, "m": 1e3, "cm": 10.0}


@register_reader(".nrrd", ".nhdr")
def read_nrrd(path: Path):
    """Read an NRRD volume in C order (slowest axis Z); spacing from its header."""
    nrrd = _backend("nrrd", "pynrrd")
    try:
        array, header = nrrd.read(str(path), index_order="C")
    except Exception as exc:  # pynrrd raises its own NRRDError and OSError
        raise InputError(f"{path}: not a readable NRRD file ({exc})") from None
    spacing = None
    if "spacings" in header:
        spacing = np.asarray(header["spacings"], dtype=np.float64)[::-1]
    elif "space directions" in header:
        directions = np.asarray(
            [np.full(3, np.nan) if d is None else d for d in header["space directions"]],
            dtype=np.float64)
        spacing = np.linalg.norm(directions, axis=1)[::-1]
    if spacing is not None:
        units = header.get("space units") or header.get("units") or []
        scale = 1.0
        if len(units):
            unit = str(units[0]).strip().lower()
            scale = _LENGTH_UNITS_MM.get(unit, 1.0)
            if unit not in _LENGTH_UNITS_MM:
                logger.warning("%s: unknown length unit %r, taking millimetres", path, unit)
        spacing = (_spacing(spacing * scale, path, "NRRD spacing")
                   if np.all(np.isfinite(spacing)) else None)
    return _as_volume(array, path), spacing


@register_reader(".tif", ".tiff")
def read_tiff(path: Path):
    """Read a TIFF page stack as ``(Z, Y, X)`` (pages along Z); no spacing."""
    tifffile = _backend("tifffile", "tifffile")
    try:
        array = tifffile.imread(str(path))
    except Exception as exc:  # tifffile raises TiffFileError, ValueError, OSError
        raise InputError(f"{path}: not a readable TIFF file ({exc})") from None
    return _as_volume(array, path), None


def reader_for(path: str | os.PathLike) -> Reader:
    """The registered reader of ``path``'s suffix; InputError with suggestions otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix not in READERS:
        hint = nearest_name(suffix, READERS)
        raise InputError(f"{path}: unknown volume file type {suffix or '(no suffix)'!r}"
                         + (f"; did you mean {hint!r}?" if hint else "")
                         + f" (readable: {', '.join(volume_suffixes())})")
    return READERS[suffix]


def read_volume(path: str | os.PathLike):
    """Read one volume file.

    Parameters
    ----------
    path : str or Path
        A file with a registered suffix (see :func:`volume_suffixes`).

    Returns
    -------
    volume : ndarray of shape (Z, Y, X), float32
        Intensities in [0, 1].
    spacing_mm : tuple of 3 float or None
        ``(dz, dy, dx)`` in mm when the file carries it.

    Raises
    ------
    InputError
        Missing file, unknown suffix, unreadable content or not a 3-D volume.
    MissingBackendError
        The format's optional dependency is not installed.
    """
    path = Path(path)
    reader = reader_for(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    return reader(path)
