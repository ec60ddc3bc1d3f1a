"""The typed schema of a study YAML: data, split, pipelines, metrics, repeats, executor, report.

Every model rejects unknown keys and describes each field (the descriptions are the
documentation of the file format, see ``hybridforce study init``). Components are named,
never imported: a feature stage, an estimator, a smoother or a CNN architecture is a name in
a registry (:mod:`hybridforce.study.registry`) plus keyword parameters, checked against the
component's constructor when the file is validated.

A minimal study::

    name: demo
    dataset:
      simulate: {preset: phantom, n_pairs: 60, shape: [16, 16, 16]}
    split: {kind: random, ratios: [0.7, 0.15, 0.15]}
    pipelines:
      - name: flow_ridge
        features: [flow]
        estimator: {ridge: {alpha: 1.0}}
      - name: siamcnn
        cnn: {architecture: siamcnn, width: 4, max_epochs: 2}
"""

from __future__ import annotations

import logging
import math
from typing import Annotated, Any, Literal

from pydantic import (
    AliasChoices,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    field_validator,
    model_validator,
)

__all__ = [
    "ComponentSpec", "SimulateSpec", "DatasetSpec", "SplitSpec", "CNNSpec", "PipelineSpec",
    "MetricsSpec", "ExecutorSpec", "ReportSpec", "StudyConfig", "NAME_PATTERN", "MAX_RUNS",
]

#: Study and pipeline names: they become file and folder names, so letters, digits and
#: ``_ . + -``, not starting with a dot (``.`` and ``..`` name folders that exist), at most
#: 100 characters (file systems allow 255 bytes for a whole name with its suffix).
NAME_PATTERN = r"^[A-Za-z0-9_+-][A-Za-z0-9_.+-]{0,99}$"
#: Most fits of one pipeline (``repeats``, ``seeds``) in a study.
MAX_RUNS = 1000


logger = logging.getLogger(__name__)


def _not_a_boolean(value):
    """YAML's ``true``/``false`` are no counts or seeds (pydantic would read them as 1/0)."""
    if isinstance(value, bool):
        raise ValueError(f"expected a whole number, got {str(value).lower()}")
    return value


#: An integer field that refuses booleans.
Int = Annotated[int, BeforeValidator(_not_a_boolean)]
#: A float field that refuses booleans.
Float = Annotated[float, BeforeValidator(_not_a_boolean)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_default=True)


class ComponentSpec(_Model):
    """A registered component and its constructor parameters.

    Written in YAML either as a bare name (``ridge``) or as a one-key mapping from the
    name to its parameters (``{ridge: {alpha: 0.1}}``).
    """

    name: str = Field(description="Registry name of the component, e.g. 'flow' or 'ridge'.")
    params: dict[str, Any] = Field(default_factory=dict,
                                   description="Keyword arguments of its constructor.")

    @property
    def label(self) -> str:
        return self.name


def _component(value: Any) -> Any:
    """Turn ``name`` or ``{name: params}`` into ``{"name": ..., "params": ...}``."""
    if isinstance(value, str):
        return {"name": value, "params": {}}
    if isinstance(value, dict) and set(value) <= {"name", "params"} and "name" in value:
        return value
    if isinstance(value, dict) and len(value) == 1:
        (name, params), = value.items()
        if params is None:
            params = {}
        if not isinstance(params, dict):
            raise ValueError(f"the parameters of {name!r} must be a mapping, got {params!r}")
        return {"name": str(name), "params": params}
    raise ValueError("expected a component name or a one-key mapping {name: {param: value}}, "
                     f"got {value!r}")


Component = Annotated[ComponentSpec, BeforeValidator(_component)]


