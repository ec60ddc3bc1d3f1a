"""The streaming engine: one force estimate per incoming volume, Kalman-smoothed, never stops.

For every frame the engine validates the volume and its timestamp, asks the model for a raw
force (and its standard deviation when the model has one), and feeds it to a Kalman
smoother with the frame's real time step; the smoother's predictive variance per
component is the GP's (``R = diag(std²)``) when the model gives one. A frame that cannot be
used (NaN or inf, intensities far outside [0, 1] (:data:`PLAUSIBLE_INTENSITY`: raw linear
counts, a wrong scale), wrong shape, a voxel spacing other than the model's, timestamp not
after the last) becomes a prediction-only step flagged ``valid: false`` with a ``reason``.

Features are in millimetres, so a volume of another voxel spacing would silently give a
wrong force: when the model's contract knows the spacing it was fitted on
(``model.contract.spacing_mm``), a source's fixed spacing (``source.spacing_mm``, e.g. a
dataset) is checked once before the first frame (an :class:`~hybridforce.errors.InputError`
naming both), and a frame's own (``Frame.spacing_mm``, e.g. a TCP header or an ``.npz``
key) on every frame. Spacings agree within a relative
:data:`~hybridforce.grid.SPACING_RTOL`; a model without a spacing skips the check.

The model is a :class:`~hybridforce.stream.types.ForceModel`: ``estimate(reference,
deformed) -> (force (3,), std (3,) or None)`` in newtons and ``prepare_reference(reference)``,
called once per reference so that it can precompute what depends on the reference alone
(:class:`~hybridforce.stream.model.PipelineModel` wraps a fitted pipeline). The smoother
runs as a live filter (:meth:`KalmanForceSmoother.live
<hybridforce.estimators.KalmanForceSmoother.live>`).

Estimates are dicts::

    {"t": s, "frame": int, "force_N": [3] smoothed, "std_N": [3] smoothed,
     "raw_force_N": [3] | None, "raw_std_N": [3] | None, "latency_ms": float,
     "valid": bool, "reason": str | None, "true_force_N": [3] (when known),
     "predicted": {"t", "horizon_s", "force_N", "std_N"} (with predict_to)}

``latency_ms`` runs from the frame's arrival (``Frame.received``) to the estimate, so it
includes any time the frame waited in the queue.

Latency compensation: with ``predict_to="delivery"`` every estimate also carries the
Kalman prediction for the moment it is delivered (``t`` + its latency), with
``predict_to=H`` for ``t + H`` seconds — the constant-velocity model extrapolates the force
along its rate, so a press or a release is not seen late. :meth:`StreamEngine.forecast_at`
gives the prediction for any time of the source's clock (:meth:`source_time`), which is
what a fixed-rate publisher (:mod:`hybridforce.stream.fixed_rate`) sends between volumes.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Iterable

import numpy as np

from hybridforce.errors import InputError
from hybridforce.grid import format_spacing, same_spacing
from hybridforce.limits import STREAM_BUFFER_BYTES, STREAM_TIME_JUMP_SECONDS
from hybridforce.stream.protocol import Frame
from hybridforce.stream.sources import as_source
from hybridforce.stream.summary import StreamSummary
from hybridforce.stream.types import EstimateSink, ForceModel, FrameSource

__all__ = ["StreamEngine", "FrameQueue", "RESYNC_FRAMES", "MAX_HORIZON_S", "MAX_QUEUE_SIZE",
           "PLAUSIBLE_INTENSITY", "check_queue_size", "check_predict_to"]

logger = logging.getLogger(__name__)

#: Refused time stamps in a row, in order among themselves, that resynchronise the clock.
RESYNC_FRAMES = 3
#: Longest prediction horizon (s) of ``predict_to``: beyond a minute a force forecast from
#: the filter's rate is its uncertainty alone.
MAX_HORIZON_S = 60.0
#: Most frames that may wait for the engine (``queue_size``); their bytes are bounded too
#: (:data:`~hybridforce.limits.STREAM_BUFFER_BYTES`).
MAX_QUEUE_SIZE = 1000
#: What :meth:`FrameQueue.get` returns when it waited in vain (the stream goes on).
WAITING = object()

#: Volumes hold log-compressed intensities scaled to [0, 1] (ARCHITECTURE); a frame whose
#: values leave this range (generous: rounding, a sender's own normalisation) was scaled
#: otherwise, and its features would silently give a wrong force.
PLAUSIBLE_INTENSITY = (-0.5, 1.5)


def check_queue_size(size) -> int:
    """``size`` as an int in 1..:data:`MAX_QUEUE_SIZE`, else InputError."""
    try:
        value = int(size)
    except (TypeError, ValueError, OverflowError):
        value = 0
    if not 1 <= value <= MAX_QUEUE_SIZE or value != size:
        raise InputError(f"queue size must be a whole number in 1..{MAX_QUEUE_SIZE}, got "
                         f"{size!r}")
    return value


def _volume_bytes(frame: Frame) -> int:
    return int(getattr(frame.volume, "nbytes", 0))


class FrameQueue:
    """A bounded queue that drops its oldest frame when a new one arrives and it is full.

    Full means ``maxsize`` frames waiting, or their volumes holding more than ``max_bytes``
    together with the new one.

    Parameters
    ----------
    maxsize : int
        Frames kept waiting at most (1..:data:`MAX_QUEUE_SIZE`).
    max_bytes : int, optional
        Bytes of waiting volumes at most (default
        :data:`~hybridforce.limits.STREAM_BUFFER_BYTES`); the newest frame is always kept.
    """

    def __init__(self, maxsize: int = 2, max_bytes: int | None = None):
        self.maxsize = check_queue_size(maxsize)
        self.max_bytes = STREAM_BUFFER_BYTES.value() if max_bytes is None else int(max_bytes)
        self.dropped = 0
        self.bytes = 0
        self._items: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._done = False

    def _full(self, incoming: int) -> bool:
        return bool(self._items) and (len(self._items) >= self.maxsize
                                      or self.bytes + incoming > self.max_bytes)

    def put(self, frame: Frame) -> None:
        """Add a frame; when full, the oldest waiting frames are dropped and counted.

        Reference frames are never dropped (the oldest ordinary frame goes instead).
        """
        incoming = _volume_bytes(frame)
        with self._cond:
            while self._full(incoming):
                at = next((i for i, f in enumerate(self._items) if not f.reference), None)
                if at is None:
                    break
                victim = self._items[at]
                del self._items[at]
                self.bytes -= _volume_bytes(victim)
                self.dropped += 1
                log = logger.warning if self.dropped == 1 or self.dropped % 100 == 0 \
                    else logger.debug
                log("engine behind: dropped frame %d (%d dropped so far)", victim.index,
                    self.dropped)
            self._items.append(frame)
            self.bytes += incoming
            self._cond.notify()

    def get(self, timeout: float | None = None):
        """The oldest waiting frame; None once :meth:`finish` was called and it is empty;
        :data:`WAITING` when ``timeout`` seconds passed without a frame."""
        with self._cond:
            while not self._items and not self._done:
                if not self._cond.wait(timeout):
                    return WAITING
            if not self._items:
                return None
            frame = self._items.popleft()
            self.bytes -= _volume_bytes(frame)
            return frame

    def finish(self) -> None:
        """No more frames will come."""
        with self._cond:
            self._done = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


def check_predict_to(value):
    """``None``, ``"delivery"`` or a horizon in seconds in [0, :data:`MAX_HORIZON_S`], else
    InputError."""
    if value is None or value == "delivery":
        return value
    try:
        horizon = float(value)
    except (TypeError, ValueError):
        horizon = float("nan")
    if not 0 <= horizon <= MAX_HORIZON_S:
        raise InputError(f"predict_to must be 'delivery' or a horizon in seconds in "
                         f"[0, {MAX_HORIZON_S:g}], got {value!r}")
    return horizon


def _as_list(x) -> list[float] | None:
    return None if x is None else [float(v) for v in np.asarray(x).reshape(-1)]


class StreamEngine:
    """Kalman-smoothed force estimation on a stream of volumes.

    Parameters
    ----------
    model : ForceModel
        Per-frame estimates (:class:`~hybridforce.stream.types.ForceModel`); its
        ``contract`` gives the grid (otherwise the first reference sets it) and the voxel
        spacing (otherwise the spacing is not checked).
    smoother : KalmanForceSmoother, optional
        Fitted or calibrated smoother; the engine steps its live filter
        (:meth:`~hybridforce.estimators.KalmanForceSmoother.live`). Default: one with its
        default parameters.
    measurement_std_N : float
        Measurement noise (per component, N) used when the model gives no std.
    rebaseline_after : int, optional
        Reference policy: after this many consecutive valid frames without contact, the
        current volume becomes the new reference (drift of the tissue at rest is removed).
        None (default) keeps the reference until a frame asks for a new one.
    contact_threshold_N : float
        No contact means a raw force magnitude below this.
    queue_size : int
        Frames that may wait for a busy engine on a live source (socket, real-time replay),
        1..:data:`MAX_QUEUE_SIZE`, their volumes within
        :data:`~hybridforce.limits.STREAM_BUFFER_BYTES`; older ones are dropped. Sources
        that are not live (a folder, a replay as fast as possible) are read on demand and
        never lose a frame.

    Notes
    -----
    The reported ``std_N`` is the smoother's: a smoother calibrated against ground truth
    (:meth:`KalmanForceSmoother.calibrate
    <hybridforce.estimators.KalmanForceSmoother.calibrate>`) includes the estimator's
    model-error std, so that the ±2σ band covers the true force.
    """

    def __init__(self, model: ForceModel, smoother=None, *, measurement_std_N: float = 0.01,
                 rebaseline_after: int | None = None, contact_threshold_N: float = 0.005,
                 queue_size: int = 2, predict_to: str | float | None = None):
        self.model = model
        if smoother is None:
            from hybridforce.estimators import KalmanForceSmoother

            smoother = KalmanForceSmoother()
        self.smoother = smoother
        self.filter = smoother.live(model.contract.target.n_columns)
        self.measurement_std_N = float(measurement_std_N)
        self.rebaseline_after = rebaseline_after
        self.contact_threshold_N = float(contact_threshold_N)
        self.queue_size = check_queue_size(queue_size)
        self.shape = model.contract.shape
        self.spacing_mm = model.contract.spacing_mm
        self.predict_to = check_predict_to(predict_to)
        self._lock = threading.Lock()          # the live filter is read by other threads
        self._doubted: list[float] = []
        self._clock: tuple[float, float] | None = None
        self.reference: np.ndarray | None = None
        self.summary = StreamSummary()
        self._reference_requested = False
        self._last_t: float | None = None
        self._no_contact = 0
        self._state: tuple[np.ndarray, np.ndarray] | None = None
        self._frames = 0
        #: The live-source queue of the current run (None when frames are pulled on
        #: demand); its ``dropped`` counts while the run goes on.
        self.queue: FrameQueue | None = None

    # -- reference --------------------------------------------------------------------------
    def set_reference(self, volume: np.ndarray, *, reset: bool = True,
                      spacing_mm=None) -> None:
        """Take ``volume`` (Z, Y, X) as the reference; ``reset`` restarts the smoother.

        ``spacing_mm`` (dz, dy, dx), when known, must match the model's.
        """
        volume = np.ascontiguousarray(volume, dtype=np.float32)
        problem = self._check_volume(volume, need_shape=self.shape is not None,
                                     spacing_mm=spacing_mm)
        if problem:
            raise InputError(f"reference volume rejected: {problem}")
        if self.shape is None:
            self.shape = volume.shape
        self.reference = volume
        self.model.prepare_reference(volume)
        self._no_contact = 0
        self.summary.references += 1
        if reset:
            with self._lock:
                self.filter.reset()
                self._state = None
                self._last_t = None
                self._clock = None
        logger.debug("new reference (%s)", "smoother reset" if reset else "smoother kept")

    def request_reference(self) -> None:
        """Make the next valid volume the new reference (the tool is known off the tissue)."""
        self._reference_requested = True

    # -- one frame --------------------------------------------------------------------------
    def _check_volume(self, volume: np.ndarray, need_shape: bool = True,
                      spacing_mm=None) -> str | None:
        if volume.ndim != 3:
            return f"expected a (Z, Y, X) volume, got shape {volume.shape}"
        if need_shape and self.shape is not None and volume.shape != self.shape:
            return f"shape {volume.shape} != model grid {self.shape}"
        if (spacing_mm is not None and self.spacing_mm is not None
                and not same_spacing(spacing_mm, self.spacing_mm)):
            return (f"voxel spacing {format_spacing(spacing_mm)} != model spacing "
                    f"{format_spacing(self.spacing_mm)}")
        if not np.isfinite(volume).all():
            return "volume holds NaN or inf"
        low, high = float(volume.min()), float(volume.max())
        if low < PLAUSIBLE_INTENSITY[0] or high > PLAUSIBLE_INTENSITY[1]:
            return (f"intensities {low:.3g}..{high:.3g} outside the plausible range "
                    f"[{PLAUSIBLE_INTENSITY[0]:g}, {PLAUSIBLE_INTENSITY[1]:g}] of "
                    "log-compressed intensities scaled to [0, 1]")
        return None

    def process(self, frame: Frame) -> dict | None:
        """Handle one frame; returns its estimate, or None when it became the reference."""
        self._frames += 1
        cpu0 = time.process_time()
        volume = np.asarray(frame.volume)
        if volume.dtype != np.float32:
            volume = volume.astype(np.float32)
        if self._take_reference(frame, volume):
            return None
        t = float(frame.t)
        reason = self._frame_problem(volume, frame.spacing_mm, t)
        raw = raw_std = None
        if reason is None:
            raw, raw_std, reason = self._raw_estimate(frame, volume)
        t_filter = t if reason is None or (np.isfinite(t) and (
            self._last_t is None or t > self._last_t)) else self._last_t
        t0 = time.perf_counter()
        with self._lock:
            mean, std = self._filter(raw, raw_std, t_filter)
            if t_filter is not None:
                self._last_t = t_filter
                self._clock = (t_filter, frame.received or time.perf_counter())
        filter_ms = (time.perf_counter() - t0) * 1e3
        estimate = self._record(frame, t, mean, std, raw, raw_std, reason)
        timings = {**self.model.last_timings_ms, "filter": filter_ms,
                   "cpu": (time.process_time() - cpu0) * 1e3}
        self.summary.add(estimate, timings=timings)
        if reason is not None:
            logger.info("frame %d invalid: %s", frame.index, reason)
        elif self.rebaseline_after is not None:
            self._apply_reference_policy(raw, volume)
        return estimate

    def _take_reference(self, frame: Frame, volume: np.ndarray) -> bool:
        """Make ``volume`` the reference when the frame asks or one is due; True if taken
        (or refused without a reference to fall back on)."""
        spacing = frame.spacing_mm
        due = frame.reference or self.reference is None or (
            self._reference_requested and self._check_volume(volume, spacing_mm=spacing) is None)
        if not due:
            return False
        try:
            self.set_reference(volume, reset=frame.reference or self.reference is None,
                               spacing_mm=spacing)
            self._reference_requested = False
            return True
        except InputError as exc:
            logger.warning("frame %d: %s", frame.index, exc)
            if self.reference is None:
                self.summary.rejected += 1
                return True
        return False

    def _frame_problem(self, volume: np.ndarray, spacing_mm, t: float) -> str | None:
        """Why a frame cannot be estimated (volume, spacing, time stamp), or None."""
        reason = self._check_volume(volume, spacing_mm=spacing_mm)
        if reason is not None:
            return reason
        if not np.isfinite(t):
            return f"timestamp {t} is not finite"
        return self._time_problem(t)

    def _time_problem(self, t: float) -> str | None:
        """A time stamp must follow the last one. One that jumps more than
        :data:`~hybridforce.limits.STREAM_TIME_JUMP_SECONDS` ahead is taken, but the filter
        starts a new sequence there (its state is meaningless after such a gap). One at or
        before the last is refused — unless :data:`RESYNC_FRAMES` such stamps in a row are
        in order among themselves: then the source's clock went back (a restart, or the
        last accepted stamp was a far-future outlier) and the filter restarts on them."""
        if self._last_t is None:
            return None
        if t > self._last_t:
            self._doubted.clear()
            if t > self._last_t + STREAM_TIME_JUMP_SECONDS.value():
                self._resync(f"the time stamp jumped {t - self._last_t:.3g} s ahead")
            return None
        doubted = self._doubted
        if doubted and not doubted[-1] < t:
            doubted.clear()
        doubted.append(t)
        if len(doubted) >= RESYNC_FRAMES:
            self._resync(f"{RESYNC_FRAMES} time stamps in a row went back before "
                         f"{self._last_t:.6f} s")
            return None
        return f"timestamp {t:.6f} s not after the last one ({self._last_t:.6f} s)"

    def _resync(self, why: str) -> None:
        """Restart the filter as a new sequence (the source's clock jumped)."""
        logger.warning("%s: the filter starts a new sequence", why)
        with self._lock:
            self.filter.reset()
            self._state, self._last_t, self._clock = None, None, None
        self._doubted.clear()
        self.summary.resyncs += 1

    def _raw_estimate(self, frame: Frame, volume: np.ndarray):
        """``(raw, raw_std, reason)`` from the model; a failure becomes the reason."""
        try:
            raw, raw_std = self.model.estimate(self.reference, volume)
            raw = np.asarray(raw, float).reshape(-1)
            raw_std = None if raw_std is None else np.asarray(raw_std, float).reshape(-1)
        except Exception as exc:  # noqa: BLE001 - a bad frame must never stop the stream
            logger.warning("frame %d: model failed: %s", frame.index, exc)
            return None, None, f"model failed: {type(exc).__name__}: {exc}"
        if not np.isfinite(raw).all():
            return None, None, "model gave a non-finite force"
        return raw, raw_std, None

    def _record(self, frame: Frame, t: float, mean, std, raw, raw_std, reason) -> dict:
        """The estimate dict of one frame (see the module docstring)."""
        latency_s = time.perf_counter() - frame.received if frame.received else None
        estimate = {
            "t": t,
            "frame": int(frame.index),
            "force_N": _as_list(mean),
            "std_N": _as_list(std),
            "raw_force_N": _as_list(raw),
            "raw_std_N": _as_list(raw_std),
            "latency_ms": None if latency_s is None else latency_s * 1e3,
            "valid": reason is None,
            "reason": reason,
        }
        if frame.force_N is not None:
            estimate["true_force_N"] = _as_list(frame.force_N)
        if self.predict_to is not None and mean is not None:
            horizon = (latency_s or 0.0) if self.predict_to == "delivery" \
                else float(self.predict_to)
            with self._lock:
                ahead, ahead_std = self.filter.forecast(horizon)
            estimate["predicted"] = {"t": self._last_t + horizon, "horizon_s": horizon,
                                     "force_N": _as_list(ahead), "std_N": _as_list(ahead_std)}
        return estimate

    # -- estimates at any time ---------------------------------------------------------------
    def source_time(self, wall: float | None = None) -> float | None:
        """The source's clock (s) at ``time.perf_counter()`` value ``wall`` (default now),
        from the last filtered frame's time stamp and arrival; None before the first."""
        with self._lock:
            clock = self._clock
        if clock is None:
            return None
        t_frame, received = clock
        return t_frame + ((time.perf_counter() if wall is None else wall) - received)

    def forecast_at(self, t: float):
        """``(force (m,), std (m,), horizon_s)`` the filter predicts for source time ``t``
        (not before the last filtered frame); None before the first estimate."""
        with self._lock:
            if self._state is None or self.filter.t is None:
                return None
            horizon = max(float(t) - self.filter.t, 0.0)
            mean, std = self.filter.forecast(horizon)
        return mean, std, horizon

    def _filter(self, z, z_std, t) -> tuple[np.ndarray | None, np.ndarray | None]:
        if z is None:
            if self._state is None:  # nothing measured yet: nothing to predict from
                return None, None
            self._state = self.filter.step(None, None, t)
        else:
            std = z_std if z_std is not None else np.full(len(z), self.measurement_std_N)
            variance = np.maximum(std, 1e-6) ** 2             # R = diag(std²), per component
            self._state = self.filter.step(z, variance, t)
        return self._state

    def _apply_reference_policy(self, raw: np.ndarray, volume: np.ndarray) -> None:
        if np.linalg.norm(raw) < self.contact_threshold_N:
            self._no_contact += 1
        else:
            self._no_contact = 0
        if self._no_contact >= self.rebaseline_after:
            logger.info("no contact for %d frames: new reference", self._no_contact)
            self.set_reference(volume.copy(), reset=False)

    # -- a whole stream -----------------------------------------------------------------------
    def check_source(self, source: FrameSource) -> None:
        """Raise InputError when ``source.spacing_mm`` (if any) is not the model's spacing."""
        spacing = source.spacing_mm
        if spacing is None or self.spacing_mm is None or same_spacing(spacing, self.spacing_mm):
            return
        raise InputError(f"{source}: volumes of voxel spacing {format_spacing(spacing)} "
                         f"(dz, dy, dx) but the model was trained on "
                         f"{format_spacing(self.spacing_mm)}; features are in mm, so resample "
                         "the volumes to the model's spacing or use a model trained on this one")

    def run(self, source: FrameSource | Iterable[Frame], sink: EstimateSink | None = None, *,
            max_frames: int | None = None, rate_hz: float | None = None,
            on_estimate: Callable[[dict], None] | None = None) -> dict:
        """Process a source until it ends (or ``max_frames`` frames); returns the summary.

        A source with a fixed ``spacing_mm`` is checked first (:meth:`check_source`). Live
        sources (``source.live``) are read by a thread into a :class:`FrameQueue` of
        ``queue_size`` frames, so that the engine always works on the newest volumes and
        drops the oldest when it falls behind; other sources are read on demand. With
        ``rate_hz``, the sink receives estimates at that fixed rate instead of one per
        volume (:class:`~hybridforce.stream.fixed_rate.FixedRatePublisher`).
        """
        source = as_source(source)
        try:
            self.check_source(source)
        except InputError:
            source.close()
            raise
        started = time.perf_counter()
        queue = FrameQueue(self.queue_size) if source.live else None
        self.queue = queue
        stop = threading.Event()
        publisher = None
        if rate_hz is not None and sink is not None:
            from hybridforce.stream.fixed_rate import FixedRatePublisher

            publisher = FixedRatePublisher(self, sink, rate_hz).start()
        n = 0
        try:
            for frame in self._frames_of(source, queue, stop, self.summary):
                estimate = self.process(frame)
                n += 1
                if estimate is not None:
                    if publisher is not None:
                        publisher.notify(estimate)
                    elif sink is not None:
                        try:
                            sink.write(estimate)
                        except BrokenPipeError:   # the reader went away: the CLI's quiet exit
                            raise
                        except OSError as exc:    # a full disk, a file too large, ...
                            self.summary.sink_error = (f"the estimates could not be written "
                                                       f"({exc.strerror or exc})")
                            logger.error("%s: ending the stream", self.summary.sink_error)
                            break
                    if on_estimate is not None:
                        on_estimate(estimate)
                if max_frames is not None and n >= max_frames:
                    break
        except KeyboardInterrupt:               # mid-frame: that frame is lost, nothing else
            logger.warning("interrupted: ending the stream")
            self.summary.interrupted = True
        finally:
            stop.set()
            source.close()
            if publisher is not None:
                publisher.stop()
        self.summary.dropped = queue.dropped if queue is not None else 0
        self.summary.rejected += int(source.rejected)
        self.summary.source_error = self.summary.source_error or getattr(source, "error", None)
        self.summary.wall_s = time.perf_counter() - started
        summary = self.summary.as_dict()
        if publisher is not None:
            summary["fixed_rate"] = {"rate_hz": publisher.rate_hz, "sent": publisher.sent,
                                     "skipped": publisher.skipped, "failed": publisher.failed}
            if publisher.failed and not summary["sink_error"]:
                total = publisher.failed + publisher.sent
                summary["sink_error"] = (f"{publisher.failed} of {total} fixed-rate records "
                                         f"could not be written (last: {publisher.last_error})")
        return summary

    @staticmethod
    def _frames_of(source: FrameSource, queue: FrameQueue | None, stop: threading.Event,
                   summary: StreamSummary):
        """The source's frames: pulled on demand, or read by a thread into ``queue``. A
        Ctrl-C ends the stream like its end (the summary says ``interrupted``)."""
        if queue is None:
            return _until_interrupted(iter(source), summary)

        def produce():
            try:
                for frame in source:
                    if stop.is_set():
                        break
                    queue.put(frame)
            except Exception as exc:  # noqa: BLE001 - ends the stream with its summary
                summary.source_error = f"the source failed: {exc!r:.300}"
                logger.error("%s", summary.source_error)
                logger.debug("source failure", exc_info=True)
            finally:
                queue.finish()

        threading.Thread(target=produce, name="hybridforce-stream-source", daemon=True).start()
        return _until_interrupted(iter(lambda: queue.get(timeout=0.2), None), summary)


def _until_interrupted(frames, summary: StreamSummary):
    """The frames until they end or Ctrl-C; an interrupt is recorded, not raised."""
    try:
        for frame in frames:
            if frame is WAITING:
                continue
            yield frame
    except KeyboardInterrupt:
        logger.warning("interrupted: ending the stream")
        summary.interrupted = True
