"""The study folder format: file names, schema version, split codes and entry keys.

A study output folder (written by :func:`hybridforce.study.run_study`)::

    results.json            schema "hybridforce.results", version 2
    predictions/<run>.npz   index, split, y_true, y_pred [, y_std, y_inversion,
                            time_s, sequence, y_smooth, y_smooth_std]
    models/<run>/           ForcePipeline.save (pipeline.json + estimator/ [+ smoother/])
    features/<stage>-<hash>/chunk-<k>.npz   the shared feature cache
    cells/<run>.json        done marker of each pipeline cell (spec hash + entry)
    config.yaml             the resolved configuration
    environment.json        versions, CPU, GPU (:func:`hybridforce.environment.environment`)
    study.log               the log of every run of this study
    inputs.json             size, modification time and fingerprint of the data set file
    study.lock              held while a study run writes the folder
    example_pair.npz        the pair drawn in the report (optional)
    report.pdf, report/     the report and its figures and tables

``<run>`` is the pipeline name, suffixed ``.r<k>`` for repeat k > 0 and ``.n<size>`` for a
fit on a subset of the training split (``train_sizes``). ``results.json`` has
the sections ``study``, ``dataset``, ``target``, ``split``, ``environment`` and
``pipelines`` (one entry per run, keys :data:`ENTRY_KEYS`; interpretability keys
:data:`INTERPRETABILITY_KEYS`).

Version history: 1 — the first format; 2 — adds the ``target`` section (names and units of
the estimated columns) and ``interpretability["linear_coef_standardized"]``; 3 — adds the
``verdicts`` section (:mod:`~hybridforce.results.comparison`: intervals of every test MAE,
paired differences with the best, Holm-corrected). Readers accept all three; a missing
``target`` means force, missing ``verdicts`` mean none were computed.
"""

from __future__ import annotations

__all__ = [
    "RESULTS_FILE", "RESULTS_SCHEMA", "RESULTS_SCHEMA_VERSION", "READABLE_VERSIONS",
    "SPLIT_CODES", "PREDICTIONS_DIR", "MODELS_DIR", "FEATURES_DIR", "CELLS_DIR",
    "EXAMPLE_PAIR_FILE", "ENVIRONMENT_FILE", "CONFIG_FILE", "LOG_FILE", "INPUTS_FILE",
    "LOCK_FILE", "PREDICTION_KEYS",
    "ENTRY_KEYS", "INTERPRETABILITY_KEYS", "STUDY_KEYS", "DATASET_KEYS", "SPLIT_KEYS",
    "run_name", "predictions_file", "model_folder",
]

RESULTS_FILE = "results.json"
RESULTS_SCHEMA = "hybridforce.results"
RESULTS_SCHEMA_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)

PREDICTIONS_DIR = "predictions"
MODELS_DIR = "models"
FEATURES_DIR = "features"
CELLS_DIR = "cells"
EXAMPLE_PAIR_FILE = "example_pair.npz"
ENVIRONMENT_FILE = "environment.json"
CONFIG_FILE = "config.yaml"
LOG_FILE = "study.log"
INPUTS_FILE = "inputs.json"
LOCK_FILE = "study.lock"

#: Codes of the ``split`` array in a predictions file.
SPLIT_CODES = {"train": 0, "val": 1, "test": 2}

#: Arrays every predictions file holds.
PREDICTION_KEYS = ("index", "split", "y_true", "y_pred")

