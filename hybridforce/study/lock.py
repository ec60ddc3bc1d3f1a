"""One study run per output folder: an exclusive lock file, ``<out>/study.lock``.

Two ``hybridforce study run`` into the same ``--out`` would write the same cells, markers and
``results.json`` at once. :func:`study_lock` lets one in and gives the other a one-line
:class:`~hybridforce.errors.InputError` naming the holder (pid, host, start time).

The lock is an ``fcntl.flock`` on the lock file, held while the study runs: the kernel
releases it when the holder exits, however it exits (even ``kill -9``), so a lock is never
left stale. On a file system without ``flock`` the file itself is the lock, created with
``O_EXCL``; a lock file left by a process that no longer runs on this host (its pid is gone,
or is now another process's) is then stale and taken over.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

from hybridforce.errors import InputError
from hybridforce.results.format import LOCK_FILE

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None

__all__ = ["study_lock", "lock_holder", "process_start_ticks"]

logger = logging.getLogger(__name__)

_NO_FLOCK = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


def process_start_ticks(pid: int) -> int | None:
    """When process ``pid`` started (clock ticks since boot, Linux), or None if unknown.

    Tells a live process from an earlier one that had the same pid.
    """
    try:
        stat = Path(f"/proc/{int(pid)}/stat").read_text()
    except OSError:
        return None
    try:
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (IndexError, ValueError):
        return None


def _holder_record() -> dict:
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "start_ticks": process_start_ticks(pid),
            "started": datetime.now(UTC).isoformat(timespec="seconds")}


def lock_holder(path: Path) -> dict:
    """The record in a lock file (pid, host, start time), ``{}`` when unreadable."""
    try:
        record = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return record if isinstance(record, dict) else {}


def _busy(folder: Path, record: dict) -> InputError:
    who = (f"pid {record.get('pid', '?')} on {record.get('host', '?')}, started "
           f"{record.get('started', '?')}" if record else "another process")
    return InputError(f"{folder}: another study run ({who}) is writing this folder; wait for "
                      "it to finish or choose another --out")


def _is_stale(record: dict) -> bool:
    """Whether a lock record names a process of this host that no longer runs."""
    pid = record.get("pid")
    if not isinstance(pid, int) or record.get("host") != socket.gethostname():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        return False
    ticks = record.get("start_ticks")
    return ticks is not None and process_start_ticks(pid) not in (None, ticks)


def _write_record(fd: int) -> None:
    os.ftruncate(fd, 0)
    os.pwrite(fd, (json.dumps(_holder_record()) + "\n").encode(), 0)


def _flock(path: Path, folder: Path) -> int | None:
    """An fd holding ``flock`` on ``path``; None when the file system has no ``flock``."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise _busy(folder, lock_holder(path)) from None
        except OSError as exc:
            os.close(fd)
            if exc.errno in _NO_FLOCK:
                return None
            raise
        try:  # the holder before us may have removed the file between our open and flock
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            left = lock_holder(path)
            if left.get("pid") is not None:
                logger.info("%s: taking over the lock left by pid %s on %s, which ended", path,
                            left.get("pid"), left.get("host"))
            _write_record(fd)
            return fd
        os.close(fd)


def _exclusive_file(path: Path, folder: Path) -> int:
    """Create ``path`` with ``O_EXCL``, taking over a stale one once."""
    for _ in range(2):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            record = lock_holder(path)
            if not _is_stale(record):
                raise _busy(folder, record) from None
            logger.warning("%s: removing the stale lock of pid %s (no longer running)", path,
                           record.get("pid"))
            path.unlink(missing_ok=True)
            continue
        _write_record(fd)
        return fd
    raise _busy(folder, lock_holder(path))


@contextmanager
def study_lock(folder: str | os.PathLike) -> Iterator[Path]:
    """Hold the lock of a study output folder (which must exist) for a block.

    Yields
    ------
    Path
        The lock file; removed when the block ends.

    Raises
    ------
    InputError
        Another process holds the lock; or the folder cannot hold a lock file.
    """
    folder = Path(folder)
    path = folder / LOCK_FILE
    try:
        fd = _flock(path, folder) if fcntl is not None else None
        if fd is None:
            fd = _exclusive_file(path, folder)
    except OSError as exc:  # read-only, permissions, a folder named study.lock, ...
        raise InputError(f"{folder}: cannot create the lock file {LOCK_FILE} "
                         f"({exc.strerror or exc})") from None
    try:
        yield path
    finally:
        path.unlink(missing_ok=True)  # while still holding it: a waiting open sees a new file
        os.close(fd)
