"""The HDF5 dataset container: one file per data set, read lazily.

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
attribute ``compression`` names it); files written before compression existed, and files
written with ``compression="none"``, are read the same way.

A file is written as ``PATH.partial`` and renamed to ``PATH`` only when every sample is
written, so a killed run never leaves a file that reads as complete; ``DatasetWriter``
with ``resume=True`` continues a ``.partial`` file whose configuration matches. The
``written`` flags of a batch of samples reach the file only after the batch's data were
flushed, so a resumed run never trusts a sample that a kill lost.
"""

from __future__ import annotations

import json
import logging
import math
import os
import stat
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from hybridforce.atomic import check_replaceable
from hybridforce.errors import InputError
from hybridforce.grid import check_spacing
from hybridforce.locking import FileLock, holder_text

__all__ = ["Pair", "Dataset", "PairArray", "DatasetWriter", "load_dataset",
           "check_output_path", "DamagedDatasetError", "FORMAT", "FORMAT_VERSION",
           "COMPRESSIONS",
           "FORCE_TARGET_NAMES", "FORCE_TARGET_UNITS"]

logger = logging.getLogger(__name__)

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


@dataclass
class Pair:
    """One sample: a reference volume, a deformed volume and the force between them.

    Attributes
    ----------
    reference, deformed : ndarray of shape (Z, Y, X), float32
        Log-compressed intensities in [0, 1].
    force : ndarray of shape (3,)
        Sensor label (Fx, Fy, Fz) in newtons.
    meta : dict
        ``index``, ``reference_index``, ``subject``, ``roi``, ``sequence``, ``time_s``,
        ``pose`` (θx, θy, θz in degrees, d in mm) and ``force_clean`` (N).
    displacement : ndarray of shape (3, Z, Y, X) or None
        Ground-truth apparent displacement (uz, uy, ux) in voxels, when stored.
    """

    reference: np.ndarray
    deformed: np.ndarray
    force: np.ndarray
    meta: dict = field(default_factory=dict)
    displacement: np.ndarray | None = None


