"""Reading a dataset file lazily: :class:`Dataset`, its pairs (:class:`PairArray`) and
:func:`load_dataset` (the file's checks in :mod:`~hybridforce.data.forged`)."""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hybridforce.data.forged import (
    _count_and_dtype_problem,
    _infinite_problem,
    _open_checked,
    _read_targets,
    _shape_attr,
    _spacing_attr,
    _strings,
)
from hybridforce.data.layout import (
    _SAMPLE_FIELDS,
    FORCE_COLUMNS,
    FORCE_TARGET_NAMES,
    FORCE_TARGET_UNITS,
    POSE_COLUMNS,
    _compression_of,
    _decode,
    _dtype_name,
    _filters_available,
)
from hybridforce.errors import InputError
from hybridforce.grid import check_spacing

__all__ = ["Pair", "Dataset", "PairArray", "load_dataset"]

logger = logging.getLogger(__name__)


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
