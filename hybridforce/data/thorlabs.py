"""Thorlabs ``.oct`` files (ThorImage OCT / SpectralRadar): a ZIP archive of a header and data.

The archive holds ``Header.xml`` and the processed intensity ``data/Intensity.data``. What is
read from the header (root element ``<Ocity>``)::

    <Ocity>
      <Acquisition><RefractiveIndex>1.0</RefractiveIndex></Acquisition>      (optional)
      <Image><SizeReal><SizeZ>2.66</SizeZ><SizeX>10</SizeX><SizeY>10</SizeY></SizeReal>
      </Image>                                                             (optional, mm)
      <DataFiles>
        <DataFile Type="Real" SizeZ="512" SizeX="128" SizeY="128" BytesPerPixel="4"
                  RangeZ="2.66" RangeX="10" RangeY="10">data\\Intensity.data</DataFile>
      </DataFiles>
    </Ocity>

- The ``DataFile`` element whose text names ``Intensity.data`` (either path separator).
- Element type from ``Type`` and ``BytesPerPixel``: ``Real`` with 4 or 8 bytes is float32 /
  float64 intensity in dB; ``Raw`` with 1, 2 or 4 bytes is unsigned integer intensity
  (already display-scaled). Little-endian.
- Shape from ``SizeZ``, ``SizeX``, ``SizeY`` (pixels). The file is a sequence of ``SizeY``
  B-scans of ``SizeX`` A-scans of ``SizeZ`` samples (Z fastest), i.e. a C array
  ``(SizeY, SizeX, SizeZ)``, returned transposed to the project's ``(Z, Y, X)``.
- Spacing from ``RangeZ/X/Y`` (mm, the extent of each axis; else ``Image/SizeReal``)
  divided by the pixel counts. ThorImage shows depth divided by the refractive index it was
  set to; the axial spacing is multiplied back by ``RefractiveIndex`` to give optical path
  length per voxel, the project's convention.
"""

from __future__ import annotations

import logging
import os
import zipfile
import zlib
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

from hybridforce.errors import InputError
from hybridforce.grid import check_spacing
from hybridforce.limits import IMPORT_HEADER_BYTES, IMPORT_VOLUME_BYTES

__all__ = ["ThorlabsVolume", "read_thorlabs_oct", "db_to_unit", "db_window"]

logger = logging.getLogger(__name__)

_ELEMENT_TYPES = {("real", 4): "<f4", ("real", 8): "<f8",
                  ("raw", 1): "u1", ("raw", 2): "<u2", ("raw", 4): "<u4"}


class ThorlabsVolume:
    """The intensity volume of one ``.oct`` file.

    Attributes
    ----------
    data : ndarray of shape (Z, Y, X)
        Intensity as stored: dB (float) for ``Type="Real"``, counts for ``Type="Raw"``.
    spacing_mm : tuple of 3 float or None
        ``(dz, dy, dx)``, dz in optical path length.
    is_db : bool
        Whether ``data`` is in decibels.
    header : dict
        The attributes of the intensity ``DataFile`` element.
    """

    def __init__(self, data, spacing_mm, is_db, header):
        self.data = data
        self.spacing_mm = spacing_mm
        self.is_db = is_db
        self.header = header


def _float(text, what: str, path: Path) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        raise InputError(f"{path}: Header.xml {what} = {text!r} is not a number") from None


def _read_member(archive: zipfile.ZipFile, name: str, limit, path: Path) -> bytes:
    """One archive member, its declared uncompressed size checked against ``limit`` first
    (a few bytes of a ZIP can declare gigabytes: zipfile reads what a member declares)."""
    info = archive.getinfo(name)
    limit.check(info.file_size, f"{path}: {name} (uncompressed, as the archive declares it)")
    try:
        return archive.read(info)
    except (zipfile.BadZipFile, NotImplementedError, EOFError, OSError, zlib.error) as exc:
        raise InputError(f"{path}: cannot read {name} from the archive ({exc}); the file is "
                         "damaged or uses a ZIP compression this reader lacks") from None


def _size(attrs: dict, key: str, path: Path) -> int:
    text = attrs.get(key)
    try:
        value = int(str(text).strip())
    except ValueError:
        raise InputError(f"{path}: Header.xml DataFile needs integer SizeZ, SizeX and "
                         f"SizeY attributes, got {attrs}") from None
    if value < 1:
        raise InputError(f"{path}: Header.xml DataFile {key}={text!r} must be a positive "
                         "number of pixels")
    return value


