"""Reading back a JSON file that may have been truncated, damaged or forged.

The toolkit's own JSON files (``results.json``, ``model.json``, ``pipeline.json``, the done
markers of study cells) are written atomically, but a disk can fill up, a copy can stop
half-way and a user can edit them. :func:`read_json_file` turns every way such a file can be
unreadable into one :class:`~hybridforce.errors.InputError` line naming the file: missing,
a folder, larger than :data:`hybridforce.limits.JSON_FILE_BYTES`, not UTF-8, not JSON (with
line and column), or nested too deeply for the parser.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from hybridforce.errors import InputError
from hybridforce.limits import JSON_FILE_BYTES

__all__ = ["read_json_file"]


def read_json_file(path: str | os.PathLike, *, what: str = "JSON file") -> Any:
    """The JSON document in ``path``.

    Parameters
    ----------
    path : str or Path
        The file.
    what : str
        What the file should be (``"results.json"``, ``"model file"``), for the messages.

    Raises
    ------
    InputError
        The file is missing, not a file, too large, not UTF-8 text or not JSON; the message
        starts with the path and is one line.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    if not path.is_file():
        raise InputError(f"{path}: is not a file; expected a {what}")
    JSON_FILE_BYTES.check(size, f"{path}")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: is not a {what} (not UTF-8 text)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        # an unterminated string is one whose closing quote the parser did not find by the end
        at_end = exc.pos >= len(text.rstrip()) or exc.msg.startswith("Unterminated string")
        ending = "; the file ends early (truncated?)" if at_end else ""
        raise InputError(f"{path} is not valid JSON: {exc.msg} (line {exc.lineno}, column "
                         f"{exc.colno}){ending}") from None
    except RecursionError:
        raise InputError(f"{path}: is not a {what} (its JSON is nested too deeply to "
                         "read)") from None
