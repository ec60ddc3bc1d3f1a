"""What a dataset file must be before it is read: the checks that refuse forged files.

A file is opened only when it is a regular file, an HDF5 file, a complete hybridforce data
set of this format version, with every node of the right kind (an array where an array
belongs, a group where a group does), attributes of the right types, and per-sample arrays
whose counts, dtypes and values agree (:func:`open_checked` and the helpers the reader's
:meth:`~hybridforce.data.reader.Dataset._layout_problem` calls). Every refusal is one
:class:`~hybridforce.errors.InputError` line naming the file and what is wrong.
"""

from __future__ import annotations

import json
import stat
from pathlib import Path

import numpy as np

from hybridforce.data.layout import (
    _DATASET_NODES,
    _GROUP_NODES,
    _SAMPLE_FIELDS,
    FORMAT,
    FORMAT_VERSION,
    _h5py,
    _name_unit_problem,
)
from hybridforce.errors import InputError

__all__: list[str] = []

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
