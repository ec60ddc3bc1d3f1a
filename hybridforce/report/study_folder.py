"""Read a finished study folder: ``results.json``, per-sample predictions, the example pair.

The report is a function of this folder alone; nothing here fits a model or computes a
feature. The folder layout and the ``results.json`` schema (``"hybridforce.results"``,
version 1) are those written by :func:`hybridforce.study.run_study`:

``results.json``
    Study, dataset, split and environment summaries and one entry per pipeline run
    (``pipelines``). Runs of one pipeline repeated with different seeds share ``name`` and
    differ in ``repeat``; each run names its own predictions file.
``predictions/<run>.npz``
    ``index`` (n,) sample indices, ``split`` (n,) 0 train / 1 val / 2 test, ``y_true`` and
    ``y_pred`` (n, 3) in newtons; optionally ``y_std`` (n, 3) N; for streaming studies
    ``time_s`` (n,), ``sequence`` (n,), ``y_smooth`` and ``y_smooth_std`` (n, 3) N; for
    pipelines with a Boussinesq–Cerruti inversion stage ``y_inversion`` (n, 3) N, the raw
    physics estimate before the regression.
``example_pair.npz`` (optional)
    See :class:`ExamplePair`.

The interpretability page reads, per pipeline entry, ``interpretability["feature_names"]``
with ``"linear_coef_standardized"`` (3 × k, N per standard deviation of each feature; it
ranks features of different units) or else ``"linear_coef"`` (3 × k, N per feature unit),
``"gp_length_scales"`` (1 × k or 3 × k, in standard deviations of each feature) and
``"inversion"`` (a summary of scalar parameters, printed).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from hybridforce.errors import InputError

__all__ = [
    "RESULTS_SCHEMA", "RESULTS_SCHEMA_VERSION", "SPLIT_CODES", "ExamplePair", "PipelineRun",
    "StudyResults", "load_study_results",
]

logger = logging.getLogger(__name__)

RESULTS_SCHEMA = "hybridforce.results"
RESULTS_SCHEMA_VERSION = 1
#: Codes of the ``split`` array in a predictions file.
SPLIT_CODES = {"train": 0, "val": 1, "test": 2}

_PREDICTION_KEYS = ("index", "split", "y_true", "y_pred")


@dataclass(frozen=True)
class PipelineRun:
    """One entry of ``results.json["pipelines"]``: a pipeline fitted with one seed.

    Attributes
    ----------
    entry : dict
        The entry as written by the study runner.
    study_dir : Path
        The study folder, to resolve the relative ``predictions`` path.
    """

    entry: dict
    study_dir: Path

    @property
    def name(self) -> str:
        return str(self.entry.get("name", "?"))

    @property
    def repeat(self) -> int:
        return int(self.entry.get("repeat") or 0)

    @property
    def done(self) -> bool:
        return self.entry.get("status", "done") == "done"

    def metric(self, split: str, key: str):
        """``metrics[split][key]``, or None when the study did not record it."""
        return ((self.entry.get("metrics") or {}).get(split) or {}).get(key)

    @cached_property
    def predictions(self) -> dict[str, np.ndarray] | None:
        """The run's per-sample predictions (see the module docstring), or None if absent."""
        relative = self.entry.get("predictions")
        if not relative or not self.done:
            return None
        path = self.study_dir / relative
        if not path.is_file():
            logger.warning("predictions of pipeline %r not found: %s", self.name, path)
            return None
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
        missing = [key for key in _PREDICTION_KEYS if key not in arrays]
        if missing:
            raise InputError(f"{path}: missing arrays {missing}; a predictions file holds "
                             f"{list(_PREDICTION_KEYS)} (and optional streaming arrays)")
        return arrays

    def split_predictions(self, split: str) -> tuple[np.ndarray, np.ndarray] | None:
        """``(y_true, y_pred)`` in newtons of one split's samples with finite estimates, or
        None if there are none."""
        arrays = self.predictions
        if arrays is None:
            return None
        mask = (arrays["split"] == SPLIT_CODES[split]) & np.isfinite(arrays["y_pred"]).all(1)
        if not mask.any():
            return None
        return arrays["y_true"][mask], arrays["y_pred"][mask]


