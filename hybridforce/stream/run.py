"""``run_stream``: a fitted study pipeline, a source and a sink, wired into the engine."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from hybridforce.errors import InputError
from hybridforce.stream.engine import StreamEngine
from hybridforce.stream.model import PipelineModel
from hybridforce.stream.sinks import open_sink
from hybridforce.stream.sources import open_source

__all__ = ["run_stream", "study_grid_shape", "study_calibration"]

logger = logging.getLogger(__name__)


def study_grid_shape(model_dir) -> tuple[int, int, int] | None:
    """The (Z, Y, X) grid a study's pipelines were trained on (from ``results.json``)."""
    path = Path(model_dir) / "results.json"
    try:
        shape = json.loads(path.read_text()).get("dataset", {}).get("shape")
    except (OSError, json.JSONDecodeError):
        return None
    return tuple(int(s) for s in shape) if shape and len(shape) == 3 else None


def study_calibration(model_dir, name: str | None):
    """Tune the smoother on a study's validation sequences, when it recorded them.

    Reads ``predictions/<run>.npz`` of the finished run called ``name`` (the one with the
    lowest test MAE when several repeats share it) and calibrates on its validation samples
    (``split == 1``) that belong to sequences. Returns a
    :class:`~hybridforce.stream.calibration.SmootherCalibration`, or None when the study
    has no such samples (then the pipeline's own smoother is used as it is).
    """
    from hybridforce.stream.calibration import calibrate_smoother

    model_dir = Path(model_dir)
    try:
        runs = json.loads((model_dir / "results.json").read_text()).get("pipelines", [])
    except (OSError, json.JSONDecodeError):
        return None
    runs = [r for r in runs if r.get("status") == "done" and r.get("predictions")
            and (name is None or r.get("name") == name)]
    if not runs:
        return None

    def test_mae(r):
        mae = ((r.get("metrics") or {}).get("test") or {}).get("mae_mN")
        return float("inf") if mae is None else mae

    path = model_dir / min(runs, key=test_mae)["predictions"]
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return None
    needed = ("split", "y_true", "y_pred", "time_s", "sequence")
    if any(k not in arrays for k in needed):
        return None
    use = (arrays["split"] == 1) & (arrays["sequence"] >= 0) & np.isfinite(arrays["time_s"])
    if use.sum() < 10:
        return None
    std = arrays["y_std"][use] if "y_std" in arrays else None
    logger.info("calibrating the smoother on %d validation samples of %s", int(use.sum()),
                path)
    return calibrate_smoother(arrays["y_pred"][use], std, arrays["y_true"][use],
                              arrays["time_s"][use], arrays["sequence"][use])


def run_stream(model_dir, pipeline: str | None = None, source: str = "", *,
               realtime: bool = False, out: str | None = None, max_frames: int | None = None,
               idle_timeout_s: float | None = None, rebaseline_after: int | None = None,
               queue_size: int = 2, calibrate: bool = True) -> dict:
    """Stream force estimates from ``source`` to ``out`` with a pipeline of a finished study.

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
        Frames that may wait on a live source before the oldest are dropped.
    calibrate : bool
        Tune the smoother and its uncertainty on the study's validation sequences when
        the study recorded them (:func:`study_calibration`).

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
    smoother = getattr(pipe, "smoother", None)
    calibration = study_calibration(model_dir, getattr(pipe, "name", None) or pipeline) \
        if calibrate else None
    if calibration is not None:
        smoother = calibration.smoother
    engine = StreamEngine(PipelineModel(pipe, shape=shape), smoother,
                          rebaseline_after=rebaseline_after, queue_size=queue_size,
                          model_error_std_N=None if calibration is None
                          else calibration.model_error_std_N)
    sink = open_sink(out)
    logger.info("streaming %s with %s", source, pipe)
    try:
        summary = engine.run(src, sink, max_frames=max_frames)
    finally:
        sink.close()
    summary["pipeline"] = getattr(pipe, "name", None)
    if calibration is not None:
        summary["calibration"] = calibration.as_dict()
    summary["source"] = str(source)
    return summary
