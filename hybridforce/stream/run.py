"""``run_stream``: a fitted study pipeline, a source and a sink, wired into the engine."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from hybridforce.errors import InputError
from hybridforce.stream.engine import StreamEngine
from hybridforce.stream.model import PipelineModel, pipeline_spacing_mm
from hybridforce.stream.sinks import open_sink
from hybridforce.stream.sources import open_source

__all__ = ["run_stream", "study_grid_shape", "study_spacing_mm"]

logger = logging.getLogger(__name__)


def study_grid_shape(model_dir) -> tuple[int, int, int] | None:
    """The (Z, Y, X) grid a study's pipelines were trained on (from ``results.json``)."""
    path = Path(model_dir) / "results.json"
    try:
        shape = json.loads(path.read_text()).get("dataset", {}).get("shape")
    except (OSError, json.JSONDecodeError):
        return None
    return tuple(int(s) for s in shape) if shape and len(shape) == 3 else None


def study_spacing_mm(model_dir) -> tuple[float, float, float] | None:
    """The voxel spacing (dz, dy, dx) in mm of a study's data set (from ``results.json``)."""
    path = Path(model_dir) / "results.json"
    try:
        spacing = json.loads(path.read_text()).get("dataset", {}).get("spacing_mm")
        return tuple(float(s) for s in spacing) if spacing and len(spacing) == 3 else None
    except (OSError, json.JSONDecodeError, TypeError, ValueError):
        return None


def run_stream(model_dir, pipeline: str | None = None, source: str = "", *,
               realtime: bool = False, out: str | None = None, max_frames: int | None = None,
               idle_timeout_s: float | None = None, rebaseline_after: int | None = None,
               queue_size: int = 2) -> dict:
    """Stream force estimates from ``source`` to ``out`` with a pipeline of a finished study.

    The model's voxel spacing is its feature stages' ``spacing_mm`` or, for a pipeline
    without one (a CNN), the study data set's (``results.json``); volumes of another
    spacing are refused (see :mod:`hybridforce.stream.engine`).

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

    Returns
    -------
    dict
        The summary (:class:`~hybridforce.stream.summary.StreamSummary`).
    """
    from hybridforce.study import load_pipeline

    if not source:
        raise InputError("no source given: use dataset:PATH[:SEQUENCE], folder:DIR or "
                         "tcp:HOST:PORT")
    pipe = load_pipeline(model_dir, pipeline)
    options = {}
    if idle_timeout_s is not None and not str(source).startswith("dataset:"):
        options["idle_timeout_s"] = idle_timeout_s
    src = open_source(source, realtime=realtime, **options)
    shape = study_grid_shape(model_dir)
    src_shape = getattr(src, "shape", None)
    if shape is not None and src_shape is not None and tuple(src_shape) != shape:
        src.close()
        raise InputError(f"source {source!r} has volumes of shape {tuple(src_shape)} but the "
                         f"pipelines of {model_dir} were trained on {shape}")
    # the study calibrated the smoother (noise levels, model-error std) on its validation
    # sequences and saved it with the pipeline
    smoother = getattr(pipe, "smoother", None)
    calibration = getattr(smoother, "calibration_", None)
    if smoother is not None and calibration is None:
        logger.warning("the smoother of %s was not calibrated against ground truth: its 2σ "
                       "band describes the filter alone and is too narrow for estimators "
                       "with autocorrelated errors (rerun the study to calibrate it)",
                       getattr(pipe, "name", None) or pipeline)
    spacing = pipeline_spacing_mm(pipe) or study_spacing_mm(model_dir)
    engine = StreamEngine(PipelineModel(pipe, shape=shape, spacing_mm=spacing), smoother,
                          rebaseline_after=rebaseline_after, queue_size=queue_size)
    try:
        engine.check_source(src)
    except InputError:
        src.close()
        raise
    sink = open_sink(out)
    logger.info("streaming %s with %s", source, pipe)
    try:
        summary = engine.run(src, sink, max_frames=max_frames)
    finally:
        sink.close()
    summary["pipeline"] = getattr(pipe, "name", None)
    if calibration is not None:
        summary["calibration"] = {
            **calibration,
            "process_noise": np.asarray(smoother.process_noise_).tolist(),
            "measurement_noise_scale": np.asarray(smoother.measurement_noise_scale_).tolist(),
            "model_error_std_N": np.asarray(smoother.model_error_std_).tolist()}
    summary["source"] = str(source)
    return summary
