"""The identity of a study's data set file, to notice that it changed under the study.

A study reads its data set many times: once per feature chunk and once per pipeline cell,
in several processes, and again on ``--resume``. If the file is replaced or rewritten in
between, the cells would silently mix two data sets. :func:`dataset_identity` records what
identifies the file — its size, modification time and the SHA-256 of its bytes (read once,
when a study starts) — and :func:`dataset_change` says what differs from that record now.
While size and modification time are unchanged only ``stat`` is read; otherwise the bytes
decide, so a file that was merely touched or copied without ``-p`` is still the same file.
Anything else stops the study with :class:`DatasetChangedError` (an
:class:`~hybridforce.errors.InputError`).
"""

from __future__ import annotations

import hashlib
import os
from datetime import UTC, datetime
from pathlib import Path

from hybridforce.errors import InputError

__all__ = ["DatasetChangedError", "dataset_identity", "dataset_change", "stat_unchanged",
           "check_dataset_unchanged", "file_sha256"]

_READ_BYTES = 8 << 20


class DatasetChangedError(InputError):
    """The data set file of a running (or resumed) study is not the one it started with."""


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of the bytes of ``path`` (read in 8 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(_READ_BYTES):
            digest.update(block)
    return digest.hexdigest()


def dataset_identity(path: str | os.PathLike, fingerprint: str | None = None) -> dict:
    """What identifies the data set file ``path`` now (reads the whole file once).

    Parameters
    ----------
    path : str or Path
        The data set file.
    fingerprint : str, optional
        Its :attr:`~hybridforce.data.Dataset.fingerprint`, recorded for the messages.

    Returns
    -------
    dict
        ``path`` (as given: the study's cells name the file so), ``absolute_path``, ``size``
        (bytes), ``mtime_ns``, ``modified`` (ISO time), ``fingerprint`` and ``sha256``.
    """
    path = Path(path)
    stat = path.stat()
    return {"path": str(path), "absolute_path": str(path.absolute()), "size": stat.st_size,
            "mtime_ns": stat.st_mtime_ns, "modified": _iso(stat.st_mtime_ns),
            "fingerprint": fingerprint, "sha256": file_sha256(path)}


def _iso(mtime_ns: int) -> str:
    return datetime.fromtimestamp(mtime_ns / 1e9, UTC).isoformat(timespec="seconds")


def stat_unchanged(recorded: dict) -> bool:
    """Whether the recorded file has still the recorded size and modification time."""
    try:
        stat = Path(recorded["path"]).stat()
    except OSError:
        return False
    return stat.st_size == recorded.get("size") and stat.st_mtime_ns == recorded.get("mtime_ns")


def dataset_change(recorded: dict, path: str | os.PathLike | None = None) -> str | None:
    """What differs between the file now and its ``recorded`` identity, or None if nothing.

    Parameters
    ----------
    recorded : dict
        From :func:`dataset_identity`.
    path : str or Path, optional
        The file to compare (default: the recorded path).
    """
    path = Path(path if path is not None else recorded["path"])
    try:
        stat = path.stat()
    except OSError as exc:
        return f"it is gone ({exc.strerror})"
    if stat.st_size == recorded.get("size") and stat.st_mtime_ns == recorded.get("mtime_ns"):
        return None
    modified = f"modified {recorded.get('modified')} -> {_iso(stat.st_mtime_ns)}"
    if stat.st_size != recorded.get("size"):
        return f"size {recorded.get('size')} -> {stat.st_size} bytes, {modified}"
    if file_sha256(path) != recorded.get("sha256"):
        return f"other content of the same size, {modified}"
    return None


def check_dataset_unchanged(recorded: dict, *, when: str) -> None:
    """Raise :class:`DatasetChangedError` when the file is not the ``recorded`` one.

    Parameters
    ----------
    recorded : dict
        From :func:`dataset_identity` when the study loaded it.
    when : str
        Where the study noticed (``"while the study ran"``), for the message.
    """
    change = dataset_change(recorded)
    if change is not None:
        raise DatasetChangedError(
            f"{recorded['path']}: the data set file changed {when} ({change}); the results "
            "would mix two data sets, so the study stopped; restore the file and rerun with "
            "--resume, or run into a new --out")
