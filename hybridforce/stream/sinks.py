"""Where force estimates go: JSON lines (stdout or a file), a CSV file, a TCP publisher.

A sink has ``write(estimate: dict)`` and ``close()``. Estimates are the engine's dicts
(``t``, ``frame``, ``force_N``, ``std_N``, ``raw_force_N``, ``latency_ms``, ``valid`` ...);
unknown values are written as JSON ``null`` / empty CSV cells.
:func:`open_sink` builds one from ``--out``: nothing (stdout), ``FILE.csv``,
``FILE.jsonl`` or ``tcp:HOST:PORT``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import socket
import sys
import threading
from pathlib import Path

from hybridforce.atomic import check_output_file, open_in_place
from hybridforce.errors import InputError
from hybridforce.limits import STREAM_CONNECTIONS
from hybridforce.serialization import json_safe
from hybridforce.stream.listener import ACCEPT_POLL_S, listen

__all__ = ["JsonLinesSink", "CsvSink", "TcpPublisher", "open_sink", "check_sink",
           "CSV_COLUMNS"]

logger = logging.getLogger(__name__)

#: Columns of the CSV sink; vectors are spread over ``_x``, ``_y``, ``_z`` columns.
CSV_COLUMNS = ("frame", "t", "valid", "force_N", "std_N", "raw_force_N", "raw_std_N",
               "latency_ms", "reason")
#: Columns of the CSV sink of a fixed-rate stream (:mod:`hybridforce.stream.fixed_rate`).
FIXED_RATE_CSV_COLUMNS = ("t", "kind", "frame", "horizon_s", "valid", "force_N", "std_N")


def _dumps(estimate: dict) -> str:
    """One strict-JSON line (NaN and infinities as null)."""
    return json.dumps(json_safe(estimate), separators=(",", ":"), allow_nan=False)


class JsonLinesSink:
    """One JSON object per line on a text stream (default stdout) or in a file."""

    def __init__(self, target=None):
        if target is None:
            self._stream, self._own = sys.stdout, False
        else:
            self._stream, self._own = open_in_place(target), True

    def write(self, estimate: dict) -> None:
        self._stream.write(_dumps(estimate) + "\n")
        self._stream.flush()

    def close(self) -> None:
        if self._own:
            self._stream.close()


class CsvSink:
    """A CSV file with one row per estimate (columns :data:`CSV_COLUMNS`, vectors spread)."""

    def __init__(self, path, columns=CSV_COLUMNS):
        self.path = Path(path)
        self.columns = tuple(columns)
        try:
            self._file = open_in_place(self.path, newline="")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot write the CSV sink: {exc}") from None
        self._writer = csv.writer(self._file)
        header = []
        for col in self.columns:
            header += [f"{col}_{c}" for c in "xyz"] if col.endswith("_N") else [col]
        self._writer.writerow(header)

    def write(self, estimate: dict) -> None:
        row = []
        for col in self.columns:
            value = estimate.get(col)
            if col.endswith("_N"):
                values = list(value) if value is not None else [None] * 3
                row += ["" if v is None or not math.isfinite(v) else repr(float(v))
                        for v in values]
            elif isinstance(value, float):
                row.append(repr(value) if math.isfinite(value) else "")
            else:
                row.append("" if value is None else value)
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class TcpPublisher:
    """Publish each estimate as a JSON line to every connected subscriber (a haptic loop).

    Binds to ``host:port`` (port 0 picks a free one: see :attr:`address`). A subscriber that
    cannot keep up (its socket buffer is full) is disconnected rather than slowing the
    engine down. At most ``max_subscribers`` at once (default
    :data:`~hybridforce.limits.STREAM_CONNECTIONS`); one more is told so in a JSON line
    (``{"error": ...}``) and closed.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *,
                 max_subscribers: int | None = None):
        self.max_subscribers = STREAM_CONNECTIONS.value() if max_subscribers is None \
            else int(max_subscribers)
        self.refused = 0
        self._server = listen(host, port, scheme="tcp")
        self.address = self._server.getsockname()[:2]
        self._clients: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = threading.Event()
        threading.Thread(target=self._accept_loop, daemon=True,
                         name="hybridforce-publisher").start()
        logger.info("publishing estimates on %s:%d", *self.address)

    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError as exc:
                if self._closed.is_set() or self._server.fileno() == -1:
                    return
                logger.warning("cannot accept an estimate subscriber: %s", exc.strerror or exc)
                self._closed.wait(ACCEPT_POLL_S)
                continue
            with self._lock:
                full = len(self._clients) >= self.max_subscribers
                if not full:
                    conn.setblocking(False)
                    self._clients.append(conn)
            if full:
                self.refused += 1
                try:
                    conn.sendall((json.dumps({"error": (
                        f"too many subscribers ({self.max_subscribers} connected; "
                        f"{STREAM_CONNECTIONS.variable})")}) + "\n").encode())
                except OSError:
                    pass
                conn.close()

    @property
    def n_subscribers(self) -> int:
        with self._lock:
            return len(self._clients)

    def write(self, estimate: dict) -> None:
        data = (_dumps(estimate) + "\n").encode("utf-8")
        with self._lock:
            alive = []
            for conn in self._clients:
                try:
                    sent = conn.send(data)
                    if sent != len(data):
                        raise BlockingIOError("partial send")
                    alive.append(conn)
                except OSError as exc:
                    logger.warning("dropping estimate subscriber: %s", exc)
                    conn.close()
            self._clients = alive

    def close(self) -> None:
        self._closed.set()
        self._server.close()
        with self._lock:
            for conn in self._clients:
                conn.close()
            self._clients = []


