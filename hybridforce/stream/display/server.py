"""The live force display: a small local web server that pushes estimates to a browser.

:class:`ForceDisplay` serves, on ``http://127.0.0.1:PORT/`` by default,

``/``, ``/app.js``, ``/app.css``
    the page (plain HTML, JavaScript and CSS shipped in ``static/``; no build step, nothing
    fetched from elsewhere): Fx, Fy, Fz and |F| with their ±2σ band over the last
    ``window_s`` seconds, the latest values, latency, dropped / invalid / rejected counts
    and the en-face and B-scan images of the current volume;
``/events``
    server-sent events: ``config`` once, then ``update`` (``{"estimates": [...new...],
    "stats": {...}, "image": {...} or null}``) at most ``update_hz`` times a second, and
    ``end`` when the stream is over;
``/state.json``
    the latest estimate, the counts and the image description, for scripts;
``/image/enface.png``, ``/image/bscan.png`` (``?frame=N``)
    the images (:mod:`.images`), announced at most ``image_hz`` times a second.

The engine never waits for the display: :meth:`ForceDisplay.push` appends to a bounded
ring (:class:`~.buffer.EstimateBuffer`) and returns; every browser is served by its own
thread that reads the ring, and a browser that stops reading is dropped when a write has
not gone through for ``send_timeout_s``. At most ``max_clients`` event streams at once.
Requests naming another host than the server's (DNS rebinding) are refused while it is
bound to the loopback interface.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs

from hybridforce.errors import InputError
from hybridforce.serialization import json_safe
from hybridforce.stream.display.buffer import EstimateBuffer, FrameStore, slim_estimate
from hybridforce.stream.display.images import VIEWS, to_png, view_extent_mm, view_image
from hybridforce.stream.display.tap import DisplayedSource

__all__ = ["ForceDisplay", "STATIC_FILES"]

logger = logging.getLogger(__name__)

#: Page files served from ``hybridforce/stream/display/static`` (path -> content type).
STATIC_FILES = {"/index.html": "text/html; charset=utf-8",
                "/app.js": "text/javascript; charset=utf-8",
                "/app.css": "text/css; charset=utf-8"}
_CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
        "connect-src 'self'; base-uri 'none'; form-action 'none'")


def _load_static() -> dict[str, bytes]:
    root = resources.files("hybridforce.stream.display") / "static"
    return {path: (root / path.lstrip("/")).read_bytes() for path in STATIC_FILES}


class ForceDisplay:
    """Serve the live force page (see the module docstring).

    Parameters
    ----------
    host : str
        Interface to bind (``127.0.0.1`` unless told otherwise).
    port : int
        Port; 0 picks a free one (see :attr:`url` after :meth:`start`).
    title : str
        Shown in the page's header (e.g. the pipeline's name).
    window_s : float
        Seconds of history plotted.
    spacing_mm : (dz, dy, dx), optional
        Voxel spacing for the images' aspect ratio when frames do not carry one.
    stats : callable, optional
        Returns extra counts to show, called from the HTTP threads (``dropped``,
        ``rejected``).
    max_clients : int
        Event streams served at once.
    update_hz, image_hz : float
        Most updates and new images a browser gets per second.
    send_timeout_s : float
        A browser whose socket takes no data for this long is dropped.
    frames_kept : int
        Volumes kept for the images (by reference): at least the frames that may wait
        for the engine plus two, so that the image is that of the latest estimate's frame.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, title: str = "hybridforce",
                 window_s: float = 10.0, spacing_mm=None, stats=None, max_clients: int = 8,
                 update_hz: float = 20.0, image_hz: float = 5.0, send_timeout_s: float = 2.0,
                 frames_kept: int = 4):
        if window_s <= 0 or update_hz <= 0 or image_hz <= 0:
            raise InputError("display window_s, update_hz and image_hz must be positive")
        self.host, self.port = host, int(port)
        self.title = str(title)
        self.window_s = float(window_s)
        self.spacing_mm = None if spacing_mm is None else tuple(float(s) for s in spacing_mm)
        self.stats = stats
        self.max_clients = int(max_clients)
        self.update_period_s = 1.0 / float(update_hz)
        self.image_period_s = 1.0 / float(image_hz)
        self.send_timeout_s = float(send_timeout_s)
        self.buffer = EstimateBuffer()
        self.frames = FrameStore(frames_kept)
        self.address: tuple[str, int] | None = None
        self.clients = 0
        self.dropped_clients = 0
        self._lock = threading.Lock()
        self._png_cache: dict[tuple[int, str], bytes] = {}
        self._server: ThreadingHTTPServer | None = None
        self._static = _load_static()

    # -- life cycle -----------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host, port = self.address or (self.host, self.port)
        return f"http://{host if ':' not in host else f'[{host}]'}:{port}/"

    def start(self) -> ForceDisplay:
        """Bind and serve in a background thread; idempotent."""
        if self._server is not None:
            return self
        handler = type("Handler", (_Handler,), {"display": self})
        try:
            self._server = _DisplayServer((self.host, self.port), handler)
        except OSError as exc:
            raise InputError(f"display {self.host}:{self.port}: cannot listen: {exc}") from None
        self._server.daemon_threads = True
        self.address = self._server.server_address[:2]
        threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                         name="hybridforce-display", daemon=True).start()
        logger.info("force display on %s", self.url)
        return self

    def close(self, linger_s: float = 2.0) -> None:
        """End the event streams (each browser gets what is left and ``end``), then stop."""
        self.buffer.close()
        end = time.monotonic() + linger_s
        while self.clients and time.monotonic() < end:
            time.sleep(0.02)
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    # -- what the engine calls ----------------------------------------------------------------
    def push(self, estimate: dict) -> None:
        """Show one engine estimate (``on_estimate``); returns at once."""
        self.buffer.append(slim_estimate(estimate))

    write = push  # an EstimateSink too

    def tap(self, source) -> DisplayedSource:
        """``source`` with every frame's volume kept for the images."""
        return DisplayedSource(source, self)

    def offer_frame(self, index: int, volume, spacing_mm) -> None:
        """Keep a frame's volume (by reference) for the images."""
        self.frames.put(index, volume, spacing_mm or self.spacing_mm)

    # -- what the HTTP threads read -------------------------------------------------------------
    def config(self) -> dict:
        return {"title": self.title, "window_s": self.window_s,
                "image_period_s": self.image_period_s}

    def counts(self) -> dict:
        out = {"estimates": self.buffer.seq, "invalid": self.buffer.n_invalid,
               "clients": self.clients}
        if self.stats is not None:
            try:
                out.update(self.stats())
            except Exception:  # noqa: BLE001 - a failing counter must not end the page
                logger.debug("display stats failed", exc_info=True)
        return out

    def image_info(self) -> dict | None:
        """The frame whose images the page should show (the latest estimate's, if kept)."""
        latest = self.buffer.latest()
        got = self.frames.get(None if latest is None else latest["frame"])
        if got is None:
            return None
        index, volume, spacing = got
        shape = tuple(int(s) for s in getattr(volume, "shape", ()))
        if len(shape) != 3:
            return None
        return {"frame": index, "shape": list(shape),
                **{f"{view}_mm": view_extent_mm(view, shape, spacing) for view in VIEWS}}

    def png(self, view: str, frame: int | None) -> bytes | None:
        """PNG of ``view`` of frame ``frame`` (or the newest kept); None if none is kept."""
        got = self.frames.get(frame)
        if got is None:
            return None
        index, volume, _ = got
        key = (index, view)
        with self._lock:
            if key in self._png_cache:
                return self._png_cache[key]
        data = to_png(view_image(volume, view))
        with self._lock:
            self._png_cache[key] = data
            while len(self._png_cache) > 2 * len(VIEWS):
                self._png_cache.pop(next(iter(self._png_cache)))
        return data

    def state(self) -> dict:
        return {"latest": self.buffer.latest(), "stats": self.counts(),
                "image": self.image_info(), "closed": self.buffer.closed}

    def _enter(self) -> bool:
        with self._lock:
            if self.clients >= self.max_clients:
                return False
            self.clients += 1
            return True

    def _leave(self, dropped: bool) -> None:
        with self._lock:
            self.clients -= 1
            self.dropped_clients += int(dropped)


