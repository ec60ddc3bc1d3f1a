"""A fitted study pipeline as the engine's per-frame model, with as little overhead as possible.

:class:`PipelineModel` turns a :class:`~hybridforce.study.ForcePipeline` (hybrid or CNN) into
``estimate(reference, deformed) -> (force (3,), std (3,) or None)``. Per frame it

* writes the deformed volume into one preallocated ``(1, 2, Z, Y, X)`` pair buffer whose
  reference half is filled once per reference (no per-frame allocation of the pair);
* lets feature stages that can precompute what depends on the reference alone do so:
  a stage with ``prepare_reference(reference)`` and ``transform_deformed(deformed)`` is
  called that way (e.g. the reference's pyramid and structure tensor), any other stage
  through its ordinary ``transform``;
* records the time of every stage in :attr:`PipelineModel.last_timings_ms` (keys: the
  stage's short name such as ``flow``, ``surface``, ``inversion``, then ``estimator``).

When a reference is set, the staged prediction of the pair (reference, reference) is
checked against ``pipeline.predict`` on the same pair (this also warms the stages up, off
the per-frame path); if the two disagree the model falls back to ``pipeline.predict`` for
good (and says so), so a stage's fast path can never silently change the numbers.

:attr:`PipelineModel.spacing_mm` is the voxel spacing the pipeline was trained on (given,
or else the one its feature stages carry, :func:`pipeline_spacing_mm`), so that the engine
can refuse volumes of another spacing.
"""

from __future__ import annotations

import logging
import re
import time

import numpy as np

from hybridforce.errors import InputError

__all__ = ["PipelineModel", "stage_name", "pipeline_spacing_mm"]

logger = logging.getLogger(__name__)


def stage_name(transformer) -> str:
    """Short name of a feature stage for timings: ``FlowFeatures`` -> ``flow``."""
    name = type(transformer).__name__.lstrip("_")
    name = re.sub(r"Features?$", "", name) or name
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def pipeline_spacing_mm(pipeline) -> tuple[float, float, float] | None:
    """The voxel spacing (dz, dy, dx) in mm that a pipeline's feature stages compute in.

    None when no stage sets ``spacing_mm`` (a CNN, or stages that take it from the data).

    Raises
    ------
    InputError
        Two stages carry different spacings.
    """
    found = None
    for t in getattr(pipeline, "features", []):
        spacing = getattr(t, "spacing_mm", None)
        if spacing is None:
            continue
        spacing = tuple(float(v) for v in spacing)
        if found is not None and not np.allclose(spacing, found, rtol=1e-9, atol=0):
            raise InputError(f"the feature stages of {getattr(pipeline, 'name', None)!r} "
                             f"disagree on the voxel spacing: {found} and {spacing} mm")
        found = spacing
    return found


class PipelineModel:
    """Per-frame force estimates from a fitted pipeline (see the module docstring).

    Parameters
    ----------
    pipeline : ForcePipeline
        Fitted; ``features`` (list of transformers, empty for a CNN), ``estimator`` and
        ``predict(X, return_std=True)``.
    shape : tuple of int, optional
        The grid the pipeline was trained on (Z, Y, X); default: the first reference's.
    spacing_mm : tuple of 3 float, optional
        The voxel spacing (dz, dy, dx) in mm it was trained on; default: its feature
        stages' (:func:`pipeline_spacing_mm`); None for neither (not checked).
    check_first : bool
        Check the staged prediction against ``pipeline.predict`` on every new reference.
    """

    def __init__(self, pipeline, *, shape=None, spacing_mm=None, check_first: bool = True):
        self.pipeline = pipeline
        self.shape = tuple(shape) if shape is not None else None
        if spacing_mm is None:
            spacing_mm = pipeline_spacing_mm(pipeline)
        self.spacing_mm = None if spacing_mm is None else tuple(float(v) for v in spacing_mm)
        self.check_first = bool(check_first)
        self.last_timings_ms: dict[str, float] = {}
        self._buffer: np.ndarray | None = None
        self._reference: np.ndarray | None = None
        self._prepared: list[bool] = []
        self._fast = True
        self._names = [stage_name(t) for t in getattr(pipeline, "features", [])]

    def prepare_reference(self, reference: np.ndarray) -> None:
        """Hold ``reference`` (Z, Y, X) and precompute what depends on it alone."""
        reference = np.asarray(reference, dtype=np.float32)
        if self._buffer is None or self._buffer.shape[2:] != reference.shape:
            self._buffer = np.empty((1, 2, *reference.shape), dtype=np.float32)
        self._buffer[0, 0] = reference
        self._reference = reference
        self._prepared = []
        for t in getattr(self.pipeline, "features", []):
            ok = hasattr(t, "prepare_reference") and hasattr(t, "transform_deformed")
            if ok:
                t.prepare_reference(self._buffer[0, 0])
            self._prepared.append(ok)
        if self.check_first and self._fast:
            self._check_staged()

    def _check_staged(self) -> None:
        """Staged vs whole-pipeline prediction on (reference, reference)."""
        self._buffer[0, 1] = self._buffer[0, 0]
        force, _ = self._predict_staged()
        expected, _ = self._predict_whole()
        if not np.allclose(force, expected, rtol=1e-5, atol=1e-7):
            logger.warning("staged per-frame prediction differs from pipeline.predict (%s vs "
                           "%s); using pipeline.predict from now on", force, expected)
            self._fast = False

    def estimate(self, reference: np.ndarray, deformed: np.ndarray):
        """Force (3,) and its std (3,) or None, in newtons, for one deformed volume."""
        if reference is not self._reference:
            self.prepare_reference(reference)
        self._buffer[0, 1] = deformed
        return self._predict_staged() if self._fast else self._predict_whole()

    def _predict_whole(self):
        t0 = time.perf_counter()
        out = self.pipeline.predict(self._buffer, return_std=True)
        mean, std = out if isinstance(out, tuple) else (out, None)
        self.last_timings_ms = {"pipeline": (time.perf_counter() - t0) * 1e3}
        return (np.asarray(mean, float).reshape(3),
                None if std is None else np.asarray(std, float).reshape(3))

    def _predict_staged(self):
        pipe = self.pipeline
        timings: dict[str, float] = {}
        features = getattr(pipe, "features", [])
        if features:
            blocks = []
            for t, name, prepared in zip(features, self._names, self._prepared):
                t0 = time.perf_counter()
                f = (t.transform_deformed(self._buffer[0, 1]) if prepared
                     else t.transform(self._buffer))
                blocks.append(np.asarray(f, dtype=np.float64).reshape(1, -1))
                timings[name] = timings.get(name, 0.0) + (time.perf_counter() - t0) * 1e3
            F = np.concatenate(blocks, axis=1)
            t0 = time.perf_counter()
            mean, std = pipe.predict_features(F, return_std=True)
        else:
            t0 = time.perf_counter()
            out = pipe.predict(self._buffer, return_std=True)
            mean, std = out if isinstance(out, tuple) else (out, None)
        timings["estimator"] = (time.perf_counter() - t0) * 1e3
        self.last_timings_ms = timings
        return (np.asarray(mean, float).reshape(3),
                None if std is None else np.asarray(std, float).reshape(3))
