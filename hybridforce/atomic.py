"""Writes that are all or nothing: a file or folder appears complete under its name, or not.

Every helper writes to a hidden temporary sibling (same folder, hence same file system) and
renames it into place with ``os.replace``, which is atomic on POSIX and Windows. A process
killed mid-write leaves at most a ``.*.tmp*`` file, never a truncated result; readers and
resumed runs therefore trust any file they find under its final name.
"""

from __future__ import annotations

import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from hybridforce.serialization import dumps

__all__ = ["atomic_path", "atomic_directory", "atomic_write_text", "atomic_write_bytes",
           "atomic_write_json", "atomic_savez", "check_replaceable"]


def check_replaceable(path: str | os.PathLike) -> None:
    """Refuse to write over ``path`` when it is not a regular file (or nothing yet).

    A rename replaces whatever has the name: a named pipe, a device (``/dev/full`` as root)
    or a socket would become a plain file, and a dangling link would be replaced by one.
    Links to regular files are fine (the link is replaced, its target left alone).

    Raises
    ------
    InputError
        ``path`` is a folder, a named pipe, a device, a socket or a dangling link.
    """
    import stat

    from hybridforce.errors import InputError

    path = Path(path)
    try:
        mode = path.lstat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        return                                 # nothing there (the writer says why not)
    if stat.S_ISLNK(mode):
        try:
            mode = path.stat().st_mode
        except OSError:
            raise InputError(f"{path}: is a link to nothing; remove it or write elsewhere") \
                from None
    if not stat.S_ISREG(mode):
        kind = ("a folder" if stat.S_ISDIR(mode) else "a named pipe" if stat.S_ISFIFO(mode)
                else "a device" if stat.S_ISCHR(mode) or stat.S_ISBLK(mode)
                else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")
        raise InputError(f"{path}: is {kind}, not a file that can be replaced")


def _temporary_sibling(path: Path, suffix: str = "") -> Path:
    """A hidden name beside ``path``, unique to this process and call (workers may write
    the same file at the same time)."""
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = "") -> Iterator[Path]:
    """A temporary path to write ``path`` through; renamed to ``path`` when the block ends.

    Parameters
    ----------
    path : str or Path
        The final file.
    suffix : str
        Ending of the temporary name, for writers that insist on one (``".npz"``).

    Yields
    ------
    Path
        Write the complete file here. If the block raises, it is removed and ``path`` is
        left as it was.
    """
    path = Path(path)
    check_replaceable(path)
    tmp = _temporary_sibling(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@contextmanager
def atomic_directory(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary folder that replaces the folder ``path`` when the block ends.

    An existing ``path`` is removed only after the new folder is complete; the two renames
    leave, at any moment, either the old folder, the new one, or (for an instant) none.
    """
    path = Path(path)
    tmp = _temporary_sibling(path)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        if path.exists():
            old = _temporary_sibling(path, ".old")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def check_output_file(path: str | os.PathLike, *, overwrite: bool, what: str = "output",
                      protected=()) -> Path:
    """The checks every writer of a named output file makes before any work starts.

    Refuses a folder, a special file or a dangling link (:func:`check_replaceable`), an
    existing file without ``overwrite``, a missing parent folder, and a path that is, or
    lies inside, one of ``protected`` (what the command reads: its data set, the study
    folder whose model it runs).

    Parameters
    ----------
    path : str or Path
    overwrite : bool
        ``--force`` was given.
    what : str
        What is written, for the messages ("recording", "predictions CSV").
    protected : iterable of (str or Path, str)
        Files and folders the output must not replace or enter, each with what it is to
        the command ("the data set being predicted", "the study folder").

    Returns
    -------
    Path
    """
    from hybridforce.errors import InputError

    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give a file name for the {what}")
    check_replaceable(path)
    target = path.resolve()
    for other, label in protected:
        other = Path(other)
        if target == other.resolve():
            raise InputError(f"{path}: is {label}; write the {what} elsewhere")
        if other.is_dir() and other.resolve() in target.parents:
            raise InputError(f"{path}: lies in {label} {other}; write the {what} elsewhere")
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise InputError(f"{path}: exists; use --force to replace the {what}")
    if str(path.parent) not in ("", ".") and not path.parent.is_dir():
        raise InputError(f"{path}: its folder {path.parent} does not exist")
    return path


def open_in_place(path: str | os.PathLike, *, newline: str | None = None):
    """Open a checked output (:func:`check_output_file`) for writing as it goes (a stream's
    recording, kept if the stream stops): a link in its place is replaced, never written
    through, and nothing but a regular file is opened (no FIFO to hang on)."""
    path = Path(path)
    if path.is_symlink():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0)
                 | getattr(os, "O_NONBLOCK", 0), 0o644)
    import stat

    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        from hybridforce.errors import InputError

        raise InputError(f"{path}: not a regular file; the recording is written to files "
                         "only")
    os.set_blocking(fd, True)
    return os.fdopen(fd, "w", encoding="utf-8", newline=newline)


def atomic_write_json(path: str | os.PathLike, value: Any, *, indent: int | None = 2) -> Path:
    """Write ``value`` as JSON (:func:`hybridforce.serialization.dumps`) atomically."""
    return atomic_write_text(path, dumps(value, indent=indent) + "\n")


def atomic_savez(path: str | os.PathLike, **arrays) -> Path:
    """``numpy.savez`` of ``arrays`` to ``path`` atomically (no pickled objects)."""
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)
    return Path(path)
