"""The dataset file's format: its layout, the per-sample fields, filters and encoding.

Layout of a file (``format = "hybridforce-dataset"``, ``format_version = 1``)::

    /                     attrs: format, format_version, complete, shape (Z, Y, X),
                          spacing_mm (dz, dy, dx), volume_dtype, source, config (JSON),
                          created, uid, n_samples, n_references
    /references           (M, Z, Y, X) float16 or uint8, intensities in [0, 1]
    /deformed             (N, Z, Y, X) same dtype
    /displacement         (N, 3, Z, Y, X) float16, voxels, optional (uz, uy, ux)
    /samples/reference_index  (N,) int64   row of /references the sample pairs with
    /samples/force            (N, 3) float64  sensor label (Fx, Fy, Fz), newtons
    /samples/force_clean      (N, 3) float64  noise-free force, newtons (NaN if unknown)
    /samples/pose             (N, 4) float64  simulated tool θx, θy, θz (degrees), depth d (mm)
    /samples/subject          (N,) int64   subject id (0 when there is one)
    /samples/roi              (N,) int64   region of interest id (one per reference)
    /samples/sequence         (N,) int64   sequence id, -1 for independent pairs
    /samples/time_s           (N,) float64 acquisition time (s), NaN for pairs
    /samples/written          (N,) bool    which rows are filled (resumable writing)
    /samples/targets          (N, K) float64  optional named targets, attrs ``names`` and
                          ``units`` (JSON lists of K strings), NaN where unknown; without it
                          the targets are the force columns (``fx_N, fy_N, fz_N`` in N)
    /samples/extra/<name>     (N, ...) float64  optional per-sample values of an importer,
                          NaN where unknown
    /samples/name             (N,) str     optional source file of each deformed volume
    /reference_names          (M,) str     optional source file of each reference volume

Volumes (and the displacement) are chunked one sample per chunk and compressed with a
lossless HDF5 filter (:data:`COMPRESSIONS`; Zstandard from ``hdf5plugin`` by default, the
attribute ``compression`` names it), each chunk followed by its Fletcher-32 checksum; files
written before compression or checksums existed, and files written with
``compression="none"``, are read the same way.
"""

from __future__ import annotations

import numpy as np

from hybridforce.errors import InputError

__all__ = ["FORMAT", "FORMAT_VERSION", "FORCE_TARGET_NAMES", "FORCE_TARGET_UNITS",
           "FORCE_COLUMNS", "POSE_COLUMNS", "COMPRESSIONS"]

FORMAT = "hybridforce-dataset"


FORMAT_VERSION = 1


_SAMPLE_FIELDS = {
    "reference_index": ((), np.int64, -1),
    "force": ((3,), np.float64, np.nan),
    "force_clean": ((3,), np.float64, np.nan),
    "pose": ((4,), np.float64, np.nan),
    "subject": ((), np.int64, 0),
    "roi": ((), np.int64, 0),
    "sequence": ((), np.int64, -1),
    "time_s": ((), np.float64, np.nan),
}


#: Names and units of the targets of a dataset without ``/samples/targets``: its forces.
FORCE_TARGET_NAMES = ("fx_N", "fy_N", "fz_N")

FORCE_TARGET_UNITS = ("N", "N", "N")


#: Column names of ``/samples/force`` and ``/samples/force_clean``, and of
#: ``/samples/pose``, as messages name them.
FORCE_COLUMNS = ("fx", "fy", "fz")

POSE_COLUMNS = ("theta_x", "theta_y", "theta_z", "depth")


#: What each node of a dataset file must be: an HDF5 dataset (an array) or a group; the
#: optional ones are checked when present.
_DATASET_NODES = ("references", "deformed", "displacement", "reference_names",
                  *(f"samples/{name}" for name in _SAMPLE_FIELDS), "samples/targets",
                  "samples/name")

_GROUP_NODES = ("samples", "samples/extra")


#: Lossless filters for the volumes, by the name :class:`DatasetWriter` takes. Measured on
#: the 1,000 real needle volumes (uint8, 512 x 64 x 64, mostly background): Zstandard level
#: 3 stores them 77x smaller and reads a volume as fast as uncompressed (2.4 vs 2.6 ms);
#: gzip level 1 gives 50x but reads 1.9x slower, lzf 35x and 3.2x slower. Simulated speckle
#: (float16) compresses about 1.5x with the byte shuffle, which only multi-byte types get.
COMPRESSIONS = ("zstd", "gzip", "lzf", "none")

_ZSTD_LEVEL = 3


_GZIP_LEVEL = 1


def _h5py():
    import h5py

    try:                  # registers the Zstandard filter with HDF5 (reading and writing)
        import hdf5plugin  # noqa: F401
    except ImportError:   # pragma: no cover - a dependency; uncompressed files still read
        pass
    return h5py


