"""Volumes from OpenIGTLink senders (PLUS, 3D Slicer, a pyigtl client) as stream frames.

:class:`IgtlSource` is an OpenIGTLink server: senders connect and push IMAGE messages,
each becomes a :class:`~hybridforce.stream.protocol.Frame` (axes and scalar types as in
:mod:`hybridforce.stream.igtl.image`). The socket handling is its own (pyigtl only packs
and unpacks): messages are read with :func:`~hybridforce.stream.igtl.wire.read_message`
(size limit before the body is read, a deadline per message, CRC checked).

What happens to each message:

- an IMAGE (from the chosen ``device``, if one is given) becomes a frame; its timestamp is
  the frame's ``t`` (the arrival time when the sender left it 0), its matrix gives
  ``Frame.spacing_mm``; v2 metadata ``reference: true`` or an image from
  ``reference_device`` marks a new reference, metadata ``force_N`` (a JSON list) is the
  true force;
- another standard message (TRANSFORM, STATUS, GET_CAPABIL, an IMAGE of another device,
  ...) is read, checked and ignored (counted in :attr:`ignored`): trackers and PLUS send
  them on the same connection;
- anything that breaks the protocol or the limits (a body over ``max_message_bytes``,
  refused unread; a message not complete within ``message_timeout_s``; a CRC mismatch; a
  type outside the standard; an unreadable IMAGE or a scalar type not accepted) is counted
  in :attr:`rejected` and its connection is closed (an OpenIGTLink peer cannot parse an
  error reply); the server goes on serving the others.

At most ``max_connections`` senders at once; more are closed on arrival (counted in
:attr:`refused_connections`). The bodies of the messages being read and of the images not
yet taken by the engine hold at most ``max_buffered_bytes`` together (a message beyond is
rejected). The defaults are the stream limits of :mod:`hybridforce.limits`
(``HYBRIDFORCE_MAX_STREAM_FRAME_BYTES``, ``..._FRAME_SECONDS``, ``..._CONNECTIONS``,
``..._BUFFER_BYTES``), as for the TCP source.

With ``connect=True`` (``--source igtl-client:HOST:PORT``) the source is the client
instead: it connects to an OpenIGTLink server that pushes images — PlusServer, or a 3D
Slicer connector of type server — reads its messages the same way, and reconnects every
``reconnect_s`` seconds while the server is away.
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
from collections.abc import Iterator

from hybridforce.errors import InputError
from hybridforce.limits import STREAM_BUFFER_BYTES, STREAM_CONNECTIONS, STREAM_FRAME_SECONDS
from hybridforce.stream.igtl.image import check_axes, decode_image
from hybridforce.stream.igtl.wire import (
    QUERY_PREFIXES,
    STANDARD_TYPES,
    IgtlMessage,
    MessageError,
    message_limit_bytes,
    read_message,
)
from hybridforce.stream.listener import accept_loop, listen
from hybridforce.stream.protocol import ByteBudget, Frame

__all__ = ["IgtlSource", "DEFAULT_IGTL_PORT"]

logger = logging.getLogger(__name__)

#: The port OpenIGTLink uses by convention.
DEFAULT_IGTL_PORT = 18944


class IgtlSource:
    """An OpenIGTLink server receiving IMAGE messages (see the module docstring).

    Parameters
    ----------
    host : str
        Interface to bind (``127.0.0.1`` unless told otherwise).
    port : int
        Port; 0 picks a free one (read :attr:`address` after :meth:`start`).
    device : str, optional
        Take IMAGE messages of this device name only (others are ignored).
    reference_device : str, optional
        IMAGE messages of this device name are new references.
    axes : str
        The IGTL axes that become Z, Y, X (default ``"kji"``; see
        :mod:`hybridforce.stream.igtl.image`).
    max_message_bytes : int, optional
        Largest message body accepted (default: the stream's frame limit plus 4 KiB for the
        image header).
    message_timeout_s : float, optional
        A message must arrive whole within this long from its first byte (between
        messages a sender may stay silent as long as it likes).
    max_connections : int, optional
        Senders served at once.
    max_buffered_bytes : int, optional
        Message bodies held at once by all connections and the queue of images.
    idle_timeout_s : float, optional
        Stop when no frame arrived for this long (default: serve until closed).
    check_crc : bool
        Check every body's CRC-64.
    connect : bool
        Connect to an OpenIGTLink server at ``host:port`` instead of listening.
    reconnect_s : float
        With ``connect``: seconds between connection attempts.
    """

    live = True
    #: Each IMAGE carries its own spacing.
    spacing_mm = None
    shape = None

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_IGTL_PORT, *,
                 device: str | None = None, reference_device: str | None = None,
                 axes: str = "kji", max_message_bytes: int | None = None,
                 message_timeout_s: float | None = None, max_connections: int | None = None,
                 max_buffered_bytes: int | None = None,
                 idle_timeout_s: float | None = None, check_crc: bool = True,
                 connect: bool = False, reconnect_s: float = 1.0):
        try:
            self.axes = check_axes(axes)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        max_connections = STREAM_CONNECTIONS.value() if max_connections is None \
            else int(max_connections)
        if max_connections < 1:
            raise InputError(f"max_connections must be at least 1, got {max_connections}")
        self.host = host
        self.port = int(port)
        self.device = device
        self.reference_device = reference_device
        self.max_message_bytes = message_limit_bytes() if max_message_bytes is None \
            else int(max_message_bytes)
        self.message_timeout_s = float(STREAM_FRAME_SECONDS.value()) \
            if message_timeout_s is None else float(message_timeout_s)
        self.max_connections = max_connections
        self.budget = ByteBudget(STREAM_BUFFER_BYTES.value() if max_buffered_bytes is None
                                 else int(max_buffered_bytes))
        self.idle_timeout_s = idle_timeout_s
        self.check_crc = bool(check_crc)
        self.connect = bool(connect)
        self.reconnect_s = float(reconnect_s)
        self.address: tuple[str, int] | None = None
        self.rejected = 0
        self.ignored = 0
        self.connections = 0
        self.refused_connections = 0
        self._open = 0
        self._frames: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        self._server: socket.socket | None = None
        self._lock = threading.Lock()
        self._count = 0

    def __str__(self) -> str:
        host, port = self.address or (self.host, self.port)
        return f"igtl{'-client' if self.connect else ''}:{host}:{port}"

    @property
    def n_connected(self) -> int:
        """Senders connected now."""
        with self._lock:
            return self._open

    def start(self) -> IgtlSource:
        """Bind and listen (or start connecting, with ``connect``); idempotent."""
        if self._server is not None or self.address is not None:
            return self
        if self.connect:
            self.address = (self.host, self.port)
            threading.Thread(target=self._connect_loop, name="hybridforce-igtl-client",
                             daemon=True).start()
            return self
        self._server = listen(self.host, self.port, scheme="igtl")
        self.address = self._server.getsockname()[:2]
        logger.info("listening for OpenIGTLink images on %s:%d", *self.address)
        threading.Thread(target=accept_loop, args=(self._server, self._closed), kwargs={
            "admit": self._admit, "refuse": self._refuse, "serve": self._serve,
            "thread_name": "hybridforce-igtl"}, name="hybridforce-igtl-accept",
            daemon=True).start()
        return self

    def _admit(self) -> bool:
        """Take a connection slot (False when all :attr:`max_connections` are taken)."""
        with self._lock:
            if self._open >= self.max_connections:
                self.refused_connections += 1
                return False
            self._open += 1
            self.connections += 1
            return True

    def _refuse(self, conn: socket.socket, peer) -> None:
        logger.warning("refusing OpenIGTLink sender %s:%d: %d connections already",
                       peer[0], peer[1], self.max_connections)
        conn.close()

    def _connect_loop(self) -> None:
        """Connect to the server, read until it goes, try again (``connect=True``)."""
        announced = False
        while not self._closed.is_set():
            try:
                conn = socket.create_connection((self.host, self.port), timeout=5.0)
            except OSError as exc:
                if not announced:
                    logger.warning("no OpenIGTLink server on %s:%d yet (%s); retrying every "
                                   "%.1f s", self.host, self.port, exc, self.reconnect_s)
                    announced = True
                self._closed.wait(self.reconnect_s)
                continue
            announced = False
            with self._lock:
                self._open += 1
                self.connections += 1
            logger.info("connected to the OpenIGTLink server %s:%d", self.host, self.port)
            self._serve(conn, (self.host, self.port))
            self._closed.wait(self.reconnect_s)

    def _wait_for_data(self, conn: socket.socket) -> bool:
        """Block until the sender starts a message (True) or leaves / we close (False)."""
        conn.settimeout(0.2)
        while not self._closed.is_set():
            try:
                return bool(conn.recv(1, socket.MSG_PEEK))
            except TimeoutError:
                continue
            except OSError:
                return False
        return False

    def _reject(self, peer, exc: Exception) -> None:
        with self._lock:
            self.rejected += 1
        logger.warning("rejected OpenIGTLink message from %s:%d: %s", peer[0], peer[1], exc)

    def _serve(self, conn: socket.socket, peer) -> None:
        try:
            with conn:
                while self._wait_for_data(conn):
                    try:
                        message = read_message(conn, max_message_bytes=self.max_message_bytes,
                                               timeout_s=self.message_timeout_s,
                                               check_crc=self.check_crc, budget=self.budget)
                        if message is None:
                            return
                        handed_on = False
                        try:
                            handed_on = self._handle(message, peer)
                        finally:
                            if not handed_on:
                                self.budget.release(message.reserved)
                    except MessageError as exc:
                        self._reject(peer, exc)
                        return
                    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
                        # what the checks above did not foresee still ends one sender only
                        self._reject(peer, MessageError(f"unreadable message: {exc!r:.200}"))
                        return
                    except OSError as exc:  # resets
                        logger.warning("OpenIGTLink sender %s:%d dropped: %s", peer[0],
                                       peer[1], exc)
                        return
        finally:
            with self._lock:
                self._open -= 1

    def _handle(self, message: IgtlMessage, peer) -> bool:
        """Queue an image as a frame (True: its reserved bytes go with it) or ignore a
        message (False); MessageError for one that breaks the protocol."""
        kind = message.type
        if kind != "IMAGE" or (self.device is not None and message.device != self.device):
            if kind in STANDARD_TYPES or kind.startswith(QUERY_PREFIXES):
                with self._lock:
                    self.ignored += 1
                logger.debug("ignoring %s message from %r", kind, message.device)
                return False
            raise MessageError(f"unknown message type {kind!r}")
        image = decode_image(message, self.axes)
        meta = image.metadata
        reference = meta.get("reference", False) or (
            self.reference_device is not None and image.device == self.reference_device)
        with self._lock:
            index = self._count
            self._count += 1
        self._frames.put((Frame(image.volume, t=image.timestamp or time.time(), index=index,
                                reference=bool(reference), force_N=meta.get("force_N"),
                                received=time.perf_counter(),
                                meta={"peer": f"{peer[0]}:{peer[1]}", "device": image.device},
                                spacing_mm=image.spacing_mm), message.reserved))
        return True

    def __iter__(self) -> Iterator[Frame]:
        self.start()
        last_arrival = time.monotonic()
        while not self._closed.is_set():
            try:
                frame, reserved = self._frames.get(timeout=0.05)
            except queue.Empty:
                if (self.idle_timeout_s is not None
                        and time.monotonic() - last_arrival > self.idle_timeout_s):
                    logger.info("no OpenIGTLink image for %.1f s: stopping",
                                self.idle_timeout_s)
                    return
                continue
            self.budget.release(reserved)      # the frame is the engine's from here on
            last_arrival = time.monotonic()
            yield frame

    def close(self) -> None:
        self._closed.set()
        while True:                             # images never taken give their bytes back
            try:
                self.budget.release(self._frames.get_nowait()[1])
            except queue.Empty:
                break
        if self._server is not None:
            self._server.close()
