"""What the streaming engine talks to, as typed protocols.

The engine never probes its collaborators with ``getattr``: a model, a source, a sink and a
live smoother are whatever satisfies these structural types.

- :class:`ForceModel` — per-frame estimates from a fitted pipeline
  (:class:`~hybridforce.stream.model.PipelineModel`);
- :class:`FrameSource` — an iterable of :class:`~hybridforce.stream.protocol.Frame`
  (:mod:`hybridforce.stream.sources`);
- :class:`EstimateSink` — where estimates go (:mod:`hybridforce.stream.sinks`);
- :class:`LiveSmoother` — the live Kalman filter
  (:class:`~hybridforce.estimators.kalman_core.LiveFilter`,
  from :meth:`KalmanForceSmoother.live <hybridforce.estimators.KalmanForceSmoother.live>`);
- :class:`ReferenceStagedFeatures` — a feature stage that precomputes what depends on the
  reference alone once per reference and then transforms each deformed volume.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

import numpy as np

from hybridforce.pipeline.contract import InputContract
from hybridforce.stream.protocol import Frame

__all__ = ["ForceModel", "FrameSource", "EstimateSink", "LiveSmoother",
           "ReferenceStagedFeatures"]


@runtime_checkable
class ForceModel(Protocol):
    """Raw estimates of one deformed volume against the current reference."""

    #: Grid, spacing and target the model accepts.
    contract: InputContract
    #: Milliseconds of each stage of the last estimate (``flow``, ``estimator``, ...).
    last_timings_ms: dict[str, float]

    def prepare_reference(self, reference: np.ndarray) -> None:
        """Hold ``reference`` (Z, Y, X) and precompute what depends on it alone."""

    def estimate(self, reference: np.ndarray,
                 deformed: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Estimate (m,) and its std (m,) or None, in the target's units."""


@runtime_checkable
class FrameSource(Protocol):
    """Frames from a recording, a folder or a socket."""

    #: Frames arrive on their own clock (a socket): read in a thread, oldest dropped.
    live: bool
    #: The spacing of every volume when the source knows it for all of them, else None.
    spacing_mm: tuple[float, float, float] | None
    #: Inputs the source refused before they became frames.
    rejected: int
    #: The grid of every volume when the source knows it for all of them, else None.
    shape: tuple[int, int, int] | None

    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None: ...


@runtime_checkable
class EstimateSink(Protocol):
    """Where estimates (dicts, see :mod:`hybridforce.stream.engine`) are written."""

    def write(self, estimate: dict) -> None: ...

    def close(self) -> None: ...


@runtime_checkable
class LiveSmoother(Protocol):
    """A filter stepped one frame at a time."""

    def step(self, z=None, R=None, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Filtered estimate and std at time ``t`` after measurement ``z`` (None: none)."""

    def forecast(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Estimate and std predicted ``h`` seconds after the last step."""

    def reset(self) -> object:
        """Start a new sequence."""


@runtime_checkable
class ReferenceStagedFeatures(Protocol):
    """A feature stage split into a per-reference and a per-frame part."""

    def prepare_reference(self, reference: np.ndarray) -> None: ...

    def transform_deformed(self, deformed: np.ndarray) -> np.ndarray: ...
