"""Train / validation / test splits of a dataset's samples.

``random_split`` draws samples independently; ``group_split`` keeps every group (a subject,
a sequence, a reference volume) on one side, so the test set holds only unseen groups, as in
the founding paper's porcine protocol (one unseen subject in test); ``time_split`` trains on
the earliest acquisitions and tests on the latest, as a fitted model meets later
acquisitions of the same set-up (slow drift included).

All return ``(train_idx, val_idx, test_idx)``: sorted ``int64`` arrays that are disjoint and
together cover ``range(n)``.

``read_split_file`` reads a published split instead (a JSON, YAML or CSV file of named
index lists, see its docstring): its arrays keep the order of the file, are disjoint and
need not cover ``range(n)`` (a sample in no list is not used).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from hybridforce.errors import InputError, nearest_name

__all__ = ["random_split", "group_split", "time_split", "check_ratios", "read_split_file",
           "load_split_file", "resolve_split", "SPLIT_FILE_PARTS", "SPLIT_FILE_SUFFIXES"]

logger = logging.getLogger(__name__)


def check_ratios(ratios) -> np.ndarray:
    """Validate split ratios and return them as ``(train, val, test)``.

    Parameters
    ----------
    ratios : sequence of 2 or 3 float
        ``(train, test)`` or ``(train, val, test)``; non-negative, summing to 1, train > 0.

    Returns
    -------
    ndarray of shape (3,), float64

    Raises
    ------
    InputError
        Wrong length, a negative or non-finite value, a sum other than 1 or no training part.
    """
    try:
        r = np.asarray(ratios, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"split ratios must be numbers, got {ratios!r}") from None
    if r.size == 2:
        r = np.array([r[0], 0.0, r[1]])
    if r.size != 3:
        raise InputError(f"split ratios must be (train, val, test) or (train, test), "
                         f"got {list(np.atleast_1d(ratios))}")
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise InputError(f"split ratios must be non-negative, got {r.tolist()}")
    if abs(r.sum() - 1.0) > 1e-6:
        raise InputError(f"split ratios must sum to 1, got {r.tolist()} (sum {r.sum():g})")
    if r[0] == 0:
        raise InputError(f"split ratios leave no training data: {r.tolist()}")
    return r


def _allocate(n: int, ratios: np.ndarray, what: str) -> np.ndarray:
    """Split ``n`` items into counts proportional to ``ratios`` (largest remainder).

    Every part with a positive ratio gets at least one item.
    """
    wanted = int(np.count_nonzero(ratios))
    if n < wanted:
        raise InputError(f"cannot split {n} {what} into {wanted} non-empty parts "
                         f"(ratios {ratios.tolist()})")
    exact = ratios * n
    counts = np.floor(exact).astype(np.int64)
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[: n - counts.sum()]] += 1
    for k in np.flatnonzero((counts == 0) & (ratios > 0)):
        donor = int(np.argmax(counts))
        counts[donor] -= 1
        counts[k] += 1
    return counts


def random_split(n: int, ratios: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0):
    """Split ``range(n)`` at random.

    Parameters
    ----------
    n : int
        Number of samples.
    ratios : sequence of float
        ``(train, val, test)`` fractions (or ``(train, test)``), summing to 1.
    seed : int
        Seed of the permutation; the same seed gives the same split.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        Sorted, disjoint, covering ``range(n)``.
    """
    n = int(n)
    if n < 1:
        raise InputError(f"cannot split {n} samples")
    r = check_ratios(ratios)
    counts = _allocate(n, r, "samples")
    perm = np.random.default_rng(seed).permutation(n)
    bounds = np.cumsum(counts)[:-1]
    return tuple(np.sort(part).astype(np.int64) for part in np.split(perm, bounds))


def time_split(times_s, ratios: Sequence[float] = (0.8, 0.1, 0.1)):
    """Split samples by acquisition time: the earliest to train, then val, the latest to test.

    Parameters
    ----------
    times_s : array-like of shape (n,)
        Acquisition time of each sample (s); finite.
    ratios : sequence of float
        ``(train, val, test)`` fractions (or ``(train, test)``), summing to 1.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        Sorted, disjoint, covering ``range(n)``; every training time is at or before every
        validation time, and those before every test time (ties keep the sample order).

    Raises
    ------
    InputError
        No samples, or a time that is not finite (an importer that did not know it).
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if t.size < 1:
        raise InputError("cannot split 0 samples")
    if not np.all(np.isfinite(t)):
        raise InputError(f"a split by time needs the acquisition time of every sample; "
                         f"{int(np.count_nonzero(~np.isfinite(t)))} of {t.size} are unknown")
    counts = _allocate(t.size, check_ratios(ratios), "samples")
    order = np.argsort(t, kind="stable")
    return tuple(np.sort(part).astype(np.int64)
                 for part in np.split(order, np.cumsum(counts)[:-1]))


