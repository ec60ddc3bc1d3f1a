"""JSON for every file the toolkit writes: one sanitiser, one encoder, one configuration hash.

JSON has no NumPy scalars, arrays, tuples, paths, NaN or infinities. :func:`json_safe`
turns a nested value into plain JSON types by one rule everywhere: NumPy scalars and arrays
become Python numbers and lists, tuples become lists, paths become strings, mapping keys
become strings, and non-finite floats become ``None`` (``null``). Anything else raises a
``TypeError`` naming it, so an object that cannot be written is never silently turned into
its ``repr``.
"""

from __future__ import annotations

import hashlib
import json
import math
from os import PathLike
from typing import Any

import numpy as np

__all__ = ["json_safe", "dumps", "config_hash"]


def json_safe(value: Any) -> Any:
    """``value`` with every part converted to a JSON type (see the module docstring).

    Raises
    ------
    TypeError
        A part is of a type that JSON cannot represent (a set, an object, bytes, ...).
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)) and not isinstance(value, np.bool_):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, dict):
        return {str(key): json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, PathLike):
        return str(value)
    raise TypeError(f"{type(value).__name__} value {value!r:.60} cannot be written as JSON")


def dumps(value: Any, *, indent: int | None = 2) -> str:
    """``value`` as JSON text after :func:`json_safe` (never NaN or Infinity tokens)."""
    return json.dumps(json_safe(value), indent=indent, allow_nan=False)


def config_hash(value: Any, length: int = 12) -> str:
    """A short, stable hash of a configuration: hex SHA-256 of its canonical JSON.

    Keys are sorted and values that JSON cannot hold are written by ``str``, so that equal
    configurations hash alike across runs and processes.
    """
    text = json.dumps(value, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:length]
