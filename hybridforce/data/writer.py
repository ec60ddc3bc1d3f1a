"""Writing a dataset file: :class:`DatasetWriter`, resumable and atomic on completion.

A file is written as ``PATH.partial`` and renamed to ``PATH`` only when every sample is
written, so a killed run never leaves a file that reads as complete; ``DatasetWriter``
with ``resume=True`` continues a ``.partial`` file whose configuration matches. The
``written`` flags of a batch of samples reach the file only after the batch's data were
flushed, so a resumed run never trusts a sample that a kill lost. One writer at a time:
the writer holds ``PATH.lock`` (:class:`hybridforce.locking.FileLock`). Before the rename
the finished file is opened as :func:`~hybridforce.data.reader.load_dataset` opens it, so
that no file its reader rejects is ever left.
"""

from __future__ import annotations

import json
import logging
import os
import uuid
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from hybridforce.atomic import check_replaceable
from hybridforce.data.layout import (
    _SAMPLE_FIELDS,
    COMPRESSIONS,
    FORMAT,
    FORMAT_VERSION,
    _check_target_labels,
    _encode,
    _filter_options,
    _h5py,
)
from hybridforce.data.reader import Dataset
from hybridforce.errors import InputError
from hybridforce.grid import check_spacing
from hybridforce.locking import FileLock, holder_text

__all__ = ["DatasetWriter", "DamagedDatasetError", "check_output_path"]

logger = logging.getLogger(__name__)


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