def read_thorlabs_oct(path: str | os.PathLike, *, spacing: bool = True) -> ThorlabsVolume:
    """Read the intensity volume of a Thorlabs ``.oct`` archive (see the module docstring).

    Parameters
    ----------
    path : str or Path
    spacing : bool
        Read the voxel spacing from the header (False: ``spacing_mm`` is None, for a caller
        that is given the spacing).

    Raises
    ------
    InputError
        Not a ZIP archive, no ``Header.xml``, no intensity entry in it, an unknown element
        type, sizes that are not positive, a member whose declared size is above
        :data:`~hybridforce.limits.IMPORT_VOLUME_BYTES` (or
        :data:`~hybridforce.limits.IMPORT_HEADER_BYTES` for the header), a data file whose
        size disagrees with the header, a damaged member, or (with ``spacing``) ranges or a
        refractive index that give no finite positive spacing.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError):
        raise InputError(f"{path}: not a Thorlabs .oct file (not a ZIP archive)") from None
    with archive:
        names = {name.replace("\\", "/"): name for name in archive.namelist()}
        header_name = next((n for n in names if n.lower() == "header.xml"), None)
        if header_name is None:
            raise InputError(f"{path}: a .oct archive without Header.xml (entries: "
                             f"{', '.join(sorted(names)[:6]) or 'none'})")
        try:
            root = ElementTree.fromstring(_read_member(archive, names[header_name],
                                                       IMPORT_HEADER_BYTES, path))
        except ElementTree.ParseError as exc:
            raise InputError(f"{path}: Header.xml is not valid XML ({exc})") from None
        node = next((d for d in root.iter("DataFile")
                     if (d.text or "").replace("\\", "/").strip().endswith("Intensity.data")),
                    None)
        if node is None:
            raise InputError(f"{path}: Header.xml has no DataFile element for Intensity.data")
        entry = node.text.replace("\\", "/").strip()
        if entry not in names:
            raise InputError(f"{path}: Header.xml names {entry!r}, which the archive lacks")
        attrs = dict(node.attrib)
        kind = attrs.get("Type", "Real").strip().lower()
        nbytes = _float(attrs.get("BytesPerPixel", 4), "BytesPerPixel", path)
        nbytes = int(nbytes) if np.isfinite(nbytes) and nbytes == int(nbytes) else nbytes
        if (kind, nbytes) not in _ELEMENT_TYPES:
            raise InputError(f"{path}: Header.xml DataFile Type={attrs.get('Type')!r} with "
                             f"BytesPerPixel={nbytes} is not a supported element type "
                             "(Real 4/8 or Raw 1/2/4)")
        dtype = np.dtype(_ELEMENT_TYPES[kind, nbytes])
        sizes = [_size(attrs, k, path) for k in ("SizeZ", "SizeX", "SizeY")]
        nz, nx, ny = sizes
        declared = archive.getinfo(names[entry]).file_size
        IMPORT_VOLUME_BYTES.check(declared, f"{path}: {entry} (uncompressed, as the archive "
                                  "declares it)")
        expected = nz * nx * ny * dtype.itemsize
        IMPORT_VOLUME_BYTES.check(expected, f"{path}: Header.xml DataFile {nz} x {nx} x {ny} "
                                  f"x {dtype.itemsize} B")
        if declared != expected:
            raise InputError(f"{path}: {entry} holds {declared} bytes, the header's "
                             f"{nz} x {nx} x {ny} x {dtype.itemsize} B needs {expected}")
        spacing_mm = _spacing(root, attrs, sizes, path) if spacing else None
        raw = _read_member(archive, names[entry], IMPORT_VOLUME_BYTES, path)
    if len(raw) != expected:             # zipfile checks the CRC; this cannot happen quietly
        raise InputError(f"{path}: {entry} holds {len(raw)} bytes, the header's "
                         f"{nz} x {nx} x {ny} x {dtype.itemsize} B needs {expected}")
    data = np.frombuffer(raw, dtype=dtype).reshape(ny, nx, nz).transpose(2, 0, 1)
    return ThorlabsVolume(np.ascontiguousarray(data), spacing_mm, kind == "real", attrs)


def _spacing(root, attrs, sizes, path):
    nz, nx, ny = sizes
    ranges = [attrs.get(k) for k in ("RangeZ", "RangeX", "RangeY")]
    if any(r is None for r in ranges):
        real = root.find("Image/SizeReal")
        ranges = ([None] * 3 if real is None else
                  [real.findtext(k) for k in ("SizeZ", "SizeX", "SizeY")])
    if any(r is None for r in ranges):
        return None
    rz, rx, ry = (_float(r, "range", path) for r in ranges)
    index = root.findtext("Acquisition/RefractiveIndex")
    n = _float(index, "RefractiveIndex", path) if index is not None else 1.0
    given = {"RangeZ": rz, "RangeY": ry, "RangeX": rx, "RefractiveIndex": n}
    bad = [f"{k}={v:g}" for k, v in given.items() if not (np.isfinite(v) and v > 0)]
    spacing = (rz * n / nz, ry / ny, rx / nx)
    if not bad and all(np.isfinite(d) and d > 0 for d in spacing):
        return check_spacing(spacing, what=f"{path}: Header.xml spacing")
    detail = ", ".join(bad) or "spacing " + " x ".join(f"{d:g}" for d in spacing) + " mm"
    raise InputError(f"{path}: Header.xml gives no usable voxel spacing ({detail}; ranges and "
                     "the refractive index must be finite and positive); pass --spacing DZ DY "
                     "DX (mm)")


def db_window(reference_db: np.ndarray, dynamic_range_db: float = 60.0, *,
              what: str = "the reference volume"):
    """A display window ``(low, high)`` in dB taken from a reference volume.

    ``high`` is the 99.9th percentile of the reference (robust to a few saturated voxels),
    ``low = high - dynamic_range_db``, the 40–60 dB display range of OCT systems. Using one
    window for every volume of a dataset keeps intensities comparable between them.
    """
    finite = np.asarray(reference_db)[np.isfinite(reference_db)]
    if not finite.size:
        raise InputError(f"{what}: no finite dB value to set the display window from (all "
                         "NaN or infinite)")
    high = float(np.percentile(finite, 99.9))
    return high - float(dynamic_range_db), high


def db_to_unit(volume_db: np.ndarray, window) -> np.ndarray:
    """Map dB intensities linearly from ``window = (low, high)`` to float32 [0, 1]."""
    low, high = window
    scaled = (np.asarray(volume_db, dtype=np.float32) - np.float32(low)) / np.float32(high - low)
    return np.clip(np.nan_to_num(scaled, nan=0.0), 0.0, 1.0)
