"""Force estimates to OpenIGTLink receivers (3D Slicer's OpenIGTLinkIF, a pyigtl client).

:class:`IgtlPublisher` is an OpenIGTLink server: receivers connect (3D Slicer: a client
connector to ``HOST:PORT``) and get two messages per estimate, both stamped with the
estimate's acquisition time ``t``:

``TRANSFORM``, device ``Force`` (``force_device``)
    Identity rotation, translation = the smoothed force (Fx, Fy, Fz) in **millinewtons**,
    in the volume frame (along the image's i, j, k with the default axes of
    :mod:`hybridforce.stream.igtl.image`). Slicer shows it as a linear transform node
    (Transforms module: the translation column reads the force); a model or markup placed
    under it moves by the force vector, 1 mm per mN. Not sent while there is no estimate
    yet (``force_N`` null).
``STRING``, device ``ForceEstimate`` (``json_device``)
    The estimate as one strict-JSON object, the same as a line of the JSON-lines sink
    (``t``, ``frame``, ``force_N``, ``std_N``, ``raw_force_N``, ``latency_ms``, ``valid``,
    ``reason`` ...). Slicer shows it as a text node; a script reads the std from it.

A TRANSFORM carries the numbers any OpenIGTLink tool displays and plots without code
(NDARRAY and POINT are not shown by every receiver); the STRING keeps everything else
(std, validity, latency) without inventing a message layout. Messages use header
version 1, which every OpenIGTLink receiver reads.

A receiver that cannot keep up (its socket buffer is full) is disconnected rather than
slowing the engine down; bytes receivers send (Slicer's STATUS or capability queries) are
read and discarded. At most ``max_receivers`` at once.
"""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
import threading
import time

import numpy as np

from hybridforce.errors import InputError
from hybridforce.serialization import json_safe
from hybridforce.stream.igtl.source import DEFAULT_IGTL_PORT
from hybridforce.stream.listener import listen

__all__ = ["IgtlPublisher", "estimate_messages"]

logger = logging.getLogger(__name__)

_MAX_STRING_BYTES = 65535  # STRING length is a uint16
_MAX_STAMP_S = 2.0 ** 32  # an OpenIGTLink header's seconds are a uint32


def _dumps(estimate: dict) -> str:
    return json.dumps(json_safe(estimate), separators=(",", ":"), allow_nan=False)


def estimate_messages(estimate: dict, *, force_device: str = "Force",
                      json_device: str = "ForceEstimate") -> bytes:
    """The packed TRANSFORM (force in mN, if any) and STRING (JSON) of one estimate."""
    from pyigtl import StringMessage, TransformMessage

    t = estimate.get("t")
    # the header's time stamp holds whole seconds as a uint32 (until 2106): a time outside
    # it (a sender's clock in milliseconds, a relative 0) is stamped with now; the JSON
    # STRING carries the estimate's own t in any case
    stamp = float(t) if isinstance(t, (int, float)) and math.isfinite(t) \
        and 0 < t < _MAX_STAMP_S else time.time()
    out = b""
    force = estimate.get("force_N")
    if force is not None and all(v is not None and math.isfinite(v) for v in force):
        matrix = np.eye(4)
        matrix[:3, 3] = np.asarray(force, dtype=np.float64) * 1e3  # N -> mN
        out += TransformMessage(matrix, timestamp=stamp, device_name=force_device).pack()
    text = _dumps(estimate)
    if len(text.encode("utf-8")) > _MAX_STRING_BYTES:
        text = _dumps({k: estimate.get(k) for k in ("t", "frame", "force_N", "std_N",
                                                     "valid")})
    out += StringMessage(text, timestamp=stamp, device_name=json_device).pack()
    return out


class IgtlPublisher:
    """Publish each estimate as OpenIGTLink TRANSFORM + STRING (see the module docstring).

    Parameters
    ----------
    host : str
        Interface to bind (``127.0.0.1`` unless told otherwise).
    port : int
        Port; 0 picks a free one (see :attr:`address`).
    force_device, json_device : str
        Device names of the TRANSFORM and the STRING message.
    max_receivers : int
        Receivers served at once; more are closed on arrival.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_IGTL_PORT, *,
                 force_device: str = "Force", json_device: str = "ForceEstimate",
                 max_receivers: int = 8):
        for name in (force_device, json_device):
            if not name or len(name.encode("ascii", "replace")) > 20:
                raise InputError(f"OpenIGTLink device name {name!r}: 1 to 20 characters")
        self._server = listen(host, port, scheme="igtl", timeout=None)   # served by select
        self.address = self._server.getsockname()[:2]
        self.force_device = force_device
        self.json_device = json_device
        self.max_receivers = int(max_receivers)
        self.sent = 0
        self._clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._selector = selectors.DefaultSelector()
        self._server.setblocking(False)
        self._selector.register(self._server, selectors.EVENT_READ)
        threading.Thread(target=self._io_loop, daemon=True,
                         name="hybridforce-igtl-publisher").start()
        logger.info("publishing estimates over OpenIGTLink on %s:%d", *self.address)

    def __str__(self) -> str:
        return f"igtl:{self.address[0]}:{self.address[1]}"

    @property
    def n_receivers(self) -> int:
        with self._lock:
            return len(self._clients)

    def _drop(self, conn: socket.socket, why) -> None:
        with self._lock:
            if conn in self._clients:
                self._clients.remove(conn)
        try:
            self._selector.unregister(conn)
        except (KeyError, ValueError):
            pass
        logger.info("OpenIGTLink receiver gone: %s", why)
        conn.close()

    def _accept(self) -> None:
        try:
            conn, peer = self._server.accept()
        except OSError:
            return
        with self._lock:
            full = len(self._clients) >= self.max_receivers
            if not full:
                conn.setblocking(False)
                self._clients.append(conn)
        if full:
            logger.warning("refusing OpenIGTLink receiver %s:%d: %d already", peer[0],
                           peer[1], self.max_receivers)
            conn.close()
            return
        self._selector.register(conn, selectors.EVENT_READ)

    def _io_loop(self) -> None:
        """Accept receivers and read (and discard) what they send."""
        while not self._closed.is_set():
            try:
                events = self._selector.select(timeout=0.2)
            except (OSError, ValueError):
                return
            for key, _ in events:
                if key.fileobj is self._server:
                    self._accept()
                    continue
                try:
                    data = key.fileobj.recv(65536)
                except BlockingIOError:
                    continue
                except OSError as exc:
                    self._drop(key.fileobj, exc)
                    continue
                if not data:
                    self._drop(key.fileobj, "closed by the receiver")

    def write(self, estimate: dict) -> None:
        data = estimate_messages(estimate, force_device=self.force_device,
                                 json_device=self.json_device)
        with self._lock:
            clients = list(self._clients)
        for conn in clients:
            try:
                sent = conn.send(data)
                if sent != len(data):
                    raise BlockingIOError("receiver too slow (partial send)")
            except OSError as exc:
                self._drop(conn, exc)
        self.sent += 1

    def close(self) -> None:
        self._closed.set()
        with self._lock:
            clients, self._clients = self._clients, []
        for conn in clients:
            conn.close()
        self._server.close()
        try:
            self._selector.close()
        except (OSError, ValueError):
            pass