def group_split(groups, ratios: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0, *,
                test_groups=None):
    """Split samples so that each group lies on one side only.

    Groups are shuffled with ``seed`` and dealt out whole: the number of groups on each
    side follows ``ratios`` (largest remainder, at least one group per non-empty side), so
    sample fractions follow the ratios only as closely as group sizes allow.

    Parameters
    ----------
    groups : array-like of shape (n,)
        Group label of each sample (``ds.subjects``, ``ds.sequences``,
        ``ds.reference_index``).
    ratios : sequence of float
        ``(train, val, test)`` fractions of the *groups* (or ``(train, test)``).
    seed : int
        Seed of the group shuffle.
    test_groups : sequence, optional
        Put exactly these groups in test (e.g. one held-out subject); the others are
        split between train and val by the renormalised ``ratios[:2]``.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        Sorted, disjoint, covering ``range(n)``; no group appears in two of them.
    """
    groups = np.asarray(groups)
    if groups.ndim != 1 or groups.size == 0:
        raise InputError(f"groups must be a non-empty 1-D array, got shape {groups.shape}")
    r = check_ratios(ratios)
    labels, inverse = np.unique(groups, return_inverse=True)
    rng = np.random.default_rng(seed)
    side = np.empty(len(labels), dtype=np.int64)
    if test_groups is not None:
        test_groups = np.atleast_1d(np.asarray(test_groups))
        unknown = np.setdiff1d(test_groups, labels)
        if unknown.size:
            raise InputError(f"test groups {unknown.tolist()} do not occur (groups: "
                             f"{labels.tolist()})")
        is_test = np.isin(labels, test_groups)
        rest = np.flatnonzero(~is_test)
        if rest.size == 0:
            raise InputError("test_groups leave no group for training")
        side[is_test] = 2
        tv = np.array([r[0], r[1], 0.0]) / (r[0] + r[1])
        counts = _allocate(rest.size, tv, "groups")
        side[rng.permutation(rest)] = np.repeat(np.arange(3), counts)
    else:
        counts = _allocate(len(labels), r, "groups")
        side[rng.permutation(len(labels))] = np.repeat(np.arange(3), counts)
    sample_side = side[inverse]
    logger.debug("group split: %s groups per side", np.bincount(side, minlength=3).tolist())
    return tuple(np.flatnonzero(sample_side == k).astype(np.int64) for k in range(3))


# -- published splits: a file of named index lists ------------------------------------------
#: The lists of a split file, in the order of the returned arrays.
SPLIT_FILE_PARTS = ("train", "val", "test")
#: File name endings of the split-file formats (case-insensitive).
SPLIT_FILE_SUFFIXES = {".json": "json", ".yaml": "yaml", ".yml": "yaml", ".csv": "csv"}
#: Header names of the sample column of a CSV split file.
_CSV_SAMPLE_COLUMNS = ("sample", "index", "name")
#: Most sample names searched for the nearest one to an unknown name (difflib is linear).
_MAX_NAMES_SEARCHED = 50_000


class _NotAnIndex(str):
    """A cell of a CSV ``index`` column that is no number."""


def _fail(path, where: str, message: str) -> InputError:
    """A one-line error naming the file and the entry at fault."""
    return InputError(f"{path}: {where}: {message}" if where else f"{path}: {message}")