@dataclass(frozen=True)
class ExamplePair:
    """The sample drawn on the report's example page (``example_pair.npz``).

    Keys of the file (the study writes them):

    ``reference``, ``deformed`` : float32 (Z, Y, X)
        Log-compressed intensities in [0, 1].
    ``flow`` : float32 (3, Z, Y, X)
        Estimated displacement ``(uz, uy, ux)`` in voxels, Lagrangian on the reference grid.
    ``spacing_mm`` : (3,)
        ``(dz, dy, dx)`` in millimetres per voxel.
    ``force_N`` : (3,)
        True force ``(Fx, Fy, Fz)`` in newtons.
    ``force_pred_N`` : (3,), optional
        Estimated force in newtons.
    ``pipeline`` : str, optional
        Name of the pipeline whose flow / estimate is shown.
    ``depth_reference``, ``depth_deformed`` : (Y, X), optional
        Surface depth maps in voxels along Z; when absent the page draws
        :func:`~hybridforce.features.surfaces.surface_depth_map` of the stored volumes.
    """

    reference: np.ndarray
    deformed: np.ndarray
    flow: np.ndarray
    spacing_mm: np.ndarray
    force_N: np.ndarray
    force_pred_N: np.ndarray | None = None
    pipeline: str | None = None
    depth_reference: np.ndarray | None = None
    depth_deformed: np.ndarray | None = None

    @classmethod
    def from_file(cls, path: Path) -> ExamplePair:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
        required = ("reference", "deformed", "flow", "spacing_mm", "force_N")
        missing = [key for key in required if key not in arrays]
        if missing:
            raise InputError(f"{path}: missing arrays {missing}; expected {list(required)}")
        shape = arrays["reference"].shape
        if (len(shape) != 3 or arrays["deformed"].shape != shape
                or arrays["flow"].shape != (3, *shape)):
            raise InputError(f"{path}: expected reference and deformed (Z, Y, X) and flow "
                             f"(3, Z, Y, X); got {shape}, {arrays['deformed'].shape}, "
                             f"{arrays['flow'].shape}")
        pipeline = arrays.get("pipeline")
        return cls(
            reference=arrays["reference"], deformed=arrays["deformed"], flow=arrays["flow"],
            spacing_mm=np.asarray(arrays["spacing_mm"], dtype=float).reshape(3),
            force_N=np.asarray(arrays["force_N"], dtype=float).reshape(3),
            force_pred_N=(np.asarray(arrays["force_pred_N"], dtype=float).reshape(3)
                          if "force_pred_N" in arrays else None),
            pipeline=str(pipeline) if pipeline is not None else None,
            depth_reference=arrays.get("depth_reference"),
            depth_deformed=arrays.get("depth_deformed"),
        )


@dataclass(frozen=True)
class StudyResults:
    """A finished study folder, read lazily.

    Attributes
    ----------
    study_dir : Path
    results : dict
        ``results.json`` as written by the study runner.
    runs : list of PipelineRun
        One per entry of ``results["pipelines"]``, in file order.
    """

    study_dir: Path
    results: dict
    runs: list[PipelineRun] = field(default_factory=list)

    @property
    def name(self) -> str:
        return str(self.section("study").get("name") or self.study_dir.name)

    def section(self, key: str) -> dict:
        """A top-level section of ``results.json`` (empty dict when absent)."""
        return self.results.get(key) or {}

    @property
    def done_runs(self) -> list[PipelineRun]:
        return [run for run in self.runs if run.done]

    def groups(self) -> dict[str, list[PipelineRun]]:
        """Runs by pipeline name (repeats together, sorted by ``repeat``), in file order."""
        grouped: dict[str, list[PipelineRun]] = {}
        for run in self.runs:
            grouped.setdefault(run.name, []).append(run)
        return {name: sorted(runs, key=lambda r: r.repeat) for name, runs in grouped.items()}

    @cached_property
    def example_pair(self) -> ExamplePair | None:
        path = self.study_dir / "example_pair.npz"
        return ExamplePair.from_file(path) if path.is_file() else None


def load_study_results(study_dir) -> StudyResults:
    """Read ``study_dir/results.json`` and check its schema.

    Parameters
    ----------
    study_dir : str or Path
        A study output folder (``hybridforce study run`` writes one).

    Raises
    ------
    InputError
        When the folder or ``results.json`` is missing, is not JSON, or is not schema
        ``"hybridforce.results"`` version 1.
    """
    study_dir = Path(study_dir)
    path = study_dir / "results.json"
    if study_dir.is_file():
        raise InputError(f"{study_dir} is a file, not a study folder (give the --out folder "
                         "of 'hybridforce study run')")
    if not study_dir.is_dir():
        raise InputError(f"study folder {study_dir} does not exist")
    if not path.is_file():
        raise InputError(f"{path} not found: {study_dir} is not a finished study folder "
                         "(`hybridforce study run` writes results.json)")
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} is not valid JSON: {exc}") from None
    if not isinstance(results, dict) or results.get("schema") != RESULTS_SCHEMA:
        found = results.get("schema") if isinstance(results, dict) else type(results).__name__
        raise InputError(f"{path}: schema {found!r} is not {RESULTS_SCHEMA!r}")
    version = results.get("schema_version")
    if version != RESULTS_SCHEMA_VERSION:
        raise InputError(f"{path}: schema_version {version!r} is not supported; this version "
                         f"of hybridforce reads schema_version {RESULTS_SCHEMA_VERSION}")
    pipelines = results.get("pipelines")
    if not isinstance(pipelines, list):
        raise InputError(f"{path}: key 'pipelines' must be a list of pipeline entries")
    runs = [PipelineRun(entry, study_dir) for entry in pipelines if isinstance(entry, dict)]
    return StudyResults(study_dir=study_dir, results=results, runs=runs)
