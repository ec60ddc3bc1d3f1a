"""Importers: real OCT data into the dataset container (``hybridforce import KIND ...``).

Kinds (:data:`IMPORTERS`):

``folder``
    A folder of volumes (any suffix of :mod:`hybridforce.data.readers`) or a list of volume
    files, plus a forces CSV (see :func:`read_forces_csv`). Every CSV row is one sample: the
    volume ``file`` paired with its reference, labelled ``(fx, fy, fz)`` in newtons.
``thorlabs``
    Thorlabs ``.oct`` archives (:mod:`hybridforce.data.thorlabs`) with a forces CSV, as for
    ``folder``. Intensities in dB map to [0, 1] through one 60 dB window set by the first
    reference volume (:func:`~hybridforce.data.thorlabs.db_window`).
``recording4d``
    HDF5 recordings of the 4D (time-resolved) follow-up of the founding paper, one sequence
    per file; see :func:`import_recording4d` for how the keys are read.
``needle_poses``
    The ``.npz`` files of the 3DOCT 6-DoF needle-pose data set (Laves et al., MIDL 2020):
    real volumes without force labels; see :func:`import_needle_poses`.

Every importer writes through :class:`~hybridforce.data.container.DatasetWriter` (to
``OUTPUT.partial``, renamed when complete) and can resample to a working grid (``shape``).
"""

from __future__ import annotations

import csv
import inspect
import io
import logging
import os
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybridforce.data.writer import DamagedDatasetError, DatasetWriter, check_output_path
from hybridforce.data.preprocess import resample_volume
from hybridforce.data.readers import npz_member, read_volume, to_unit_intensity, volume_suffixes
from hybridforce.errors import InputError, look_up_option
from hybridforce.grid import check_grid_shape, check_spacing, format_spacing, same_spacing
from hybridforce.progress import progress

__all__ = ["IMPORTERS", "import_dataset", "import_folder", "import_thorlabs",
           "import_recording4d", "import_needle_poses", "read_forces_csv", "ForceRow",
           "NEEDLE_POSES_SPACING_MM", "NEEDLE_POSES_MEASURED_SPACING_MM",
           "NEEDLE_POSES_ARTEFACT_BANDS", "NEEDLE_POSES_TARGET_NAMES",
           "NEEDLE_POSES_TARGET_UNITS"]

logger = logging.getLogger(__name__)

#: Nominal voxel spacing (dz, dy, dx) of the needle-pose volumes: 512 x 64 x 64 voxels over
#: about 3 x 3 x 3 mm (the data set's description).
NEEDLE_POSES_SPACING_MM = (3.0 / 512, 3.0 / 64, 3.0 / 64)
#: Spacing with the Y pitch measured on the 1,000 shared volumes: the needle's Y motion in
#: voxels per hexapod millimetre is 0.61 of what 3 mm / 64 predicts (76.5 µm per voxel).
NEEDLE_POSES_MEASURED_SPACING_MM = (3.0 / 512, 0.0765, 3.0 / 64)
#: Depth rows of the native 512-row grid: 0-7 (reflection at zero delay) and 20-23 (a second
#: saturated band); measured in every one of the 1,000 shared files, as [start, stop).
NEEDLE_POSES_ARTEFACT_BANDS = ((0, 8), (20, 24))
NEEDLE_POSES_NATIVE_ROWS = 512
#: Target names and units of a needle-pose data set, in the order of the hexapod's ``pos``.
NEEDLE_POSES_TARGET_NAMES = ("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg")
NEEDLE_POSES_TARGET_UNITS = ("mm", "mm", "mm", "deg", "deg", "deg")

_REQUIRED_COLUMNS = ("file", "fx", "fy", "fz")
_OPTIONAL_COLUMNS = ("t", "subject", "reference", "sequence")
#: Integer ids (``subject``, ``sequence``) are stored as int64.
_ID_RANGE = (-(2**63), 2**63 - 1)


# --- the forces CSV -------------------------------------------------------------------------
@dataclass
class ForceRow:
    """One row of a forces CSV."""

    line: int
    file: str
    force: np.ndarray
    time_s: float = float("nan")
    subject: str | None = None
    reference: str | None = None
    sequence: int | None = None


