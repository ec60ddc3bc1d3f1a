"""``run_stream``: a fitted study pipeline, a source and a sink, wired into the engine."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from hybridforce.errors import InputError
from hybridforce.stream.engine import StreamEngine, check_predict_to, check_queue_size
from hybridforce.stream.fixed_rate import check_rate
from hybridforce.stream.model import PipelineModel
from hybridforce.stream.sinks import check_sink, open_sink
from hybridforce.stream.sources import DatasetSource, open_source

__all__ = ["run_stream"]

logger = logging.getLogger(__name__)


def run_stream(model_dir, pipeline: str | None = None, source: str = "", *,
               realtime: bool = False, out: str | None = None, max_frames: int | None = None,
               idle_timeout_s: float | None = None, rebaseline_after: int | None = None,
               queue_size: int = 2, predict_to: str | float | None = None,
               rate_hz: float | None = None, display: int | None = None,
               display_host: str = "127.0.0.1", overwrite: bool = False) -> dict:
    """Stream force estimates from ``source`` to ``out`` with a pipeline of a finished study.

    The pipeline's input contract (grid, voxel spacing) is checked against the source
    and every frame (see :mod:`hybridforce.stream.engine`).

    Parameters
    ----------
    model_dir, pipeline : str
        Study output folder and pipeline name (default: the one with the lowest test MAE).
    source : str
        ``dataset:PATH[:SEQUENCE]``, ``folder:DIR``, ``tcp:HOST:PORT``, ``igtl:HOST:PORT``
        or ``igtl-client:HOST:PORT``.
    realtime, out, overwrite : optional
        Replay a dataset at its recorded rate; the sink (``FILE.csv``, ``FILE.jsonl``,
        ``tcp:HOST:PORT`` or ``igtl:HOST:PORT``; default JSON lines on stdout), an existing
        file replaced only with ``overwrite``.
    max_frames, idle_timeout_s : optional
        Stop after this many frames, or (live sources) after this long without one (s).
    rebaseline_after : int, optional
        Take a new reference after this many frames without contact.
    queue_size : int
        Frames that may wait on a live source (TCP, ``realtime`` replay) before the oldest
        are dropped; a folder is read on demand and never drops a file.
    predict_to : "delivery" or float, optional
        Also give each estimate predicted for its delivery time, or ``predict_to`` seconds
        ahead (latency compensation, see :mod:`hybridforce.stream.engine`).
    rate_hz : float, optional
        Publish at this fixed rate, predicting between volumes
        (:mod:`hybridforce.stream.fixed_rate`); needs a source on a real clock (TCP, a
        folder, a ``realtime`` replay).
    display, display_host : int and str, optional
        Serve the live force page (:mod:`hybridforce.stream.display`) on this port and
        interface while streaming (port 0: any free one; the URL is the summary's
        ``display_url``).

    Returns
    -------
    dict
        The summary (:class:`~hybridforce.stream.summary.StreamSummary`).
    """
    from hybridforce.results import load_pipeline

    # the options first: nothing is bound or loaded for a stream that cannot run
    protected = _check_options(model_dir, source, realtime, out, overwrite, queue_size,
                               predict_to, rate_hz)
    pipe = load_pipeline(model_dir, pipeline)
    _warn_if_uncalibrated(pipe)
    model = PipelineModel(pipe)
    model.self_check()
    src = _open_source_for(pipe, source, realtime, idle_timeout_s, model_dir)
    try:
        engine = StreamEngine(model, pipe.smoother,
                              rebaseline_after=rebaseline_after, queue_size=queue_size,
                              predict_to=predict_to)
        src = _watch_seen_frames(engine.summary, src, model_dir, pipeline)
        engine.check_source(src)
        sink = open_sink(out, fixed_rate=rate_hz is not None, overwrite=overwrite,
                         protected=protected)
    except BaseException:
        src.close()
        raise
    shown, src = _open_display(engine, src, sink, display, display_host, pipe.name)
    logger.info("streaming %s with %s", source, pipe)
    try:
        summary = engine.run(src, sink, max_frames=max_frames, rate_hz=rate_hz,
                             on_estimate=None if shown is None else shown.push)
    finally:
        close_error = _close_sink(engine, sink)
        if shown is not None:
            shown.close()
    return _finished_summary(summary, close_error, shown, pipe, source)


def _finished_summary(summary: dict, close_error, shown, pipe, source) -> dict:
    """The engine's summary with what the command adds: a sink error met on closing, the
    display's address, the pipeline, its smoother's calibration and the source."""
    if close_error is not None:
        summary["sink_error"] = summary.get("sink_error") or close_error
    if shown is not None:
        summary["display_url"] = shown.url
    summary["pipeline"] = pipe.name
    summary.update(_calibration_summary(pipe.smoother))
    summary["source"] = str(source)
    return summary


class _SampleLog:
    """A dataset source that keeps the sample index of each frame by frame number (the
    engine's estimates carry the frame number only); anything else is the source's."""

    def __init__(self, source: DatasetSource):
        self.source = source
        self.samples: dict[int, int] = {}

    def __getattr__(self, name):
        if name == "source":                    # not set yet (a copy being built)
            raise AttributeError(name)
        return getattr(self.source, name)

    def __str__(self) -> str:
        return str(self.source)

    def __iter__(self):
        for frame in self.source:
            if "sample" in frame.meta:
                self.samples[int(frame.index)] = int(frame.meta["sample"])
            yield frame

    def close(self) -> None:
        self.source.close()


def _check_options(model_dir, source, realtime, out, overwrite, queue_size, predict_to,
                   rate_hz) -> tuple:
    """Refuse options that cannot run before anything is loaded or bound; returns what the
    stream reads (:func:`_read_paths`), which its recording must not replace."""
    if not source:
        raise InputError("no source given: use dataset:PATH[:SEQUENCE], folder:DIR or "
                         "tcp:HOST:PORT")
    if rate_hz is not None and str(source).startswith("dataset:") and not realtime:
        raise InputError("--rate needs a source on a real clock: a dataset replayed with "
                         "--realtime, a folder or a socket")
    check_queue_size(queue_size)
    check_predict_to(predict_to)
    protected = _read_paths(model_dir, source)
    check_sink(out, overwrite=overwrite, protected=protected)
    if rate_hz is not None:
        check_rate(rate_hz)
    return protected


def _close_sink(engine, sink) -> str | None:
    """Close the sink; the error when its last buffered lines did not fit (recorded in the
    engine's summary too), else None."""
    try:
        sink.close()
    except OSError as exc:
        engine.summary.sink_error = engine.summary.sink_error or (
            f"the estimates could not be written ({exc.strerror or exc})")
        return engine.summary.sink_error
    return None


def _read_paths(model_dir, source: str) -> tuple:
    """What the stream reads, which its recording must not replace: the study folder and,
    for a ``dataset:PATH[:SEQ]`` or ``folder:DIR`` source, that file or folder."""
    paths = [(Path(model_dir), "the study folder whose model runs")]
    kind, _, rest = str(source).partition(":")
    if kind == "dataset" and rest:
        head, sep, tail = rest.rpartition(":")
        paths.append((Path(head if sep and tail.lstrip("-").isdigit() else rest),
                      "the data set being streamed"))
    elif kind == "folder" and rest:
        paths.append((Path(rest), "the watched folder"))
    return tuple(paths)


def _watch_seen_frames(summary, src, model_dir, pipeline):
    """For a dataset source, let the summary say which frames' samples the model was fitted
    on (:mod:`hybridforce.results.seen`); returns the source to stream from."""
    if not isinstance(src, DatasetSource):
        return src
    from hybridforce.results.seen import model_seen_samples

    seen = model_seen_samples(model_dir, pipeline, src.dataset)
    log = _SampleLog(src)
    summary.truth_dataset = seen.dataset
    if seen.known:
        summary.truth_split = lambda frames: seen.codes([log.samples.get(int(f), -1)
                                                        for f in frames])
    return log


def _open_display(engine, src, sink, port, host: str, title: str | None):
    """``(display or None, source)``: the live page attached to the engine and the source
    (which it taps for images); on failure the sink and source are closed."""
    if port is None:
        return None, src
    from hybridforce.stream.display import attach_display

    try:
        return attach_display(engine, src, port, host=host, title=title or "hybridforce")
    except InputError:
        sink.close()
        src.close()
        raise


def _warn_if_uncalibrated(pipe) -> None:
    # the study calibrated the smoother (noise levels, model-error std) on held-out
    # sequences and saved it with the pipeline
    if pipe.smoother is not None and getattr(pipe.smoother, "calibration_", None) is None:
        logger.warning("the smoother of %s was not calibrated against ground truth: its 2σ "
                       "band describes the filter alone and is too narrow for estimators "
                       "with autocorrelated errors (rerun the study to calibrate it)",
                       pipe.name)


def _calibration_summary(smoother) -> dict:
    calibration = getattr(smoother, "calibration_", None) if smoother is not None else None
    if calibration is None:
        return {}
    return {"calibration": {
        **calibration,
        "process_noise": np.asarray(smoother.process_noise_).tolist(),
        "measurement_noise_scale": np.asarray(smoother.measurement_noise_scale_).tolist(),
        "model_error_std_N": np.asarray(smoother.model_error_std_).tolist()}}


def _open_source_for(pipe, source: str, realtime: bool, idle_timeout_s, model_dir):
    """Open ``source`` and refuse it when its grid is not the pipeline's."""
    options = {}
    if idle_timeout_s is not None and not str(source).startswith("dataset:"):
        options["idle_timeout_s"] = idle_timeout_s
    src = open_source(source, realtime=realtime, **options)
    shape = pipe.contract.shape
    if shape is not None and src.shape is not None and tuple(src.shape) != shape:
        src.close()
        raise InputError(f"source {source!r} has volumes of shape {tuple(src.shape)} but the "
                         f"pipelines of {model_dir} were trained on {shape}")
    return src