class Dataset:
    """A lazy, read-only view of a dataset file (see the module docstring for the layout).

    Safe to pass to worker processes: the HDF5 handle is opened on first use in each
    process. Arrays of per-sample metadata (``forces``, ``subjects`` ...) are read once.

    Parameters
    ----------
    path : str or Path
        A complete dataset file.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._file = None
        self._pid = None
        f = self._open()
        try:
            self.shape = _shape_attr(f.attrs["shape"])
            self.spacing_mm = _spacing_attr(f.attrs["spacing_mm"])
            self.config = json.loads(f.attrs.get("config", "{}"))
            self.source = str(f.attrs.get("source", ""))
            self.uid = str(f.attrs.get("uid", ""))
            self.created = str(f.attrs.get("created", ""))
            self.volume_dtype = str(f.attrs.get("volume_dtype", f["deformed"].dtype.name))
            self.has_displacement = "displacement" in f
            g = f["samples"]
            self._samples = {name: g[name][()] for name in _SAMPLE_FIELDS}
            self.extra = ({name: g["extra"][name][()] for name in g["extra"]}
                          if "extra" in g else {})
            self._targets = _read_targets(g)
            self.compression = _compression_of(f["deformed"])
            self.n_references = int(f["references"].shape[0])
            self.names = _strings(g["name"]) if "name" in g else None
            self.reference_names = (_strings(f["reference_names"]) if "reference_names" in f
                                    else None)
            stored_shape = tuple(int(s) for s in f["deformed"].shape[1:])
            problem = (f"volume shape {stored_shape} != attribute shape {self.shape}"
                       if stored_shape != self.shape else self._layout_problem(f))
        except (KeyError, ValueError, TypeError, OSError) as exc:
            self.close()
            raise InputError(f"{self.path}: damaged hybridforce dataset ({exc})") from None
        if problem:
            self.close()
            raise InputError(f"{self.path}: damaged hybridforce dataset ({problem})")

    def _layout_problem(self, f) -> str | None:
        """What makes the file's arrays disagree with each other, or None: every read
        after opening trusts that they agree (a wrong reference index would pair a sample
        with another volume, or fail deep inside a study)."""
        if len(self.spacing_mm) != 3 or not all(math.isfinite(d) and d > 0
                                                 for d in self.spacing_mm):
            return f"spacing_mm {self.spacing_mm} is not three finite positive numbers"
        try:
            check_spacing(self.spacing_mm)
        except InputError as exc:                # outside the physical range
            return str(exc)
        n = int(f["deformed"].shape[0])
        for key in ("references", "deformed", "displacement"):
            if key in f and f[key].dtype.kind not in "fiub":
                return (f"/{key} holds {_dtype_name(f[key].dtype)} values, not numbers "
                        "(volumes are float16 or uint8 intensities)")
        problem = _count_and_dtype_problem(f, n, self.n_references)
        if problem:
            return problem
        if tuple(f["references"].shape[1:]) != self.shape:
            return (f"/references have volume shape {tuple(f['references'].shape[1:])}, "
                    f"not {self.shape}")
        arrays = {f"/samples/{name}": (value, _SAMPLE_FIELDS[name][0])
                  for name, value in self._samples.items()}
        arrays.update({f"/samples/extra/{name}": (value, None)
                       for name, value in self.extra.items()})
        if self._targets is not None:
            arrays["/samples/targets"] = (self._targets[0], None)
        for key, (value, tail) in arrays.items():
            value = np.asarray(value)
            if value.dtype.kind not in "fiub":
                return (f"{key} holds {_dtype_name(value.dtype)} values, not numbers")
            if value.ndim < 1 or value.shape[0] != n:
                return (f"{key} has {value.shape[0] if value.ndim else 0} rows for the {n} "
                        "samples of /deformed")
            if tail is not None and tuple(value.shape[1:]) != tail:
                return f"{key} has shape {value.shape}, expected {(n, *tail)}"
        columns = {"/samples/force": FORCE_COLUMNS, "/samples/force_clean": FORCE_COLUMNS,
                   "/samples/pose": POSE_COLUMNS, "/samples/targets": self.target_names}
        for key, (value, _) in arrays.items():
            problem = _infinite_problem(key, np.asarray(value), columns.get(key))
            if problem:
                return problem
        if self.names is not None and len(self.names) != n:
            return f"/samples/name has {len(self.names)} rows for the {n} samples of /deformed"
        if self.reference_names is not None and len(self.reference_names) != self.n_references:
            return (f"/reference_names has {len(self.reference_names)} rows for the "
                    f"{self.n_references} references")
        index = self._samples["reference_index"]
        if index.dtype.kind not in "iu" and not np.all(index == np.round(index)):
            return "/samples/reference_index holds values that are not whole numbers"
        outside = np.flatnonzero((index < 0) | (index >= self.n_references))
        if outside.size:
            i = int(outside[0])
            return (f"/samples/reference_index has {outside.size} value(s) outside [0, "
                    f"{self.n_references}), the references stored (sample {i}: "
                    f"{index[i]:g})")
        self._samples["reference_index"] = index.astype(np.int64, copy=False)
        return None

    # -- file handle -------------------------------------------------------------------
    def _open(self):
        if self._file is None or self._pid != os.getpid():
            self._file = _open_checked(self.path)
            self._pid = os.getpid()
        return self._file

    def close(self) -> None:
        """Close the HDF5 handle (it reopens on next access)."""
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_file"] = None
        state["_pid"] = None
        return state

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- per-sample metadata -------------------------------------------------------------
    def __len__(self) -> int:
        return int(self._samples["force"].shape[0])

    @property
    def forces(self) -> np.ndarray:
        """ndarray of shape (n, 3): sensor labels (Fx, Fy, Fz) in newtons."""
        return self._samples["force"]

    @property
    def forces_clean(self) -> np.ndarray:
        """ndarray of shape (n, 3): noise-free forces in newtons (NaN when unknown)."""
        return self._samples["force_clean"]

    @property
    def reference_index(self) -> np.ndarray:
        """ndarray of shape (n,): the reference volume each sample pairs with."""
        return self._samples["reference_index"]

    @property
    def subjects(self) -> np.ndarray:
        """ndarray of shape (n,): subject id of each sample."""
        return self._samples["subject"]

    @property
    def rois(self) -> np.ndarray:
        """ndarray of shape (n,): region-of-interest id of each sample."""
        return self._samples["roi"]

    @property
    def sequences(self) -> np.ndarray:
        """ndarray of shape (n,): sequence id of each sample, -1 for independent pairs."""
        return self._samples["sequence"]

    @property
    def times_s(self) -> np.ndarray:
        """ndarray of shape (n,): acquisition time in seconds (NaN for independent pairs)."""
        return self._samples["time_s"]

    @property
    def poses(self) -> np.ndarray:
        """ndarray of shape (n, 4): simulated tool θx, θy, θz (degrees), depth d (mm)."""
        return self._samples["pose"]

    @property
    def targets(self) -> np.ndarray:
        """ndarray of shape (n, k): the named targets (NaN where unknown).

        ``/samples/targets`` when the file has it, else the force columns (Fx, Fy, Fz, N).
        """
        return self.forces if self._targets is None else self._targets[0]

    @property
    def target_names(self) -> tuple[str, ...]:
        """Names of the columns of :attr:`targets` (``fx_N, fy_N, fz_N`` for forces)."""
        return FORCE_TARGET_NAMES if self._targets is None else self._targets[1]

    @property
    def target_units(self) -> tuple[str, ...]:
        """Units of the columns of :attr:`targets` (``N`` for forces)."""
        return FORCE_TARGET_UNITS if self._targets is None else self._targets[2]

    def volume_storage(self) -> dict[str, Any]:
        """How the volumes are stored: ``compression`` (a :data:`COMPRESSIONS` name, or the
        HDF5 filter's), ``stored_bytes`` and ``raw_bytes`` of the reference, deformed and
        displacement arrays, and their ``ratio`` (raw / stored; 1 uncompressed)."""
        f = self._open()
        stored = raw = 0
        for key in ("references", "deformed", "displacement"):
            if key in f:
                stored += int(f[key].id.get_storage_size())
                raw += int(f[key].size) * f[key].dtype.itemsize
        return {"compression": self.compression, "stored_bytes": stored, "raw_bytes": raw,
                "ratio": raw / stored if stored else 1.0}

    @property
    def fingerprint(self) -> str:
        """A string that identifies this file's content, for cache keys."""
        return f"{self.uid}-{len(self)}"

    # -- volumes -----------------------------------------------------------------------
    def _read_volume(self, key: str, i: int) -> np.ndarray:
        try:
            return self._open()[key][int(i)]
        except OSError as exc:     # a filter HDF5 cannot apply, or a damaged chunk
            what = (f"reference volume {int(i)}" if key == "references"
                    else f"sample {int(i)}")
            dataset = self._open()[key]
            if not _filters_available(dataset):
                hint = ("; the volumes are Zstandard-compressed: pip install hdf5plugin"
                        if self.compression == "zstd" else "")
                raise InputError(f"{self.path}: cannot read /{key}[{int(i)}] of {what} "
                                 f"({exc}){hint}") from None
            why = ("the checksum of its stored /{key} chunk does not match" if
                   dataset.fletcher32 else "its stored /{key} chunk no longer decodes")
            raise InputError(f"{self.path}: {what} is damaged: {why.format(key=key)} (the "
                             "file was altered after it was written, or the disk is "
                             "failing)") from None

    @property
    def checksummed(self) -> bool:
        """Whether every stored volume chunk carries a Fletcher-32 checksum (files written
        before checksums were added do not; they read as before, unverified)."""
        f = self._open()
        return all(f[key].fletcher32 for key in ("references", "deformed", "displacement")
                   if key in f)

    def verify(self) -> dict[str, Any]:
        """Read every stored volume chunk, so that HDF5 verifies its checksum.

        Returns
        -------
        dict
            ``checksummed`` (bool), ``volumes`` (chunks read) and ``damaged``: a list of
            one-line descriptions (empty when every chunk is intact). With
            ``checksummed`` False, a damaged chunk is found only where it no longer
            decompresses.
        """
        f = self._open()
        damaged, volumes = [], 0
        for key in ("references", "deformed", "displacement"):
            if key not in f:
                continue
            for i in range(int(f[key].shape[0])):
                volumes += 1
                try:
                    self._read_volume(key, i)
                except InputError as exc:
                    damaged.append(str(exc).removeprefix(f"{self.path}: "))
        return {"checksummed": self.checksummed, "volumes": volumes, "damaged": damaged}

    def reference(self, j: int, out: np.ndarray | None = None) -> np.ndarray:
        """Reference volume ``j`` as float32 (Z, Y, X), written into ``out`` when given."""
        return _decode(self._read_volume("references", j), out)

    def deformed(self, i: int, out: np.ndarray | None = None) -> np.ndarray:
        """Deformed volume of sample ``i`` as float32 (Z, Y, X), into ``out`` when given."""
        return _decode(self._read_volume("deformed", i), out)

    def displacement(self, i: int) -> np.ndarray | None:
        """Ground-truth displacement of sample ``i``, float32 (3, Z, Y, X), or None."""
        if not self.has_displacement:
            return None
        return self._read_volume("displacement", i).astype(np.float32)

    def meta(self, i: int) -> dict[str, Any]:
        """Metadata of sample ``i`` as plain Python values (plus ``extra`` when stored)."""
        s = self._samples
        meta = {
            "index": int(i),
            "reference_index": int(s["reference_index"][i]),
            "subject": int(s["subject"][i]),
            "roi": int(s["roi"][i]),
            "sequence": int(s["sequence"][i]),
            "time_s": float(s["time_s"][i]),
            "pose": s["pose"][i].tolist(),
            "force_clean": s["force_clean"][i].tolist(),
        }
        if self.names is not None:
            meta["name"] = self.names[i]
        if self._targets is not None:
            meta["targets"] = dict(zip(self.target_names, self._targets[0][i].tolist()))
        if self.extra:
            meta["extra"] = {name: np.asarray(v[i]).tolist() for name, v in self.extra.items()}
        return meta

    def __getitem__(self, i: int) -> Pair:
        n = len(self)
        if not -n <= int(i) < n:
            raise IndexError(f"sample {i} out of range for a dataset of {n} samples")
        i = int(i) % n
        return Pair(
            reference=self.reference(self._samples["reference_index"][i]),
            deformed=self.deformed(i),
            force=self.forces[i].copy(),
            meta=self.meta(i),
            displacement=self.displacement(i),
        )

    def pairs(self, indices: Sequence[int] | np.ndarray | None = None) -> PairArray:
        """A lazy ``(n, 2, Z, Y, X)`` array of (reference, deformed) pairs; see PairArray."""
        return PairArray(self, indices)

    def __repr__(self) -> str:
        return (f"Dataset({str(self.path)!r}, n={len(self)}, shape={self.shape}, "
                f"spacing_mm={self.spacing_mm})")


class PairArray:
    """Lazy array of shape ``(n, 2, Z, Y, X)``: channel 0 the reference, 1 the deformed.

    The input type that every force pipeline (feature transformers and CNNs) accepts as
    ``X``; a plain ndarray of the same shape works everywhere too. Integer indexing reads
    one pair, ``float32 (2, Z, Y, X)``; slices and index arrays read ``(k, 2, Z, Y, X)``.

    Parameters
    ----------
    dataset : Dataset
    indices : sequence of int, optional
        Sample indices of the dataset (default: all).
    """

    ndim = 5
    dtype = np.dtype(np.float32)

    def __init__(self, dataset: Dataset, indices=None):
        self.dataset = dataset
        n = len(dataset)
        self.indices = np.arange(n) if indices is None else np.asarray(indices, dtype=np.int64)
        if self.indices.ndim != 1:
            raise ValueError("indices must be one-dimensional")
        if self.indices.size and (self.indices.min() < 0 or self.indices.max() >= n):
            raise IndexError(f"sample indices must lie in [0, {n})")

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.indices), 2, *self.dataset.shape)

    def __len__(self) -> int:
        return len(self.indices)

    def keys(self) -> list[str]:
        """Stable cache keys, one per pair: ``"<dataset fingerprint>:<sample index>"``."""
        fp = self.dataset.fingerprint
        return [f"{fp}:{int(i)}" for i in self.indices]

    def _read(self, samples: np.ndarray) -> np.ndarray:
        """Read pairs straight into one array; a reference shared in the batch is read once."""
        ds = self.dataset
        out = np.empty((len(samples), 2, *ds.shape), dtype=np.float32)
        first_row_of_reference: dict[int, int] = {}
        for row, i in enumerate(samples):
            j = int(ds.reference_index[i])
            if j in first_row_of_reference:
                out[row, 0] = out[first_row_of_reference[j], 0]
            else:
                ds.reference(j, out=out[row, 0])
                first_row_of_reference[j] = row
            ds.deformed(int(i), out=out[row, 1])
        return out

    def __getitem__(self, item):
        if isinstance(item, (int, np.integer)):
            return self._read(self.indices[[item]])[0]
        return self._read(np.atleast_1d(self.indices[item]))

    def subset(self, item) -> PairArray:
        """A PairArray over ``indices[item]`` without reading any volume."""
        return PairArray(self.dataset, self.indices[item])

    def __array__(self, dtype=None, copy=None):
        arr = self[np.arange(len(self))]
        return arr if dtype is None else arr.astype(dtype)

    def __repr__(self) -> str:
        return f"PairArray(n={len(self)}, shape={self.shape}, dataset={self.dataset.path.name!r})"