def _number(text: str, column: str, where: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {column} = {text!r} is not a number") from None


def read_forces_csv(path: str | os.PathLike) -> list[ForceRow]:
    """Read a forces CSV.

    Columns (header row required, case-insensitive, any order): ``file`` (a volume's file
    name), ``fx``, ``fy``, ``fz`` (force of the tool on the tissue in newtons, volume frame,
    pressing in gives fz > 0); optional ``t`` (acquisition time, s), ``subject`` (an id or
    label), ``reference`` (file name of this sample's reference volume), ``sequence`` (an
    integer id). Other columns are refused (a misspelt one would silently drop its
    values). A ``subject`` that reads as a number is an integer id (``2.0`` is 2; ``1.5``
    is refused); any other text is a label. Blank lines are ignored. The file is UTF-8
    text (a byte-order mark is allowed).

    Returns
    -------
    list of ForceRow

    Raises
    ------
    InputError
        Missing file or column, text that is not UTF-8, a column given twice, a column
        that is none of the above (a typo: the message names the nearest), a row with
        more fields than the header, a value that is not a finite number (naming the
        line), a ``sequence`` or numeric ``subject`` that is not a whole number or does
        not fit int64, a file listed twice, or no rows.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such forces CSV")
    text = _csv_text(path)
    try:
        rows = _parse_forces(path, text)
    except csv.Error as exc:          # a NUL byte, an unterminated quote at the end ...
        raise InputError(f"{path}: not a readable CSV file ({exc})") from None
    if not rows:
        raise InputError(f"{path}: the forces CSV has a header but no rows")
    return rows


def _csv_text(path: Path) -> str:
    """The text of a CSV: UTF-8 (with or without a byte-order mark), else an InputError
    naming the line of the first byte that is not."""
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise InputError(f"{path} line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at "
                         f"offset {exc.start}); save the CSV as UTF-8") from None


def _parse_forces(path: Path, text: str) -> list[ForceRow]:
    reader = csv.DictReader(io.StringIO(text, newline=""))
    if reader.fieldnames is None:
        raise InputError(f"{path}: empty forces CSV (expected a header "
                         f"{','.join(_REQUIRED_COLUMNS)})")
    columns: dict[str, str] = {}
    for k, name in enumerate(reader.fieldnames):
        key = (name or "").strip().lower()
        if not key:
            continue
        if key in columns:
            first = reader.fieldnames.index(columns[key]) + 1
            raise InputError(f"{path} line 1: column {key!r} appears twice (columns {first} "
                             f"and {k + 1}); keep one")
        try:
            look_up_option(key, _REQUIRED_COLUMNS + _OPTIONAL_COLUMNS, what="column")
        except InputError as exc:      # a typo (subjcet) would silently drop its values
            raise InputError(f"{path} line 1: {exc}") from None
        columns[key] = name
    missing = [c for c in _REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise InputError(f"{path} line 1: missing column(s) {', '.join(missing)} (header "
                         f"has {', '.join(map(str, reader.fieldnames))}; expected "
                         f"{','.join(_REQUIRED_COLUMNS)}[,{','.join(_OPTIONAL_COLUMNS)}])")
    rows: list[ForceRow] = []
    seen: dict[str, int] = {}
    for record in reader:
        values = {c: (record.get(columns[c]) or "").strip() for c in columns}
        surplus = [v for v in record.get(None) or [] if v.strip()]
        if not any(values.values()) and not surplus:
            continue
        where = f"{path} line {reader.line_num}"
        if surplus:
            raise InputError(f"{where}: {len(reader.fieldnames) + len(record[None])} fields, "
                             f"the header has {len(reader.fieldnames)} (a comma too many?)")
        name = values["file"]
        if not name:
            raise InputError(f"{where}: empty 'file'")
        key = Path(name).name
        if key in seen:
            raise InputError(f"{where}: {name!r} is already listed on line {seen[key]}")
        seen[key] = reader.line_num
        force = np.array([_finite(values[c], c, where) for c in ("fx", "fy", "fz")])
        sequence = values.get("sequence") or None
        if sequence is not None:
            sequence = _integer_id(sequence, "sequence", where)
        subject = values.get("subject") or None
        if subject is not None and _is_number(subject):
            subject = str(_integer_id(subject, "subject", where))
        rows.append(ForceRow(
            line=reader.line_num, file=name, force=force,
            time_s=_finite(values["t"], "t", where) if values.get("t") else float("nan"),
            subject=subject,
            reference=values.get("reference") or None,
            sequence=sequence))
    return rows


def _is_number(text: str) -> bool:
    """Whether ``text`` reads as a number (``3``, ``1.5``, ``nan``), not as a label."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def _integer_id(text: str, column: str, where: str) -> int:
    """An integer id (``sequence``, a numeric ``subject``) that int64 holds; ``2.0`` is 2.

    Raises
    ------
    InputError
        Not a finite number, not whole (``1.5``), or outside the int64 range.
    """
    try:
        number = int(text)                       # exact for long digit strings
    except ValueError:
        value = _finite(text, column, where)
        if value != int(value):
            hint = ("; a subject is an integer id or a label that is not a number (pig03)"
                    if column == "subject" else "")
            raise InputError(f"{where}: {column} = {text!r} is not an integer{hint}") \
                from None
        number = int(value)
    low, high = _ID_RANGE
    if not low <= number <= high:
        raise InputError(f"{where}: {column} = {text!r} is outside the range of an id "
                         f"({low} .. {high})")
    return number


def _finite(text: str, column: str, where: str) -> float:
    value = _number(text, column, where)
    if not np.isfinite(value):
        hint = "; leave it empty when unknown" if column == "t" else ""
        raise InputError(f"{where}: {column} = {text!r} is not a finite number{hint}")
    return value


# --- the import plan, shared by every kind ---------------------------------------------------
@dataclass
class _Sample:
    source: object
    reference: int
    force: np.ndarray
    name: str
    time_s: float = float("nan")
    subject: int = 0
    sequence: int = -1
    extra: dict = field(default_factory=dict)


def _target_grid(shape, spacing_mm, target):
    """Spacing after resampling ``shape`` to ``target`` (None keeps the native grid)."""
    if target is None:
        return tuple(shape), tuple(spacing_mm)
    target = check_grid_shape(target)
    return target, tuple(float(d) * n / t for d, n, t in zip(spacing_mm, shape, target))


def _to_grid(volume: np.ndarray, target) -> np.ndarray:
    """Block averaging where the sizes divide, linear interpolation otherwise."""
    return np.clip(resample_volume(volume, target, order=1), 0.0, 1.0)


def _write_dataset(output, *, kind: str, references: list, reference_names: list[str],
                   samples: list[_Sample], load: Callable[[object], np.ndarray], shape,
                   spacing_mm, target_shape=None, config: dict, volume_dtype="float16",
                   extra_fields=None, targets=None, compression="zstd") -> Path:
    """Write the import plan.

    ``load(source)`` returns the volume, or ``(volume, target values)`` when ``targets`` is
    given as ``(names, units)`` (one read per file).
    """
    if target_shape is None:                # a resampled grid is checked with the option
        check_grid_shape(shape, what=f"{_source_label(references[0])}: volume shape")
    grid, spacing = _target_grid(shape, spacing_mm, target_shape)
    resample = target_shape is not None and tuple(grid) != tuple(shape)
    if resample:
        volume_dtype = "float16"

    def checked(source, name):
        volume = load(source)
        if targets is not None:
            volume, values = volume
            return checked_grid(volume, name), values
        return checked_grid(volume, name)

    def checked_grid(volume, name):
        if tuple(volume.shape) != tuple(shape):
            raise InputError(f"{name}: volume shape {tuple(volume.shape)} differs from the "
                             f"reference's {tuple(shape)}")
        if not resample:
            return volume          # uint8 stays bit for bit, floats are clipped by the reader
        if volume.dtype == np.uint8:
            volume = volume.astype(np.float32) / 255.0
        return _to_grid(volume, grid)

    config = {"importer": kind, "native_shape": list(shape), **config}
    names, units = targets if targets is not None else (None, None)
    writer = DatasetWriter(output, shape=grid, spacing_mm=spacing,
                           n_references=len(references), n_samples=len(samples),
                           config=config, source=f"import:{kind}", volume_dtype=volume_dtype,
                           store_names=True, extra_fields=extra_fields, target_names=names,
                           target_units=units, compression=compression)
    try:
        with writer:
            for j, (source, name) in enumerate(zip(references, reference_names)):
                volume = checked(source, name)
                writer.write_reference(j, volume[0] if targets is not None else volume,
                                       name=name)
            for i, s in enumerate(progress(samples, total=len(samples), desc=f"import {kind}")):
                volume, values = checked(s.source, s.name) if targets is not None else \
                    (checked(s.source, s.name), None)
                writer.write_sample(i, reference_index=s.reference, deformed=volume,
                                    force=s.force, subject=s.subject, sequence=s.sequence,
                                    time_s=s.time_s, extra=s.extra, name=s.name,
                                    targets=values)
    except DamagedDatasetError as exc:            # the writer has removed its .partial file
        raise InputError(f"{_culprit(exc.problem, samples, config)}: the imported values "
                         f"would make a {exc.problem}; {output} was not written") from None
    except BaseException:
        if writer.partial.is_file():               # an import is not resumable: leave nothing
            writer.partial.unlink()
        raise
    logger.info("imported %d samples (%d references) into %s", len(samples), len(references),
                output)
    return Path(output)


def _source_label(source) -> str:
    """How a message names a volume of the import plan: its file, or ``FILE frame T``."""
    if isinstance(source, tuple):
        path, t = source
        return f"{path} frame {t}"
    return str(source)


def _culprit(problem: str, samples: list[_Sample], config: dict) -> str:
    """The source a reader's ``problem`` comes from: the volume of the sample it names
    (``... at sample 3 ...``), else the import's sources."""
    match = re.search(r"\bsample (\d+)", problem)
    if match and int(match.group(1)) < len(samples):
        return _source_label(samples[int(match.group(1))].source)
    sources = [str(s) for s in config.get("sources", [])]
    return ", ".join(sources[:3]) + (", ..." if len(sources) > 3 else "") or "import"


def _spacing_or_error(spacing_mm, found, what: str):
    if spacing_mm is not None:
        return check_spacing(tuple(spacing_mm), what="spacing")
    if found is not None:
        return check_spacing(tuple(found), what=f"{what}: spacing_mm")
    raise InputError(f"{what} carries no voxel spacing; pass --spacing DZ DY DX (mm)")


def _list_volumes(sources, suffixes: Sequence[str], what: str) -> dict[str, Path]:
    """Volume files by file name: the files of one folder, or the given files."""
    sources = [Path(s) for s in ([sources] if isinstance(sources, (str, os.PathLike))
                                 else sources)]
    if not sources:
        raise InputError(f"no {what} given")
    files: list[Path] = []
    for src in sources:
        if src.is_dir():
            files.extend(sorted(p for p in src.iterdir()      # .name: hidden, skipped
                                if p.is_file() and not p.name.startswith(".")
                                and p.suffix.lower() in suffixes))
        elif src.is_file():
            files.append(src)
        else:
            raise InputError(f"{src}: no such file or folder")
    if not files:
        raise InputError(f"{', '.join(map(str, sources))}: no {what} "
                         f"({', '.join(suffixes)}) found")
    by_name: dict[str, Path] = {}
    for p in files:
        if p.name in by_name:
            raise InputError(f"{p}: file name also used by {by_name[p.name]}; names must be "
                             "unique across the sources")
        by_name[p.name] = p
    return by_name


def _plan_from_csv(volumes: dict[str, Path], forces_csv, reference, what: str):
    """Match a forces CSV to volume files; returns (reference paths, samples, labels)."""
    if forces_csv is None:
        raise InputError(f"the {what} importer needs a forces CSV (--forces FILE.csv with "
                         f"columns {','.join(_REQUIRED_COLUMNS)})")
    rows = read_forces_csv(forces_csv)

    def resolve(name: str, where: str) -> Path:
        """The source volume a row names: by file name, or by a path (relative to the CSV,
        or absolute) that leads to that very source file. A row never reaches a file
        outside the sources (``../x.npy``, ``/elsewhere/x.npy``)."""
        named = Path(name)
        volume = volumes.get(named.name)
        if volume is not None and len(named.parts) > 1:
            target = named if named.is_absolute() else Path(forces_csv).parent / named
            if target.resolve() != volume.resolve():
                volume = None
        if volume is None and (named.is_absolute() or len(named.parts) > 1):
            roots = sorted({str(p.parent) for p in volumes.values()})
            raise InputError(f"{where}: {name!r} is not a volume of the source folder(s) "
                             f"({', '.join(roots)}); a forces CSV names the volumes of its "
                             "sources, never files elsewhere")
        if volume is None:
            raise InputError(f"{where}: no volume {name!r} among the {len(volumes)} volumes "
                             f"({', '.join(list(volumes)[:5])}"
                             f"{', ...' if len(volumes) > 5 else ''})")
        return volume

    def option_path(name: str) -> Path:          # --reference: the user's own path
        if Path(name).name in volumes:
            return volumes[Path(name).name]
        if Path(name).is_file():
            return Path(name)
        return resolve(name, "--reference")

    default_ref = (option_path(str(reference)) if reference is not None
                   else next(iter(volumes.values())))
    subject_labels = _subject_ids([row.subject or "0" for row in rows])
    ref_paths: list[Path] = []
    samples: list[_Sample] = []
    for row in rows:
        where = f"{forces_csv} line {row.line}"
        path = resolve(row.file, where)
        ref = resolve(row.reference, where) if row.reference else default_ref
        if ref not in ref_paths:
            ref_paths.append(ref)
        samples.append(_Sample(source=path, reference=ref_paths.index(ref), force=row.force,
                               name=path.name, time_s=row.time_s,
                               subject=subject_labels[row.subject or "0"],
                               sequence=-1 if row.sequence is None else row.sequence))
    listed = {s.name for s in samples} | {p.name for p in ref_paths}
    unlisted = [name for name in volumes if name not in listed]
    if unlisted:
        last = rows[-1].line
        raise InputError(
            f"{forces_csv}: {len(volumes)} volumes but {len(rows)} rows (lines 2-{last}); "
            f"no row for {', '.join(map(repr, unlisted[:5]))}"
            f"{' ...' if len(unlisted) > 5 else ''} (add them after line {last} or remove "
            "them from the folder)")
    if all(row.sequence is None for row in rows) and any(np.isfinite(s.time_s) for s in samples):
        runs: dict[tuple[int, int], int] = {}
        for s in samples:
            s.sequence = runs.setdefault((s.subject, s.reference), len(runs))
    _check_time_order(forces_csv, rows, samples)
    return ref_paths, samples, subject_labels


def _check_time_order(forces_csv, rows: list[ForceRow], samples: list[_Sample]) -> None:
    """Time stamps of one sequence must not go backwards down the CSV (equal ones may: a
    coarse clock); a row that does is a mislabelled row or a clock reset, refused."""
    last: dict[int, tuple[float, int]] = {}
    for row, s in zip(rows, samples):
        if s.sequence < 0 or not np.isfinite(s.time_s):
            continue
        if s.sequence in last and s.time_s < last[s.sequence][0]:
            before, line = last[s.sequence]
            raise InputError(
                f"{forces_csv} line {row.line}: t = {s.time_s:g} s goes back from "
                f"t = {before:g} s on line {line} in the same sequence; time stamps of a "
                "sequence must not decrease (sort the rows by time, or give the runs "
                "separate 'sequence' ids)")
        last[s.sequence] = (s.time_s, row.line)


def _subject_ids(labels: list[str]) -> dict[str, int]:
    """Subject id of each label: integers keep their value, otherwise all labels are
    numbered in order of first appearance."""
    unique = list(dict.fromkeys(labels))
    if all(label.lstrip("-").isascii() and label.lstrip("-").isdigit() for label in unique):
        return {label: int(label) for label in unique}
    return {label: k for k, label in enumerate(unique)}


# --- the kinds ------------------------------------------------------------------------------
def import_folder(sources, output, *, forces_csv=None, spacing_mm=None, reference=None,
                  shape=None, compression="zstd") -> Path:
    """Import a folder of volumes (or a list of volume files) labelled by a forces CSV.

    Parameters
    ----------
    sources : path or sequence of paths
        One or more folders (their files with a readable suffix, in name order) or files.
    output : path
        Dataset file to write.
    forces_csv : path
        See :func:`read_forces_csv`. Every volume that is not a reference needs a row;
        a reference with a row is also a sample (paired with itself).
    spacing_mm : sequence of 3 float, optional
        ``(dz, dy, dx)`` in mm; default: read from the reference file (NRRD, NPZ).
    reference : str, optional
        File name of the reference volume of rows without a ``reference`` column entry;
        default: the first volume in name order.
    shape : sequence of 3 int, optional
        Resample every volume to this working grid (block averaging when it divides).

    Returns
    -------
    Path
        The dataset file.
    """
    check_output_path(output, overwrite=True)   # a folder is refused before any work
    volumes = _list_volumes(sources, volume_suffixes(), "volume files")
    ref_paths, samples, labels = _plan_from_csv(volumes, forces_csv, reference, "folder")
    first, found = read_volume(ref_paths[0])
    spacing = _spacing_or_error(spacing_mm, found, str(ref_paths[0]))

    def load(path):
        volume, carried = read_volume(path)
        if spacing_mm is None:             # --spacing overrides what the files carry
            _check_same_spacing(ref_paths[0], found, path, carried)
        return volume

    return _write_dataset(
        output, kind="folder", references=ref_paths,
        reference_names=[p.name for p in ref_paths], samples=samples,
        load=load, shape=first.shape, spacing_mm=spacing,
        target_shape=shape, compression=compression,
        config={"sources": [str(s) for s in np.atleast_1d(sources)],
                "forces_csv": str(forces_csv), "subject_labels": labels})


def _check_same_spacing(first: Path, spacing, path: Path, carried) -> None:
    """Refuse a volume file that carries another spacing than the first reference's (the
    spacing the dataset is written with); a file that carries none is taken at it.

    Raises
    ------
    InputError
        Naming both files and their spacings.
    """
    if carried is None or same_spacing(carried, spacing):
        return
    raise InputError(f"{path}: spacing_mm {format_spacing(carried)} differs from "
                     f"{format_spacing(spacing)} of {first}; import volumes of one spacing "
                     "together (or pass --spacing DZ DY DX to override what the files carry)")


def import_thorlabs(sources, output, *, forces_csv=None, spacing_mm=None, reference=None,
                    shape=None, compression="zstd") -> Path:
    """Import Thorlabs ``.oct`` archives labelled by a forces CSV (as :func:`import_folder`).

    dB intensities are mapped to [0, 1] through one window for all files, set by the first
    reference volume (:func:`~hybridforce.data.thorlabs.db_window`, 60 dB below its 99.9th
    percentile); ``Raw`` integer data are scaled by their type's maximum.
    """
    from hybridforce.data.thorlabs import db_to_unit, db_window, read_thorlabs_oct

    check_output_path(output, overwrite=True)   # a folder is refused before any work
    volumes = _list_volumes(sources, [".oct"], "Thorlabs .oct files")
    ref_paths, samples, labels = _plan_from_csv(volumes, forces_csv, reference, "thorlabs")
    first = read_thorlabs_oct(ref_paths[0], spacing=spacing_mm is None)
    window = db_window(first.data, what=str(ref_paths[0])) if first.is_db else None
    spacing = _spacing_or_error(spacing_mm, first.spacing_mm, str(ref_paths[0]))

    def load(path):
        vol = read_thorlabs_oct(path, spacing=False)   # the spacing is the first file's
        return db_to_unit(vol.data, window) if vol.is_db else to_unit_intensity(vol.data)

    return _write_dataset(
        output, kind="thorlabs", references=ref_paths,
        reference_names=[p.name for p in ref_paths], samples=samples, load=load,
        shape=first.data.shape, spacing_mm=spacing, target_shape=shape, compression=compression,
        config={"sources": [str(s) for s in np.atleast_1d(sources)],
                "forces_csv": str(forces_csv), "subject_labels": labels,
                "db_window": None if window is None else list(window)})


_TIME_KEYS = ("time_s", "t", "times", "timestamps")


def _recording_volume(vols, t: int, what: str) -> np.ndarray:
    frame = np.asarray(vols[t])
    frame = frame.reshape([n for n in frame.shape if n != 1] or [1])
    if frame.ndim != 3:
        raise InputError(f"{what}: 'vols' frames have shape {vols.shape[1:]}, expected "
                         "(Z, Y, X) (a singleton channel axis is allowed)")
    return to_unit_intensity(frame, what=what)


def import_recording4d(sources, output, *, forces_csv=None, spacing_mm=None, reference=None,
                       shape=None, compression="zstd") -> Path:
    """Import HDF5 recordings of the 4D follow-up, one sequence per file.

    How the keys are read:

    - ``vols`` (T, Z, Y, X), optionally with a singleton channel axis: volume ``t`` of the
      time series, depth first; intensities scaled as in :mod:`hybridforce.data.readers`.
    - ``forces_t_mean`` (T, 3): the force (N, Fx Fy Fz in the volume frame) averaged over
      volume ``t``'s acquisition window; the label of sample ``t``.
    - ``indices_0``: which frames are references (unloaded volumes). With T entries it is
      read as the reference frame of each sample; otherwise as the list of reference frames,
      and each frame pairs with the latest reference at or before it (so the list must
      include frame 0). Reference frames are samples too (paired with themselves).
    - Times from ``time_s``/``t``/``times``/``timestamps`` (s) when present, else from a
      ``volume_rate_hz`` attribute (one number in :data:`VOLUME_RATE_RANGE_HZ`), else NaN;
      times must not decrease (NaN marks an unknown one). Spacing from a ``spacing_mm``
      attribute of the file or of ``vols``, else ``spacing_mm``.

    Every file becomes one sequence (id = its position in ``sources``); subject 0.
    """
    import h5py

    check_output_path(output, overwrite=True)   # a folder is refused before any work
    if forces_csv is not None or reference is not None:
        raise InputError("recording4d files carry their own forces and references; drop "
                         "--forces/--reference")
    files = [Path(s) for s in ([sources] if isinstance(sources, (str, os.PathLike))
                               else sources)]
    references: list[tuple[Path, int]] = []
    samples: list[_Sample] = []
    native_shape = found_spacing = None
    for k, path in enumerate(files):
        if not path.is_file():
            raise InputError(f"{path}: no such recording file")
        try:
            f = h5py.File(path, "r")
        except OSError:
            raise InputError(f"{path}: not a readable HDF5 recording (truncated or "
                             "foreign)") from None
        with f:
            missing = [key for key in ("vols", "forces_t_mean", "indices_0") if key not in f]
            if missing:
                raise InputError(f"{path}: recording lacks key(s) {', '.join(missing)} "
                                 f"(has {', '.join(f.keys())})")
            vols, forces = f["vols"], _recording_numbers(f, "forces_t_mean", path)
            n_frames = vols.shape[0]
            if forces.shape != (n_frames, 3):
                raise InputError(f"{path}: 'forces_t_mean' has shape {forces.shape}, expected "
                                 f"({n_frames}, 3) for {n_frames} volumes")
            frame_refs = _reference_frames(np.asarray(f["indices_0"]).reshape(-1), n_frames,
                                           path)
            times = _recording_times(f, n_frames, path)
            spacing = f.attrs.get("spacing_mm", vols.attrs.get("spacing_mm"))
            if found_spacing is None and spacing is not None:
                try:
                    if np.asarray(spacing).dtype.kind not in "iuf":   # text, booleans
                        raise TypeError(spacing)
                    found_spacing = tuple(float(s) for s in
                                          np.asarray(spacing, dtype=np.float64).reshape(3))
                except (TypeError, ValueError):
                    raise InputError(f"{path}: attribute spacing_mm must be three numbers "
                                     f"(dz, dy, dx) in mm, got {spacing!r}") from None
                check_spacing(found_spacing, what=f"{path}: attribute spacing_mm")
            if native_shape is None:
                native_shape = _recording_volume(vols, 0, str(path)).shape
        for t in range(n_frames):
            key = (path, int(frame_refs[t]))
            if key not in references:
                references.append(key)
            samples.append(_Sample(source=(path, t), reference=references.index(key),
                                   force=forces[t], name=f"{path.name}:{t}",
                                   time_s=float(times[t]), sequence=k))
    spacing = _spacing_or_error(spacing_mm, found_spacing, str(files[0]))

    def load(source):
        path, t = source
        with h5py.File(path, "r") as f:
            return _recording_volume(f["vols"], t, f"{path} frame {t}")

    return _write_dataset(
        output, kind="recording4d", references=references,
        reference_names=[f"{p.name}:{t}" for p, t in references], samples=samples, load=load,
        shape=native_shape, spacing_mm=spacing, target_shape=shape, compression=compression,
        config={"sources": [str(p) for p in files]})


#: Volume rates a ``volume_rate_hz`` attribute may give: one volume per 1000 s to 1 MHz.
VOLUME_RATE_RANGE_HZ = (1e-3, 1e6)


def _recording_numbers(f, key: str, path: Path) -> np.ndarray:
    """The numeric dataset ``key`` of a recording as float64.

    Raises
    ------
    InputError
        ``key`` is a group, or holds text, booleans or other values that are not numbers.
    """
    import h5py

    node = f[key]
    if not isinstance(node, h5py.Dataset):
        raise InputError(f"{path}: '{key}' is an HDF5 group, expected an array of numbers")
    if node.dtype.kind not in "iuf":
        kind = "string" if node.dtype.kind in "SUO" else node.dtype.name
        raise InputError(f"{path}: '{key}' holds {kind} values, not numbers")
    return np.asarray(node[()], dtype=np.float64)


def _volume_rate(value, path: Path) -> float:
    """The ``volume_rate_hz`` attribute as a float in :data:`VOLUME_RATE_RANGE_HZ`.

    Raises
    ------
    InputError
        Not one real number (text, a list, a boolean), not finite, or outside the range
        (0 or a negative rate would give NaN or backward times).
    """
    low, high = VOLUME_RATE_RANGE_HZ
    array = np.asarray(value)
    ok = array.size == 1 and array.dtype.kind in "iuf"
    rate = float(array.reshape(-1)[0]) if ok else float("nan")
    if not (ok and np.isfinite(rate) and low <= rate <= high):
        shown = value.tolist() if isinstance(value, (np.ndarray, np.generic)) else value
        if isinstance(shown, bytes):
            shown = shown.decode(errors="replace")
        raise InputError(f"{path}: attribute volume_rate_hz must be one finite number of "
                         f"volumes per second in {low:g} .. {high:g} Hz, got {shown!r}")
    return rate


def _recording_times(f, n_frames: int, path: Path) -> np.ndarray:
    """Acquisition time of every frame (s): from the first of :data:`_TIME_KEYS`, else
    ``volume_rate_hz``, else NaN.

    Raises
    ------
    InputError
        Times that are not numbers, of the wrong length, infinite, or going backwards
        (equal times may: a coarse clock); NaN marks an unknown time.
    """
    key = next((k for k in _TIME_KEYS if k in f), None)
    if key is not None:
        times = _recording_numbers(f, key, path).reshape(-1)
    elif "volume_rate_hz" in f.attrs:
        key = "volume_rate_hz"
        times = np.arange(n_frames) / _volume_rate(f.attrs["volume_rate_hz"], path)
    else:
        return np.full(n_frames, np.nan)
    if times.shape != (n_frames,):
        raise InputError(f"{path}: times '{key}' have shape {times.shape}, expected "
                         f"({n_frames},) for {n_frames} volumes")
    infinite = np.flatnonzero(np.isinf(times))
    if infinite.size:
        t = int(infinite[0])
        raise InputError(f"{path}: {key}[{t}] = {times[t]:g} s is not a finite number; an "
                         "unknown time is NaN")
    known = np.flatnonzero(np.isfinite(times))
    back = np.flatnonzero(np.diff(times[known]) < 0)
    if back.size:
        before, t = int(known[back[0]]), int(known[back[0] + 1])
        raise InputError(f"{path}: {key}[{t}] = {times[t]:g} s goes back from {key}[{before}] "
                         f"= {times[before]:g} s; the times of a recording must not decrease")
    return times


def _reference_frames(indices: np.ndarray, n_frames: int, path: Path) -> np.ndarray:
    """The reference frame of every frame, from ``indices_0`` (see import_recording4d)."""
    if indices.size == 0:
        raise InputError(f"{path}: 'indices_0' is empty; it must name the reference frames")
    if indices.dtype.kind not in "iu" and not np.all(indices == np.round(indices)):
        raise InputError(f"{path}: 'indices_0' must hold frame indices, got {indices[:5]}")
    indices = indices.astype(np.int64)
    if indices.min() < 0 or indices.max() >= n_frames:
        raise InputError(f"{path}: 'indices_0' values must lie in [0, {n_frames}), got "
                         f"{indices.min()}..{indices.max()}")
    if indices.size == n_frames:
        return indices
    refs = np.unique(indices)
    if refs[0] > 0:                # no reference at or before frames 0 .. refs[0] - 1
        raise InputError(f"{path}: 'indices_0' = {refs.tolist()[:5]}: frame(s) 0..{refs[0] - 1} "
                         f"come before the first reference frame {refs[0]}, and a frame pairs "
                         "with the latest reference at or before it; list frame 0 as a "
                         f"reference, or give one reference frame per volume ({n_frames} "
                         "entries)")
    latest = np.searchsorted(refs, np.arange(n_frames), side="right") - 1
    return refs[latest]


def import_needle_poses(sources, output, *, forces_csv=None, spacing_mm=None, reference=None,
                        shape=None, artefact_rows="keep", compression="zstd") -> Path:
    """Import the 3DOCT 6-DoF needle-pose ``.npz`` files: real volumes labelled by a pose.

    Each file holds ``data`` (uint8, (512, 64, 64), depth first: taken as (Z, Y, X)) and
    ``pos`` (6,), the hexapod pose (three translations in mm, three rotations in degrees).
    Files are taken in the order of their names read as numbers (the names are acquisition
    time stamps in seconds, so this is acquisition order; a name that is not a finite
    number is refused, hidden files are skipped); the reference is ``reference`` or the
    first file (the zero pose). Every file is a sample paired with the reference, with

    - targets :data:`NEEDLE_POSES_TARGET_NAMES` (``pos`` in its order) in
      :data:`NEEDLE_POSES_TARGET_UNITS`; forces NaN (unknown); ``/samples/pose`` (the
      simulator's tool pose) NaN;
    - ``time_s``: seconds since the first file's time stamp, which is
      ``config["time_origin_unix_s"]``;
    - the volume as uint8, bit for bit, except where ``artefact_rows="zero"``.

    Parameters
    ----------
    sources : path or sequence of paths
        Folder(s) of ``.npz`` files, or the files.
    output : path
        Dataset file to write.
    spacing_mm : sequence of 3 float, optional
        ``(dz, dy, dx)`` in mm; default :data:`NEEDLE_POSES_SPACING_MM`, the nominal
        3 x 3 x 3 mm field of view. Measured on the 1,000 shared volumes, the needle moves
        0.61 times as many Y voxels per hexapod millimetre as the nominal 47 µm pitch
        predicts, i.e. an apparent Y pitch of about 77 µm
        (:data:`NEEDLE_POSES_MEASURED_SPACING_MM`); pass that spacing to register the
        needle in true millimetres.
    reference : str, optional
        File name of the reference volume (default: the first file).
    shape : sequence of 3 int, optional
        Resample to this working grid (the volumes become float16).
    artefact_rows : {"keep", "zero"}
        The two saturated bands of the device's own reflections in every file,
        :data:`NEEDLE_POSES_ARTEFACT_BANDS` (rows 0-7 and 20-23), brighter than the needle.
        ``"keep"`` (default) stores them untouched: their intensity follows the slow drift
        of the set-up over the recording (the needle's apparent depth moves by 20-35 µm
        and the band intensity with it), so pose features read their statistics, and
        skip those rows when they look for the needle. ``"zero"`` sets them to 0, for
        pipelines that take the brightest voxel of each A-scan as the surface.
    compression : {"zstd", "gzip", "lzf", "none"}
        Filter of the stored volumes (see :data:`~hybridforce.data.container.COMPRESSIONS`).
    """
    check_output_path(output, overwrite=True)   # a folder is refused before any work
    if forces_csv is not None:
        raise InputError("the needle-pose data carry no forces; use the 'folder' importer "
                         "to label .npz volumes with a forces CSV")
    artefact_rows = look_up_option(artefact_rows, ("keep", "zero"), what="artefact_rows")
    volumes = _in_time_order(_list_volumes(sources, [".npz"], "needle-pose .npz files"))
    ref_path = volumes[Path(reference).name] if reference is not None and \
        Path(reference).name in volumes else None
    if reference is not None and ref_path is None:
        raise InputError(f"--reference {reference!r}: not among the {len(volumes)} .npz files")
    ref_path = ref_path or next(iter(volumes.values()))
    native_shape = _needle_native_shape(next(iter(volumes.values())))
    stamps = np.array([_time_stamp(path) for path in volumes.values()])
    origin = float(stamps[0])
    bands = _artefact_bands(native_shape[0])

    def load(path):
        volume, pos = _read_needle_npz(path, native_shape)
        if artefact_rows == "zero":
            for start, stop in bands:
                volume[start:stop] = 0
        return volume, pos

    samples = [_Sample(source=path, reference=0, force=np.full(3, np.nan), name=name,
                       time_s=float(stamp - origin))
               for (name, path), stamp in zip(volumes.items(), stamps)]
    return _write_dataset(
        output, kind="needle_poses", references=[ref_path], reference_names=[ref_path.name],
        samples=samples, load=load, shape=native_shape, spacing_mm=_spacing_or_error(
            NEEDLE_POSES_SPACING_MM if spacing_mm is None else spacing_mm, None, ""),
        target_shape=shape, volume_dtype="uint8", compression=compression,
        targets=(NEEDLE_POSES_TARGET_NAMES, NEEDLE_POSES_TARGET_UNITS),
        config={"sources": [str(s) for s in np.atleast_1d(sources)],
                "artefact_rows": artefact_rows, "artefact_bands": [list(b) for b in bands],
                "time_origin_unix_s": origin,
                "pose": "hexapod pos: tx, ty, tz (mm), rx, ry, rz (degrees)"})


def _artefact_bands(n_rows: int) -> list[tuple[int, int]]:
    """:data:`NEEDLE_POSES_ARTEFACT_BANDS` on a grid of ``n_rows`` depth rows."""
    scale = n_rows / NEEDLE_POSES_NATIVE_ROWS
    return [(int(np.floor(a * scale)), int(np.ceil(b * scale)))
            for a, b in NEEDLE_POSES_ARTEFACT_BANDS]


def _time_stamp(path: Path) -> float:
    """The acquisition time stamp (s) a needle-pose file is named by (``1565077565.98.npz``).

    Raises
    ------
    InputError
        The name is not a finite number (``inf.npz``, ``1e400.npz``, ``scan.npz``).
    """
    try:
        stamp = float(path.stem)
    except ValueError:
        stamp = float("nan")
    if not np.isfinite(stamp):
        raise InputError(f"{path}: file name {path.stem!r} is not a time stamp; needle-pose "
                         "files are named by their acquisition time, a finite number of "
                         "seconds (1565077565.9816186.npz)")
    return stamp


def _in_time_order(volumes: dict[str, Path]) -> dict[str, Path]:
    """The files by their numeric time stamp (``9.npz`` before ``10.npz``), ties by name."""
    return dict(sorted(volumes.items(), key=lambda item: (_time_stamp(item[1]), item[0])))


def _read_needle_npz(path: Path, shape=None) -> tuple[np.ndarray, np.ndarray]:
    """``(data, pos)`` of one needle-pose archive: the uint8 volume and the 6 pose values."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            if "data" not in archive.files or "pos" not in archive.files:
                raise InputError(f"{path}: expected arrays 'data' and 'pos', found "
                                 f"{archive.files}")
            data = npz_member(archive, "data", path)
            pos = _real_pos(npz_member(archive, "pos", path), path)
    except (OSError, ValueError, EOFError, AttributeError, zipfile.BadZipFile) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable .npz archive ({exc})") from None
    if pos.shape != (6,):
        raise InputError(f"{path}: 'pos' has {pos.size} values, expected 6 (x, y, z mm; three "
                         "rotations, degrees)")
    if data.ndim != 3 or (shape is not None and data.shape != tuple(shape)):
        raise InputError(f"{path}: 'data' has shape {data.shape}, expected "
                         f"{tuple(shape) if shape is not None else '(Z, Y, X)'}")
    if data.dtype != np.uint8:
        data = np.round(to_unit_intensity(data, what=str(path)) * 255).astype(np.uint8)
    return data, pos


def _real_pos(pos: np.ndarray, path: Path) -> np.ndarray:
    """``pos`` of a needle-pose archive as float64 values, flattened.

    Raises
    ------
    InputError
        Values that are not real numbers (complex, text, booleans) or are infinite (NaN
        stays: an unknown pose value).
    """
    pos = np.asarray(pos)
    if pos.dtype.kind not in "iuf":
        kind = "string" if pos.dtype.kind in "SUO" else pos.dtype.name
        raise InputError(f"{path}: 'pos' holds {kind} values, expected 6 real numbers (x, y, "
                         "z mm; three rotations, degrees)")
    pos = pos.astype(np.float64).reshape(-1)
    infinite = np.flatnonzero(np.isinf(pos))
    if infinite.size:
        k = int(infinite[0])
        raise InputError(f"{path}: 'pos'[{k}] = {pos[k]:g} is not a finite number")
    return pos


def _needle_native_shape(path: Path) -> tuple[int, int, int]:
    return tuple(int(n) for n in _read_needle_npz(path)[0].shape)


#: Importers by kind (``hybridforce import KIND``).
IMPORTERS: dict[str, Callable[..., Path]] = {
    "folder": import_folder,
    "thorlabs": import_thorlabs,
    "recording4d": import_recording4d,
    "needle_poses": import_needle_poses,
}


def import_dataset(kind: str, sources, output, *, forces_csv=None, spacing_mm=None,
                   reference=None, shape=None, overwrite: bool = False, compression="zstd",
                   **options) -> Path:
    """Import real data of ``kind`` (one of :data:`IMPORTERS`) into a dataset file.

    Parameters
    ----------
    kind : str
        ``folder``, ``thorlabs``, ``recording4d`` or ``needle_poses`` (``-`` may stand for
        ``_``: ``needle-poses``).
    sources : path or sequence of paths
        Input folder(s) or file(s).
    output : path
        Dataset file to write (``.h5``).
    forces_csv : path, optional
        Forces CSV (``folder`` and ``thorlabs``; see :func:`read_forces_csv`).
    spacing_mm : sequence of 3 float, optional
        ``(dz, dy, dx)`` in mm, when the source does not carry it (or to override it).
    reference : str, optional
        The reference volume's file name (``folder``, ``thorlabs``, ``needle_poses``).
    shape : sequence of 3 int, optional
        Resample to this working grid (Z, Y, X), at least
        :data:`~hybridforce.grid.MIN_GRID_EDGE` voxels along every axis.
    overwrite : bool
        Replace an existing ``output`` (otherwise an existing file is an InputError).
    compression : {"zstd", "gzip", "lzf", "none"}
        Lossless filter of the stored volumes.
    **options
        Options of one kind only, e.g. ``artefact_rows`` of :func:`import_needle_poses`.

    Returns
    -------
    Path
    """
    kind = look_up_option(str(kind).replace("-", "_"), IMPORTERS, what="importer")
    importer = IMPORTERS[kind]
    unknown = sorted(set(options) - set(inspect.signature(importer).parameters))
    if unknown:
        raise InputError(f"the {kind} importer has no option {unknown[0]!r}")
    if shape is not None:
        shape = check_grid_shape(shape)   # before any file is read
    check_output_path(output, overwrite=overwrite)
    return importer(sources, output, forces_csv=forces_csv, spacing_mm=spacing_mm,
                    reference=reference, shape=shape, compression=compression, **options)
