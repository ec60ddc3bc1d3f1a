"""An exclusive lock file: one writer at a time for a study folder or a data set file.

The lock is an ``fcntl.flock`` on the lock file, held while the writer works: the kernel
releases it when the holder exits, however it exits (even ``kill -9``), so a lock is never
left stale. On a file system without ``flock`` the file itself is the lock, created with
``O_EXCL``; a lock file left by a process that no longer runs on this host (its pid is gone,
or is now another process's) is then stale and taken over. The file holds the holder's pid,
host and start time, for the message the next writer gets.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import socket
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from hybridforce.errors import InputError

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None

__all__ = ["FileLock", "lock_holder", "holder_text", "process_start_ticks"]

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


def holder_text(record: dict) -> str:
    """``"pid 12 on host, started 2026-..."`` of a lock record (``"another process"``)."""
    return (f"pid {record.get('pid', '?')} on {record.get('host', '?')}, started "
            f"{record.get('started', '?')}" if record else "another process")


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


def _flock(path: Path, busy: Callable[[dict], InputError]) -> int | None:
    """An fd holding ``flock`` on ``path``; None when the file system has no ``flock``."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise busy(lock_holder(path)) from None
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


def _exclusive_file(path: Path, busy: Callable[[dict], InputError]) -> int:
    """Create ``path`` with ``O_EXCL``, taking over a stale one once."""
    for _ in range(2):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            record = lock_holder(path)
            if not _is_stale(record):
                raise busy(record) from None
            logger.warning("%s: removing the stale lock of pid %s (no longer running)", path,
                           record.get("pid"))
            path.unlink(missing_ok=True)
            continue
        _write_record(fd)
        return fd
    raise busy(lock_holder(path))


class FileLock:
    """Hold the lock file ``path`` from :meth:`acquire` to :meth:`release` (or a ``with``).

    Parameters
    ----------
    path : str or Path
        The lock file (created; removed on release).
    busy : callable
        ``busy(record) -> InputError``: the error for the next writer, given the holder's
        record (``{}`` when unreadable).
    """

    def __init__(self, path: str | os.PathLike, busy: Callable[[dict], InputError]):
        self.path = Path(path)
        self.busy = busy
        self._fd: int | None = None

    def acquire(self) -> FileLock:
        """Take the lock.

        Raises
        ------
        InputError
            Another process holds it (``busy``), or the lock file cannot be created.
        """
        try:
            fd = _flock(self.path, self.busy) if fcntl is not None else None
            if fd is None:
                fd = _exclusive_file(self.path, self.busy)
        except OSError as exc:  # read-only, permissions, a folder of that name, ...
            raise InputError(f"{self.path.parent}: cannot create the lock file "
                             f"{self.path.name} ({exc.strerror or exc})") from None
        self._fd = fd
        return self

    def release(self) -> None:
        """Give the lock back (removing the file while still holding it, so that a waiting
        open sees a new file); a no-op when not held."""
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> FileLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
