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

The optional backends (pynrrd, tifffile) are imported on first use and fail with an install
hint (``pip install hybridforce[io]``).
"""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hybridforce.errors import HybridforceError, InputError, nearest_name
from hybridforce.grid import check_spacing

__all__ = ["READERS", "MissingBackendError", "register_reader", "reader_for", "read_volume",
           "to_unit_intensity", "volume_suffixes"]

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
    try:
        spacing = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{path}: {what} must be three numbers, got {values!r}") from None
    return check_spacing(spacing, what=f"{path}: {what}")


@register_reader(".npy")
def read_npy(path: Path):
    """Read a ``.npy`` array as ``(Z, Y, X)``; no spacing."""
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: not a readable .npy file ({exc})") from None
    return _as_volume(array, path), None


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
            array = archive[key]
            spacing = (_spacing(archive["spacing_mm"], path, "'spacing_mm'")
                       if "spacing_mm" in names else None)
    except (OSError, ValueError, EOFError) as exc:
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
