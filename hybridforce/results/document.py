"""The shape of a ``results.json`` document, checked once before anything reads it.

A ``results.json`` that was edited, damaged or forged must fail where it is opened, with one
line naming the file and the key, not later as an ``AttributeError`` deep in the report or
the stream. :func:`check_results_document` checks the types that readers rely on: every
section is a mapping; every pipeline entry a mapping with a name (or a run name), a known
status, numbers (or lists of numbers) as metrics by split, and relative paths inside the
study folder as its predictions and model.
"""

from __future__ import annotations

import math
from numbers import Real
from pathlib import Path, PurePosixPath
from typing import Any

from hybridforce.errors import InputError

__all__ = ["check_results_document"]

_SECTIONS = ("study", "dataset", "target", "split", "environment", "verdicts")
_STATUSES = ("done", "failed")
_TEXT_KEYS = ("name", "run", "kind", "description", "estimator", "smoother", "error")
_PATH_KEYS = ("predictions", "model")


def _is_number(value: Any) -> bool:
    return value is None or (isinstance(value, Real) and not isinstance(value, bool))


def _metric_problem(value: Any) -> bool:
    if isinstance(value, list):
        return not all(_is_number(v) for v in value)
    return not _is_number(value)


def _inside_folder(relative: str) -> bool:
    parts = PurePosixPath(relative.replace("\\", "/")).parts
    return bool(parts) and not Path(relative).is_absolute() and ".." not in parts


def _entry_problem(entry: Any) -> str | None:
    """What is wrong with one pipeline entry, or None."""
    if not isinstance(entry, dict):
        return f"is a {type(entry).__name__}, not a mapping"
    if not any(isinstance(entry.get(key), str) and entry[key] for key in ("name", "run")):
        return "has neither a pipeline 'name' nor a 'run'"
    for key in _TEXT_KEYS:
        if entry.get(key) is not None and not isinstance(entry[key], str):
            return f"{key!r} is a {type(entry[key]).__name__}, not text"
    if entry.get("status") is not None and entry["status"] not in _STATUSES:
        return f"status {entry['status']!r} is not one of {', '.join(_STATUSES)}"
    for key in _PATH_KEYS:
        value = entry.get(key)
        if value is not None and not (isinstance(value, str) and _inside_folder(value)):
            return f"{key!r} {value!r} is not a relative path inside the study folder"
    for key in ("repeat", "seed"):
        if entry.get(key) is not None and not isinstance(entry[key], int):
            return f"{key!r} {entry[key]!r} is not an integer"
    for key in ("train_time_s", "feature_time_s_per_pair", "latency_ms_median",
                "latency_ms_p95", "cell_time_s"):
        if not _is_number(entry.get(key)):
            return f"{key!r} {entry[key]!r} is not a number"
    return _metrics_problem(entry.get("metrics"))


def _metrics_problem(metrics: Any) -> str | None:
    if metrics is None:
        return None
    if not isinstance(metrics, dict):
        return f"'metrics' is a {type(metrics).__name__}, not a mapping of splits"
    for split, values in metrics.items():
        if values is None:
            continue
        if not isinstance(values, dict):
            return f"metrics[{split!r}] is a {type(values).__name__}, not a mapping"
        for key, value in values.items():
            if _metric_problem(value):
                return f"metrics[{split!r}][{key!r}] = {value!r:.40} is not a number"
    return None


def _dataset_problem(dataset: dict) -> str | None:
    """What is wrong with the ``dataset`` section (the values the report prints), or None."""
    shape = dataset.get("shape")
    if shape is not None and not (isinstance(shape, list) and len(shape) == 3 and all(
            isinstance(v, int) and not isinstance(v, bool) and 0 < v < 2 ** 31
            for v in shape)):
        return f"'shape' {shape!r} is not three positive whole numbers (Z, Y, X)"
    spacing = dataset.get("spacing_mm")
    if spacing is not None and not (isinstance(spacing, list) and len(spacing) == 3 and all(
            _is_number(v) and v is not None and math.isfinite(v) and v > 0 for v in spacing)):
        return f"'spacing_mm' {spacing!r} is not three positive numbers (dz, dy, dx)"
    for key in ("n_samples", "n_references", "n_subjects"):
        value = dataset.get(key)
        if value is not None and not (isinstance(value, int) and not isinstance(value, bool)
                                      and value >= 0):
            return f"{key!r} {value!r} is not a count"
    for key, value in dataset.items():
        vector = key.endswith("_mN") or key in ("target_mean", "target_std")
        if vector and value is not None and not (
                _is_number(value) or (isinstance(value, list)
                                      and all(_is_number(v) for v in value))):
            return f"{key!r} {value!r} is not a number or a list of numbers"
    for key in ("path", "source", "name", "fingerprint"):
        if dataset.get(key) is not None and not isinstance(dataset[key], str):
            return f"{key!r} {dataset[key]!r} is not text"
    return None


def check_results_document(path: Path, results: dict) -> None:
    """Raise a one-line :class:`InputError` when ``results`` cannot be read as a study's
    results (see the module docstring); ``path`` names the file in the message."""
    for key in _SECTIONS:
        if results.get(key) is not None and not isinstance(results[key], dict):
            raise InputError(f"{path}: section {key!r} is a {type(results[key]).__name__}, "
                             "not a mapping")
    target = results.get("target") or {}
    if target.get("name") is not None and not isinstance(target["name"], str):
        raise InputError(f"{path}: target 'name' {target['name']!r} is not text")
    for key in ("columns", "units"):
        if target.get(key) is not None and not (
                isinstance(target[key], list) and all(isinstance(v, str) for v in target[key])):
            raise InputError(f"{path}: target {key!r} must be a list of names")
    problem = _dataset_problem(results.get("dataset") or {})
    if problem:
        raise InputError(f"{path}: dataset {problem}")
    for i, entry in enumerate(results["pipelines"]):
        problem = _entry_problem(entry)
        if problem:
            raise InputError(f"{path}: pipelines[{i}] {problem}")