class SimulateSpec(_Model):
    """Simulate the data set with :func:`hybridforce.sim.simulate_dataset` (cached)."""

    preset: str = Field("phantom", description="Simulator preset: phantom, tissue, sequence "
                        "or sequence_fast.")
    n_pairs: Int | None = Field(None, ge=1, description="Number of samples (default: the "
                                "preset's).")
    shape: tuple[Int, Int, Int] | None = Field(None, description="Working grid (Z, Y, X) in "
                                               "voxels (default: the preset's).")
    seed: Int = Field(0, ge=0, description="Seed of the simulation.")
    store_displacement: bool = Field(False, description="Also store ground-truth displacement.")

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, preset):
        from hybridforce.sim.presets import get_preset

        get_preset(preset)  # InputError with "did you mean" for an unknown name
        return preset

    @field_validator("shape")
    @classmethod
    def _positive_shape(cls, shape):
        from hybridforce.grid import check_grid_shape
        from hybridforce.limits import GRID_VOXELS

        if shape is None:
            return None
        shape = check_grid_shape(shape)
        GRID_VOXELS.check(math.prod(shape), f"working grid {shape}")
        return shape


class DatasetSpec(_Model):
    """Where the samples come from: a simulator configuration or an existing file."""

    simulate: SimulateSpec | None = Field(None, description="Simulate the data set; the file "
                                          "is cached by a hash of this configuration.")
    path: str | None = Field(None, description="An existing dataset file (.h5), relative to "
                             "the working directory.")
    cache_dir: str = Field("data/cache", description="Folder of simulated data sets, relative "
                           "to the working directory.")

    @model_validator(mode="after")
    def _one_source(self):
        if (self.simulate is None) == (self.path is None):
            raise ValueError("give exactly one of 'simulate' or 'path'")
        return self


class SplitSpec(_Model):
    """How samples are divided into train, validation and test sets."""

    kind: Literal["random", "time", "subject", "sequence", "reference", "file"] = Field(
        "random", description="random: samples independently (the paper's phantom protocol); "
        "time: by acquisition time, the earliest to train and the latest to test (a model "
        "meeting later acquisitions of the same set-up); "
        "subject: whole subjects (unseen subjects in test); sequence: whole time series; "
        "reference: all pairs of one reference volume together; "
        "file: exactly the lists of a published split file (see 'path').")
    ratios: tuple[Float, Float, Float] = Field(
        (0.8, 0.1, 0.1), description="Fractions [train, val, test], summing to 1 (of samples "
        "or of groups); ignored by kind 'file'.")
    seed: Int = Field(0, ge=0, description="Seed of the shuffle (kind 'file': only of the "
                      "nested training subsets of 'train_sizes').")
    path: str | None = Field(
        None, description="kind 'file' (required there, refused otherwise): the split file, "
        "relative to the working directory: JSON or YAML (.json, .yaml, .yml) mapping "
        "'train', 'val' (optional) and 'test' to lists of samples, or CSV (.csv) with the "
        "columns 'sample' (or 'index', or 'name') and 'split' (train, val or test). A "
        "sample is a 0-based row index of the data set or its name (/samples/name); a "
        "sample in no list is not used.")
    test_subjects: list[Int] | None = Field(
        None, description="kind 'subject': these subject ids form the test set (the ratios "
        "then divide the others into train and val).")

    @field_validator("ratios")
    @classmethod
    def _ratios_sum_to_one(cls, ratios):
        if any(r < 0 for r in ratios):
            raise ValueError(f"ratios must be non-negative, got {list(ratios)}")
        if not math.isclose(sum(ratios), 1.0, abs_tol=1e-6):
            raise ValueError(f"ratios [train, val, test] must sum to 1, got {list(ratios)} "
                             f"(sum {sum(ratios):.4g})")
        if ratios[0] <= 0:
            raise ValueError("the train ratio must be positive")
        return ratios

    @model_validator(mode="after")
    def _subjects_only_for_subject_split(self):
        if self.test_subjects is not None and self.kind != "subject":
            raise ValueError("test_subjects needs kind: subject")
        return self

    @model_validator(mode="after")
    def _path_only_for_file_split(self):
        if self.kind == "file" and self.path is None:
            raise ValueError("kind: file needs 'path', the split file")
        if self.kind != "file" and self.path is not None:
            raise ValueError(f"a split 'path' needs kind: file (kind {self.kind!r} computes "
                             "its own lists)")
        return self


