"""Limits on what an input may ask of the machine: named defaults that a user can raise.

A file or option can ask for more than a machine has: a YAML file whose aliases expand to a
billion nodes, a working grid of 10^15 voxels, a model file whose header claims 2^62
bytes. Every such bound is one :class:`Limit` below, checked *before* the work or the
allocation, and reported as a one-line :class:`~hybridforce.errors.InputError` that names
the value, the limit and how to raise it. Each limit is read at the time of the check
from its environment variable (``HYBRIDFORCE_MAX_...``), so a user who means it can raise
it without changing code::

    HYBRIDFORCE_MAX_GRID_VOXELS=100000000 hybridforce simulate --shape 512 512 256 -o big.h5

The defaults (see the table in README.md) are far above what the shipped studies need and
far below what would exhaust a workstation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from hybridforce.errors import InputError

__all__ = ["Limit", "LIMITS", "STUDY_FILE_BYTES", "YAML_NODES", "YAML_DEPTH", "JSON_FILE_BYTES",
           "MODEL_FILE_BYTES", "TENSOR_HEADER_BYTES", "GRID_VOXELS", "IMPORT_VOLUME_BYTES",
           "IMPORT_HEADER_BYTES", "STREAM_FRAME_BYTES",
           "STREAM_BUFFER_BYTES", "STREAM_CONNECTIONS", "STREAM_FRAME_SECONDS",
           "STREAM_TIME_JUMP_SECONDS", "format_bytes"]


def format_bytes(n: int | float) -> str:
    """``n`` bytes in the largest binary unit that keeps it at least 1 (``"60.0 MiB"``)."""
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(value) < 1024 or unit == "PiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


@dataclass(frozen=True)
class Limit:
    """One bound on an input, its default and the environment variable that raises it.

    Parameters
    ----------
    variable : str
        Environment variable holding a positive integer that replaces ``default``.
    default : int
        The bound when the variable is not set.
    unit : str
        ``"bytes"`` (messages then print binary units) or the name of what is counted.
    what : str
        What is bounded, for the documentation and the messages.
    """

    variable: str
    default: int
    unit: str
    what: str

    def value(self) -> int:
        """The bound in force: the environment variable if set, else the default.

        Raises
        ------
        InputError
            The variable is set to something other than a positive integer.
        """
        text = os.environ.get(self.variable)
        if text is None or not text.strip():
            return self.default
        try:
            value = int(text.strip().replace("_", ""))
        except ValueError:
            value = 0
        if value < 1:
            raise InputError(f"environment variable {self.variable}={text!r}: expected a "
                             f"positive integer ({self.what}, default {self.default})")
        return value

    def _format(self, n: int | float) -> str:
        return format_bytes(n) if self.unit == "bytes" else f"{int(n):,} {self.unit}"

    def check(self, amount: int | float, subject: str) -> None:
        """Raise an :class:`InputError` when ``amount`` is above the bound.

        Parameters
        ----------
        amount : number
            What the input asks for, in ``unit``.
        subject : str
            The file, option or key at fault; starts the message.
        """
        bound = self.value()
        if amount > bound:
            raise InputError(f"{subject}: {self._format(amount)} exceeds the limit of "
                             f"{self._format(bound)} ({self.what}); raise it with "
                             f"{self.variable}=N if you mean it")


#: Size of a study YAML; the shipped studies are a few KiB.
STUDY_FILE_BYTES = Limit("HYBRIDFORCE_MAX_STUDY_FILE_BYTES", 1 << 20, "bytes",
                         "size of a study YAML file")
#: Nodes of a study YAML counted with every alias expanded (a "billion laughs" file of a
#: few hundred bytes expands to 10^9); the shipped studies have a few hundred.
YAML_NODES = Limit("HYBRIDFORCE_MAX_YAML_NODES", 100_000, "nodes",
                   "nodes of a study YAML with its aliases expanded")
#: Nesting depth of a study YAML; the schema itself is 5 levels deep.
YAML_DEPTH = Limit("HYBRIDFORCE_MAX_YAML_DEPTH", 64, "levels", "nesting depth of a study YAML")
#: Size of a JSON file the toolkit reads back: results.json, model.json, cell markers.
JSON_FILE_BYTES = Limit("HYBRIDFORCE_MAX_JSON_BYTES", 256 << 20, "bytes",
                        "size of a results.json, model.json or cell marker")
#: Size of a saved model's tensor file (model.safetensors); a 64³ SIAMCNN is a few MiB,
#: an exact GP on 5,000 pairs about 0.6 GiB.
MODEL_FILE_BYTES = Limit("HYBRIDFORCE_MAX_MODEL_BYTES", 8 << 30, "bytes",
                         "size of a model.safetensors file")
#: Size of the JSON header of a safetensors file (one short entry per tensor).
TENSOR_HEADER_BYTES = Limit("HYBRIDFORCE_MAX_TENSOR_HEADER_BYTES", 16 << 20, "bytes",
                            "JSON header of a model.safetensors file")
#: Voxels of one volume of a working grid to simulate or resample to: 2^24 is 256³, twice
#: the raw 512 × 128 × 128 scanner grid; the paper works at 64³.
GRID_VOXELS = Limit("HYBRIDFORCE_MAX_GRID_VOXELS", 1 << 24, "voxels",
                    "voxels of one volume of the working grid")
#: Uncompressed size of one imported volume's data as a source file declares it (a
#: Thorlabs .oct member, a .npy header, a .npz member): 2 GiB is a 512 x 1024 x 1024
#: float32 volume; the raw scanner grid
#: (512 x 128 x 128 float32) is 32 MiB.
IMPORT_VOLUME_BYTES = Limit("HYBRIDFORCE_MAX_IMPORT_VOLUME_BYTES", 2 << 30, "bytes",
                            "uncompressed size of one imported volume")
#: Uncompressed size of the Header.xml of a Thorlabs .oct archive (a few KiB).
IMPORT_HEADER_BYTES = Limit("HYBRIDFORCE_MAX_IMPORT_HEADER_BYTES", 16 << 20, "bytes",
                            "uncompressed Header.xml of a Thorlabs .oct archive")

#: Payload of one streamed volume (a TCP frame, a file in a watched folder): 64 MiB is a
#: 256³ float32 volume.
STREAM_FRAME_BYTES = Limit("HYBRIDFORCE_MAX_STREAM_FRAME_BYTES", 64 << 20, "bytes",
                           "size of one streamed volume")
#: Bytes that all connections of a stream source may hold at once while frames arrive.
STREAM_BUFFER_BYTES = Limit("HYBRIDFORCE_MAX_STREAM_BUFFER_BYTES", 256 << 20, "bytes",
                            "bytes buffered by all the connections of a stream source")
#: Senders connected to a stream source at once.
STREAM_CONNECTIONS = Limit("HYBRIDFORCE_MAX_STREAM_CONNECTIONS", 8, "connections",
                           "senders connected to a stream source at once")
#: Seconds a sender may take for one frame, from its first byte to its last.
STREAM_FRAME_SECONDS = Limit("HYBRIDFORCE_MAX_STREAM_FRAME_SECONDS", 10, "s",
                             "time to receive one streamed frame")
#: Seconds a frame's time stamp may jump ahead of the last one before it is doubted.
STREAM_TIME_JUMP_SECONDS = Limit("HYBRIDFORCE_MAX_STREAM_TIME_JUMP_SECONDS", 60, "s",
                                 "forward jump of a streamed frame's time stamp")

#: Every limit, for the documentation and ``hybridforce info``-style listings.
LIMITS = (STUDY_FILE_BYTES, YAML_NODES, YAML_DEPTH, JSON_FILE_BYTES, MODEL_FILE_BYTES,
          TENSOR_HEADER_BYTES, GRID_VOXELS, IMPORT_VOLUME_BYTES, IMPORT_HEADER_BYTES,
          STREAM_FRAME_BYTES, STREAM_BUFFER_BYTES, STREAM_CONNECTIONS, STREAM_FRAME_SECONDS,
          STREAM_TIME_JUMP_SECONDS)
