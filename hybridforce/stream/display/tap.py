"""A frame source that lets the display see each volume on its way to the engine."""

from __future__ import annotations

from collections.abc import Iterator

from hybridforce.stream.protocol import Frame

__all__ = ["DisplayedSource"]


class DisplayedSource:
    """Wrap a :class:`~hybridforce.stream.types.FrameSource`: every frame is handed to the
    display (a reference to its volume, O(1)) and passed on unchanged.

    ``live``, ``spacing_mm``, ``shape``, ``rejected`` and ``error`` are the wrapped source's, so the
    engine treats the wrapper exactly as it treats the source.

    Parameters
    ----------
    source : FrameSource
    display : ForceDisplay
        Anything with ``offer_frame(index, volume, spacing_mm)``.
    """

    def __init__(self, source, display):
        self.source = source
        self.display = display

    @property
    def live(self) -> bool:
        return self.source.live

    @property
    def spacing_mm(self):
        return self.source.spacing_mm

    @property
    def shape(self):
        return self.source.shape

    @property
    def rejected(self) -> int:
        return self.source.rejected

    @property
    def error(self) -> str | None:
        """Why the wrapped source ended early (None if it did not, or cannot say)."""
        return getattr(self.source, "error", None)

    def __str__(self) -> str:
        return str(self.source)

    def __iter__(self) -> Iterator[Frame]:
        for frame in self.source:
            self.display.offer_frame(frame.index, frame.volume,
                                     frame.spacing_mm or self.source.spacing_mm)
            yield frame

    def close(self) -> None:
        self.source.close()
