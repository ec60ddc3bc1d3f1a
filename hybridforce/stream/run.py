"""``run_stream``: a fitted study pipeline, a source and a sink, wired into the engine."""

from __future__ import annotations

import logging

import numpy as np

from hybridforce.errors import InputError
from hybridforce.stream.engine import StreamEngine
from hybridforce.stream.model import PipelineModel
from hybridforce.stream.sinks import open_sink
from hybridforce.stream.sources import open_source

__all__ = ["run_stream"]

logger = logging.getLogger(__name__)


def run_stream(model_dir, pipeline: str | None = None, source: str = "", *,
               realtime: bool = False, out: str | None = None, max_frames: int | None = None,
               idle_timeout_s: float | None = None, rebaseline_after: int | None = None,
               queue_size: int = 2, display: int | None = None,
               display_host: str = "127.0.0.1") -> dict:
    """Stream force estimates from ``source`` to ``out`` with a pipeline of a finished study.

    The pipeline's input contract (grid and voxel spacing of the data it was fitted on)
    is checked against the source and every frame; volumes of another grid or spacing
    are refused (see :mod:`hybridforce.stream.engine`).

    Parameters
    ----------
    model_dir : str or Path
        Study output folder (``results.json``, ``models/``).
    pipeline : str, optional
        Pipeline name; default: the one with the lowest test MAE.
    source : str
        ``dataset:PATH[:SEQUENCE]``, ``folder:DIR`` or ``tcp:HOST:PORT``.
    realtime : bool
        Replay a dataset at its recorded rate.
    out : str, optional
        ``FILE.csv``, ``FILE.jsonl`` or ``tcp:HOST:PORT``; default JSON lines on stdout.
    max_frames : int, optional
        Stop after this many frames.
    idle_timeout_s : float, optional
        Folder and TCP sources stop after this long without a frame.
    rebaseline_after : int, optional
        Take a new reference after this many frames without contact.
    queue_size : int
        Frames that may wait on a live source (TCP, ``realtime`` replay) before the oldest
        are dropped; a folder is read on demand and never drops a file.
    display : int, optional
        Serve the live force page (:mod:`hybridforce.stream.display`) on this port while
        streaming (0: any free port; the URL is logged and is the summary's
        ``display_url``).
    display_host : str
        Interface the page is served on.

    Returns
    -------
    dict
        The summary (:class:`~hybridforce.stream.summary.StreamSummary`).
    """
    from hybridforce.results import load_pipeline

    if not source:
        raise InputError("no source given: use dataset:PATH[:SEQUENCE], folder:DIR or "
                         "tcp:HOST:PORT")
    pipe = load_pipeline(model_dir, pipeline)
    src = _open_source_for(pipe, source, realtime, idle_timeout_s, model_dir)
    # the study calibrated the smoother (noise levels, model-error std) on held-out
    # sequences and saved it with the pipeline
    smoother = pipe.smoother
    calibration = getattr(smoother, "calibration_", None) if smoother is not None else None
    if smoother is not None and calibration is None:
        logger.warning("the smoother of %s was not calibrated against ground truth: its 2σ "
                       "band describes the filter alone and is too narrow for estimators "
                       "with autocorrelated errors (rerun the study to calibrate it)",
                       pipe.name or pipeline)
    engine = StreamEngine(PipelineModel(pipe), smoother, rebaseline_after=rebaseline_after,
                          queue_size=queue_size)
    try:
        engine.check_source(src)
    except InputError:
        src.close()
        raise
    sink = open_sink(out)
    shown = None
    if display is not None:
        from hybridforce.stream.display import attach_display

        try:
            shown, src = attach_display(engine, src, display, host=display_host,
                                        title=pipe.name or "hybridforce")
        except InputError:
            sink.close()
            src.close()
            raise
    logger.info("streaming %s with %s", source, pipe)
    try:
        summary = engine.run(src, sink, max_frames=max_frames,
                             on_estimate=None if shown is None else shown.push)
    finally:
        sink.close()
        if shown is not None:
            shown.close()
    if shown is not None:
        summary["display_url"] = shown.url
    summary["pipeline"] = pipe.name
    if calibration is not None:
        summary["calibration"] = {
            **calibration,
            "process_noise": np.asarray(smoother.process_noise_).tolist(),
            "measurement_noise_scale": np.asarray(smoother.measurement_noise_scale_).tolist(),
            "model_error_std_N": np.asarray(smoother.model_error_std_).tolist()}
    summary["source"] = str(source)
    return summary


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
