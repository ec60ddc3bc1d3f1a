"""Writing a study folder: pipeline entries, predictions files and ``results.json``.

The study runner builds every entry through these functions, so that the keys written are
exactly those :mod:`hybridforce.results.format` declares and :mod:`~hybridforce.results.reader`
reads (a contract test holds the two together).
"""

from __future__ import annotations

import traceback
from pathlib import Path

import numpy as np

from hybridforce.atomic import atomic_savez, atomic_write_json
from hybridforce.metrics import pearson_r
from hybridforce.results.format import (
    ENTRY_KEYS,
    INTERPRETABILITY_KEYS,
    PREDICTION_KEYS,
    RESULTS_FILE,
    RESULTS_SCHEMA,
    RESULTS_SCHEMA_VERSION,
    model_folder,
    predictions_file,
    run_name,
)

__all__ = ["entry_head", "failed_entry", "done_entry", "training_record", "interpretability",
           "inversion_summary", "results_document", "write_results", "write_predictions"]


def _checked(entry: dict) -> dict:
    unknown = set(entry) - set(ENTRY_KEYS)
    if unknown:
        raise KeyError(f"pipeline entry keys {sorted(unknown)} are not in the results format")
    return entry


def entry_head(pipeline: dict, repeat: int, seed: int, subset: int | None = None) -> dict:
    """The part of a run's entry known before it runs.

    Parameters
    ----------
    pipeline : dict
        Plain-data pipeline entry of the study (``PipelineSpec.model_dump()``).
    repeat, seed : int
        Repeat index and seed of the run.
    subset : int, optional
        Training pairs of a data-efficiency run on a subset of the training split.
    """
    run = run_name(pipeline["name"], repeat, subset)
    cnn = pipeline.get("cnn")
    return _checked({
        "name": pipeline["name"], "run": run, "kind": "cnn" if cnn else "hybrid",
        "description": pipeline.get("description", ""),
        "features": [s["name"] for s in pipeline.get("features") or []],
        "estimator": f"cnn:{cnn['architecture']}" if cnn else pipeline["estimator"]["name"],
        "smoother": (pipeline.get("smoother") or {}).get("name"),
        "repeat": int(repeat), "seed": int(seed),
        "predictions": predictions_file(run), "model": model_folder(run),
    })


def failed_entry(head: dict, exc: BaseException) -> dict:
    """The entry of a run that raised ``exc`` (its error, no metrics)."""
    return _checked({**head, "status": "failed", "error": f"{type(exc).__name__}: {exc}"})


def failure_traceback(exc: BaseException) -> str:
    """The last frames of ``exc``'s traceback, for the study log."""
    return "".join(traceback.format_exception(exc, limit=8))


def training_record(estimator) -> dict:
    """How a CNN's training went: what stopped it, its learning curve, its arithmetic
    (all None for an estimator that does not train by epochs)."""
    return {"stopped_by": getattr(estimator, "stopped_by_", None),
            "history": getattr(estimator, "history_", None),
            "precision": getattr(estimator, "precision_", None),
            "memory_format": getattr(estimator, "memory_format_", None)}


def done_entry(head: dict, *, train_time_s: float, feature_time_s_per_pair: float | None,
               latencies_ms: list[float], metrics: dict, interpretability: dict,
               train_size: int, training: dict | None = None) -> dict:
    """The entry of a finished run (``training``: :func:`training_record`)."""
    unknown = set(interpretability) - set(INTERPRETABILITY_KEYS)
    if unknown:
        raise KeyError(f"interpretability keys {sorted(unknown)} are not in the results format")
    return _checked({
        **head, "status": "done", "error": None,
        "train_time_s": float(train_time_s),
        "feature_time_s_per_pair": feature_time_s_per_pair,
        "latency_ms_median": float(np.median(latencies_ms)) if latencies_ms else None,
        "latency_ms_p95": float(np.percentile(latencies_ms, 95)) if latencies_ms else None,
        "latency_pairs": len(latencies_ms),
        "metrics": metrics,
        "interpretability": interpretability,
        "train_size": int(train_size),
        **(training or training_record(None)),
    })


def interpretability(pipeline) -> dict:
    """What a fitted pipeline's estimator tells about its features (JSON-ready).

    ``feature_names``; for a linear estimator ``linear_coef`` (m × k, target units per unit
    of each feature) and ``linear_coef_standardized`` (per standard deviation of each
    feature, which ranks features of different units); for a GP ``gp_length_scales``.
    """
    info: dict = {}
    names = list(getattr(pipeline, "feature_names_", []))
    if names:
        info["feature_names"] = names
    estimator = pipeline.estimator
    for key, attribute in (("linear_coef", "coef_"),
                           ("linear_coef_standardized", "standardized_coef_")):
        coef = getattr(estimator, attribute, None)
        if coef is not None:
            info[key] = np.atleast_2d(np.asarray(coef, dtype=np.float64)).tolist()
    scales = getattr(estimator, "length_scales_", None)
    if scales is not None:
        info["gp_length_scales"] = np.atleast_2d(np.asarray(scales, float)).tolist()
        bounds = getattr(estimator, "length_scale_bounds", None)
        if bounds is not None and len(bounds) == 2:
            info["gp_length_scale_bounds"] = [float(b) for b in bounds]
    return info


def inversion_summary(y_inversion, y_true, modulus_pa: float | None) -> dict:
    """How the raw Boussinesq–Cerruti estimate relates to the true force (training set).

    ``calibration_slope`` is the least-squares factor from the inversion's force (at the
    nominal modulus) to the true force, per component: about E_true / E_nominal for Fz;
    ``r_per_component`` the correlation of the two.
    """
    slopes, r = [], []
    for k in range(3):
        a, b = y_inversion[:, k], y_true[:, k]
        ok = np.isfinite(a) & np.isfinite(b)
        denom = float(a[ok] @ a[ok])
        slopes.append(float(a[ok] @ b[ok]) / denom if denom > 0 else None)
        r.append(pearson_r(a[ok], b[ok]) if ok.sum() > 2 and a[ok].std() > 0
                 and b[ok].std() > 0 else None)
    return {"calibration_slope": slopes, "r_per_component": r,
            "nominal_modulus_pa": modulus_pa}


def write_predictions(out: Path, run: str, arrays: dict) -> Path:
    """Write a run's predictions file (:data:`~hybridforce.results.format.PREDICTION_KEYS`
    and optional arrays) atomically."""
    missing = [key for key in PREDICTION_KEYS if key not in arrays]
    if missing:
        raise KeyError(f"predictions of {run} lack {missing}")
    path = Path(out) / predictions_file(run)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_savez(path, **arrays)


def results_document(*, study: dict, dataset: dict, target: dict, split: dict,
                     environment: dict, pipelines: list[dict],
                     verdicts: dict | None = None) -> dict:
    """The ``results.json`` document of the current schema version."""
    return {"schema": RESULTS_SCHEMA, "schema_version": RESULTS_SCHEMA_VERSION,
            "study": study, "dataset": dataset, "target": target, "split": split,
            "environment": environment, "pipelines": pipelines, "verdicts": verdicts}


def write_results(out: Path, document: dict) -> Path:
    """Write ``results.json`` into the study folder ``out`` atomically; returns its path."""
    return atomic_write_json(Path(out) / RESULTS_FILE, document)