def _encode_event(event: str, data: dict) -> bytes:
    body = json.dumps(json_safe(data), separators=(",", ":"), allow_nan=False)
    return f"event: {event}\ndata: {body}\n\n".encode()


class _DisplayServer(ThreadingHTTPServer):
    """The display's HTTP server: a request that fails (a browser that reset its connection,
    a request the handler did not foresee) is one log line, never a traceback on stderr."""

    daemon_threads = True

    def handle_error(self, request, client_address):
        exc = sys.exc_info()[1]
        log = logger.debug if isinstance(exc, OSError) else logger.warning
        log("display request from %s failed: %r", client_address[0], exc)


#: A frame number in a query: ASCII digits with one optional minus, at most 18 of them.
_FRAME_NUMBER = re.compile(r"-?[0-9]{1,18}")


class _Handler(BaseHTTPRequestHandler):
    """One request of the display's server; ``display`` is set on a per-server subclass."""

    display: ForceDisplay
    server_version = "hybridforce-display"
    timeout = 10  # seconds to send the request itself

    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        logger.debug("display %s - %s", self.address_string(), format % args)

    def _host_allowed(self) -> bool:
        host = self.display.address[0]
        if host not in ("127.0.0.1", "localhost", "::1"):
            return True
        port = self.display.address[1]
        allowed = {f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"}
        return self.headers.get("Host", "") in allowed

    def _reply(self, code: int, body: bytes, content_type: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("Content-Security-Policy", _CSP)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self):  # noqa: N802 - the base class's name
        if not self._host_allowed():
            self.send_error(421, "unknown host")
            return
        path, _, query = self.path.partition("?")
        if path == "/":
            path = "/index.html"
        if path in STATIC_FILES:
            self._reply(200, self.display._static[path], STATIC_FILES[path])
        elif path == "/favicon.ico":
            self.send_response(204)
            self.end_headers()
        elif path == "/events":
            self._events()
        elif path == "/state.json":
            body = json.dumps(json_safe(self.display.state()), allow_nan=False).encode()
            self._reply(200, body, "application/json")
        elif path.startswith("/image/") and path.endswith(".png") and path[7:-4] in VIEWS:
            self._image(path[7:-4], parse_qs(query).get("frame", [None])[0])
        else:
            self.send_error(404, "not here")

    def _image(self, view: str, frame: str | None) -> None:
        # a frame number is a running count: 18 digits are far beyond any stream
        number = frame is not None and _FRAME_NUMBER.fullmatch(frame) is not None
        if frame is not None and not number:
            self.send_error(400, "frame must be a frame number")
            return
        data = self.display.png(view, int(frame) if number else None)
        if data is None:
            self.send_error(404, "no volume yet")
        else:
            self._reply(200, data, "image/png")

    def _events(self) -> None:
        display = self.display
        if not display._enter():
            self.send_error(503, "too many display clients")
            return
        dropped = False
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            self.connection.settimeout(display.send_timeout_s)
            self._stream(display)
        except OSError as exc:  # a stalled or vanished browser; timeouts are OSErrors
            dropped = True
            logger.info("display client %s dropped: %s", self.address_string(), exc)
        finally:
            display._leave(dropped)
            self.close_connection = True

    def _await_hang_up(self, timeout_s: float) -> None:
        """Wait (at most ``timeout_s``) for the browser to close its event stream.

        The page hangs up once the last announced images have loaded, so that the display is
        not shut down under their requests (the client count includes this connection).
        """
        deadline = time.monotonic() + timeout_s
        try:
            while (left := deadline - time.monotonic()) > 0:
                self.connection.settimeout(left)
                if not self.connection.recv(1024):
                    return
        except OSError:
            pass

    def _stream(self, display: ForceDisplay) -> None:
        """Send the last ``window_s`` seconds, then what comes, until the stream ends."""
        buffer = display.buffer
        self.wfile.write(_encode_event("config", display.config()))
        closed = False
        batch, seq = buffer.window(display.window_s)
        image_at, image_frame = -float("inf"), None
        last_write = time.monotonic()
        while True:
            now = time.monotonic()
            image = None
            if closed or now - image_at >= display.image_period_s:
                image = display.image_info()
                if image is None or image["frame"] == image_frame:
                    image = None
                else:
                    image_at, image_frame = now, image["frame"]
            if batch or image is not None or now - last_write > 5.0:
                self.wfile.write(_encode_event("update", {
                    "estimates": batch, "stats": display.counts(), "image": image}))
                last_write = now
            if closed:
                self.wfile.write(_encode_event("end", {"stats": display.counts()}))
                self.wfile.flush()
                self._await_hang_up(display.send_timeout_s)
                return
            time.sleep(display.update_period_s)
            buffer.wait(seq, timeout=min(1.0, display.image_period_s))
            closed = buffer.closed      # read first: whatever came before the end is sent
            batch, seq = buffer.since(seq, limit=5000)