class CNNSpec(BaseModel):
    """An end-to-end CNN (:class:`hybridforce.estimators.nets.CNNForceEstimator`).

    Keys besides ``architecture`` are constructor parameters of the estimator (``width``,
    ``epochs``, ...), checked against its signature at validation time.
    """

    model_config = ConfigDict(extra="allow")

    architecture: str = Field(description="siamcnn, diffcnn_minus, diffcnn_plus, surfcnn_mip "
                              "or surfcnn_depth.")

    @property
    def params(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class PipelineSpec(_Model):
    """One pipeline: feature stages and an estimator (hybrid), or a CNN."""

    name: str = Field(description="Unique name; also the file name of its predictions and "
                      "model: letters, digits and _ . + -, not starting with a dot, at most "
                      "100 characters.", pattern=NAME_PATTERN)
    description: str = Field("", description="One line shown in the report.")
    features: list[Component] | None = Field(
        None, description="Feature stages, each a name or {name: {param: value}}; their "
        "outputs are concatenated.")
    estimator: Component | None = Field(None, description="Estimator name or {name: params}.")
    smoother: Component | None = Field(
        None, description="Optional temporal smoother (kalman), applied per sequence in time "
        "order on streaming data sets.")
    cnn: CNNSpec | None = Field(None, description="End-to-end CNN instead of features + "
                                "estimator.")
    std_calibration: Literal["none", "validation"] = Field(
        "none", description="validation: rescale the estimator's predictive std per target "
        "column so that its rms z-score on the validation split is 1 (for estimators with "
        "a std, e.g. the GP); none: use the std as the estimator gives it.")

    @model_validator(mode="after")
    def _hybrid_or_cnn(self):
        if self.cnn is not None:
            if self.features is not None or self.estimator is not None:
                raise ValueError("a pipeline is either 'cnn' or 'features' + 'estimator', "
                                 "not both")
        elif not self.features or self.estimator is None:
            raise ValueError("a pipeline needs 'features' (a non-empty list) and 'estimator', "
                             "or 'cnn'")
        return self

    @property
    def kind(self) -> str:
        return "cnn" if self.cnn is not None else "hybrid"


class MetricsSpec(_Model):
    """What is measured besides the full set of force metrics (always computed)."""

    table: list[str] | None = Field(
        None, description="Metric keys shown in the summary table (default: the target's "
        "per-sample MAE with its std, then acc, rmae, r2).")
    latency_pairs: Int = Field(5, ge=1, description="Test pairs timed one at a time through "
                               "the whole pipeline for the inference latency.")
    coverage_sigma: Float = Field(2.0, gt=0, allow_inf_nan=False, description="Width (in "
                                  "predicted std) of the interval whose coverage is reported.")


class ExecutorSpec(_Model):
    """Where the cells of the study run."""

    kind: Literal["local", "dask"] = Field("local", description="local: a process pool on this "
                                           "machine; dask: a dask.distributed cluster.")
    workers: Int = Field(1, ge=1, description="Worker processes (local pool, or the local dask "
                         "cluster started when no scheduler is given).")
    threads_per_worker: Int = Field(1, ge=1, description="torch / BLAS threads in each worker.")
    scheduler: str | None = Field(None, description="Address of a running dask scheduler, e.g. "
                                  "tcp://10.0.0.5:8786 (workers must see the same files).")
    feature_chunk: Int = Field(16, ge=1, description="Samples per feature cell.")
    isolate: bool = Field(True, description="local: run every cell in a worker process, so "
                          "that a crash in native code fails that cell only (false with "
                          "workers: 1 runs the cells in this process, for debugging).")

    @model_validator(mode="after")
    def _scheduler_only_for_dask(self):
        if self.scheduler is not None and self.kind != "dask":
            raise ValueError("a scheduler needs kind: dask (kind: local runs on this machine)")
        return self

    @field_validator("threads_per_worker")
    @classmethod
    def _at_most_one_thread_per_cpu(cls, threads):
        from hybridforce.environment import available_cpus

        cpus = available_cpus()
        if threads > cpus:
            logger.warning(
                "executor.threads_per_worker: %d asked for, %d CPUs available: using %d",
                threads, cpus, cpus)
        return min(threads, cpus)


class ReportSpec(_Model):
    """The PDF report built at the end of a study."""

    enabled: bool = Field(True, description="Build report.pdf with hybridforce.report.")


class StudyConfig(_Model):
    """A comparative study: data, split, pipelines, metrics, repeats, executor, report."""

    name: str = Field(description="Study name; default output folder reports/<name>: "
                      "letters, digits and _ . + -, not starting with a dot, at most 100 "
                      "characters.", pattern=NAME_PATTERN)
    description: str = Field("", description="What the study compares.")
    target: Literal["force", "pose"] = Field(
        "force", description="What the pipelines estimate: force (fx_N, fy_N, fz_N) or pose "
        "(tx_mm, ty_mm, tz_mm, rx_deg, ry_deg, rz_deg).")
    dataset: DatasetSpec = Field(description="The samples.")
    split: SplitSpec = Field(default_factory=SplitSpec, description="Train/val/test split.")
    pipelines: list[PipelineSpec] = Field(min_length=1, description="The compared pipelines.")
    metrics: MetricsSpec = Field(default_factory=MetricsSpec, description="Measurements.")
    repeats: Int = Field(1, ge=1, le=MAX_RUNS, description="Fits of every pipeline with seeds "
                         "0..repeats-1 (ignored when 'seeds' is given); also written 'runs'. "
                         "With several, the results give the spread of the test MAE across "
                         "the runs beside its interval over the test samples.",
                         validation_alias=AliasChoices("repeats", "runs"))
    seeds: list[Annotated[Int, Field(ge=0)]] | None = Field(
        None, min_length=1, max_length=MAX_RUNS, description="Explicit seeds (distinct, "
        "non-negative), one fit each.")
    train_sizes: list[int | Literal["all"]] | None = Field(
        None, min_length=1, description="Data efficiency: also fit every pipeline on nested "
        "subsets of the training split of these sizes (training pairs; 'all' is the whole "
        "split), each evaluated on the same validation and test sets; the report draws test "
        "error against training pairs.")
    executor: ExecutorSpec = Field(default_factory=ExecutorSpec, description="Where cells run.")
    report: ReportSpec = Field(default_factory=ReportSpec, description="The PDF report.")

    @field_validator("pipelines")
    @classmethod
    def _unique_names(cls, pipelines):
        seen = set()
        for p in pipelines:
            if p.name in seen:
                raise ValueError(f"pipeline name {p.name!r} is used twice")
            seen.add(p.name)
        return pipelines

    @model_validator(mode="after")
    def _table_metrics_of_the_target(self):
        from hybridforce.errors import nearest_name
        from hybridforce.metrics import metric_names
        from hybridforce.targets import get_target

        target = get_target(self.target)
        valid = [k for k in metric_names(target) if k != "n"]
        if self.metrics.table is None:
            unit = target.groups[0].report_unit
            self.metrics.table = [f"mae_{unit}", f"mae_std_{unit}", "acc", "rmae", "r2"]
        for key in self.metrics.table:
            if key not in valid:
                hint = nearest_name(key, valid)
                did = f"; did you mean {hint!r}?" if hint else ""
                raise ValueError(f"metrics.table: {key!r} is not a metric of target "
                                 f"{self.target!r}{did} (valid: {', '.join(valid)})")
        return self

    @field_validator("seeds")
    @classmethod
    def _distinct_seeds(cls, seeds):
        if seeds is not None and len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds must be distinct (a repeated seed repeats a fit and "
                             f"shrinks the spread), got {seeds}")
        return seeds

    @field_validator("train_sizes", mode="before")
    @classmethod
    def _no_booleans(cls, sizes):
        if isinstance(sizes, list) and any(isinstance(s, bool) for s in sizes):
            raise ValueError(f"train_sizes must be numbers of training pairs or 'all', got "
                             f"{[str(s).lower() if isinstance(s, bool) else s for s in sizes]}"
                             " (a YAML true/false is not a size)")
        return sizes

    @field_validator("train_sizes")
    @classmethod
    def _positive_sizes(cls, sizes):
        if sizes is not None:
            bad = [s for s in sizes if s != "all" and (isinstance(s, bool) or s < 1)]
            if bad:
                raise ValueError(f"train_sizes must be positive numbers of training pairs "
                                 f"or 'all', got {bad}")
        return sizes

    @property
    def run_seeds(self) -> list[int]:
        """The seed of every repeat."""
        return list(self.seeds) if self.seeds else list(range(self.repeats))
