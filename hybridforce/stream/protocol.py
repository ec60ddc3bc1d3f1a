"""The volume frame protocol of the TCP source: length-prefixed frames, JSON header, no pickle.

One frame on the wire is::

    magic    4 bytes   b"HFV1"
    hlen     4 bytes   unsigned big-endian length of the header in bytes (<= 64 KiB)
    header   hlen      UTF-8 JSON object (below)
    payload  nbytes    the volume, C order, little-endian, nbytes = prod(shape) * itemsize

Header keys:

``shape`` (list of 3 ints, required)
    The volume's (Z, Y, X).
``dtype`` (str, required)
    One of :data:`ALLOWED_DTYPES` (``float32``, ``float16``, ``float64``, ``uint8``,
    ``uint16``); integer volumes are scaled to [0, 1] by their type's maximum.
``t`` (float, required)
    Acquisition timestamp in seconds (any origin; must grow from frame to frame).
``reference`` (bool, optional)
    Take this volume as the new reference (no contact).
``force_N`` (list of 3 floats, optional)
    Ground-truth force when the sender knows it (for evaluation).
``spacing_mm`` (list of 3 floats, optional)
    Voxel spacing ``(dz, dy, dx)`` in mm, each finite and positive. The engine compares it
    with the spacing the model was trained on (relative tolerance
    :data:`~hybridforce.grid.SPACING_RTOL`): a frame of another spacing becomes a
    prediction-only step flagged invalid, as a frame of the wrong shape does (features are
    in mm, so its force would be wrong). Without it the spacing is not checked.

A frame whose header is not JSON, lacks a key, names a type outside the allow-list, has an
ill-typed optional key, or announces more than ``max_frame_bytes`` is rejected with
:class:`FrameError`; nothing on the wire is ever unpickled or evaluated.
"""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from hybridforce.grid import check_spacing
from hybridforce.limits import STREAM_BUFFER_BYTES, STREAM_FRAME_BYTES, STREAM_FRAME_SECONDS

__all__ = ["MAGIC", "ALLOWED_DTYPES", "MAX_HEADER_BYTES", "DEFAULT_MAX_FRAME_BYTES",
           "FrameError", "Frame", "ByteBudget", "encode_frame", "decode_header", "read_frame",
           "send_frames", "volume_to_float32"]

MAGIC = b"HFV1"
#: Volume element types accepted on the wire (always little-endian).
ALLOWED_DTYPES = {
    "float32": np.dtype("<f4"),
    "float16": np.dtype("<f2"),
    "float64": np.dtype("<f8"),
    "uint8": np.dtype("u1"),
    "uint16": np.dtype("<u2"),
}
MAX_HEADER_BYTES = 64 * 1024
#: Default largest payload: a 256³ float32 volume (:data:`~hybridforce.limits.STREAM_FRAME_BYTES`
#: holds the limit in force).
DEFAULT_MAX_FRAME_BYTES = STREAM_FRAME_BYTES.default
_PREFIX = struct.Struct(">4sI")


class FrameError(ValueError):
    """A frame that breaks the protocol (bad magic, header, type or size)."""


@dataclass(eq=False)
class Frame:
    """One volume arriving at the engine.

    Attributes
    ----------
    volume : ndarray of shape (Z, Y, X)
        Float32 intensities in [0, 1] (not yet validated: may hold NaN or have any shape).
    t : float
        Acquisition timestamp in seconds.
    index : int
        Running number given by the source (0, 1, 2, ...).
    reference : bool
        The sender marks this volume as a new reference.
    force_N : ndarray of shape (3,) or None
        Ground-truth force in newtons when the source knows it.
    received : float
        ``time.perf_counter()`` when the frame arrived (latency is measured from here).
    meta : dict
        Source-specific extras (file name, sample index ...).
    spacing_mm : tuple of 3 float or None
        Voxel spacing ``(dz, dy, dx)`` in mm when the source knows it per frame (checked
        against the model's by the engine); None: not checked.
    """

    volume: np.ndarray
    t: float
    index: int = 0
    reference: bool = False
    force_N: np.ndarray | None = None
    received: float = 0.0
    meta: dict = field(default_factory=dict)
    spacing_mm: tuple[float, float, float] | None = None


def volume_to_float32(volume: np.ndarray) -> np.ndarray:
    """Return ``volume`` as float32, integer types scaled to [0, 1] by their maximum."""
    volume = np.asarray(volume)
    if volume.dtype.kind == "u":
        return volume.astype(np.float32) * np.float32(1.0 / np.iinfo(volume.dtype).max)
    return volume.astype(np.float32, copy=False)


