"""The two kinds of study cell, as picklable functions of plain-dict specs.

* :func:`feature_cell` computes one feature stage on one chunk of samples and writes
  ``features/<stage>-<hash>/chunk-<k>.npz`` (``index``, ``features``, ``names``, ``time_s``).
* :func:`pipeline_cell` fits one pipeline with one seed on the training samples, predicts
  every sample, evaluates train / val / test (and the smoothed test set of a streaming
  study), times single-pair inference, and writes ``predictions/<run>.npz``,
  ``models/<run>/`` and, last, the done marker ``cells/<run>.json``.

Every file is written atomically (:mod:`hybridforce.atomic`), so a killed cell leaves either
its complete output or none; the done marker carries the hash of the cell's spec, so a
resumed study recomputes a cell only when its configuration changed or its outputs are gone
or damaged (:func:`feature_chunk_problem`, :func:`saved_outputs_problem`). A cell that
finds its data set file changed (:mod:`hybridforce.study.inputs`) raises
:class:`~hybridforce.study.inputs.DatasetChangedError`, which stops the study.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridforce.atomic import atomic_directory, atomic_savez, atomic_write_json
from hybridforce.errors import InputError
from hybridforce.metrics import coverage, target_metrics
from hybridforce.results import entries
from hybridforce.results.format import SPLIT_CODES
from hybridforce.study.inputs import DatasetChangedError, check_dataset_unchanged
from hybridforce.timing import time_each

__all__ = ["feature_cell", "pipeline_cell", "load_features", "target_values",
           "feature_chunk_problem", "saved_outputs_problem"]

logger = logging.getLogger(__name__)

#: Arrays of a feature chunk file.
_CHUNK_KEYS = ("index", "features", "names", "time_s")
#: Columns of the Boussinesq–Cerruti load (N at the nominal modulus) among the features.
_INVERSION_COLUMNS = ("inv_fx_N", "inv_fy_N", "inv_fz_N")


def target_values(ds, target) -> np.ndarray:
    """The ``(n, m)`` values of ``target`` in dataset ``ds`` (forces in N for force)."""
    if target.name == "force":
        return ds.forces
    values = ds.targets
    target.check_columns(ds.target_names, getattr(ds, "target_units", None), where=str(ds.path))
    return values


# -- features ---------------------------------------------------------------------------------
def feature_cell(spec: dict) -> dict:
    """Compute one feature stage on one chunk of samples (see the module docstring).

    ``spec`` keys: ``dataset`` (path), ``indices``, ``stage`` ({name, params}),
    ``spacing_mm``, ``file`` (output npz).
    """
    from hybridforce.data import load_dataset
    from hybridforce.pipeline.registry import build_component

    ds = load_dataset(spec["dataset"])
    _check_dataset(spec)
    X = ds.pairs(np.asarray(spec["indices"], dtype=np.int64))
    stage = build_component("feature", spec["stage"]["name"], spec["stage"]["params"],
                            spacing_mm=spec["spacing_mm"])
    t0 = time.perf_counter()
    F = np.asarray(stage.fit(X[:1]).transform(X), dtype=np.float64).reshape(len(X), -1)
    elapsed = time.perf_counter() - t0
    names = [str(n) for n in stage.get_feature_names_out()]
    path = Path(spec["file"])
    path.parent.mkdir(parents=True, exist_ok=True)
    _check_dataset(spec)
    atomic_savez(path, index=X.indices, features=F, names=np.asarray(names, dtype=str),
                 time_s=np.float64(elapsed))
    ds.close()
    return {"file": str(path), "n": len(X), "width": int(F.shape[1]), "time_s": elapsed}


def _check_dataset(spec: dict) -> None:
    """Stop the cell if the data set file is not the one the study started with."""
    if spec.get("dataset_identity"):
        check_dataset_unchanged(spec["dataset_identity"], when="while the study ran")


def _try_read_chunk(file) -> tuple[dict[str, np.ndarray] | None, str | None]:
    """``(arrays, None)`` of a feature chunk, or ``(None, what is wrong)`` for a damaged file."""
    try:
        with np.load(file, allow_pickle=False) as z:
            return {key: np.asarray(z[key]) for key in _CHUNK_KEYS}, None
    except Exception as exc:  # noqa: BLE001 - zip, CRC, pickle and key errors alike
        return None, f"damaged feature chunk ({type(exc).__name__}: {exc})"


def _read_chunk(file) -> dict[str, np.ndarray]:
    """The arrays of a feature chunk; InputError (one line) for a damaged file."""
    arrays, problem = _try_read_chunk(file)
    if problem is not None:
        raise InputError(f"{file}: {problem}; rerun the study with --resume to recompute it")
    return arrays


def feature_chunk_problem(file, indices) -> str | None:
    """What is wrong with a feature chunk expected to hold samples ``indices``, or None.

    Reads the whole chunk: a truncated or corrupted file (a bad zip, a CRC error), missing
    arrays, other samples or inconsistent widths are all problems.
    """
    z, problem = _try_read_chunk(file)
    if problem is not None:
        return problem
    F, index, names = z["features"], z["index"], z["names"]
    if index.ndim != 1 or not np.array_equal(index, np.asarray(indices)):
        return "it holds other samples than expected"
    if F.ndim != 2 or F.shape[0] != index.size or names.shape != (F.shape[1],):
        return (f"inconsistent arrays (features {F.shape}, index {index.shape}, names "
                f"{names.shape})")
    return None


def load_features(files: list[str], n_samples: int) -> tuple[np.ndarray, list[str], float]:
    """Assemble one stage's chunks into ``(n_samples, k)`` (NaN rows where not computed).

    Returns the features, their names and the summed computing time (s).

    Raises
    ------
    InputError
        A chunk is damaged (named in the message; ``--resume`` recomputes it).
    """
    F, names, total = None, [], 0.0
    for file in files:
        z = _read_chunk(file)
        block, index = z["features"], z["index"]
        if F is None:
            F = np.full((n_samples, block.shape[1]), np.nan)
            names = [str(n) for n in z["names"]]
        F[index] = block
        total += float(z["time_s"])
    return F, names, total


def saved_outputs_problem(out: Path, entry: dict) -> str | None:
    """What is missing or damaged among a finished run's saved outputs, or None.

    The predictions file must open with its arrays; the model folder must load (its
    manifest, the estimator's files and their checksums).
    """
    from hybridforce.pipeline.force_pipeline import PIPELINE_FILE
    from hybridforce.results.format import PREDICTION_KEYS

    predictions, model = entry.get("predictions"), entry.get("model")
    if predictions:
        try:
            with np.load(Path(out) / predictions, allow_pickle=False) as z:
                missing = [key for key in PREDICTION_KEYS if key not in z.files]
                for key in z.files:
                    z[key]  # reads and checks the CRC of every array
        except FileNotFoundError:
            return f"{predictions} is missing"
        except Exception as exc:  # noqa: BLE001 - any damage of the file
            return f"{predictions} is damaged ({type(exc).__name__})"
        if missing:
            return f"{predictions} lacks {missing}"
    if model and not (Path(out) / model / PIPELINE_FILE).is_file():
        return f"{model} is missing" if not (Path(out) / model).exists() else \
            f"{model}/{PIPELINE_FILE} is missing"
    if model:
        from hybridforce.pipeline import ForcePipeline

        try:                    # every file of the model, its sizes and checksums
            ForcePipeline.load(Path(out) / model)
        except Exception as exc:  # noqa: BLE001 - any damage of the model
            return f"{model} is damaged ({exc})"
    return None


# -- pipelines --------------------------------------------------------------------------------
@dataclass
class _CellData:
    """What one pipeline cell works on: the data set, its split and targets."""

    ds: object
    split: np.ndarray          # (n,) split code per sample, -1 unused
    idx: dict                  # "train" / "val" / "test" -> sample indices
    y: np.ndarray              # (n, m) targets
    used: np.ndarray           # indices of the samples in some split

    @property
    def has_val(self) -> bool:
        return self.idx["val"].size > 0


@dataclass
class _Fit:
    """The outcome of fitting: time, and for a hybrid its features and their cost."""

    train_time_s: float
    features: np.ndarray | None = None
    feature_time_s: float = 0.0
    inversion: np.ndarray | None = None


def pipeline_cell(spec: dict) -> dict:
    """Fit, evaluate and save one pipeline × seed; returns its ``results.json`` entry.

    A failure is caught and returned as ``status: "failed"`` with the error (the
    traceback goes to the log), so one broken pipeline does not stop a study.
    """
    t_start = time.perf_counter()
    _check_dataset(spec)
    try:
        entry = _run_pipeline(spec)
        _check_dataset(spec)  # the file may have changed while the cell read it
    except DatasetChangedError:
        raise
    except Exception as exc:  # noqa: BLE001 - a cell reports any failure in its entry
        _check_dataset(spec)  # an error caused by a changed data set stops the study
        logger.error("pipeline %s failed: %s\n%s", spec["run"], exc,
                     entries.failure_traceback(exc))
        entry = entries.failed_entry(spec["entry"], exc)
    entry["cell_time_s"] = time.perf_counter() - t_start
    atomic_write_json(Path(spec["marker"]), {"key": spec["key"], "entry": entry})
    return entry


def _load_cell_data(spec: dict, target) -> _CellData:
    from hybridforce.data import load_dataset

    ds = load_dataset(spec["dataset"])
    idx = {k: np.asarray(spec["split"][k], dtype=np.int64) for k in SPLIT_CODES}
    split = np.full(len(ds), -1, dtype=np.int64)
    for key, code in SPLIT_CODES.items():
        split[idx[key]] = code
    return _CellData(ds=ds, split=split, idx=idx, y=target_values(ds, target),
                     used=np.flatnonzero(split >= 0))


def _run_pipeline(spec: dict) -> dict:
    from hybridforce.pipeline import InputContract, build_pipeline

    contract = InputContract.from_dict(spec["contract"])
    data = _load_cell_data(spec, contract.target)
    _check_dataset(spec)
    pipe = build_pipeline(spec["pipeline"], contract=contract, seed=spec["seed"])
    fit = _fit(pipe, data, spec["feature_files"])
    y_pred, y_std = _predict_used(pipe, data, fit)
    k_sigma = float(spec["coverage_sigma"])
    metrics = _split_metrics(data, y_pred, y_std, contract.target, k_sigma)
    arrays = _prediction_arrays(data, y_pred, y_std, fit.inversion, spec["streaming"])
    if spec["streaming"] and pipe.smoother is not None:
        smoothed, test_metrics = _smooth_sequences(pipe, data, fit, y_pred, y_std, k_sigma,
                                                   spec["run"])
        arrays.update(smoothed)
        if test_metrics is not None:
            metrics["test_smoothed"] = test_metrics
    latencies = _single_pair_latencies(pipe, data, spec["latency_pairs"])
    _check_dataset(spec)
    _save_outputs(Path(spec["out"]), spec["run"], pipe, arrays)
    info = entries.interpretability(pipe)
    if fit.inversion is not None:
        info["inversion"] = entries.inversion_summary(
            fit.inversion[data.idx["train"]], data.y[data.idx["train"]],
            _nominal_modulus(pipe))
    data.ds.close()
    return entries.done_entry(
        spec["entry"], train_time_s=fit.train_time_s,
        feature_time_s_per_pair=(fit.feature_time_s / len(data.split)
                                 if pipe.kind == "hybrid" else None),
        latencies_ms=list(latencies), metrics=metrics, interpretability=info,
        train_size=int(data.idx["train"].size),
        training=entries.training_record(pipe.estimator))


def _fit(pipe, data: _CellData, feature_files) -> _Fit:
    train, val = data.idx["train"], data.idx["val"]
    X_all = data.ds.pairs()
    if pipe.kind == "cnn":
        t0 = time.perf_counter()
        pipe.fit(X_all.subset(train), data.y[train],
                 X_all.subset(val) if data.has_val else None,
                 data.y[val] if data.has_val else None)
        return _Fit(train_time_s=time.perf_counter() - t0)
    blocks, widths, names, feature_time = [], [], [], 0.0
    for files in feature_files:
        F_stage, stage_names, seconds = load_features(files, len(data.split))
        blocks.append(F_stage)
        widths.append(F_stage.shape[1])
        names.extend(stage_names)
        feature_time += seconds
    F = np.concatenate(blocks, axis=1)
    inversion = (F[:, [names.index(c) for c in _INVERSION_COLUMNS]]
                 if all(c in names for c in _INVERSION_COLUMNS) else None)
    t0 = time.perf_counter()
    pipe.fit_features(F[train], data.y[train], F[val] if data.has_val else None,
                      data.y[val] if data.has_val else None, widths=widths,
                      X_fit=X_all.subset(train[:1]))
    return _Fit(train_time_s=time.perf_counter() - t0, features=F,
                feature_time_s=feature_time, inversion=inversion)


def _predict_used(pipe, data: _CellData, fit: _Fit):
    """Estimates ``(n, m)`` (NaN outside the splits) and their std (or None)."""
    if fit.features is not None:
        mean, std = pipe.predict_features(fit.features[data.used], return_std=True)
    else:
        mean, std = pipe.predict(data.ds.pairs().subset(data.used), return_std=True)
    shape = (len(data.split), data.y.shape[1])
    y_pred = np.full(shape, np.nan)
    y_pred[data.used] = mean
    y_std = None
    if std is not None:
        y_std = np.full(shape, np.nan)
        y_std[data.used] = std
    return y_pred, y_std


def _split_metrics(data: _CellData, y_pred, y_std, target, k_sigma: float) -> dict:
    metrics = {}
    for key, rows in data.idx.items():
        if rows.size == 0:
            metrics[key] = None
            continue
        metrics[key] = target_metrics(data.y[rows], y_pred[rows], target)
        if y_std is not None:
            metrics[key][f"coverage_{k_sigma:g}sigma"] = coverage(data.y[rows], y_pred[rows],
                                                                   y_std[rows], k_sigma)
    return metrics


def _prediction_arrays(data: _CellData, y_pred, y_std, inversion, streaming: bool) -> dict:
    used = data.used
    arrays = {"index": used, "split": data.split[used], "y_true": data.y[used],
              "y_pred": y_pred[used]}
    if y_std is not None:
        arrays["y_std"] = y_std[used]
    if inversion is not None:
        arrays["y_inversion"] = inversion[used]
    if streaming:
        arrays["time_s"] = data.ds.times_s[used]
        arrays["sequence"] = data.ds.sequences[used]
    return arrays


def _calibrate_smoother(pipe, data: _CellData, fit: _Fit, y_pred, y_std, run: str) -> None:
    """Calibrate the smoother against the truth of held-out estimates.

    The training estimates are overfit: a hybrid pipeline's estimator is refitted fold by
    fold on whole sequences of train + val, so every one of them is estimated unseen; a
    CNN uses the validation split; with neither, only the innovation likelihood is left.
    """
    from hybridforce.pipeline import calibrate_smoother_out_of_fold

    ds = data.ds
    if fit.features is not None:
        rows = np.concatenate([data.idx["train"], data.idx["val"]])
        if calibrate_smoother_out_of_fold(pipe, fit.features[rows], data.y[rows],
                                          ds.times_s[rows], ds.sequences[rows]) is not None:
            return
    rows = data.idx["val"] if data.has_val else data.idx["train"]
    if not data.has_val:
        logger.warning("pipeline %s: no validation split to calibrate the smoother on; its "
                       "noise levels are fitted on the training estimates by the innovation "
                       "likelihood and its 2σ band is not calibrated", run)
    pipe.fit_smoother(y_pred[rows], None if y_std is None else y_std[rows], ds.times_s[rows],
                      ds.sequences[rows], y_true=data.y[rows] if data.has_val else None)


def _smooth_sequences(pipe, data: _CellData, fit: _Fit, y_pred, y_std, k_sigma: float,
                      run: str):
    """Calibrate, then filter each (split, sequence) run on its own, in time order.

    Returns the smoothed arrays for the predictions file and the smoothed test metrics
    (None without test samples).
    """
    _calibrate_smoother(pipe, data, fit, y_pred, y_std, run)
    ds, used = data.ds, data.used
    groups = data.split[used] * (int(ds.sequences.max()) + 1) + ds.sequences[used]
    y_s, s_s = pipe.smooth(y_pred[used], None if y_std is None else y_std[used],
                           ds.times_s[used], groups)
    test = data.split[used] == SPLIT_CODES["test"]
    metrics = None
    if test.any():
        truth = data.y[used][test]
        metrics = target_metrics(truth, y_s[test], pipe.target)
        metrics[f"coverage_{k_sigma:g}sigma"] = coverage(truth, y_s[test], s_s[test], k_sigma)
    return {"y_smooth": y_s, "y_smooth_std": s_s}, metrics


def _single_pair_latencies(pipe, data: _CellData, n_pairs: int):
    """Milliseconds of ``pipe.predict`` on one test pair at a time (features included)."""
    X = data.ds.pairs()
    pairs = [X[int(i)][None] for i in data.idx["test"][:n_pairs]]
    return time_each(pipe.predict, pairs, warmup=1)


def _save_outputs(out: Path, run: str, pipe, arrays: dict) -> None:
    from hybridforce.results.format import model_folder

    entries.write_predictions(out, run, arrays)
    with atomic_directory(out / model_folder(run)) as folder:
        pipe.save(folder)


def _nominal_modulus(pipe) -> float | None:
    """The nominal modulus (Pa) of the pipeline's inversion stage, if it has one."""
    from hybridforce.features import InversionFeatures

    stage = next((t for t in pipe.features if isinstance(t, InversionFeatures)), None)
    return None if stage is None else float(stage.modulus_pa)
