"""``hybridforce predict``: a fitted pipeline applied to another dataset, as a CSV.

The pipeline comes from a finished study folder (:func:`hybridforce.results.load_pipeline`)
and carries its input contract: the dataset must have the same working grid and voxel
spacing, and, where it carries targets, the same target columns; anything else is refused
with one line before any volume is read. The CSV has the columns ``index``, ``name``, then
for each target column ``T`` (``fx_N`` … or ``tx_mm`` …) the columns ``T`` and ``T_std``
(empty where the estimator gives no std). Where the dataset has labels, the metrics of the
study (:func:`hybridforce.metrics.target_metrics`) are returned too: of every labelled sample,
and apart of those the model was not fitted on — on the study's own data set its training and
validation samples flatter it (:mod:`hybridforce.results.seen`); :func:`format_metrics` gives
the lines ``hybridforce predict`` prints, the unseen samples' metrics first.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
from pathlib import Path

import numpy as np

from hybridforce.atomic import atomic_write_text, check_output_file
from hybridforce.errors import InputError, write_failure
from hybridforce.metrics import coverage, target_metrics
from hybridforce.progress import progress

__all__ = ["predict_dataset", "write_predictions_csv", "dataset_target_values",
           "format_metrics"]

logger = logging.getLogger(__name__)

#: Pairs predicted per batch (bounds the memory of a CNN or of the features).
BATCH_PAIRS = 32


def dataset_target_values(ds, target) -> np.ndarray | None:
    """The ``(n, m)`` values of ``target`` in ``ds``, or None when it carries other targets.

    Force datasets (every simulated one, and files written before named targets) give
    their forces; a dataset with named targets gives them when the names are ``target``'s.
    """
    names = tuple(getattr(ds, "target_names", ()) or ())
    if names == target.columns:
        return np.asarray(ds.targets, dtype=np.float64)
    if target.name == "force" and not names:
        return np.asarray(ds.forces, dtype=np.float64)
    return None


def _check_contract(pipe, ds, path) -> np.ndarray | None:
    """Raise InputError unless ``ds`` fits the pipeline's contract; returns its targets."""
    pipe.contract.check_data(tuple(ds.shape), tuple(ds.spacing_mm), what=str(path))
    values = dataset_target_values(ds, pipe.target)
    names = tuple(getattr(ds, "target_names", ()) or ())
    if values is None:
        raise InputError(f"{path}: carries targets {list(names)} but the model estimates "
                         f"{pipe.target.name} ({', '.join(pipe.target.columns)})")
    return values


def predict_dataset(model_dir, dataset_path, *, pipeline: str | None = None,
                    indices=None) -> dict:
    """Estimates of every pair of a dataset by a study's fitted pipeline.

    Parameters
    ----------
    model_dir : str or Path
        A finished study folder.
    dataset_path : str or Path
        The dataset file (``.h5``).
    pipeline : str, optional
        Pipeline (or run) name; default: the study's best.
    indices : array-like of int, optional
        Samples to predict (default: all).

    Returns
    -------
    dict
        ``index`` (n,), ``name`` (n,) str, ``mean`` and ``std`` (n, m) (std None without
        one), ``target`` (the :class:`~hybridforce.targets.Target`), ``pipeline`` (its
        name), ``metrics`` (of every labelled sample, training ones included; None where
        the dataset has no labels), ``seen_split`` (n,) (0: in the model's training split,
        1: its validation split, -1: neither or unknown), ``seen`` (what the model saw of
        the labelled samples: :meth:`~hybridforce.results.seen.SeenSamples.counts`) and
        ``metrics_unseen`` (of the labelled samples in neither split; None where there is
        none, or where the study folder cannot tell).
    """
    from hybridforce.data import load_dataset
    from hybridforce.results import load_pipeline
    from hybridforce.results.seen import model_seen_samples

    pipe = load_pipeline(model_dir, pipeline)
    with load_dataset(dataset_path) as ds:
        truth = _check_contract(pipe, ds, dataset_path)
        seen = model_seen_samples(model_dir, pipeline, ds)
        index = np.arange(len(ds)) if indices is None else np.asarray(indices, dtype=np.int64)
        means, stds = [], []
        batches = range(0, len(index), BATCH_PAIRS)
        for start in progress(batches, total=len(batches), desc="predict"):
            mean, std = pipe.predict(ds.pairs(index[start:start + BATCH_PAIRS]),
                                     return_std=True)
            means.append(mean)
            stds.append(std)
        names = getattr(ds, "names", None)
        names = np.asarray([str(names[i]) for i in index] if names is not None
                           else [""] * len(index))
    m = pipe.target.n_columns
    mean = np.concatenate(means) if means else np.zeros((0, m))
    std = None if not stds or stds[0] is None else np.concatenate(stds)
    truth = truth[index]
    codes = seen.codes(index)
    labelled = np.isfinite(truth).all(axis=1)
    unseen = labelled & (codes < 0) if seen.known else np.zeros(len(index), bool)
    return {"index": index, "name": names, "mean": mean, "std": std, "target": pipe.target,
            "pipeline": pipe.name, "metrics": _metrics(truth, mean, std, pipe.target),
            "seen_split": codes, "seen": seen.counts(index[labelled]),
            "metrics_unseen": _metrics(truth, mean, std, pipe.target, unseen)}


