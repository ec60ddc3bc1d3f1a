"""Estimates at a fixed rate between volumes, for a control loop that runs faster than OCT.

A haptic loop wants a force every millisecond; an OCT gives one every 10–220 ms. The
:class:`FixedRatePublisher` runs beside the engine and, every ``1 / rate_hz`` seconds, asks
it for the Kalman prediction at that moment of the source's clock
(:meth:`~hybridforce.stream.engine.StreamEngine.forecast_at`) and writes one record::

    {"t": s (source clock), "force_N": [3], "std_N": [3],
     "kind": "measured" | "predicted", "frame": int, "horizon_s": float, "valid": bool}

``kind`` is ``"measured"`` for the first tick after a new volume's estimate (the record
then follows a measurement update) and ``"predicted"`` for the ticks in between, whose
``std_N`` grows with ``horizon_s``, the time since the last filtered volume. Ticks are
scheduled on absolute deadlines (no drift); a tick that finds the previous one late is
skipped rather than sent twice, and the publisher counts them.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from hybridforce.errors import InputError

__all__ = ["FixedRatePublisher", "MIN_RATE_HZ", "MAX_RATE_HZ", "check_rate"]

logger = logging.getLogger(__name__)

#: Highest publishing rate accepted (Hz).
MAX_RATE_HZ = 10_000.0
#: Slowest publishing rate: one record every 100 s.
MIN_RATE_HZ = 0.01


def check_rate(rate_hz) -> float:
    """``rate_hz`` as a float in [:data:`MIN_RATE_HZ`, :data:`MAX_RATE_HZ`], else InputError."""
    try:
        rate = float(rate_hz)
    except (TypeError, ValueError):
        rate = float("nan")
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        raise InputError(f"publishing rate must be in [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}] Hz, "
                         f"got {rate_hz!r}")
    return rate


class FixedRatePublisher:
    """Write the engine's estimate to ``sink`` at ``rate_hz`` (see the module docstring).

    Parameters
    ----------
    engine : StreamEngine
        Gives :meth:`source_time` and :meth:`forecast_at`.
    sink : EstimateSink
        Receives the records.
    rate_hz : float
        Publishing rate, [:data:`MIN_RATE_HZ`, :data:`MAX_RATE_HZ`].
    """

    def __init__(self, engine, sink, rate_hz: float):
        self.engine, self.sink, self.rate_hz = engine, sink, check_rate(rate_hz)
        self.sent = 0
        self.skipped = 0
        #: Records the sink refused, and the last reason.
        self.failed = 0
        self.last_error: str | None = None
        self._last_frame: int | None = None
        self._last_valid = True
        self._new_estimate = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def notify(self, estimate: dict) -> None:
        """Tell the publisher that a volume's estimate was made (the next tick is measured)."""
        self._last_frame = int(estimate["frame"])
        self._last_valid = bool(estimate["valid"])
        self._new_estimate.set()

    def start(self) -> FixedRatePublisher:
        self._thread = threading.Thread(target=self._run, name="hybridforce-fixed-rate",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop after the current tick."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def tick(self, wall: float | None = None) -> dict | None:
        """The record for ``time.perf_counter()`` value ``wall`` (None before any estimate)."""
        t = self.engine.source_time(wall)
        if t is None:
            return None
        forecast = self.engine.forecast_at(t)
        if forecast is None:
            return None
        mean, std, horizon = forecast
        measured = self._new_estimate.is_set()
        self._new_estimate.clear()
        return {"t": float(t), "force_N": [float(v) for v in np.asarray(mean).reshape(-1)],
                "std_N": [float(v) for v in np.asarray(std).reshape(-1)],
                "kind": "measured" if measured else "predicted", "frame": self._last_frame,
                "horizon_s": float(horizon), "valid": self._last_valid}

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        deadline = time.perf_counter()
        while not self._stop.is_set():
            deadline += period
            wait = deadline - time.perf_counter()
            if wait > 0:
                if self._stop.wait(wait):
                    break
            elif wait < -period:                 # late by more than a tick: skip ahead
                missed = int(-wait / period)
                self.skipped += missed
                deadline += missed * period
            record = self.tick()
            if record is not None:
                try:
                    self.sink.write(record)
                    self.sent += 1
                except Exception as exc:  # noqa: BLE001 - a sink failure must not stop the loop
                    self.failed += 1
                    self.last_error = f"{exc!r:.200}"
                    if self.failed == 1 or self.failed % 1000 == 0:
                        logger.warning("fixed-rate sink failed (%d so far): %s", self.failed,
                                       exc)
