"""Reading OpenIGTLink messages off a socket with bounded size and time, CRC checked.

An OpenIGTLink message is a 58-byte header followed by ``body_size`` bytes of body::

    version      uint16   1 (OpenIGTLink 1-2) or 2 (OpenIGTLink 3: extended header, metadata)
    type         char[12] IMAGE, TRANSFORM, STRING, ... (NUL-padded ASCII)
    device_name  char[20] the sending device (NUL-padded)
    timestamp    uint32 seconds + uint32 fraction of a second (0: not set)
    body_size    uint64
    crc          uint64   CRC-64 (ECMA-182) of the body

all big-endian. pyigtl (:meth:`pyigtl.MessageBase.parse_header`) parses the header;
:func:`read_message` adds what a server facing the network needs and pyigtl's own server
lacks: the announced body size is checked against a limit *before* the body is read, the
whole message must arrive within a deadline (a sender trickling bytes is dropped), the
type and device name must be printable ASCII, and the body's CRC must match. Any breach
raises :class:`MessageError`; the stream cannot be resynchronised after one, so the
connection is closed.
"""

from __future__ import annotations

import functools
import importlib.util
import logging
import socket
import struct
import time
from dataclasses import dataclass

from hybridforce.limits import STREAM_BUFFER_BYTES, STREAM_FRAME_BYTES

__all__ = ["HEADER_SIZE", "DEFAULT_MAX_MESSAGE_BYTES", "message_limit_bytes", "STANDARD_TYPES",
           "QUERY_PREFIXES", "MessageError", "IgtlMessage", "parse_header", "read_message", "crc64"]

HEADER_SIZE = 58
_HEADER = struct.Struct(">H12s20sIIQQ")
#: Bytes a message body may hold besides the volume (the IMAGE header and its metadata).
MESSAGE_OVERHEAD_BYTES = 4096
#: Default largest body accepted: a 256³ float32 volume and its image header (the limit in
#: force is :data:`~hybridforce.limits.STREAM_FRAME_BYTES` plus the overhead, see
#: :func:`message_limit_bytes`).
DEFAULT_MAX_MESSAGE_BYTES = STREAM_FRAME_BYTES.default + MESSAGE_OVERHEAD_BYTES


def message_limit_bytes() -> int:
    """Largest message body accepted now: the stream's frame limit plus the overhead."""
    return STREAM_FRAME_BYTES.value() + MESSAGE_OVERHEAD_BYTES
#: Message types of the OpenIGTLink 3 standard (a receiver may ignore those it does not use).
STANDARD_TYPES = frozenset({
    "TRANSFORM", "POSITION", "QTRANS", "IMAGE", "IMGMETA", "LBMETA", "COLORT", "STATUS",
    "CAPABILITY", "STRING", "POINT", "TRAJ", "TDATA", "QTDATA", "SENSOR", "NDARRAY",
    "POLYDATA", "BIND", "COMMAND", "RTS_COMMAND", "VIDEO", "VIDEOMETA"})
#: Prefixes of the standard query and control messages (GET_IMAGE, STT_TDATA, ...).
QUERY_PREFIXES = ("GET_", "STT_", "STP_", "RTS_")

logger = logging.getLogger(__name__)


class MessageError(ValueError):
    """A message that breaks the protocol or the receiver's limits."""


@dataclass(eq=False)
class IgtlMessage:
    """One message as read off the wire: parsed header fields and the raw body.

    Attributes
    ----------
    header : dict
        pyigtl's header fields: ``header_version``, ``message_type``, ``device_name``,
        ``timestamp`` (s, 0.0 when the sender left it unset), ``body_size``.
    body : bytes or bytearray
        The body, its CRC already checked.
    reserved : int
        Bytes taken from the reader's budget for it (0 without one).
    """

    header: dict
    body: bytes | bytearray
    reserved: int = 0

    @property
    def type(self) -> str:
        return self.header["message_type"]

    @property
    def device(self) -> str:
        return self.header["device_name"]


@functools.cache
def _warn_if_crc_is_slow() -> None:
    if importlib.util.find_spec("crcmod._crcfunext") is None:
        logger.warning("crcmod runs without its compiled extension here: checking the CRC "
                       "takes about a second per MiB (reinstall crcmod where a C compiler "
                       "is available, or do not check CRCs)")