def encode_frame(volume: np.ndarray, t: float, *, reference: bool = False,
                 force_N=None, spacing_mm=None) -> bytes:
    """Serialise one volume and its timestamp as a protocol frame.

    Parameters
    ----------
    volume : ndarray of shape (Z, Y, X)
        Of a dtype in :data:`ALLOWED_DTYPES`.
    t : float
        Timestamp in seconds.
    reference : bool
        Mark the volume as the new reference.
    force_N : array-like of shape (3,), optional
        Ground-truth force in newtons.
    spacing_mm : (dz, dy, dx), optional
        Voxel spacing in mm (lets the receiver check it against its model's).
    """
    volume = np.asarray(volume)
    name = volume.dtype.name
    if name not in ALLOWED_DTYPES:
        raise FrameError(f"dtype {name!r} is not sendable (allowed: "
                         f"{', '.join(ALLOWED_DTYPES)})")
    header = {"shape": [int(s) for s in volume.shape], "dtype": name, "t": float(t)}
    if reference:
        header["reference"] = True
    if force_N is not None:
        header["force_N"] = [float(v) for v in np.asarray(force_N).reshape(3)]
    if spacing_mm is not None:
        try:
            header["spacing_mm"] = list(check_spacing(spacing_mm))
        except ValueError as exc:
            raise FrameError(str(exc)) from None
    head = json.dumps(header).encode("utf-8")
    payload = np.ascontiguousarray(volume, dtype=ALLOWED_DTYPES[name]).tobytes()
    return _PREFIX.pack(MAGIC, len(head)) + head + payload


def decode_header(raw: bytes, *, max_frame_bytes: int | None = None) -> dict:
    """Parse and check a frame header; returns it with ``nbytes`` and ``np_dtype`` added.

    Raises
    ------
    FrameError
        Not UTF-8 JSON, not an object, a missing or ill-typed key, a dtype outside the
        allow-list, or a payload larger than ``max_frame_bytes``.
    """
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FrameError(f"frame header is not UTF-8 JSON: {exc}") from None
    except RecursionError:
        raise FrameError("frame header is nested too deeply") from None
    if not isinstance(header, dict):
        raise FrameError("frame header must be a JSON object")
    for key in ("shape", "dtype", "t"):
        if key not in header:
            raise FrameError(f"frame header lacks {key!r} (needs shape, dtype, t)")
    shape = header["shape"]
    if (not isinstance(shape, list) or len(shape) != 3
            or not all(isinstance(s, int) and not isinstance(s, bool) and s > 0
                       for s in shape)):
        raise FrameError(f"frame header 'shape' must be three positive ints, got "
                         f"{_shorten(shape)}")
    dtype = header["dtype"]
    if dtype not in ALLOWED_DTYPES:
        raise FrameError(f"frame header 'dtype' {_shorten(dtype)} not allowed (allowed: "
                         f"{', '.join(ALLOWED_DTYPES)})")
    header["t"] = _header_number(header["t"], "t")
    force = header.get("force_N")
    if force is not None:
        if not isinstance(force, list) or len(force) != 3:
            raise FrameError(f"frame header 'force_N' must be three numbers, got "
                             f"{_shorten(force)}")
        header["force_N"] = [_header_number(v, "force_N") for v in force]
    reference = header.get("reference", False)
    if not isinstance(reference, bool):
        raise FrameError(f"frame header 'reference' must be true or false, got "
                         f"{_shorten(reference)}")
    spacing = header.get("spacing_mm")
    if spacing is not None:
        try:
            header["spacing_mm"] = check_spacing(spacing, what="frame header 'spacing_mm'")
        except ValueError as exc:
            raise FrameError(str(exc)) from None
    np_dtype = ALLOWED_DTYPES[dtype]
    nbytes = math.prod(shape) * np_dtype.itemsize
    max_frame_bytes = STREAM_FRAME_BYTES.value() if max_frame_bytes is None else max_frame_bytes
    if nbytes > max_frame_bytes:
        raise FrameError(f"frame of {nbytes} bytes exceeds the limit of {max_frame_bytes}")
    header["nbytes"] = nbytes
    header["np_dtype"] = np_dtype
    return header