class DamagedDatasetError(InputError):
    """The values given to a :class:`DatasetWriter` make a file its reader rejects.

    Attributes
    ----------
    path : Path
        The dataset file that was not written.
    problem : str
        What :func:`load_dataset` would refuse, as it says it (without the file name).
    """

    def __init__(self, path: Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: not written, its reader would reject it: {problem}")


def _reader_problem(path: Path) -> str | None:
    """What :func:`load_dataset` refuses in the complete file ``path``, or None.

    Cheap: the reader's open-time checks read attributes and per-sample arrays only.
    """
    try:
        Dataset(path).close()
    except InputError as exc:
        return str(exc).removeprefix(f"{path}: ")
    return None


def _dtype_name(dtype: np.dtype) -> str:
    """``string`` for the text types HDF5 stores (fixed or variable length), else the name."""
    if dtype.kind in "SUO":
        return "string"
    return dtype.name


def _strings(dataset) -> list[str]:
    return [v.decode() if isinstance(v, bytes) else str(v) for v in dataset[()]]


def _read_targets(samples_group):
    """``(values, names, units)`` from ``/samples/targets``, or None when it is absent."""
    if "targets" not in samples_group:
        return None
    d = samples_group["targets"]
    values = np.asarray(d[()], dtype=np.float64)
    names = tuple(json.loads(d.attrs["names"]))
    units = tuple(json.loads(d.attrs["units"]))
    if values.ndim != 2 or len(names) != values.shape[1] or len(units) != values.shape[1]:
        raise ValueError(f"/samples/targets has shape {values.shape} with {len(names)} names "
                         f"and {len(units)} units")
    problem = _name_unit_problem([str(n) for n in names], [str(u) for u in units])
    if problem:
        raise ValueError(f"/samples/targets: {problem}")
    return values, names, units


def _compression_of(dataset) -> str:
    """The :data:`COMPRESSIONS` name of an HDF5 dataset's filter (or the filter's id)."""
    filters = dataset.id.get_create_plist()
    ids = [filters.get_filter(k)[0] for k in range(filters.get_nfilters())]
    names = {1: "gzip", 32000: "lzf", 32015: "zstd"}
    found = [names.get(i, f"filter {i}") for i in ids if i not in (2, 3)]  # shuffle, Fletcher-32
    return found[0] if found else "none"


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


def _shown(value) -> str:
    """``repr`` of an HDF5 attribute value as plain Python (``[1, 2]``, ``'abc'``, ``99``)."""
    if isinstance(value, (np.ndarray, np.generic)):
        value = value.tolist()
    return repr(value)


def _text_attr(value) -> str | None:
    """A text attribute as ``str`` (h5py gives ``str``, or ``bytes`` for fixed-length
    strings); None for anything else (a number, an array)."""
    if isinstance(value, bytes):
        try:
            return value.decode()
        except UnicodeDecodeError:
            return None
    return value if isinstance(value, str) else None


def _int_attr(value) -> int | None:
    """A scalar integer attribute as ``int``; None for anything else (text, a float, a
    boolean, an array)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        return None
    return int(value)


def _bool_attr(value) -> bool | None:
    """A scalar boolean (or 0/1) attribute as ``bool``; None for anything else."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    number = _int_attr(value)
    return bool(number) if number in (0, 1) else None


def _numbers_attr(value, name: str, expected: str) -> np.ndarray:
    """A numeric attribute as a 1-D array; ValueError naming ``name`` for text, booleans
    or anything else that is not a number (so ``[True, True, True]`` is never 1 mm)."""
    array = np.asarray(value) if isinstance(value, (np.ndarray, np.generic, int, float)) \
        else None
    if array is None or array.dtype.kind not in "iuf":
        raise ValueError(f"{name} {_shown(value)} is not {expected}")
    return array.reshape(-1)


def _shape_attr(value) -> tuple[int, ...]:
    """The ``shape`` attribute as a tuple of ints; ValueError unless it holds integers."""
    array = _numbers_attr(value, "attribute shape", "three integer sizes (Z, Y, X)")
    if array.dtype.kind == "f":
        raise ValueError(f"attribute shape {_shown(value)} is not three integer sizes "
                         "(Z, Y, X)")
    return tuple(int(s) for s in array)


def _spacing_attr(value) -> tuple[float, ...]:
    """The ``spacing_mm`` attribute as a tuple of floats (checked by the layout check)."""
    return tuple(float(s) for s in
                 _numbers_attr(value, "spacing_mm", "three finite positive numbers"))


def _node_problem(f) -> str | None:
    """Which node of an open dataset file is of the wrong kind (a group where an array
    belongs, or the reverse) or missing, or None; read before any node is used, so a
    forged file never reaches an attribute that its node does not have."""
    h5py = _h5py()
    kinds = ([(k, h5py.Group) for k in _GROUP_NODES]
             + [(k, h5py.Dataset) for k in _DATASET_NODES])
    for key, kind in kinds:          # the groups first: a path below a dataset is no node
        node = f.get(key)
        if node is not None and not isinstance(node, kind):
            return f"/{key} is {_node_kind(node)}, expected {_node_kind(kind)}"
    for name in _SAMPLE_FIELDS:
        if name not in f["samples"]:
            return f"dataset lacks /samples/{name}"
    if "samples/extra" in f:
        for name, node in f["samples/extra"].items():
            if not isinstance(node, h5py.Dataset):
                return f"/samples/extra/{name} is {_node_kind(node)}, expected an HDF5 dataset"
    return None


def _node_kind(node) -> str:
    """``an HDF5 group``, ``an HDF5 dataset`` or ``an HDF5 named type`` of a node (or of
    one of those classes)."""
    h5py = _h5py()
    kind = node if isinstance(node, type) else type(node)
    if issubclass(kind, h5py.Group):
        return "an HDF5 group"
    if issubclass(kind, h5py.Dataset):
        return "an HDF5 dataset"
    return "an HDF5 named type"


def _count_and_dtype_problem(f, n_samples: int, n_references: int) -> str | None:
    """What makes the root attributes ``n_samples``, ``n_references`` and
    ``volume_dtype`` (when present) disagree with the arrays stored, or None."""
    counts = (("n_samples", n_samples, "samples of /deformed"),
              ("n_references", n_references, "references of /references"))
    for name, actual, what in counts:
        if name in f.attrs:
            stored = _int_attr(f.attrs[name])
            if stored is None:
                return f"attribute {name} = {_shown(f.attrs[name])} is not an integer"
            if stored != actual:
                return f"attribute {name} = {stored} disagrees with the {actual} {what}"
    deformed, references = f["deformed"].dtype, f["references"].dtype
    if references != deformed:
        return (f"/references are stored as {references.name} and /deformed as "
                f"{deformed.name}; a dataset stores both alike")
    if "volume_dtype" in f.attrs:
        stored = _text_attr(f.attrs["volume_dtype"])
        if stored != deformed.name:
            return (f"attribute volume_dtype = {_shown(f.attrs['volume_dtype'])} disagrees "
                    f"with /deformed, stored as {deformed.name}")
    return None


def _infinite_problem(key: str, value: np.ndarray, columns=None) -> str | None:
    """Where a per-sample float array holds +-infinity, or None: NaN marks an unknown value
    (unlabelled), an infinite one is no value and would reach a study's y_true."""
    if value.dtype.kind != "f":
        return None
    infinite = np.isinf(value)
    if not infinite.any():
        return None
    where = tuple(int(k) for k in np.argwhere(infinite)[0])
    column = ""
    if len(where) == 2:
        name = columns[where[1]] if columns is not None and where[1] < len(columns) else None
        column = f", column {name or where[1]}"
    elif len(where) > 2:
        column = f", element {where[1:]}"
    return (f"{key} is {value[where]:g} at sample {where[0]}{column} ({int(infinite.sum())} "
            "infinite value(s)); an unknown value is NaN, never infinite")


def _not_regular(path: Path) -> str | None:
    """What ``path`` is when it is not a regular file (a named pipe, a device, a socket),
    else None; opening a named pipe would block until a writer comes."""
    mode = path.stat().st_mode
    if stat.S_ISREG(mode):
        return None
    if stat.S_ISFIFO(mode):
        return "a named pipe"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def _open_checked(path: Path):
    """Open ``path`` read-only, or raise InputError saying what is wrong with it."""
    h5py = _h5py()
    path = Path(path)
    if not path.exists():
        partial = path.with_name(path.name + ".partial")
        hint = (f"; an unfinished {partial.name} exists: rerun the command that writes it "
                "with --resume") if partial.exists() else ""
        raise InputError(f"{path}: no such dataset file{hint}")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a dataset file (.h5)")
    kind = _not_regular(path)
    if kind is not None:
        raise InputError(f"{path}: is {kind}, not a dataset file (.h5); give a regular file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file (truncated or foreign): {exc}") \
            from None
    try:
        _check_root(path, f)
    except BaseException:
        f.close()
        raise
    return f


def _check_root(path: Path, f) -> None:
    """Refuse a file that is not a complete hybridforce dataset of this version, or whose
    nodes are of the wrong kind (see :func:`_node_problem`)."""
    fmt = f.attrs.get("format")
    if _text_attr(fmt) != FORMAT:
        shown = "" if fmt is None else f"{_shown(fmt)}, "
        raise InputError(f"{path}: not a hybridforce dataset (HDF5 attribute 'format' is "
                         f"{shown}not {FORMAT!r}); use 'hybridforce import' for foreign data")
    raw = f.attrs.get("format_version", -1)
    version = _int_attr(raw)
    if version is None:
        raise InputError(f"{path}: damaged hybridforce dataset (attribute format_version = "
                         f"{_shown(raw)} is not an integer)")
    if version != FORMAT_VERSION:
        raise InputError(f"{path}: dataset format version {version}, this hybridforce "
                         f"reads version {FORMAT_VERSION}")
    raw = f.attrs.get("complete", False)
    complete = _bool_attr(raw)
    if complete is None:
        raise InputError(f"{path}: damaged hybridforce dataset (attribute complete = "
                         f"{_shown(raw)} is not true or false)")
    if not complete:
        raise InputError(f"{path}: dataset is incomplete (its writing was interrupted)")
    missing = [k for k in ("references", "deformed", "samples") if k not in f]
    if missing:
        raise InputError(f"{path}: dataset lacks {', '.join(missing)}")
    problem = _node_problem(f)
    if problem:
        raise InputError(f"{path}: damaged hybridforce dataset ({problem})")


def check_output_path(path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Refuse an output that cannot become the dataset file; returns ``Path(path)``.

    Commands that write a dataset call this before doing any work, so that a typo in an
    output name never silently destroys a data set that took hours to make, and a path that
    could never be written fails at once: a folder (also with ``overwrite``: a folder is
    never removed), a folder where its ``.partial`` goes, a file where its folder goes, a
    name that is not ``.h5``, or an existing file without ``overwrite``.
    """
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give the dataset file to write (.h5)")
    if partial.is_dir():
        raise InputError(f"{partial}: is a folder, where the unfinished dataset is written; "
                         "remove it or choose another output name")
    parent = next((p for p in path.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise InputError(f"{path}: cannot write the dataset here ({parent} is a file)")
    _check_suffix(path)
    check_replaceable(path)                    # a pipe, a device: never, even with --force
    check_replaceable(partial)
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise InputError(f"{path}: exists; choose another output name or replace it with "
                         "--force (overwrite=True)")
    return path


def _check_suffix(path: Path) -> None:
    if path.suffix.lower() not in (".h5", ".hdf5"):
        raise InputError(f"{path}: a dataset file is HDF5; name it with .h5 or .hdf5 "
                         f"(got {path.suffix or 'no suffix'!r})")


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Open a dataset file lazily.

    Parameters
    ----------
    path : str or Path
        A file written by ``hybridforce simulate`` or ``hybridforce import``.

    Returns
    -------
    Dataset

    Raises
    ------
    InputError
        The file is missing, not a regular file (a named pipe would block), truncated,
        foreign, of another format version or incomplete; a node is a group where an array
        belongs (or the reverse) or an attribute of the wrong type; or its arrays disagree
        (a reference index outside the stored references, per-sample rows that do not
        match the number of samples, volumes or values that are not numbers, an infinite
        force or target (NaN is an unknown one), a spacing that is not three finite
        numbers within :data:`~hybridforce.grid.MIN_SPACING_MM` ..
        :data:`~hybridforce.grid.MAX_SPACING_MM`, attributes ``n_samples``,
        ``n_references`` or ``volume_dtype`` that disagree with the arrays).
    """
    return Dataset(path)


class DatasetWriter:
    """Write a dataset file sample by sample; resumable; atomic on completion.

    Use as a context manager. References and samples may be written in any order; the
    file becomes ``path`` only when :meth:`close` finds every sample written (otherwise
    ``path.partial`` stays, and ``resume=True`` continues it).

    Parameters
    ----------
    path : str or Path
        Final file name (``.h5`` by convention).
    shape : tuple of int
        Volume shape (Z, Y, X).
    spacing_mm : tuple of float
        Voxel spacing (dz, dy, dx) in mm.
    n_references, n_samples : int
        Number of reference volumes and of samples.
    config : dict
        The generating configuration (JSON-serialisable); a resumed file must match it.
    source : str
        Where the data comes from (``"simulator:phantom"``, ``"import:folder"`` ...).
    store_displacement : bool
        Reserve ``/displacement`` (float16).
    volume_dtype : {"float16", "uint8"}
        Storage type of the volumes (float16 keeps sub-1/255 detail for flow).
    resume : bool
        Continue a matching ``.partial`` file instead of starting anew.
    store_names : bool
        Keep the source file name of every volume (``/samples/name``, ``/reference_names``),
        given by the ``name=`` arguments of the write methods.
    extra_fields : dict of str to tuple of int, optional
        Additional per-sample float64 values, by name and trailing shape (``{"artefact":
        (4,)}``), stored under ``/samples/extra`` and filled by ``write_sample(extra=...)``.
    target_names, target_units : sequence of str, optional
        Store named targets ``/samples/targets`` (n_samples, k), e.g. a pose
        (``tx_mm, ..., rz_deg`` with units ``mm, ..., deg``), filled by
        ``write_sample(targets=...)``. Without them the targets are the forces.
    compression : {"zstd", "gzip", "lzf", "none"}
        Lossless filter of the volume and displacement chunks (see :data:`COMPRESSIONS`).
    flush_every : int
        Flush to disk (and record the flushed samples as written) after this many samples
        or references; a kill loses at most the samples since the last flush.
    """

    def __init__(self, path, *, shape, spacing_mm, n_references, n_samples, config=None,
                 source="", store_displacement=False, volume_dtype="float16", resume=False,
                 store_names=False, extra_fields=None, target_names=None, target_units=None,
                 compression="zstd", flush_every=16):
        self.path = Path(path)
        _check_suffix(self.path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        self._lock = None
        self.shape = tuple(int(s) for s in shape)
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise InputError(f"volume shape must be three positive sizes (Z, Y, X), got {shape}")
        self.spacing_mm = check_spacing(tuple(float(s) for s in spacing_mm))
        self.n_references = int(n_references)
        self.n_samples = int(n_samples)
        if self.n_samples < 1 or self.n_references < 1:
            raise InputError("a dataset needs at least one reference and one sample")
        self.config = config or {}
        self.source = source
        self.store_displacement = bool(store_displacement)
        if volume_dtype not in ("float16", "uint8"):
            raise InputError(f"volume_dtype must be 'float16' or 'uint8', got {volume_dtype!r}")
        self.volume_dtype = np.dtype(volume_dtype)
        self._config_json = json.dumps(self.config, sort_keys=True, default=str)
        self._file = None
        self._written = None
        self._ref_written = None
        self._resume = resume
        self.flush_every = max(1, int(flush_every))
        self._unflushed = 0
        self.store_names = bool(store_names)
        self.extra_fields = {str(name): tuple(int(n) for n in np.atleast_1d(tail))
                             for name, tail in (extra_fields or {}).items()}
        if (target_names is None) != (target_units is None):
            raise InputError("give both target_names and target_units, or neither")
        self.target_names = self.target_units = None
        if target_names is not None:
            self.target_names, self.target_units = _check_target_labels(target_names,
                                                                        target_units)
        if compression not in COMPRESSIONS:
            raise InputError(f"compression must be one of {', '.join(COMPRESSIONS)}, got "
                             f"{compression!r}")
        self.compression = compression

    # -- lifecycle ------------------------------------------------------------------------
    def __enter__(self):
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(finalize=exc_type is None)

    def open(self) -> DatasetWriter:
        """Take the data set's lock, then start (or, with ``resume``, continue) its
        ``.partial`` file.

        Raises
        ------
        InputError
            Another writer holds ``PATH.lock`` (a second ``simulate`` or ``import`` with
            the same output, or ``--resume`` beside a running one), or the file cannot be
            written there.
        """
        h5py = _h5py()
        if self.path.is_dir():        # it would only fail at the final rename, all work done
            raise InputError(f"{self.path}: is a folder; give the dataset file to write (.h5)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{self.path}: cannot create its folder ({exc.strerror})") from None
        self._lock = self._lock or FileLock(self.path.with_name(self.path.name + ".lock"),
                                            self._busy).acquire()
        try:
            return self._open_file(h5py)
        except BaseException:
            self._lock.release()
            self._lock = None
            raise

    def _busy(self, record: dict) -> InputError:
        return InputError(f"{self.path}: another process ({holder_text(record)}) is writing "
                          "this data set; wait for it to finish or choose another output")

    def _open_file(self, h5py) -> DatasetWriter:
        if self._resume and self.partial.exists():
            self._file, self._written, self._ref_written = self._open_partial(h5py)
        if self._file is None:
            try:
                self._file = self._create()
            except OSError as exc:
                reason = os.strerror(exc.errno) if exc.errno else exc
                raise InputError(f"{self.path}: cannot write the dataset here ({reason})") \
                    from None
            self._written = np.zeros(self.n_samples, dtype=bool)
            self._ref_written = np.zeros(self.n_references, dtype=bool)
        self._unflushed = 0
        return self

    def _open_partial(self, h5py):
        """The ``.partial`` file and its written flags, or Nones when it is unreadable."""
        try:
            f = h5py.File(self.partial, "r+")
        except OSError:
            logger.warning("%s is unreadable (killed mid-write?); starting anew", self.partial)
            return None, None, None
        try:
            same = (f.attrs.get("config") == self._config_json
                    and tuple(f.attrs["shape"]) == self.shape
                    and int(f.attrs["n_samples"]) == self.n_samples
                    and int(f.attrs["n_references"]) == self.n_references)
            written = f["samples/written"][()].astype(bool)
            ref_written = f["references_written"][()].astype(bool)
        except Exception as exc:  # any damage: HDF5 raises KeyError, OSError, RuntimeError
            f.close()
            logger.warning("%s is damaged (%s); starting anew", self.partial, exc)
            return None, None, None
        if not same:
            f.close()
            raise InputError(f"{self.partial}: an unfinished dataset with another "
                             "configuration; delete it or drop --resume")
        logger.info("resuming %s: %d of %d samples already written", self.partial,
                    int(written.sum()), self.n_samples)
        return f, written, ref_written

    def _create(self):
        h5py = _h5py()
        if self.partial.exists():
            self.partial.unlink()
        f = h5py.File(self.partial, "w")
        a = f.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        a["complete"] = False
        a["shape"] = np.asarray(self.shape, dtype=np.int64)
        a["spacing_mm"] = np.asarray(self.spacing_mm, dtype=np.float64)
        a["volume_dtype"] = self.volume_dtype.name
        a["source"] = self.source
        a["config"] = self._config_json
        a["created"] = datetime.now(UTC).isoformat(timespec="seconds")
        a["uid"] = uuid.uuid4().hex
        a["n_samples"] = self.n_samples
        a["n_references"] = self.n_references
        a["compression"] = self.compression
        chunk = (1, *self.shape)                       # one volume per chunk: lazy reads
        volume_filter = _filter_options(self.compression, self.volume_dtype)
        f.create_dataset("references", (self.n_references, *self.shape),
                         dtype=self.volume_dtype, chunks=chunk, **volume_filter)
        f.create_dataset("references_written", data=np.zeros(self.n_references, bool))
        f.create_dataset("deformed", (self.n_samples, *self.shape), dtype=self.volume_dtype,
                         chunks=chunk, **volume_filter)
        if self.store_displacement:
            f.create_dataset("displacement", (self.n_samples, 3, *self.shape),
                             dtype=np.float16, chunks=(1, 3, *self.shape),
                             **_filter_options(self.compression, np.float16))
        g = f.create_group("samples")
        for name, (tail, dtype, fill) in _SAMPLE_FIELDS.items():
            g.create_dataset(name, data=np.full((self.n_samples, *tail), fill, dtype=dtype))
        if self.target_names is not None:
            d = g.create_dataset("targets", data=np.full((self.n_samples,
                                                          len(self.target_names)), np.nan))
            d.attrs["names"] = json.dumps(list(self.target_names))
            d.attrs["units"] = json.dumps(list(self.target_units))
        g.create_dataset("written", data=np.zeros(self.n_samples, dtype=bool))
        if self.store_names:
            text = _h5py().string_dtype()
            g.create_dataset("name", (self.n_samples,), dtype=text)
            f.create_dataset("reference_names", (self.n_references,), dtype=text)
        if self.extra_fields:
            e = g.create_group("extra")
            for name, tail in self.extra_fields.items():
                e.create_dataset(name, data=np.full((self.n_samples, *tail), np.nan))
        return f

    def close(self, finalize: bool = True) -> Path | None:
        """Flush; if every sample and reference is written, mark complete and rename.

        Before the rename the finished ``.partial`` file is opened as
        :func:`load_dataset` opens it (the same checks, without reading a volume).

        Returns
        -------
        Path or None
            The final path when the dataset is complete, else None.

        Raises
        ------
        DamagedDatasetError
            The written values make a file that :func:`load_dataset` rejects (an infinite
            target, a spacing outside the physical range ...); the ``.partial`` file is
            removed and ``path`` is left as it was.
        """
        if self._file is None:
            return None
        try:
            return self._close(finalize)
        finally:
            if self._lock is not None:
                self._lock.release()
                self._lock = None

    def _close(self, finalize: bool) -> Path | None:
        f = self._file
        self.flush()
        done = bool(self._written.all() and self._ref_written.all())
        if finalize and done:
            f.attrs["complete"] = True
            del f["references_written"]
            f.close()
            self._file = None
            problem = _reader_problem(self.partial)
            if problem is not None:         # never leave a file that its reader rejects
                self.partial.unlink()
                raise DamagedDatasetError(self.path, problem)
            os.replace(self.partial, self.path)
            return self.path
        f.close()
        self._file = None
        if finalize and not done:
            logger.warning("%s: %d of %d samples written; rerun with --resume to finish",
                           self.partial, int(self._written.sum()), self.n_samples)
        return None

    # -- writing ---------------------------------------------------------------------------
    @property
    def written(self) -> np.ndarray:
        """ndarray of shape (n_samples,), bool: which samples are already in the file."""
        return self._written.copy()

    @property
    def references_written(self) -> np.ndarray:
        """ndarray of shape (n_references,), bool."""
        return self._ref_written.copy()

    def write_reference(self, j: int, volume: np.ndarray, *, name: str | None = None) -> None:
        """Store reference volume ``j``, shape (Z, Y, X), intensities in [0, 1] (or uint8,
        value / 255, stored bit for bit in a uint8 dataset)."""
        self._check_volume(volume, f"reference {j}")
        self._file["references"][int(j)] = _encode(volume, self.volume_dtype)
        if self.store_names and name is not None:
            self._file["reference_names"][int(j)] = str(name)
        self._ref_written[int(j)] = True
        self._count_unflushed()

    def write_sample(self, i: int, *, reference_index: int, deformed: np.ndarray, force,
                     force_clean=None, pose=None, subject: int = 0, roi: int | None = None,
                     sequence: int = -1, time_s: float = float("nan"),
                     displacement: np.ndarray | None = None, extra=None, targets=None,
                     name: str | None = None) -> None:
        """Store sample ``i``; see the module docstring for the meaning of each field.

        ``extra`` maps names declared in ``extra_fields`` to this sample's values;
        ``targets`` holds one value per ``target_names`` (in their units); ``name`` is the
        source file of the deformed volume (kept when ``store_names``).
        """
        i = int(i)
        if not 0 <= i < self.n_samples:
            raise IndexError(f"sample {i} out of range [0, {self.n_samples})")
        if not 0 <= int(reference_index) < self.n_references:
            raise IndexError(f"reference {reference_index} out of range")
        self._check_volume(deformed, f"sample {i}")
        f = self._file
        f["deformed"][i] = _encode(deformed, self.volume_dtype)
        if self.store_displacement:
            if displacement is None:
                raise ValueError("this dataset stores displacement: pass displacement=")
            f["displacement"][i] = np.asarray(displacement, dtype=np.float16)
        g = f["samples"]
        values = {
            "reference_index": int(reference_index),
            "force": np.asarray(force, dtype=np.float64).reshape(3),
            "force_clean": (np.full(3, np.nan) if force_clean is None
                            else np.asarray(force_clean, dtype=np.float64).reshape(3)),
            "pose": np.full(4, np.nan) if pose is None else np.asarray(pose, float).reshape(4),
            "subject": int(subject),
            "roi": int(reference_index if roi is None else roi),
            "sequence": int(sequence),
            "time_s": float(time_s),
        }
        for key, value in (extra or {}).items():
            if key not in self.extra_fields:
                raise ValueError(f"extra field {key!r} was not declared in extra_fields")
            g["extra"][key][i] = np.asarray(value, dtype=np.float64).reshape(
                self.extra_fields[key])
        if targets is not None:
            if self.target_names is None:
                raise ValueError("this dataset stores no named targets: pass target_names= "
                                 "and target_units= to DatasetWriter")
            row = np.asarray(targets, dtype=np.float64).reshape(-1)
            _check_target_labels(self.target_names, self.target_units, row.size)
            g["targets"][i] = row
        if self.store_names and name is not None:
            g["name"][i] = str(name)
        for key, value in values.items():
            g[key][i] = value
        self._written[i] = True
        self._count_unflushed()

    def _count_unflushed(self) -> None:
        self._unflushed += 1
        if self._unflushed >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Flush the data to disk, then record what it holds as written.

        The flags are stored after the data flush, so on disk they never claim a sample
        whose data a kill could still lose (they reach the disk with the next flush).
        """
        f = self._file
        f.flush()
        f["samples/written"][...] = self._written
        f["references_written"][...] = self._ref_written
        self._unflushed = 0

    def _check_volume(self, volume, what):
        if tuple(np.shape(volume)) != self.shape:
            raise ValueError(f"{what}: volume shape {np.shape(volume)} != dataset shape "
                             f"{self.shape}")