def _short(value) -> str:
    """``repr`` of an entry, cut to 60 characters (a message stays one short line)."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _read_split_text(path: Path) -> str:
    """The text of a split file: its size bounded by
    :data:`~hybridforce.limits.JSON_FILE_BYTES` before a byte is read; UTF-8 (a leading
    byte-order mark, as spreadsheets write, is dropped)."""
    from hybridforce.limits import JSON_FILE_BYTES

    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise InputError(f"{path}: no such split file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the split file ({exc.strerror or exc})") \
            from None
    if not path.is_file():
        raise InputError(f"{path}: is not a file; expected a split file")
    JSON_FILE_BYTES.check(size, str(path))
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: is not a split file (not UTF-8 text, byte {exc.start})") \
            from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the split file ({exc.strerror or exc})") \
            from None
    return text.removeprefix("\ufeff")


def _parse_json(path: Path, text: str):
    def no_duplicates(pairs):  # JSON would keep the last of two lists without a word
        doc = {}
        for key, value in pairs:
            if key in doc:
                raise InputError(f"{path}: key {key!r} is written twice (a list may appear "
                                 "once)")
            doc[key] = value
        return doc

    try:
        return json.loads(text, object_pairs_hook=no_duplicates)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: is not valid JSON: {exc.msg} (line {exc.lineno}, column "
                         f"{exc.colno})") from None
    except RecursionError:
        raise InputError(f"{path}: is not a split file (nested too deeply)") from None


def _parse_yaml(path: Path, text: str):
    """What ``yaml.safe_load`` gives (the C safe loader when PyYAML has it), refusing a key
    written twice (YAML would keep the last one)."""
    import yaml

    loader_class = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    try:
        root = yaml.compose(text, Loader=loader_class)
        if root is None:
            return None
        if isinstance(root, yaml.MappingNode):
            lines: dict[str, int] = {}
            for key, _ in root.value:
                if isinstance(key, yaml.ScalarNode):
                    line = key.start_mark.line + 1
                    if key.value in lines:
                        raise InputError(f"{path}: key {key.value!r} is written twice, at "
                                         f"line {lines[key.value]} and line {line} (a list "
                                         "may appear once)")
                    lines[key.value] = line
        loader = loader_class("")
        try:
            return loader.construct_document(root)
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).replace("\n", " ")
        raise InputError(f"{path}: YAML syntax error{where}: {problem}") from None
    except RecursionError:
        raise InputError(f"{path}: is not a split file (nested too deeply)") from None


def _part_name(path: Path, value, where: str, what: str) -> str:
    """``value`` if it names a list (train, val, test), else an error with the nearest."""
    if isinstance(value, str) and value in SPLIT_FILE_PARTS:
        return value
    hint = nearest_name(str(value), SPLIT_FILE_PARTS)
    did_you_mean = f"; did you mean {hint!r}?" if hint else ""
    raise _fail(path, where, f"unknown {what} {_short(value)}{did_you_mean} (valid: "
                "'train', 'val', 'test')")


def _mapping_entries(path: Path, doc) -> dict[str, list]:
    if doc is None:
        raise InputError(f"{path}: the split file is empty; expected the lists 'train', "
                         "'val' (optional) and 'test'")
    if not isinstance(doc, dict):
        raise InputError(f"{path}: a split file holds a mapping of 'train', 'val' and 'test' "
                         f"to lists of samples, got a {type(doc).__name__}")
    parts: dict[str, list] = {}
    for key, values in doc.items():
        part = _part_name(path, key, "", "key")
        if values is None:
            values = []
        if not isinstance(values, list):
            raise _fail(path, part, f"expected a list of sample indices or names, got "
                        f"{_short(values)}")
        parts[part] = [(value, f"{part}[{i}]") for i, value in enumerate(values)]
    return parts


def _csv_columns(path: Path, header: list[str], line: int) -> tuple[int, str]:
    """``(index of the split column, kind of the sample column)`` from a CSV header."""
    columns = [cell.strip() for cell in header]
    if len(columns) != 2:
        raise _fail(path, f"line {line}", f"the header has {len(columns)} columns; a CSV "
                    "split file has two: 'sample' (or 'index' or 'name') and 'split'")
    valid = (*_CSV_SAMPLE_COLUMNS, "split")
    for column in columns:
        if column not in valid:
            hint = nearest_name(column, valid)
            did_you_mean = f"; did you mean {hint!r}?" if hint else ""
            raise _fail(path, f"line {line}", f"unknown column {_short(column)}{did_you_mean} "
                        "(a CSV split file has the columns 'sample', 'index' or 'name', and "
                        "'split')")
    if columns.count("split") != 1:
        raise _fail(path, f"line {line}", f"the header {columns} needs one 'split' column and "
                    "one 'sample', 'index' or 'name' column")
    split_column = columns.index("split")
    return split_column, columns[1 - split_column]


def _csv_value(text: str, column: str):
    """A CSV cell as an index (``int``) or a name (``str``): an ``index`` column holds
    indices, a ``name`` column names, a ``sample`` column either (a whole number, such as
    ``12`` or ``-3``, is an index)."""
    if column != "name" and re.fullmatch(r"[+-]?[0-9]+", text):
        return int(text)
    if column == "index":
        try:
            return float(text)  # 2.5: refused as a non-integer index, not as a name
        except ValueError:
            return _NotAnIndex(text)
    return text


def _csv_entries(path: Path, text: str) -> dict[str, list]:
    rows = csv.reader(io.StringIO(text, newline=""))
    parts: dict[str, list] = {part: [] for part in SPLIT_FILE_PARTS}
    columns = None
    try:
        for row in rows:
            where = f"line {rows.line_num}"
            if not any(cell.strip() for cell in row):
                continue  # a blank line
            if columns is None:
                columns = _csv_columns(path, row, rows.line_num)
                continue
            if len(row) != 2:
                fields = f"{len(row)} field{'s' if len(row) != 1 else ''}"
                raise _fail(path, where, f"{fields}, expected 2 (sample, split)")
            split_column, kind = columns
            part = _part_name(path, row[split_column].strip(), where, "split")
            sample = _csv_value(row[1 - split_column].strip(), kind)
            parts[part].append((sample, f"{where} ({part})"))
    except csv.Error as exc:
        raise _fail(path, f"line {rows.line_num}", f"malformed CSV ({exc})") from None
    if columns is None:
        raise InputError(f"{path}: the split file is empty; expected a header 'sample,split' "
                         "and one row per listed sample")
    return parts


def load_split_file(path: str | os.PathLike) -> dict[str, list]:
    """The entries of a split file as written, checked for form only (no data set needed).

    Parameters
    ----------
    path : str or Path
        The file (see :func:`read_split_file` for the formats).

    Returns
    -------
    dict
        ``{"train": [...], "val": [...], "test": [...]}``: lists of ``(entry, where)``, the
        index or name as written and its place in the file (``"train[3]"``,
        ``"line 5 (test)"``) for the messages of :func:`resolve_split`; a missing list is
        empty.

    Raises
    ------
    InputError
        One line naming the file: missing, not a file, too large, not UTF-8, an unknown
        format (file name ending), malformed JSON, YAML or CSV, a key written twice, an
        unknown key or split (with the nearest valid one), a list that is no list.
    """
    path = Path(path)
    fmt = SPLIT_FILE_SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise InputError(f"{path}: unknown split-file format {path.suffix or '(no ending)'!r};"
                         f" expected a file ending in {', '.join(SPLIT_FILE_SUFFIXES)}")
    text = _read_split_text(path)
    if fmt == "csv":
        parts = _csv_entries(path, text)
    else:
        doc = _parse_json(path, text) if fmt == "json" else _parse_yaml(path, text)
        parts = _mapping_entries(path, doc)
    return {part: parts.get(part, []) for part in SPLIT_FILE_PARTS}


class _Names:
    """Sample name -> index, for :func:`resolve_split`."""

    def __init__(self, names):
        self.names = [str(name) for name in names]
        self.index: dict[str, int] = {}
        self.repeated: set[str] = set()
        for i, name in enumerate(self.names):
            if self.index.setdefault(name, i) != i:
                self.repeated.add(name)


def _entry_index(entry, where: str, source, n_samples: int, names: _Names | None) -> int:
    """The sample index that one entry of a split file stands for."""
    if isinstance(entry, bool):
        raise _fail(source, where, f"{str(entry).lower()} is not a sample index or name")
    if isinstance(entry, _NotAnIndex):
        raise _fail(source, where, f"{_short(str(entry))} is not an integer index (the "
                    "column is 'index'; call it 'name' or 'sample' for sample names)")
    if isinstance(entry, int):
        if entry < 0:
            raise _fail(source, where, f"index {entry} is negative; indices are 0-based rows "
                        f"of the data set, 0 to {n_samples - 1}")
        if entry >= n_samples:
            raise _fail(source, where, f"index {entry} is out of range [0, {n_samples}) (the "
                        f"data set has {n_samples} samples)")
        return entry
    if isinstance(entry, float):
        whole = f" (write {int(entry)})" if entry.is_integer() else ""
        raise _fail(source, where, f"index {entry!r} is not an integer{whole}")
    if entry is None:
        raise _fail(source, where, "an empty entry (null) is not a sample index or name")
    if isinstance(entry, str):
        if names is None:
            raise _fail(source, where, f"sample name {_short(entry)} cannot be looked up: the "
                        "data set stores no sample names (/samples/name); list samples by "
                        "0-based index")
        if entry in names.repeated:
            twins = [k for k, name in enumerate(names.names) if name == entry]
            raise _fail(source, where, f"sample name {_short(entry)} belongs to "
                        f"{len(twins)} samples of the data set (indices {twins[:5]}); list "
                        "them by index")
        if entry in names.index:
            return names.index[entry]
        hint = (nearest_name(entry, names.index)
                if len(names.index) <= _MAX_NAMES_SEARCHED else None)
        did_you_mean = f"; did you mean {hint!r}?" if hint else ""
        raise _fail(source, where, f"unknown sample name {_short(entry)}{did_you_mean}")
    raise _fail(source, where, f"{_short(entry)} is not a sample index (an integer) or name "
                f"(a string) but a {type(entry).__name__}")


def resolve_split(parts: dict[str, list], n_samples: int, names=None, *,
                  source: str | os.PathLike = "split file"):
    """Sample indices of the entries of :func:`load_split_file`, every entry checked.

    Parameters
    ----------
    parts : dict
        ``{"train": [(entry, where), ...], "val": [...], "test": [...]}``.
    n_samples : int
        Samples of the data set; an index lies in ``[0, n_samples)``.
    names : sequence of str, optional
        The name of each sample (``ds.names``); None when the data set stores none (then
        any name is an error).
    source : str or Path
        The file, which starts every message.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        In the order of the file; disjoint.

    Raises
    ------
    InputError
        One line naming the file and the entry: a boolean, negative, non-integer or
        out-of-range index, a name the data set lacks (with the nearest one; any name when
        it stores none) or that several samples share, a sample listed twice in one list or
        in two lists, an empty train or test list.
    """
    n_samples = int(n_samples)
    lookup = _Names(names) if names is not None else None
    seen: dict[int, tuple[str, str]] = {}  # sample -> (list, place) where first listed
    out = []
    for part in SPLIT_FILE_PARTS:
        indices = []
        for entry, where in parts.get(part, []):
            i = _entry_index(entry, where, source, n_samples, lookup)
            if i in seen:
                first_part, first = seen[i]
                sample = f"sample {i}" + (f" ({_short(lookup.names[i])})" if lookup else "")
                if first_part == part:
                    raise _fail(source, where, f"{sample} is listed twice in {part} (also "
                                f"at {first})")
                raise _fail(source, where, f"{sample} is in both {first_part} and {part} "
                            f"(also at {first}); the lists must be disjoint")
            seen[i] = (part, where)
            indices.append(i)
        out.append(np.asarray(indices, dtype=np.int64))
    for part, idx in zip(SPLIT_FILE_PARTS, out):
        if part != "val" and idx.size == 0:
            raise InputError(f"{source}: the {part} list is empty or missing; a split file "
                             "needs at least one train and one test sample")
    return tuple(out)


def read_split_file(path: str | os.PathLike, n_samples: int, names=None):
    """The ``(train, val, test)`` sample indices of a published split, exactly as listed.

    Formats, by the file name's ending:

    * ``.json``, ``.yaml`` / ``.yml``: a mapping of ``train``, ``val`` and ``test`` to lists
      of samples (``val`` may be missing, empty or null); YAML is read with the safe loader;
    * ``.csv``: a header of two columns, ``sample`` (or ``index``, or ``name``) and
      ``split``, then one row per listed sample whose split is ``train``, ``val`` or
      ``test``.

    A sample is a 0-based row of the data set (an integer) or its name (a string, matched
    against ``names``, the data set's ``/samples/name``); in a CSV file a ``sample`` cell
    that is a whole number is an index, an ``index`` column holds indices only and a
    ``name`` column names only. A sample in no list is not used.

    Parameters
    ----------
    path : str or Path
        The split file; its size is bounded by :data:`~hybridforce.limits.JSON_FILE_BYTES`.
    n_samples : int
        Samples of the data set.
    names : sequence of str, optional
        Sample names, or None when the data set stores none.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        In the order of the file; disjoint; train and test non-empty.

    Raises
    ------
    InputError
        One line naming the file and the entry at fault (see :func:`load_split_file` and
        :func:`resolve_split`).
    """
    parts = resolve_split(load_split_file(path), n_samples, names, source=Path(path))
    logger.debug("split file %s: %d train / %d val / %d test samples", path,
                 *(p.size for p in parts))
    return parts