def _shorten(value, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _header_number(value, key: str) -> float:
    """A header number as a float (NaN and infinities pass: the engine flags them)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FrameError(f"frame header {key!r} must be a number, got {_shorten(value)}")
    try:
        return float(value)
    except OverflowError:
        raise FrameError(f"frame header {key!r} is beyond the range of a float") from None


class ByteBudget:
    """Bytes that the connections of one source may hold at once (thread-safe).

    A connection reserves a frame's bytes before it reads the payload and releases them
    when the frame has been handed on, so that many senders announcing large frames cannot
    exhaust memory together (:data:`~hybridforce.limits.STREAM_BUFFER_BYTES`).
    """

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.used = 0
        self._lock = threading.Lock()

    def acquire(self, n: int) -> bool:
        with self._lock:
            if self.used + n > self.capacity:
                return False
            self.used += n
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self.used = max(self.used - n, 0)


def _recv_exact(sock: socket.socket, n: int, deadline: float | None = None,
                started: bool = True) -> bytes | None:
    """Read exactly ``n`` bytes before ``deadline`` (``time.monotonic``); None on a clean
    end of stream before the first byte of a frame (``started=False``)."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        if deadline is not None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise FrameError(f"frame not complete in time ({got} of {n} bytes of this "
                                 "part received; the time for one frame is "
                                 f"{STREAM_FRAME_SECONDS.variable})")
            sock.settimeout(min(remaining, 30.0))
        try:
            k = sock.recv_into(view[got:], n - got)
        except TimeoutError:
            continue
        if k == 0:
            if got == 0 and not started:
                return None
            raise FrameError(f"connection closed mid-frame ({got} of {n} bytes)")
        got += k
    return bytes(buf)


def read_frame(sock: socket.socket, *, max_frame_bytes: int | None = None,
               budget: ByteBudget | None = None, frame_seconds: float | None = None
               ) -> tuple[dict, np.ndarray, int] | None:
    """Read one frame from a connected socket, within the time limit of one frame.

    Parameters
    ----------
    sock : socket.socket
    max_frame_bytes : int, optional
        Largest payload (default :data:`~hybridforce.limits.STREAM_FRAME_BYTES`).
    budget : ByteBudget, optional
        Shared by the source's connections; the frame's bytes are reserved before its
        payload is read (the caller releases them, see the returned count).
    frame_seconds : float, optional
        Time allowed from the frame's first byte to its last (default
        :data:`~hybridforce.limits.STREAM_FRAME_SECONDS`).

    Returns
    -------
    (header, volume, reserved) or None
        ``volume`` is float32 of ``header["shape"]``; ``reserved`` the bytes taken from
        ``budget`` (0 without one); None when the peer closed between frames.

    Raises
    ------
    FrameError
        Any protocol violation, a frame over the limits, or one not received in time; the
        stream cannot be resynchronised, close it.
    """
    max_frame_bytes = STREAM_FRAME_BYTES.value() if max_frame_bytes is None \
        else int(max_frame_bytes)
    deadline = None
    prefix = _recv_exact(sock, _PREFIX.size, None, started=False)
    if prefix is None:
        return None
    seconds = STREAM_FRAME_SECONDS.value() if frame_seconds is None else float(frame_seconds)
    deadline = time.monotonic() + seconds
    magic, hlen = _PREFIX.unpack(prefix)
    if magic != MAGIC:
        raise FrameError(f"bad frame magic {magic!r} (expected {MAGIC!r})")
    if hlen == 0 or hlen > MAX_HEADER_BYTES:
        raise FrameError(f"frame header of {hlen} bytes (allowed 1..{MAX_HEADER_BYTES})")
    header = decode_header(_recv_exact(sock, hlen, deadline), max_frame_bytes=max_frame_bytes)
    reserved = 0
    if budget is not None:
        # the payload and its float32 copy live at the same time
        reserved = header["nbytes"] + math.prod(header["shape"]) * 4
        if not budget.acquire(reserved):
            raise FrameError(f"server busy: {budget.used} bytes buffered by other senders, "
                             f"this frame needs {reserved} more (limit {budget.capacity}, "
                             f"{STREAM_BUFFER_BYTES.variable})")
    try:
        payload = _recv_exact(sock, header["nbytes"], deadline) if header["nbytes"] else b""
        volume = np.frombuffer(payload, dtype=header["np_dtype"]).reshape(header["shape"])
        return header, volume_to_float32(volume), reserved
    except BaseException:
        if budget is not None:
            budget.release(reserved)
        raise


def send_frames(address: tuple[str, int] | str, frames: Iterable, *,
                timeout: float = 10.0) -> int:
    """Send volumes to a running TCP source (the acquisition computer's side).

    Parameters
    ----------
    address : (host, port) or "host:port"
    frames : iterable
        Items ``(volume, t)`` or ``(volume, t, options)`` with ``options`` a dict of
        :func:`encode_frame` keywords (``reference``, ``force_N``, ``spacing_mm``), or
        ready ``bytes``.
    timeout : float
        Socket timeout in seconds.

    Returns
    -------
    int
        Number of frames sent.
    """
    if isinstance(address, str):
        host, _, port = address.rpartition(":")
        address = (host, int(port))
    n = 0
    with socket.create_connection(address, timeout=timeout) as sock:
        for item in frames:
            if isinstance(item, (bytes, bytearray)):
                data = bytes(item)
            else:
                volume, t, *rest = item
                data = encode_frame(volume, t, **(rest[0] if rest else {}))
            sock.sendall(data)
            n += 1
    return n
