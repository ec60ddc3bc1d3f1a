"""Progress bars that switch themselves off when nobody is watching.

A bar is shown only when stderr is a terminal and logging is at INFO or more verbose
(``hybridforce -q`` silences it), in the spirit of ``mne.utils.progressbar``.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

__all__ = ["progress", "progress_enabled"]


def progress_enabled() -> bool:
    """Whether progress bars should be drawn in this process."""
    quiet = logging.getLogger("hybridforce").getEffectiveLevel() > logging.INFO
    return sys.stderr.isatty() and not quiet


def progress(iterable: Iterable[T], *, total: int | None = None, desc: str = "",
             enabled: bool | None = None) -> Iterator[T]:
    """Wrap ``iterable`` in a tqdm bar when :func:`progress_enabled` (or ``enabled``)."""
    show = progress_enabled() if enabled is None else enabled
    if not show:
        yield from iterable
        return
    from tqdm.auto import tqdm

    yield from tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True)
