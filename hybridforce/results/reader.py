"""Read a finished study folder: ``results.json``, per-run predictions, the example pair.

The report, ``hybridforce stream`` and ``hybridforce predict`` read a study folder only
through this module. Sections and entries are read by key through :class:`Section`, which
accepts only the keys that :mod:`hybridforce.results.format` declares (and the study writes,
which a contract test checks), so that a reader can never silently look for a key nobody
writes.

``results.json`` schema ``"hybridforce.results"``, versions 1 and 2 (see
:mod:`~hybridforce.results.format`); predictions files hold ``index`` (n,) sample indices,
``split`` (n,) 0 train / 1 val / 2 test, ``y_true`` and ``y_pred`` (n, m) in the target's
storage units (newtons for force); optionally ``y_std`` (n, m); for streaming studies
``time_s`` (n,), ``sequence`` (n,), ``y_smooth`` and ``y_smooth_std`` (n, m); for pipelines
with a Boussinesq–Cerruti inversion stage ``y_inversion`` (n, 3) N, the raw physics estimate
before the regression.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from hybridforce.errors import InputError
from hybridforce.jsonfile import read_json_file
from hybridforce.results.document import check_results_document
from hybridforce.results.format import (
    DATASET_KEYS,
    ENTRY_KEYS,
    EXAMPLE_PAIR_FILE,
    INTERPRETABILITY_KEYS,
    PREDICTION_KEYS,
    READABLE_VERSIONS,
    RESULTS_FILE,
    RESULTS_SCHEMA,
    SPLIT_CODES,
    SPLIT_KEYS,
    STUDY_KEYS,
)
from hybridforce.targets import FORCE, Target, get_target

__all__ = ["Section", "ExamplePair", "PipelineRun", "StudyResults", "load_study_results",
           "read_results_document"]

logger = logging.getLogger(__name__)


class Section:
    """A mapping of ``results.json`` read by declared keys only.

    Parameters
    ----------
    data : mapping
        The section as written.
    declared : mapping or set of str
        The keys the format defines for it.
    name : str
        How errors name the section.
    """

    def __init__(self, data: Mapping | None, declared, name: str):
        self._data = dict(data or {}) if isinstance(data, Mapping) else {}
        self._declared = declared
        self._name = name

    def get(self, key: str, default: Any = None) -> Any:
        """The value of ``key`` (``default`` when the study did not write it).

        Raises
        ------
        KeyError
            ``key`` is not a key of this section in the results format.
        """
        if key not in self._declared:
            raise KeyError(f"{key!r} is not a key of {self._name} in the results format")
        value = self._data.get(key)
        return default if value is None else value

    def __contains__(self, key: str) -> bool:
        return self._data.get(key) is not None

    def items(self):
        """The written (key, value) pairs."""
        return self._data.items()


@dataclass(frozen=True)
class PipelineRun:
    """One entry of ``results.json["pipelines"]``: a pipeline fitted with one seed.

    Attributes
    ----------
    entry : dict
        The entry as written by the study runner.
    study_dir : Path
        The study folder, to resolve the relative ``predictions`` and ``model`` paths.
    target : Target
        What the run estimates.
    """

    entry: dict
    study_dir: Path
    target: Target = FORCE
    n_train: int | None = None

    def get(self, key: str, default: Any = None) -> Any:
        """An entry key declared in :data:`~hybridforce.results.format.ENTRY_KEYS`."""
        return Section(self.entry, ENTRY_KEYS, "a pipeline entry").get(key, default)

    @property
    def name(self) -> str:
        return str(self.get("name", "?"))

    @property
    def run(self) -> str:
        return str(self.get("run", self.name))

    @property
    def repeat(self) -> int:
        return int(self.get("repeat", 0))

    @property
    def kind(self) -> str:
        return str(self.get("kind", ""))

    @property
    def done(self) -> bool:
        return self.get("status", "done") == "done"

    @property
    def train_size(self) -> int | None:
        """Training pairs the run was fitted on (None in folders of format 1)."""
        size = self.get("train_size")
        return None if size is None else int(size)

    @property
    def subset(self) -> bool:
        """Whether the run was fitted on a subset of the training split (data efficiency)."""
        return (self.train_size is not None and self.n_train is not None
                and self.train_size < self.n_train)

    @property
    def converged(self) -> bool | None:
        """Whether a CNN's training ended by early stopping (None for hybrids): a CNN
        stopped by its time budget or epoch cap — or whose folder does not say — was
        not trained to convergence, and its error says little about the architecture."""
        if self.kind != "cnn":
            return None
        return self.get("stopped_by") == "early_stopping"

    @property
    def interpretability(self) -> Section:
        """The entry's interpretability block (keys: ``INTERPRETABILITY_KEYS``)."""
        return Section(self.get("interpretability"), INTERPRETABILITY_KEYS,
                       "an interpretability block")

    def metric(self, split: str, key: str):
        """``metrics[split][key]``, or None when the study did not record it."""
        return ((self.get("metrics") or {}).get(split) or {}).get(key)

    def has_metrics(self, split: str) -> bool:
        """Whether the run has metrics for ``split`` (``test``, ``test_smoothed``, ...)."""
        return bool((self.get("metrics") or {}).get(split))

    def _inside(self, relative: str) -> Path:
        """``study_dir / relative``, refused when links lead it out of the study folder (the
        entry's text was checked to be relative and without ``..``)."""
        path = self.study_dir / relative
        root = self.study_dir.resolve()
        if root != path.resolve() and root not in path.resolve().parents:
            raise InputError(f"{path}: leads out of the study folder (to {path.resolve()}); "
                             "a study folder's models and predictions live inside it")
        return path

    @property
    def model_dir(self) -> Path | None:
        """Folder of the saved pipeline, or None when the run saved none."""
        relative = self.get("model")
        return self._inside(relative) if relative and self.done else None

    @cached_property
    def predictions(self) -> dict[str, np.ndarray] | None:
        """The run's per-sample predictions (see the module docstring), or None if absent."""
        relative = self.get("predictions")
        if not relative or not self.done:
            return None
        path = self._inside(relative)
        if not path.is_file():
            logger.warning("predictions of pipeline %r not found: %s", self.name, path)
            return None
        arrays = read_npz(path, what="predictions file")
        missing = [key for key in PREDICTION_KEYS if key not in arrays]
        if missing:
            raise InputError(f"{path}: missing arrays {missing}; a predictions file holds "
                             f"{list(PREDICTION_KEYS)} (and optional streaming arrays)")
        return arrays

    def split_predictions(self, split: str) -> tuple[np.ndarray, np.ndarray] | None:
        """``(y_true, y_pred)`` of one split's samples with finite estimates, or None."""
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
        Name of the pipeline whose estimate is shown (the best).
    ``flow_pipeline`` : str, optional
        Name of the pipeline whose feature stage computed ``flow`` (the best pipeline that
        computes a flow; its spacing and flow parameters).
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
    flow_pipeline: str | None = None

    @classmethod
    def from_file(cls, path: Path) -> ExamplePair:
        arrays = read_npz(path, what="example pair")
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
            flow_pipeline=(str(arrays["flow_pipeline"]) if "flow_pipeline" in arrays
                           else None),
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
    def schema_version(self) -> int:
        return int(self.results.get("schema_version", 1))

    @property
    def study(self) -> Section:
        return Section(self.results.get("study"), STUDY_KEYS, "the study section")

    @property
    def dataset(self) -> Section:
        return Section(self.results.get("dataset"), DATASET_KEYS, "the dataset section")

    @property
    def split(self) -> Section:
        return Section(self.results.get("split"), SPLIT_KEYS, "the split section")

    @property
    def environment(self) -> dict:
        """The environment record (free-form: versions, machine, executor)."""
        return dict(self.results.get("environment") or {})

    @property
    def verdicts(self) -> dict | None:
        """How sure the comparison is (:func:`~hybridforce.results.comparison.compare`'s
        document), or None for folders written before it was recorded."""
        verdicts = self.results.get("verdicts")
        return verdicts if isinstance(verdicts, dict) else None

    @property
    def target(self) -> Target:
        """The estimated target (force for version-1 folders)."""
        return _target_of(self.results)

    @property
    def name(self) -> str:
        return str(self.study.get("name") or self.study_dir.name)

    @property
    def done_runs(self) -> list[PipelineRun]:
        return [run for run in self.runs if run.done]

    def groups(self) -> dict[str, list[PipelineRun]]:
        """Runs on the whole training split by pipeline name (repeats together, sorted by
        ``repeat``), in file order; data-efficiency runs on subsets are left out."""
        grouped: dict[str, list[PipelineRun]] = {}
        for run in self.runs:
            if not run.subset:
                grouped.setdefault(run.name, []).append(run)
        return {name: sorted(runs, key=lambda r: r.repeat) for name, runs in grouped.items()}

    @cached_property
    def example_pair(self) -> ExamplePair | None:
        path = self.study_dir / EXAMPLE_PAIR_FILE
        return ExamplePair.from_file(path) if path.is_file() else None


