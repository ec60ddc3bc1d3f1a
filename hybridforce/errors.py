"""User-facing errors and option lookup with "did you mean" suggestions.

Library code raises :class:`InputError` (a :class:`ValueError`) for bad input that a user
can fix: a malformed file, an impossible value, a misspelled name. The command-line
interface turns it into a one-line ``error: ...`` message and exit code 2; any other
exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import difflib
import errno
from collections.abc import Iterable

__all__ = ["HybridforceError", "InputError", "nearest_name", "look_up_option",
           "write_failure", "RESOURCE_ERRNOS"]


class HybridforceError(Exception):
    """Base class of the errors that the CLI reports without a traceback."""


class InputError(HybridforceError, ValueError):
    """Bad user input: a file, key or value at fault, named in the message."""


def nearest_name(value: str, choices: Iterable[str]) -> str | None:
    """Return the valid name closest to ``value``, or None when nothing is close.

    Parameters
    ----------
    value : str
        The name the user wrote.
    choices : iterable of str
        The valid names.
    """
    matches = difflib.get_close_matches(str(value), list(choices), n=1, cutoff=0.5)
    return matches[0] if matches else None


def look_up_option(value: str, choices: Iterable[str], *, what: str = "option") -> str:
    """Return ``value`` if it is one of ``choices``, else raise a helpful :class:`InputError`.

    The message lists the valid choices and the nearest one
    (``unknown estimator 'gausian_process'; did you mean 'gaussian_process'? ...``).
    """
    choices = sorted(choices)
    if value in choices:
        return value
    hint = nearest_name(value, choices)
    did_you_mean = f"; did you mean {hint!r}?" if hint else ""
    raise InputError(
        f"unknown {what} {value!r}{did_you_mean} (valid: {', '.join(map(repr, choices))})"
    )


#: ``errno`` values of a machine that ran out of room (not of a bad path): no space left,
#: disk quota exceeded, a file beyond what its file system allows.
RESOURCE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def write_failure(exc: OSError, message: str) -> Exception:
    """What to raise when writing an output failed with ``exc``: the ``OSError`` itself when
    the machine ran out of room (the command line reports it in one line with exit 1: the
    input was fine), else an :class:`InputError` with ``message`` (a path that cannot be
    written: exit 2)."""
    if getattr(exc, "errno", None) in RESOURCE_ERRNOS:
        return exc
    return InputError(message)
