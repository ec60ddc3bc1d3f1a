"""A live force display in the browser: ``hybridforce stream ... --display [PORT]``.

:class:`ForceDisplay` (:mod:`.server`) serves a local page that plots Fx, Fy, Fz and |F|
with their 2σ band, the latency and the dropped / invalid counts, and shows the current
volume's en-face projection and B-scan (:mod:`.images`), updated by server-sent events.
The engine hands it estimates through a bounded ring (:mod:`.buffer`) and volumes through
a wrapped source (:mod:`.tap`), so it never waits for a browser.

:func:`attach_display` wires one to an engine and a source, as ``run_stream`` does.
"""

from hybridforce.stream.display.buffer import EstimateBuffer, FrameStore, slim_estimate
from hybridforce.stream.display.server import STATIC_FILES, ForceDisplay
from hybridforce.stream.display.tap import DisplayedSource

__all__ = ["ForceDisplay", "DisplayedSource", "EstimateBuffer", "FrameStore",
           "slim_estimate", "attach_display", "STATIC_FILES"]


def attach_display(engine, source, port: int = 0, *, host: str = "127.0.0.1",
                   title: str = "hybridforce", **options):
    """Start a display for ``engine`` and return it with ``source`` wrapped for it.

    The display keeps the volumes of ``engine.queue_size + 3`` frames, so that the
    image shown is that of the latest estimate's frame. The page's ``dropped`` count is
    the engine's live-source queue's
    (``engine.queue.dropped``; 0 while frames are pulled on demand), ``rejected`` the
    source's. Pass ``display.push`` as the engine's ``on_estimate`` and close the display
    when the run ends.

    Returns
    -------
    (ForceDisplay, DisplayedSource)
    """

    def stats() -> dict:
        queue = engine.queue
        return {"dropped": 0 if queue is None else int(queue.dropped),
                "rejected": int(source.rejected)}

    options.setdefault("frames_kept", engine.queue_size + 3)
    display = ForceDisplay(host, port, title=title, spacing_mm=engine.spacing_mm,
                           stats=stats, **options).start()
    return display, display.tap(source)
