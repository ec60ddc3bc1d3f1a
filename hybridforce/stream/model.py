"""A fitted pipeline as the engine's per-frame model, with as little overhead as possible.

:class:`PipelineModel` turns a :class:`~hybridforce.pipeline.ForcePipeline` (hybrid or CNN)
into ``estimate(reference, deformed) -> (estimate (m,), std (m,) or None)``. Per frame it

* writes the deformed volume into one preallocated ``(1, 2, Z, Y, X)`` pair buffer whose
  reference half is filled once per reference (no per-frame allocation of the pair);
* lets feature stages that precompute what depends on the reference alone
  (:class:`~hybridforce.stream.types.ReferenceStagedFeatures`) do so once per reference,
  and calls any other stage through its ordinary ``transform``;
* records the time of every stage in :attr:`PipelineModel.last_timings_ms` (keys: the
  stage's short name such as ``flow``, ``surface``, ``inversion``, then ``estimator``).

When a reference is set, the staged prediction of the pair
(reference, reference) is checked against ``pipeline.predict`` on the same pair (this also
warms the stages up, off the per-frame path); if the two disagree the model falls back to
``pipeline.predict`` for good (and says so), so a stage's fast path can never silently change
the numbers.

:attr:`PipelineModel.contract` is the pipeline's input contract (grid, voxel spacing,
target), which the engine checks every volume against.
"""

from __future__ import annotations

import logging
import re
import time

import numpy as np

from hybridforce.errors import InputError
from hybridforce.stream.types import ReferenceStagedFeatures

__all__ = ["PipelineModel", "stage_name"]

logger = logging.getLogger(__name__)


def stage_name(transformer) -> str:
    """Short name of a feature stage for timings: ``FlowFeatures`` -> ``flow``."""
    name = type(transformer).__name__.lstrip("_")
    name = re.sub(r"Features?$", "", name) or name
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


class PipelineModel:
    """Per-frame estimates from a fitted pipeline (see the module docstring).

    Parameters
    ----------
    pipeline : ForcePipeline
        Fitted, with its contract.
    check_first : bool
        Check the staged prediction against ``pipeline.predict`` on every new reference.
    """

    def __init__(self, pipeline, *, check_first: bool = True):
        self.pipeline = pipeline
        self.contract = pipeline.contract
        self.check_first = bool(check_first)
        self.last_timings_ms: dict[str, float] = {}
        self._buffer: np.ndarray | None = None
        self._reference: np.ndarray | None = None
        self._staged = [isinstance(t, ReferenceStagedFeatures) for t in pipeline.features]
        self._fast = True
        self._names = [stage_name(t) for t in pipeline.features]

    def self_check(self) -> None:
        """Run the pipeline once on a volume of its grid (uniform noise as reference and
        deformed), so that a model that cannot run (parameters edited by hand, a grid its
        flow pyramid does not fit) is refused before the stream starts, not on every frame.

        Raises
        ------
        InputError
            The pipeline failed on that volume.
        """
        shape = self.contract.shape
        if shape is None:
            return
        volume = np.random.default_rng(0).random(shape, dtype=np.float32)
        check_first, self.check_first = self.check_first, False   # noise decides nothing
        try:
            self.estimate(volume, volume)
        except (InputError, ValueError, TypeError, RuntimeError) as exc:
            raise InputError(f"the pipeline {self.pipeline.name!r} cannot estimate a volume "
                             f"of its grid {tuple(shape)}: {exc}") from None
        finally:
            self.check_first = check_first
            self._reference = None              # the stream's reference is prepared anew

    def prepare_reference(self, reference: np.ndarray) -> None:
        """Hold ``reference`` (Z, Y, X) and precompute what depends on it alone."""
        reference = np.asarray(reference, dtype=np.float32)
        if self._buffer is None or self._buffer.shape[2:] != reference.shape:
            self._buffer = np.empty((1, 2, *reference.shape), dtype=np.float32)
        self._buffer[0, 0] = reference
        self._reference = reference
        for t, staged in zip(self.pipeline.features, self._staged):
            if staged:
                t.prepare_reference(self._buffer[0, 0])
        if self.check_first and self._fast:
            self._check_staged()

    def _check_staged(self) -> None:
        """Staged vs whole-pipeline prediction on (reference, reference)."""
        self._buffer[0, 1] = self._buffer[0, 0]
        value, _ = self._predict_staged()
        expected, _ = self._predict_whole()
        if not np.allclose(value, expected, rtol=1e-5, atol=1e-7):
            logger.warning("staged per-frame prediction differs from pipeline.predict (%s vs "
                           "%s); using pipeline.predict from now on", value, expected)
            self._fast = False

    def estimate(self, reference: np.ndarray, deformed: np.ndarray):
        """Estimate (m,) and its std (m,) or None (newtons for force) of one volume."""
        if reference is not self._reference:
            self.prepare_reference(reference)
        self._buffer[0, 1] = deformed
        return self._predict_staged() if self._fast else self._predict_whole()

    def _result(self, mean, std):
        return (np.asarray(mean, float).reshape(-1),
                None if std is None else np.asarray(std, float).reshape(-1))

    def _predict_whole(self):
        t0 = time.perf_counter()
        mean, std = self.pipeline.predict(self._buffer, return_std=True)
        self.last_timings_ms = {"pipeline": (time.perf_counter() - t0) * 1e3}
        return self._result(mean, std)

    def _predict_staged(self):
        pipe = self.pipeline
        timings: dict[str, float] = {}
        if pipe.features:
            blocks = []
            for t, name, staged in zip(pipe.features, self._names, self._staged):
                t0 = time.perf_counter()
                f = t.transform_deformed(self._buffer[0, 1]) if staged else \
                    t.transform(self._buffer)
                blocks.append(np.asarray(f, dtype=np.float64).reshape(1, -1))
                timings[name] = timings.get(name, 0.0) + (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            mean, std = pipe.predict_features(np.concatenate(blocks, axis=1), return_std=True)
        else:
            t0 = time.perf_counter()
            mean, std = pipe.predict(self._buffer, return_std=True)
        timings["estimator"] = (time.perf_counter() - t0) * 1e3
        self.last_timings_ms = timings
        return self._result(mean, std)