def _check_output_file(path: Path, overwrite: bool, protected=()) -> None:
    """Refuse, before the stream starts, what every writer refuses
    (:func:`hybridforce.atomic.check_output_file`): a recording over what the stream reads
    (its study folder, its data set), a folder, a special file, an existing file without
    ``overwrite``."""
    check_output_file(path, overwrite=overwrite, what="recording", protected=protected)


def check_sink(spec: str | None, *, overwrite: bool = False, protected=()) -> None:
    """What :func:`open_sink` would refuse about a file sink (an existing recording without
    ``overwrite``, a folder, a missing folder, a special file, a path into what the stream
    reads: ``protected``), checked before anything is bound or loaded."""
    if spec is None or spec == "-" or str(spec).startswith(("tcp:", "igtl:")):
        return
    if Path(str(spec)).suffix.lower() in (".csv", ".jsonl", ".json", ".ndjson"):
        _check_output_file(Path(str(spec)), overwrite, protected)


def open_sink(spec: str | None, *, fixed_rate: bool = False, overwrite: bool = False,
              protected=()):
    """``None`` -> JSON lines on stdout; ``FILE.csv``; ``FILE.jsonl``; ``tcp:HOST:PORT``.

    ``fixed_rate``: the records are those of a fixed-rate publisher (CSV columns
    :data:`FIXED_RATE_CSV_COLUMNS`).
    """
    if spec is None or spec == "-":
        return JsonLinesSink()
    spec = str(spec)
    if spec.startswith("tcp:"):
        host, sep, port = spec[4:].rpartition(":")
        if not sep or not port.isdigit():
            raise InputError(f"sink {spec!r}: expected tcp:HOST:PORT")
        return TcpPublisher(host or "127.0.0.1", int(port))
    if spec.startswith("igtl:"):
        host, sep, port = spec[5:].rpartition(":")
        if not sep or not port.isdigit():
            raise InputError(f"sink {spec!r}: expected igtl:HOST:PORT (e.g. "
                             "igtl:127.0.0.1:18944)")
        from hybridforce.stream.igtl import IgtlPublisher

        return IgtlPublisher(host or "127.0.0.1", int(port))
    suffix = Path(spec).suffix.lower()
    if suffix in (".csv", ".jsonl", ".json", ".ndjson"):
        _check_output_file(Path(spec), overwrite, protected)
    if suffix == ".csv":
        return CsvSink(spec, FIXED_RATE_CSV_COLUMNS if fixed_rate else CSV_COLUMNS)
    if suffix in (".jsonl", ".json", ".ndjson"):
        try:
            return JsonLinesSink(spec)
        except OSError as exc:
            raise InputError(f"{spec}: cannot write the JSON-lines sink: {exc}") from None
    raise InputError(f"sink {spec!r}: expected FILE.csv, FILE.jsonl, tcp:HOST:PORT or "
                     "igtl:HOST:PORT")