#: Keys of a pipeline entry of ``results.json["pipelines"]`` and what each holds.
ENTRY_KEYS = {
    "name": "pipeline name",
    "run": "run name (the pipeline name, .r<k> for repeat k > 0)",
    "kind": "'hybrid' or 'cnn'",
    "description": "one line from the YAML",
    "features": "names of the feature stages",
    "estimator": "estimator name, or 'cnn:<architecture>'",
    "smoother": "smoother name or None",
    "repeat": "repeat index",
    "seed": "seed of the run",
    "predictions": "relative path of the predictions file",
    "model": "relative path of the saved pipeline",
    "status": "'done' or 'failed'",
    "error": "the error of a failed run, else None",
    "train_time_s": "fit time of the estimator (s; features excluded for hybrids)",
    "feature_time_s_per_pair": "feature extraction time per pair (s; hybrids)",
    "latency_ms_median": "median single-pair inference latency (ms)",
    "latency_ms_p95": "95th percentile of it (ms)",
    "latency_pairs": "pairs timed for the latency",
    "metrics": "split -> metrics dict (train, val, test, test_smoothed)",
    "interpretability": "what the fitted estimator tells about the features",
    "cell_time_s": "wall time of the whole cell (s)",
    "stopped_by": "CNNs: 'early_stopping', 'budget' or 'max_epochs' (None for hybrids)",
    "history": "CNNs: per epoch {epoch, train_loss, val_loss, lr, time_s} (None for hybrids)",
    "precision": "CNNs: arithmetic of training ('float32', 'bfloat16', ...)",
    "memory_format": "CNNs: memory layout of training ('contiguous', 'channels_last')",
    "train_size": "training pairs the run was fitted on",
    "components": "the package and version of every component (plugins included)",
}

#: Keys of an entry's ``interpretability`` block.
INTERPRETABILITY_KEYS = {
    "feature_names": "names of the features, in column order",
    "linear_coef": "ridge coefficients (m x k), target units per unit of the feature",
    "linear_coef_standardized": "ridge coefficients (m x k), target units per standard "
                                "deviation of the feature (ranks features of any unit)",
    "gp_length_scales": "GP ARD length-scales (1 x k or m x k), in standard deviations",
    "gp_length_scale_bounds": "[low, high] of the GP's length-scale search (a scale at "
                              "high: the feature was found irrelevant)",
    "inversion": "summary of the Boussinesq–Cerruti load inversion against the truth",
}


#: Keys of the ``study`` section.
STUDY_KEYS = {
    "name": "study name", "description": "what it compares", "config_file": "the YAML run",
    "started": "UTC start time", "finished": "UTC end time (None while running)",
    "status": "'complete', 'interrupted' or 'running'",
    "metrics_table": "metric keys of the summary table",
}

#: Keys of the ``dataset`` section.
DATASET_KEYS = {
    "source": "simulator:<preset>, import:<kind> or file", "path": "the dataset file",
    "fingerprint": "content fingerprint of the dataset file",
    "n_samples": "samples", "n_references": "reference volumes", "n_subjects": "subjects",
    "shape": "working grid (Z, Y, X)", "spacing_mm": "voxel spacing (dz, dy, dx) in mm",
    "force_mean_mN": "mean force per component (mN)",
    "force_std_mN": "std of the force per component (mN)",
    "force_min_mN": "smallest force per component (mN)",
    "force_max_mN": "largest force per component (mN)",
    "target_mean": "mean of each target column, in its report unit",
    "target_std": "std of each target column, in its report unit",
    "has_sequences": "whether samples form time series",
    "label_noise_mae_mN": "MAE of the labels against the noise-free forces (mN), or None",
}

#: Keys of the ``split`` section.
SPLIT_KEYS = {
    "kind": "random, time, subject, sequence, reference or file",
    "ratios": "[train, val, test] (None for kind file)",
    "seed": "seed of the shuffle", "n_train": "training samples", "n_val": "validation samples",
    "n_test": "test samples", "test_subjects": "subject ids in the test set",
    "file": "kind file: the split file (None for the other kinds)",
    "file_sha256": "kind file: SHA-256 of the split file",
}


def run_name(pipeline: str, repeat: int, train_size: int | None = None) -> str:
    """File name of one run: the pipeline name, suffixed ``.r<k>`` for repeat k > 0 and
    ``.n<size>`` for a run on a subset of the training split (data efficiency)."""
    name = pipeline if repeat == 0 else f"{pipeline}.r{repeat}"
    return name if train_size is None else f"{name}.n{int(train_size)}"


def predictions_file(run: str) -> str:
    """Relative path of a run's predictions file."""
    return f"{PREDICTIONS_DIR}/{run}.npz"


def model_folder(run: str) -> str:
    """Relative path of a run's saved pipeline."""
    return f"{MODELS_DIR}/{run}"
