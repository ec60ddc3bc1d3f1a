"""Where streamed volumes come from: a recorded sequence, a watched folder, a TCP socket.

Every source is an iterable of :class:`~hybridforce.stream.protocol.Frame` with

``live`` (bool)
    Frames arrive on their own clock and perish if not taken in time (a socket, a real-time
    replay: the engine reads them in a thread and drops the oldest when it falls behind)
    rather than wait to be asked for (a recording replayed as fast as possible, files in a
    folder: the engine pulls the next frame when it is ready for it, so none is dropped).
``spacing_mm`` (optional)
    The voxel spacing ``(dz, dy, dx)`` in mm of every volume, when the source knows it for
    all of them (a dataset); the engine checks it once against the model's before the
    first frame. Sources that learn the spacing per volume put it on the frame
    (``Frame.spacing_mm``) instead.
``close()``
    Release files, sockets and threads.

:func:`open_source` builds one from a command-line spec: ``dataset:PATH[:SEQUENCE]``,
``folder:DIR`` or ``tcp:HOST:PORT``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import socket
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from hybridforce.data.readers import npy_header
from hybridforce.errors import InputError, look_up_option
from hybridforce.grid import check_spacing
from hybridforce.limits import (
    STREAM_BUFFER_BYTES,
    STREAM_CONNECTIONS,
    STREAM_FRAME_BYTES,
    STREAM_FRAME_SECONDS,
)
from hybridforce.stream.listener import accept_loop, check_port, listen
from hybridforce.stream.protocol import (
    ByteBudget,
    Frame,
    FrameError,
    read_frame,
    volume_to_float32,
)

__all__ = ["DatasetSource", "FolderSource", "TcpSource", "FrameIterable", "as_source",
           "open_source", "SOURCE_KINDS"]

logger = logging.getLogger(__name__)

SOURCE_KINDS = ("dataset", "folder", "tcp", "igtl", "igtl-client")


class FrameIterable:
    """Any iterable of :class:`~hybridforce.stream.protocol.Frame` as a source: pulled on
    demand (not live), without a spacing or grid of its own."""

    live = False
    spacing_mm = None
    shape = None

    def __init__(self, frames):
        self.frames = frames
        self.rejected = 0

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def __str__(self) -> str:
        return f"frames from {type(self.frames).__name__}"

    def close(self) -> None:
        """Nothing to release."""


def as_source(source):
    """``source`` if it is a frame source, else the iterable of frames wrapped as one."""
    from hybridforce.stream.types import FrameSource

    return source if isinstance(source, FrameSource) else FrameIterable(source)


class DatasetSource:
    """Replay one sequence of a dataset file, with its ground-truth forces.

    Yields the sequence's reference volume first (``reference=True``; again whenever the
    reference changes), then its deformed volumes in time order.

    Parameters
    ----------
    path : str or Path
        A dataset file with sequences (``hybridforce simulate --preset sequence``).
    sequence : int, optional
        Sequence id (default: the first one).
    realtime : bool
        Replay at the recorded rate (``time_s``) instead of as fast as the engine takes them.
    speed : float
        Replay speed factor when ``realtime`` (2 = twice as fast).
    """

    def __init__(self, path, sequence: int | None = None, *, realtime: bool = False,
                 speed: float = 1.0):
        from hybridforce.data import load_dataset

        self.path = Path(path)
        self.dataset = load_dataset(path)
        ds = self.dataset
        sequences = ds.sequences
        ids = sorted(int(s) for s in np.unique(sequences[sequences >= 0]))
        if not ids:
            raise InputError(f"{path}: dataset has no sequences to stream (simulate one with "
                             "'hybridforce simulate --preset sequence')")
        if sequence is None:
            sequence = ids[0]
        elif int(sequence) not in ids:
            shown = ", ".join(map(str, ids[:20])) + (" ..." if len(ids) > 20 else "")
            raise InputError(f"{path}: no sequence {sequence} (valid: {shown})")
        self.sequence = int(sequence)
        idx = np.flatnonzero(sequences == self.sequence)
        times = ds.times_s[idx]
        if not np.all(np.isfinite(times)):
            raise InputError(f"{path}: sequence {self.sequence} lacks timestamps (time_s)")
        order = np.argsort(times, kind="stable")
        self.indices = idx[order]
        self.realtime = bool(realtime)
        self.live = self.realtime
        if speed <= 0:
            raise InputError(f"replay speed must be positive, got {speed}")
        self.speed = float(speed)
        self.shape = ds.shape
        self.spacing_mm = tuple(float(s) for s in ds.spacing_mm)
        self.rejected = 0

    def __str__(self) -> str:
        return str(self.path)

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[Frame]:
        ds = self.dataset
        times = ds.times_s
        forces = ds.forces
        clean = ds.forces_clean
        t0 = float(times[self.indices[0]]) if len(self.indices) else 0.0
        start = time.perf_counter()
        last_ref = None
        n = 0
        for i in self.indices:
            t = float(times[i])
            r = int(ds.reference_index[i])
            if self.realtime:
                wait = start + (t - t0) / self.speed - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            if r != last_ref:
                last_ref = r
                yield Frame(ds.reference(r), t=t, index=n, reference=True,
                            received=time.perf_counter(), meta={"reference_index": r})
                n += 1
            volume = ds.deformed(i)
            yield Frame(volume, t=t, index=n, force_N=forces[i].copy(),
                        received=time.perf_counter(),
                        meta={"sample": int(i), "force_clean_N": clean[i].tolist()})
            n += 1

    def close(self) -> None:
        self.dataset.close()


def _npy_nbytes(handle) -> int:
    """Bytes of the array a ``.npy`` stream holds, from its header alone."""
    shape, dtype = npy_header(handle)
    return math.prod(shape) * dtype.itemsize


def check_volume_file(path: Path) -> None:
    """Refuse a volume file whose arrays would exceed
    :data:`~hybridforce.limits.STREAM_FRAME_BYTES` once loaded, before reading them: the
    ``.npy`` header's shape, the uncompressed sizes of an ``.npz``'s members (a small
    compressed file may unpack to gigabytes)."""
    limit = STREAM_FRAME_BYTES
    try:
        if path.suffix == ".npy":
            with path.open("rb") as handle:
                limit.check(_npy_nbytes(handle), f"{path}: its volume")
            return
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            limit.check(sum(m.file_size for m in members), f"{path}: its arrays, unpacked")
            for member in members:
                if member.filename == "volume.npy":
                    with archive.open(member) as handle:
                        limit.check(_npy_nbytes(handle), f"{path}: its volume")
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: not a readable volume file ({exc})") from None


def _npz_number(value: np.ndarray, path: Path, key: str) -> float:
    """One real number (an int or float scalar) of an ``.npz``, else InputError."""
    if value.shape != () or value.dtype.kind not in "fiu":
        raise InputError(f"{path}: {key!r} must be one real number, got {value.dtype} of "
                         f"shape {value.shape}")
    return float(value)


def _load_volume_file(path: Path) -> tuple[np.ndarray, dict]:
    """Read a ``.npy`` or ``.npz`` volume without unpickling; returns (volume, extras)."""
    check_volume_file(path)
    extras: dict = {}
    if path.suffix == ".npy":
        volume = np.load(path, allow_pickle=False)
    else:
        with np.load(path, allow_pickle=False) as z:
            if "volume" not in z.files:
                raise InputError(f"{path}: .npz needs a 'volume' array (has: "
                                 f"{', '.join(z.files) or 'nothing'})")
            volume = z["volume"]
            if "t" in z.files:
                extras["t"] = _npz_number(z["t"], path, "t")
            if "reference" in z.files:
                flag = z["reference"]
                if flag.shape != () or flag.dtype.kind != "b":
                    raise InputError(f"{path}: 'reference' must be one boolean, got "
                                     f"{flag.dtype} of shape {flag.shape}")
                extras["reference"] = bool(flag)
            if "force_N" in z.files:
                force = z["force_N"]
                if force.size != 3 or force.dtype.kind not in "fiu":
                    raise InputError(f"{path}: 'force_N' must be three real numbers (N), got "
                                     f"{force.dtype} of shape {force.shape}")
                extras["force_N"] = force.astype(np.float64).reshape(3)
            if "spacing_mm" in z.files:
                spacing = z["spacing_mm"]
                if spacing.dtype.kind not in "fiu":
                    raise InputError(f"{path}: 'spacing_mm' of dtype {spacing.dtype} (expected "
                                     "three positive numbers (dz, dy, dx) in mm)")
                extras["spacing_mm"] = check_spacing(spacing.astype(np.float64),
                                                     what=f"{path}: 'spacing_mm'")
    if volume.dtype.kind not in "fu":
        raise InputError(f"{path}: volume of dtype {volume.dtype} (expected float or uint)")
    return volume_to_float32(volume), extras


class FolderSource:
    """Watch a folder for new ``.npy`` / ``.npz`` volumes.

    A file is read once its size and modification time have stayed the same for one poll
    (so a file still being written is left alone); names starting with ``.`` or ending in
    ``.partial`` / ``.tmp`` are ignored, so writers can also write-then-rename. Files
    already there when watching starts are taken too, oldest first. A file that cannot be
    read is skipped (counted once in :attr:`rejected`) and tried again if it changes (read
    then, it no longer counts). A name that is replaced by another file (a new inode, e.g.
    ``os.replace(tmp, "latest.npz")`` for every volume) is read again. When the folder itself
    goes away the iteration ends and :attr:`error` says why.

    Files are not perishable, so none is ever dropped because the engine is slower than the
    writer: the folder is not a ``live`` source, the engine pulls the next file when it is
    ready for it (backpressure: the files waiting on disk are the queue, however many). A
    slow engine falls behind but estimates every file once, in order. ``Frame.received`` is
    the time the file was read, so latency does not count the time it waited on disk.

    ``.npz`` files may carry ``volume`` (required), ``t`` (s), ``reference`` (bool),
    ``force_N`` (3,) and ``spacing_mm`` (3,) (dz, dy, dx; finite and positive, else the file
    is skipped as unreadable; a spacing other than the model's makes the frame invalid, as
    a wrong shape does); a ``.npy`` holds the volume alone and is timed by its modification
    time. A file whose name starts with ``reference`` is a new reference.

    Parameters
    ----------
    directory : str or Path
    poll_s : float
        Seconds between scans.
    idle_timeout_s : float, optional
        Stop when no new file arrived for this long (default: watch until closed).
    """

    live = False
    suffixes = (".npy", ".npz")
    #: Each file carries its own spacing (if any); the folder has none of its own.
    spacing_mm = None
    shape = None

    def __init__(self, directory, *, poll_s: float = 0.05, idle_timeout_s: float | None = None):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise InputError(f"{self.directory}: no such folder to watch")
        self.poll_s = float(poll_s)
        self.idle_timeout_s = check_idle_timeout(idle_timeout_s)
        self.rejected = 0
        #: Why the folder could not be watched to the end (it vanished ...); None if it could.
        self.error: str | None = None
        self._seen: dict[str, int] = {}                  # name -> inode of the file read
        self._pending: dict[str, tuple[int, int]] = {}
        self._arriving = False                           # a file appeared or grew this poll
        self._failed: dict[str, tuple[int, int]] = {}
        self._closed = threading.Event()

    def __str__(self) -> str:
        return f"folder:{self.directory}"

    def _candidates(self) -> list[os.DirEntry]:
        """Regular files not read yet: a name read before counts again once it names
        another file (a writer that replaces ``latest.npz`` each time). Raises OSError when
        the folder itself cannot be read."""
        out = []
        with os.scandir(self.directory) as it:
            for entry in it:
                name = entry.name
                if name.startswith(".") or not name.endswith(self.suffixes):
                    continue
                try:
                    if not entry.is_file():
                        continue
                    # the inode of the file itself (a link's target, as stat gives it)
                    inode = entry.stat().st_ino if entry.is_symlink() else entry.inode()
                    if self._seen.get(name) == inode:
                        continue
                except OSError:   # a link loop, a file gone since the listing: not a volume
                    continue
                out.append(entry)
        return out

    def _ready_files(self) -> list[tuple[Path, tuple[int, int], int]]:
        """(path, (size, mtime_ns), inode) of the files that stood still for one poll."""
        ready = []
        self._arriving = False
        candidates = self._candidates()
        listed = {entry.name for entry in candidates}
        for name in [n for n in self._pending if n not in listed]:
            del self._pending[name]            # gone (or read) since the last poll
        for entry in candidates:
            try:
                st = entry.stat()
            except OSError:       # removed between the listing and now
                self._pending.pop(entry.name, None)
                continue
            sig = (st.st_size, st.st_mtime_ns)
            if self._failed.get(entry.name) == sig:
                continue  # unreadable as it stands; retried if it changes
            if st.st_size > 0 and self._pending.get(entry.name) == sig:
                ready.append((st.st_mtime_ns, entry.name, sig, st.st_ino))
            else:
                if self._pending.get(entry.name) != sig:
                    self._arriving = True      # new or still growing (not an empty leftover)
                self._pending[entry.name] = sig
        ready.sort()
        return [(self.directory / name, sig, inode) for _, name, sig, inode in ready]

    def __iter__(self) -> Iterator[Frame]:
        n = 0
        last_arrival = time.monotonic()
        while not self._closed.is_set():
            try:
                files = self._ready_files()
            except OSError as exc:
                self.error = (f"{self.directory}: the watched folder can no longer be read "
                              f"({exc.strerror or exc}); stopping")
                logger.error("%s", self.error)
                return
            for path, sig, inode in files:
                self._pending.pop(path.name, None)
                try:
                    volume, extras = _load_volume_file(path)
                except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                    if path.name not in self._failed:
                        self.rejected += 1
                    self._failed[path.name] = sig
                    logger.warning("skipping %s: %s", path, exc)
                    continue
                self._seen[path.name] = inode
                if self._failed.pop(path.name, None) is not None:
                    self.rejected -= 1              # it was still being written
                t = extras.get("t", sig[1] / 1e9)
                reference = extras.get("reference", path.name.startswith("reference"))
                yield Frame(volume, t=float(t), index=n, reference=reference,
                            force_N=extras.get("force_N"), received=time.perf_counter(),
                            meta={"file": path.name}, spacing_mm=extras.get("spacing_mm"))
                n += 1
                last_arrival = time.monotonic()
            if self._arriving:
                last_arrival = time.monotonic()     # a file is arriving: not idle
            elif (self.idle_timeout_s is not None
                    and time.monotonic() - last_arrival > self.idle_timeout_s):
                logger.info("no new file in %s for %.1f s: stopping", self.directory,
                            self.idle_timeout_s)
                return
            self._closed.wait(self.poll_s)

    def close(self) -> None:
        self._closed.set()


def _refuse(conn: socket.socket, reason: str) -> None:
    """Tell a sender why (one JSON line) and close its connection."""
    try:
        conn.sendall((json.dumps({"error": reason}) + "\n").encode())
    except OSError:
        pass
    finally:
        conn.close()


def check_idle_timeout(seconds) -> float | None:
    """None, or a positive number of seconds, else InputError."""
    if seconds is None:
        return None
    try:
        value = float(seconds)
    except (TypeError, ValueError):
        value = float("nan")
    if not (value > 0 and np.isfinite(value)):
        raise InputError(f"idle timeout must be a positive number of seconds, got {seconds!r}")
    return value


class TcpSource:
    """Receive volumes from an acquisition computer over TCP (see :mod:`.protocol`).

    The server binds to ``host:port`` (``127.0.0.1`` unless told otherwise; port 0 picks a
    free one, read it from :attr:`address` after :meth:`start`), accepts several senders,
    and rejects any frame that breaks the protocol or the limits: the offending connection
    gets a one-line JSON ``{"error": ...}`` and is closed, the server goes on. Resources are
    bounded (:mod:`hybridforce.limits`): at most ``max_connections`` senders at once (more
    are refused on arrival), at most ``max_buffered_bytes`` held by all connections while
    frames arrive and wait for the engine, and each frame must arrive completely within
    ``frame_timeout_s`` of its first byte (a sender trickling bytes is dropped; between
    frames a sender may stay silent as long as it likes).

    Parameters
    ----------
    host : str
    port : int
    max_frame_bytes : int, optional
        Largest payload accepted (default :data:`~hybridforce.limits.STREAM_FRAME_BYTES`).
    idle_timeout_s : float, optional
        Stop when no frame arrived for this long (default: serve until closed).
    frame_timeout_s : float, optional
        Time for one frame (default :data:`~hybridforce.limits.STREAM_FRAME_SECONDS`).
    max_connections, max_buffered_bytes : int, optional
        Defaults :data:`~hybridforce.limits.STREAM_CONNECTIONS` and
        :data:`~hybridforce.limits.STREAM_BUFFER_BYTES`.
    """

    live = True
    #: Each frame header carries its own spacing (if any).
    spacing_mm = None
    shape = None

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *,
                 max_frame_bytes: int | None = None, idle_timeout_s: float | None = None,
                 frame_timeout_s: float | None = None, max_connections: int | None = None,
                 max_buffered_bytes: int | None = None):
        self.host = host
        self.port = check_port(port, f"tcp:{host}:{port}")
        self.max_frame_bytes = (STREAM_FRAME_BYTES.value() if max_frame_bytes is None
                                else int(max_frame_bytes))
        self.idle_timeout_s = check_idle_timeout(idle_timeout_s)
        self.frame_timeout_s = (float(STREAM_FRAME_SECONDS.value()) if frame_timeout_s is None
                                else float(frame_timeout_s))
        self.max_connections = (STREAM_CONNECTIONS.value() if max_connections is None
                                else int(max_connections))
        self.budget = ByteBudget(STREAM_BUFFER_BYTES.value() if max_buffered_bytes is None
                                 else int(max_buffered_bytes))
        self.address: tuple[str, int] | None = None
        self.rejected = 0
        self.connections = 0
        self.refused_connections = 0
        self._active = 0
        self._frames: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        self._server: socket.socket | None = None
        self._lock = threading.Lock()
        self._count = 0

    def __str__(self) -> str:
        host, port = self.address or (self.host, self.port)
        return f"tcp:{host}:{port}"

    def start(self) -> TcpSource:
        """Bind and listen; idempotent."""
        if self._server is not None:
            return self
        self._server = listen(self.host, self.port, scheme="tcp")
        self.address = self._server.getsockname()[:2]
        logger.info("listening for volumes on %s:%d", *self.address)
        threading.Thread(target=accept_loop, args=(self._server, self._closed), kwargs={
            "admit": self._admit, "refuse": self._refuse, "serve": self._serve,
            "thread_name": "hybridforce-tcp"}, name="hybridforce-tcp-accept",
            daemon=True).start()
        return self

    def _admit(self) -> bool:
        """Take a connection slot (False when all :attr:`max_connections` are taken)."""
        with self._lock:
            if self._active >= self.max_connections:
                self.refused_connections += 1
                return False
            self._active += 1
            self.connections += 1
            return True

    def _refuse(self, conn: socket.socket, peer) -> None:
        _refuse(conn, f"too many senders ({self.max_connections} connected; "
                      f"{STREAM_CONNECTIONS.variable})")

    def _wait_for_data(self, conn: socket.socket) -> bool:
        """Block until the sender starts a frame (True) or leaves / we close (False)."""
        conn.settimeout(0.2)
        while not self._closed.is_set():
            try:
                return bool(conn.recv(1, socket.MSG_PEEK))
            except TimeoutError:
                continue
            except OSError:
                return False
        return False

    def _serve(self, conn: socket.socket, peer) -> None:
        try:
            with conn:
                while self._wait_for_data(conn):
                    if not self._receive(conn, peer):
                        return
        finally:
            with self._lock:
                self._active -= 1

    def _receive(self, conn: socket.socket, peer) -> bool:
        """Read one frame into the queue; False when the connection is to be closed."""
        try:
            got = read_frame(conn, max_frame_bytes=self.max_frame_bytes, budget=self.budget,
                             frame_seconds=self.frame_timeout_s)
        except (FrameError, TypeError, OverflowError, RecursionError) as exc:
            # FrameError: the protocol's checks; the others: what they did not foresee
            # still ends this sender only (read_frame gave back any reserved bytes)
            with self._lock:
                self.rejected += 1
            logger.warning("rejected frame from %s:%d: %s", peer[0], peer[1], exc)
            _refuse(conn, str(exc) if isinstance(exc, FrameError)
                    else f"unreadable frame: {exc!r:.200}")
            return False
        except OSError as exc:  # resets
            logger.warning("connection from %s:%d dropped: %s", peer[0], peer[1], exc)
            return False
        if got is None:
            return False
        header, volume, reserved = got
        with self._lock:
            index = self._count
            self._count += 1
        force = header.get("force_N")
        # decode_header checked and converted every key: nothing here can fail
        frame = Frame(volume, t=header["t"], index=index,
                      reference=header.get("reference", False),
                      force_N=None if force is None else np.asarray(force, dtype=np.float64),
                      received=time.perf_counter(), meta={"peer": f"{peer[0]}:{peer[1]}"},
                      spacing_mm=header.get("spacing_mm"))
        self._frames.put((frame, reserved))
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
                    logger.info("no frame for %.1f s: stopping", self.idle_timeout_s)
                    return
                continue
            self.budget.release(reserved)      # the frame is the engine's from here on
            last_arrival = time.monotonic()
            yield frame

    def close(self) -> None:
        self._closed.set()
        while True:                             # frames never taken give their bytes back
            try:
                self.budget.release(self._frames.get_nowait()[1])
            except queue.Empty:
                break
        if self._server is not None:
            self._server.close()


def open_source(spec: str, *, realtime: bool = False, **options):
    """Build a source from ``dataset:PATH[:SEQUENCE]``, ``folder:DIR``, ``tcp:HOST:PORT``,
    ``igtl:HOST:PORT`` (an OpenIGTLink server taking IMAGE messages) or
    ``igtl-client:HOST:PORT`` (connecting to one, e.g. PlusServer; see
    :mod:`hybridforce.stream.igtl`).

    ``options`` go to the source's constructor (e.g. ``idle_timeout_s``).
    """
    kind, sep, rest = str(spec).partition(":")
    if not sep or not rest:
        raise InputError(f"source {spec!r}: expected dataset:PATH[:SEQUENCE], folder:DIR, "
                         "tcp:HOST:PORT, igtl:HOST:PORT or igtl-client:HOST:PORT")
    kind = look_up_option(kind, SOURCE_KINDS, what="source kind")
    if kind == "dataset":
        path, sequence = rest, None
        head, sep2, tail = rest.rpartition(":")
        if sep2 and tail.lstrip("-").isdigit():
            path, sequence = head, int(tail)
        return DatasetSource(path, sequence, realtime=realtime, **options)
    if kind == "folder":
        return FolderSource(rest, **options)
    host, sep2, port = rest.rpartition(":")
    if not sep2 or not port.isdigit():
        raise InputError(f"source {spec!r}: expected {kind}:HOST:PORT (e.g. "
                         f"{kind}:127.0.0.1:{5600 if kind == 'tcp' else 18944})")
    if kind in ("igtl", "igtl-client"):
        from hybridforce.stream.igtl import IgtlSource

        check_port(port, spec, connect=kind == "igtl-client")
        source = IgtlSource(host or "127.0.0.1", int(port), connect=kind == "igtl-client",
                            **options)
        return source if kind == "igtl-client" else source.start()   # bind now
    return TcpSource(host or "127.0.0.1", int(port), **options).start()   # bind now