def _metrics(truth, mean, std, target, rows=None) -> dict | None:
    """Metrics of the labelled samples (of ``rows`` among them, a boolean mask), or None."""
    known = np.isfinite(truth).all(axis=1)
    if rows is not None:
        known &= rows
    if not known.any():
        return None
    metrics = target_metrics(truth[known], mean[known], target)
    if std is not None:
        metrics["coverage_2sigma"] = coverage(truth[known], mean[known], std[known], 2.0)
    return metrics


def format_metrics(result: dict) -> list[str]:
    """The lines ``hybridforce predict`` prints on :func:`predict_dataset`'s metrics (none
    without labels): the metrics of the samples the model was not fitted on first (the
    ``metrics:`` line), then, where some were in its training or validation split, a line
    saying how many and one of the metrics of all of them, labelled as such."""
    from hybridforce.results.seen import seen_statement

    if result["metrics"] is None:
        return []
    seen = result["seen"]
    statement = seen_statement(seen)
    if seen.get("n_train", 0) + seen.get("n_val", 0) == 0:
        return [_metrics_line("metrics", result["metrics"]), statement]
    included = " and ".join(f"{n} {what}" for n, what in ((seen["n_train"], "training"),
                                                          (seen["n_val"], "validation"))
                            if n)
    headline = (_metrics_line("metrics", result["metrics_unseen"])
                if result["metrics_unseen"] is not None else
                "metrics: none (every labelled sample was in the model's training or "
                "validation split)")
    others = "other one" if seen["n_unseen"] == 1 else f"{seen['n_unseen']} others"
    return [f"{statement}; the metrics of the {others}:", headline,
            _metrics_line(f"metrics of all {seen['n']}, including the {included} samples",
                          result["metrics"])]


def _metrics_line(label: str, metrics: dict) -> str:
    shown = {k: v for k, v in metrics.items()
             if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return f"{label}: " + ", ".join(f"{k} {v:.4g}" for k, v in shown.items())


def check_predictions_output(output, *, dataset, model_dir, overwrite: bool = False) -> Path:
    """Refuse, before any work, an output that would replace what predict reads (its data
    set, a file of the study folder), a folder or special file, or an existing file without
    ``overwrite`` (:func:`hybridforce.atomic.check_output_file`); returns ``Path(output)``."""
    return check_output_file(output, overwrite=overwrite, what="predictions CSV",
                             protected=((dataset, "the data set being predicted"),
                                        (model_dir, "the study folder")))


def _check_csv_output(output: Path, overwrite: bool) -> Path:
    return check_output_file(output, overwrite=overwrite, what="predictions CSV")


def write_predictions_csv(result: dict, output, *, overwrite: bool = False) -> Path:
    """Write :func:`predict_dataset`'s result as CSV (see the module docstring)."""
    output = _check_csv_output(Path(output), overwrite)
    columns = result["target"].columns
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["index", "name", *[c for col in columns for c in (col, f"{col}_std")]])
    for row in range(len(result["index"])):
        cells = [int(result["index"][row]), result["name"][row]]
        for k in range(len(columns)):
            cells.append(_number(result["mean"][row, k]))
            cells.append("" if result["std"] is None else _number(result["std"][row, k]))
        writer.writerow(cells)
    try:
        os.makedirs(output.parent, exist_ok=True) if output.parent != Path("") else None
        return atomic_write_text(output, buffer.getvalue())
    except OSError as exc:
        raise write_failure(exc, f"{output}: cannot write the predictions ({exc.strerror})") \
            from None


def _number(value) -> str:
    value = float(value)
    return repr(value) if math.isfinite(value) else ""