def _filters_available(dataset) -> bool:
    """Whether HDF5 can apply every filter of ``dataset``'s pipeline here (a missing plugin
    is a reason a chunk cannot be read; with every filter there, the chunk is damaged)."""
    h5py = _h5py()
    plist = dataset.id.get_create_plist()
    return all(h5py.h5z.filter_avail(plist.get_filter(k)[0])
               for k in range(plist.get_nfilters()))


def _filter_options(compression: str, dtype: np.dtype) -> dict:
    """Keyword arguments of ``h5py.create_dataset`` for a lossless filter, followed by the
    Fletcher-32 checksum of every stored chunk.

    HDF5 applies the checksum last, to the bytes as stored (compressed), and verifies it on
    every read: a chunk altered after it was written fails to read instead of decoding to
    other voxels. Fletcher-32 sums 16-bit words modulo 65535, so a change of one byte (which
    moves one word by 1..255 or by 256..65280) always changes the checksum.
    """
    shuffle = np.dtype(dtype).itemsize > 1
    if compression == "zstd":
        try:
            import hdf5plugin
        except ImportError:
            raise InputError("compression 'zstd' needs the hdf5plugin package: pip install "
                             "hdf5plugin (or choose compression 'gzip')") from None
        return {"shuffle": shuffle, **hdf5plugin.Zstd(clevel=_ZSTD_LEVEL), "fletcher32": True}
    if compression == "gzip":
        return {"shuffle": shuffle, "compression": "gzip", "compression_opts": _GZIP_LEVEL,
                "fletcher32": True}
    if compression == "lzf":
        return {"shuffle": shuffle, "compression": "lzf", "fletcher32": True}
    return {"fletcher32": True}


def _encode(volume: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Intensities in [0, 1] to the storage type; uint8 input to uint8 storage is kept as is
    (its value / 255 is the intensity), bit for bit."""
    if dtype == np.uint8 and getattr(volume, "dtype", None) == np.uint8:
        return np.asarray(volume)
    volume = np.asarray(volume, dtype=np.float32)
    if dtype == np.uint8:
        return np.round(np.clip(volume, 0.0, 1.0) * 255.0).astype(np.uint8)
    return volume.astype(dtype)


def _decode(stored: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Stored volume to float32 intensities, written into ``out`` when given."""
    if out is None:
        out = np.empty(stored.shape, dtype=np.float32)
    if stored.dtype == np.uint8:
        np.multiply(stored, np.float32(1.0 / 255.0), out=out, casting="unsafe")
    else:
        out[...] = stored
    return out


def _compression_of(dataset) -> str:
    """The :data:`COMPRESSIONS` name of an HDF5 dataset's filter (or the filter's id)."""
    filters = dataset.id.get_create_plist()
    ids = [filters.get_filter(k)[0] for k in range(filters.get_nfilters())]
    names = {1: "gzip", 32000: "lzf", 32015: "zstd"}
    found = [names.get(i, f"filter {i}") for i in ids if i not in (2, 3)]  # shuffle, Fletcher-32
    return found[0] if found else "none"


def _dtype_name(dtype: np.dtype) -> str:
    """``string`` for the text types HDF5 stores (fixed or variable length), else the name."""
    if dtype.kind in "SUO":
        return "string"
    return dtype.name


#: Units a target name may end in (``fx_N``, ``tz_mm``): the name's unit must be the
#: stored one, or the values would be scored in the wrong unit (mN read as N: 1000x off).
_NAMED_UNITS = ("N", "mN", "uN", "kN", "mm", "um", "m", "cm", "deg", "rad")


def _name_unit_problem(names, units) -> str | None:
    """The first target whose name ends in another unit than it is stored in, or None."""
    for name, unit in zip(names, units):
        suffix = name.rsplit("_", 1)[1] if "_" in name else None
        if suffix in _NAMED_UNITS and suffix != unit:
            return (f"target {name!r} is stored in {unit!r}: its name says {suffix!r}; the "
                    "values would be scored in the wrong unit")
    return None


def _check_target_labels(names, units, n_columns=None) -> tuple[tuple[str, ...], ...]:
    names = tuple(str(n) for n in names)
    units = tuple(str(u) for u in units)
    if not names or len(names) != len(units) or len(set(names)) != len(names):
        raise InputError(f"targets need one unit per name and distinct names, got names "
                         f"{list(names)} and units {list(units)}")
    if n_columns is not None and n_columns != len(names):
        raise InputError(f"{n_columns} target values for {len(names)} target names")
    problem = _name_unit_problem(names, units)
    if problem:
        raise InputError(problem)
    return names, units