def read_npz(path: Path, *, what: str) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file written by a study (no pickled objects).

    Raises
    ------
    InputError
        One line naming the file: not a zip, truncated, a CRC error, an object array.
    """
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {key: npz[key] for key in npz.files}
    except Exception as exc:  # noqa: BLE001 - zip, CRC, EOF, pickle and format errors alike
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"{path}: damaged {what} ({reason})") from None


def _target_of(results: dict) -> Target:
    block = results.get("target") or {"name": "force"}
    target = get_target(block.get("name"))
    if "columns" in block:
        target.check_columns(block["columns"], block.get("units"), where=RESULTS_FILE)
    return target


def read_results_document(study_dir) -> tuple[Path, dict]:
    """``(study_dir, results.json as a dict)`` after checking the folder and the schema.

    Raises
    ------
    InputError
        The folder or ``results.json`` is missing, is not JSON, or is of another schema or
        of a version this hybridforce cannot read (named in the message).
    """
    study_dir = Path(study_dir)
    path = study_dir / RESULTS_FILE
    if study_dir.is_file():
        raise InputError(f"{study_dir} is a file, not a study folder (give the --out folder "
                         "of 'hybridforce study run')")
    if not study_dir.is_dir():
        raise InputError(f"study folder {study_dir} does not exist")
    if not path.is_file():
        raise InputError(f"{path} not found: {study_dir} is not a finished study folder "
                         "(`hybridforce study run` writes results.json)")
    results = read_json_file(path, what="results.json")
    if not isinstance(results, dict) or results.get("schema") != RESULTS_SCHEMA:
        found = results.get("schema") if isinstance(results, dict) else type(results).__name__
        raise InputError(f"{path}: schema {found!r} is not {RESULTS_SCHEMA!r}")
    version = results.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise InputError(f"{path}: schema_version {version!r} is not supported; this version "
                         f"of hybridforce reads schema_version "
                         f"{', '.join(map(str, READABLE_VERSIONS))}")
    if not isinstance(results.get("pipelines"), list):
        raise InputError(f"{path}: key 'pipelines' must be a list of pipeline entries")
    check_results_document(path, results)
    return study_dir, results


def load_study_results(study_dir) -> StudyResults:
    """Read ``study_dir/results.json`` (see :func:`read_results_document`)."""
    study_dir, results = read_results_document(study_dir)
    target = _target_of(results)
    n_train = (results.get("split") or {}).get("n_train")
    runs = [PipelineRun(entry, study_dir, target, n_train) for entry in results["pipelines"]]
    return StudyResults(study_dir=study_dir, results=results, runs=runs)
