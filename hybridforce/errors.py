"""User-facing errors and option lookup with "did you mean" suggestions.

Library code raises :class:`InputError` (a :class:`ValueError`) for bad input that a user
can fix: a malformed file, an impossible value, a misspelled name. The command-line
interface turns it into a one-line ``error: ...`` message and exit code 2; any other
exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = ["HybridforceError", "InputError", "nearest_name", "look_up_option"]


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
