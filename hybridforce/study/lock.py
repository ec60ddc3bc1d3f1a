"""One study run per output folder: an exclusive lock file, ``<out>/study.lock``.

Two ``hybridforce study run`` into the same ``--out`` would write the same cells, markers and
``results.json`` at once. :func:`study_lock` lets one in and gives the other a one-line
:class:`~hybridforce.errors.InputError` naming the holder (pid, host, start time); the lock
itself is :class:`hybridforce.locking.FileLock` (released by the kernel when its holder
exits, however it exits).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from hybridforce.errors import InputError
from hybridforce.locking import FileLock, holder_text, lock_holder, process_start_ticks
from hybridforce.results.format import LOCK_FILE

__all__ = ["study_lock", "lock_holder", "process_start_ticks"]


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

    def busy(record: dict) -> InputError:
        return InputError(f"{folder}: another study run ({holder_text(record)}) is writing "
                          "this folder; wait for it to finish or choose another --out")

    with FileLock(folder / LOCK_FILE, busy) as lock:
        yield lock.path
