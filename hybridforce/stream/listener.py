"""Listening sockets of the stream's servers: bound with a one-line error, and an accept
loop that admits a bounded number of senders, each served in its own thread."""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable

from hybridforce.errors import InputError

__all__ = ["ACCEPT_POLL_S", "check_port", "listen", "accept_loop"]

logger = logging.getLogger(__name__)

#: How often (s) a blocked ``accept`` wakes to see whether its server was closed.
ACCEPT_POLL_S = 0.2


def check_port(port, what: str, *, connect: bool = False) -> int:
    """``port`` as an int in 0..65535 (0: any free port to listen on; a port to connect to
    is 1..65535), else InputError naming ``what``."""
    try:
        value = int(port)
    except (TypeError, ValueError):
        value = -1
    low = 1 if connect else 0
    if not low <= value <= 65535:
        raise InputError(f"{what}: port must be a number in {low}..65535, got {port!r}")
    return value


def listen(host: str, port: int, *, scheme: str,
           timeout: float | None = ACCEPT_POLL_S) -> socket.socket:
    """A socket bound to ``(host, port)`` and listening.

    Parameters
    ----------
    host, port : str, int
        Interface and port (0: any free port).
    scheme : str
        How the user named it (``"tcp"``, ``"igtl"``), for the message.
    timeout : float or None
        Socket timeout (s) so that an accept loop can notice a close; None for a socket
        served by ``select``.

    Raises
    ------
    InputError
        The address cannot be bound (in use, not an interface of this machine, ...).
    """
    check_port(port, f"{scheme}:{host}:{port}")
    try:
        server = socket.create_server((host, int(port)))
    except OSError as exc:
        raise InputError(f"{scheme}:{host}:{port}: cannot listen: "
                         f"{exc.strerror or exc}") from None
    server.settimeout(timeout)
    return server


def accept_loop(server: socket.socket, closed: threading.Event, *,
                admit: Callable[[], bool],
                refuse: Callable[[socket.socket, tuple], None],
                serve: Callable[[socket.socket, tuple], None], thread_name: str) -> None:
    """Accept senders until ``closed`` is set or the server socket is closed.

    ``admit()`` takes a connection slot (False when all are taken: the sender is handed to
    ``refuse(conn, peer)``); an admitted sender is served by ``serve(conn, peer)`` in a daemon
    thread named ``thread_name-<peer port>``.
    """
    while not closed.is_set():
        try:
            conn, peer = server.accept()
        except TimeoutError:
            continue
        except OSError as exc:
            if closed.is_set() or server.fileno() == -1:
                return                          # the server was closed
            # out of file descriptors (or a sender gone before it was accepted): the
            # senders already served go on, and new ones are accepted when it passes
            logger.warning("cannot accept a connection: %s", exc.strerror or exc)
            closed.wait(ACCEPT_POLL_S)
            continue
        if not admit():
            refuse(conn, peer)
            continue
        threading.Thread(target=serve, args=(conn, peer), daemon=True,
                         name=f"{thread_name}-{peer[1]}").start()