def crc64(data) -> int:
    """OpenIGTLink's CRC-64 (ECMA-182 polynomial, no reflection) of ``data``."""
    from pyigtl.messages import CRC64

    if len(data) > 1 << 16:
        _warn_if_crc_is_slow()
    return CRC64(bytes(data) if isinstance(data, memoryview) else data)


def _printable(text: str) -> bool:
    return all(" " <= c <= "~" for c in text)


def parse_header(raw: bytes, *, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
                 ) -> tuple[dict, int]:
    """Parse and check a 58-byte header; returns (pyigtl's header fields, CRC).

    Raises
    ------
    MessageError
        A version other than 1 or 2, a type or device name that is not printable ASCII,
        or a body larger than ``max_message_bytes``.
    """
    from pyigtl import MessageBase

    if len(raw) != HEADER_SIZE:
        raise MessageError(f"message header of {len(raw)} bytes (expected {HEADER_SIZE})")
    crc = _HEADER.unpack(raw)[6]
    try:
        fields = MessageBase.parse_header(raw)
    except (UnicodeDecodeError, struct.error) as exc:
        raise MessageError(f"unreadable message header: {exc}") from None
    if fields["header_version"] not in (1, 2):
        raise MessageError(f"message header version {fields['header_version']} "
                           "(OpenIGTLink knows 1 and 2)")
    kind, device = fields["message_type"], fields["device_name"]
    if not kind or not _printable(kind) or not _printable(device):
        raise MessageError(f"message type {kind!r} / device name {device!r} is not "
                           "printable ASCII")
    if fields["body_size"] > max_message_bytes:
        raise MessageError(f"{kind} message of {fields['body_size']} bytes exceeds the "
                           f"limit of {max_message_bytes}")
    return fields, crc


def _recv_exact(sock: socket.socket, n: int, deadline: float, started: bool) -> bytearray | None:
    """``n`` bytes before ``deadline`` (monotonic); None on a clean end before the first."""
    buf = bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise MessageError(f"message not complete in time ({got} of {n} bytes)")
        sock.settimeout(remaining)
        try:
            k = sock.recv_into(view[got:], n - got)
        except TimeoutError:
            raise MessageError(f"message not complete in time ({got} of {n} bytes)") from None
        if k == 0:
            if got == 0 and not started:
                return None
            raise MessageError(f"connection closed mid-message ({got} of {n} bytes)")
        got += k
    return buf


def read_message(sock: socket.socket, *, max_message_bytes: int | None = None,
                 timeout_s: float = 10.0, check_crc: bool = True,
                 budget=None) -> IgtlMessage | None:
    """Read one message whose first byte is waiting on ``sock``.

    Parameters
    ----------
    sock : socket.socket
        A connected socket (its timeout is changed).
    max_message_bytes : int, optional
        Largest body accepted (default :func:`message_limit_bytes`); a larger one is refused
        from its header, unread.
    timeout_s : float
        Deadline for the whole message, from its first byte.
    check_crc : bool
        Compare the body's CRC-64 with the header's.
    budget : ByteBudget, optional
        Shared by a source's connections: the body's bytes are reserved before it is read
        (refused with MessageError when the budget is spent); the caller releases
        ``message.reserved`` once it has handed the message on.

    Returns
    -------
    IgtlMessage or None
        None when the peer closed the connection before the message began.

    Raises
    ------
    MessageError
        See :func:`parse_header`; also a message not complete within ``timeout_s``, a
        connection closed mid-message and a CRC mismatch.
    """
    if max_message_bytes is None:
        max_message_bytes = message_limit_bytes()
    deadline = time.monotonic() + float(timeout_s)
    raw = _recv_exact(sock, HEADER_SIZE, deadline, started=False)
    if raw is None:
        return None
    fields, crc = parse_header(bytes(raw), max_message_bytes=max_message_bytes)
    size = fields["body_size"]
    if budget is not None and not budget.acquire(size):
        raise MessageError(f"server busy: {budget.used} bytes buffered by other senders, this "
                           f"message needs {size} more (limit {budget.capacity}, "
                           f"{STREAM_BUFFER_BYTES.variable})")
    try:
        body = _recv_exact(sock, size, deadline, started=True) if size else bytearray()
        if check_crc and crc64(body) != crc:
            raise MessageError(f"{fields['message_type']} message from "
                               f"{fields['device_name']!r}: CRC mismatch")
    except BaseException:
        if budget is not None:
            budget.release(size)
        raise
    return IgtlMessage(fields, body, reserved=size if budget is not None else 0)
