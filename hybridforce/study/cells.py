"""The two kinds of study cell, as picklable functions of plain-dict specs.

* :func:`feature_cell` computes one feature stage on one chunk of samples and writes
  ``features/<stage>-<hash>/chunk-<k>.npz`` (``index``, ``features``, ``names``, ``time_s``).
* :func:`pipeline_cell` fits one pipeline with one seed on the training samples, predicts
  every sample, evaluates train / val / test (and the smoothed test set of a streaming
  study), times single-pair inference, and writes ``predictions/<run>.npz``,
  ``models/<run>/`` and, last, the done marker ``cells/<run>.json``.

Every file is written to a temporary name and renamed, so a killed cell leaves either its
complete output or none; the done marker carries the hash of the cell's spec, so a resumed
study recomputes a cell only when its configuration changed.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import traceback
from pathlib import Path

import numpy as np

__all__ = ["feature_cell", "pipeline_cell", "atomic_write_json", "atomic_savez",
           "load_features"]

logger = logging.getLogger(__name__)


def atomic_write_json(path: Path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False))
    os.replace(tmp, path)


def _finite(obj):
    """Replace NaN and infinities by None (JSON has no such numbers)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    return obj


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def atomic_savez(path: Path, **arrays) -> None:
    """``numpy.savez`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


# -- features ---------------------------------------------------------------------------------
def feature_cell(spec: dict) -> dict:
    """Compute one feature stage on one chunk of samples (see the module docstring).

    ``spec`` keys: ``dataset`` (path), ``indices``, ``stage`` ({name, params}),
    ``spacing_mm``, ``file`` (output npz).
    """
    from hybridforce.data import load_dataset
    from hybridforce.study import registry

    ds = load_dataset(spec["dataset"])
    X = ds.pairs(np.asarray(spec["indices"], dtype=np.int64))
    stage = registry.build_component("feature", spec["stage"]["name"], spec["stage"]["params"],
                                     spacing_mm=tuple(spec["spacing_mm"]))
    t0 = time.perf_counter()
    F = np.asarray(stage.fit(X[:1]).transform(X), dtype=np.float64).reshape(len(X), -1)
    elapsed = time.perf_counter() - t0
    try:
        names = [str(n) for n in stage.get_feature_names_out()]
    except (AttributeError, ValueError, TypeError):
        names = [f"x{j}" for j in range(F.shape[1])]
    path = Path(spec["file"])
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_savez(path, index=X.indices, features=F, names=np.asarray(names, dtype=str),
                 time_s=np.float64(elapsed))
    ds.close()
    return {"file": str(path), "n": len(X), "width": int(F.shape[1]), "time_s": elapsed}


def load_features(files: list[str], n_samples: int) -> tuple[np.ndarray, list[str], float]:
    """Assemble one stage's chunks into ``(n_samples, k)`` (NaN rows where not computed).

    Returns the features, their names and the summed computing time (s).
    """
    F, names, total = None, [], 0.0
    for file in files:
        with np.load(file, allow_pickle=False) as z:
            block, index = z["features"], z["index"]
            if F is None:
                F = np.full((n_samples, block.shape[1]), np.nan)
                names = [str(n) for n in z["names"]]
            F[index] = block
            total += float(z["time_s"])
    return F, names, total


# -- pipelines --------------------------------------------------------------------------------
def _time_single_predictions(pipe, X, indices, repeats_warmup: int = 1) -> list[float]:
    """Milliseconds of ``pipe.predict`` on one pair at a time (features included)."""
    times = []
    for k, i in enumerate(indices):
        x = X[int(i)][None]
        if k < repeats_warmup:
            pipe.predict(x)
        t0 = time.perf_counter()
        pipe.predict(x)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _coverage(y_true, mean, std, k: float) -> float | None:
    if std is None or not np.all(np.isfinite(std)):
        return None
    return float(np.mean(np.abs(y_true - mean) <= k * std))


def pipeline_cell(spec: dict) -> dict:
    """Fit, evaluate and save one pipeline × seed; returns its ``results.json`` entry.

    A failure is caught and returned as ``status: "failed"`` with the error, so one broken
    pipeline does not stop a study.
    """
    t_start = time.perf_counter()
    try:
        entry = _pipeline_cell(spec)
    except Exception as exc:  # noqa: BLE001 - a cell reports any failure in its entry
        logger.error("pipeline %s failed: %s", spec["run"], exc)
        entry = {**spec["entry"], "status": "failed",
                 "error": f"{type(exc).__name__}: {exc}",
                 "traceback": traceback.format_exc(limit=8)}
    entry["cell_time_s"] = time.perf_counter() - t_start
    atomic_write_json(Path(spec["marker"]), {"key": spec["key"], "entry": entry})
    return entry


def _pipeline_cell(spec: dict) -> dict:
    from hybridforce.data import load_dataset
    from hybridforce.study.metrics import force_metrics
    from hybridforce.study.pipeline import build_pipeline
    from hybridforce.study.schema import PipelineSpec

    out = Path(spec["out"])
    ds = load_dataset(spec["dataset"])
    n = len(ds)
    pspec = PipelineSpec.model_validate(spec["pipeline"])
    pipe = build_pipeline(pspec, spacing_mm=ds.spacing_mm, seed=spec["seed"])
    idx = {k: np.asarray(spec["split"][k], dtype=np.int64) for k in ("train", "val", "test")}
    split = np.full(n, -1, dtype=np.int64)
    for code, key in enumerate(("train", "val", "test")):
        split[idx[key]] = code
    used = np.flatnonzero(split >= 0)
    y = ds.forces
    has_val = idx["val"].size > 0
    X_all = ds.pairs()

    feature_time = 0.0
    inversion = None
    if pipe.kind == "hybrid":
        blocks, widths, names = [], [], []
        for files in spec["feature_files"]:
            F_stage, stage_names, t = load_features(files, n)
            blocks.append(F_stage)
            widths.append(F_stage.shape[1])
            names.extend(stage_names)
            feature_time += t
        F = np.concatenate(blocks, axis=1)
        if all(c in names for c in _INVERSION_COLUMNS):
            inversion = F[:, [names.index(c) for c in _INVERSION_COLUMNS]]
        t0 = time.perf_counter()
        pipe.fit_features(F[idx["train"]], y[idx["train"]],
                          F[idx["val"]] if has_val else None,
                          y[idx["val"]] if has_val else None,
                          widths=widths, X_fit=X_all.subset(idx["train"][:1]))
        train_time = time.perf_counter() - t0
        pred = pipe.predict_features(F[used], return_std=True)
    else:
        t0 = time.perf_counter()
        pipe.fit(X_all.subset(idx["train"]), y[idx["train"]],
                 X_all.subset(idx["val"]) if has_val else None,
                 y[idx["val"]] if has_val else None)
        train_time = time.perf_counter() - t0
        pred = pipe.predict(X_all.subset(used), return_std=True)

    y_pred = np.full((n, 3), np.nan)
    y_pred[used] = pred[0]
    y_std = None
    if pred[1] is not None:
        y_std = np.full((n, 3), np.nan)
        y_std[used] = pred[1]

    k_sigma = float(spec["coverage_sigma"])
    cov_key = f"coverage_{k_sigma:g}sigma"
    metrics = {}
    for key in ("train", "val", "test"):
        rows = idx[key]
        if rows.size == 0:
            metrics[key] = None
            continue
        metrics[key] = force_metrics(y[rows], y_pred[rows])
        if y_std is not None:
            metrics[key][cov_key] = _coverage(y[rows], y_pred[rows], y_std[rows], k_sigma)

    arrays = {"index": used, "split": split[used], "y_true": y[used], "y_pred": y_pred[used]}
    if y_std is not None:
        arrays["y_std"] = y_std[used]
    if inversion is not None:
        arrays["y_inversion"] = inversion[used]
    if spec["streaming"]:
        arrays["time_s"] = ds.times_s[used]
        arrays["sequence"] = ds.sequences[used]
    if spec["streaming"] and pipe.smoother is not None:
        # calibrated against the truth of held-out estimates (the training estimates are
        # overfit): a hybrid pipeline's estimator is refitted fold by fold on whole
        # sequences of train + val, so every one of them is estimated unseen; a CNN uses
        # the validation split; with neither, only the innovation likelihood is left.
        # Then each (split, sequence) run is filtered on its own, in time order.
        fit_rows = np.concatenate([idx["train"], idx["val"]])
        folds = None
        if pipe.kind == "hybrid":
            from hybridforce.estimators.out_of_fold import out_of_fold_estimates

            folds = out_of_fold_estimates(pipe.estimator, F[fit_rows], y[fit_rows],
                                          ds.sequences[fit_rows],
                                          return_std=y_std is not None)
        if folds is not None:
            tune, z_tune, s_tune, truth = fit_rows, folds[0], folds[1], y[fit_rows]
            logger.info("pipeline %s: smoother calibrated on out-of-fold estimates of %d "
                        "sequences", spec["run"], len(np.unique(ds.sequences[fit_rows])))
        else:
            tune = idx["val"] if has_val else idx["train"]
            z_tune, truth = y_pred[tune], (y[tune] if has_val else None)
            s_tune = None if y_std is None else y_std[tune]
            if not has_val:
                logger.warning("pipeline %s: no validation split to calibrate the smoother "
                               "on; its noise levels are fitted on the training estimates by "
                               "the innovation likelihood and its 2σ band is not calibrated",
                               spec["run"])
        pipe.fit_smoother(z_tune, s_tune, ds.times_s[tune], ds.sequences[tune],
                          y_true=truth)
        groups = split[used] * (int(ds.sequences.max()) + 1) + ds.sequences[used]
        y_s, s_s = pipe.smooth(y_pred[used], None if y_std is None else y_std[used],
                               ds.times_s[used], groups)
        arrays["y_smooth"], arrays["y_smooth_std"] = y_s, s_s
        test = split[used] == 2
        if test.any():
            m = force_metrics(y[used][test], y_s[test])
            m[cov_key] = _coverage(y[used][test], y_s[test], s_s[test], k_sigma)
            metrics["test_smoothed"] = m

    latencies = _time_single_predictions(pipe, X_all, idx["test"][: spec["latency_pairs"]]) \
        if idx["test"].size else []

    (out / "predictions").mkdir(parents=True, exist_ok=True)
    atomic_savez(out / spec["entry"]["predictions"], **arrays)
    model_dir = out / spec["entry"]["model"]
    tmp_dir = model_dir.with_name(f".{model_dir.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp_dir, ignore_errors=True)
    pipe.save(tmp_dir)
    if model_dir.exists():
        shutil.rmtree(model_dir)
    os.replace(tmp_dir, model_dir)
    ds.close()

    entry = dict(spec["entry"])
    entry.update({
        "status": "done",
        "error": None,
        "train_time_s": train_time,
        "feature_time_s_per_pair": feature_time / n if pipe.kind == "hybrid" else None,
        "latency_ms_median": float(np.median(latencies)) if latencies else None,
        "latency_ms_p95": float(np.percentile(latencies, 95)) if latencies else None,
        "latency_pairs": len(latencies),
        "metrics": metrics,
        "interpretability": pipe.interpretability(),
    })
    if inversion is not None:
        entry["interpretability"]["inversion"] = _inversion_summary(
            inversion[idx["train"]], y[idx["train"]], pspec)
    return entry


#: Columns of the Boussinesq–Cerruti load (N at the nominal modulus) among the features.
_INVERSION_COLUMNS = ("inv_fx_N", "inv_fy_N", "inv_fz_N")


def _inversion_summary(y_inv, y_true, pspec) -> dict:
    """How the raw physics estimate relates to the true force on the training set.

    ``calibration_slope`` is the least-squares factor from the inversion's force (at the
    nominal modulus) to the true force, per component: about E_true / E_nominal for Fz.
    """
    slopes, r = [], []
    for k in range(3):
        a, b = y_inv[:, k], y_true[:, k]
        ok = np.isfinite(a) & np.isfinite(b)
        denom = float(a[ok] @ a[ok])
        slopes.append(float(a[ok] @ b[ok]) / denom if denom > 0 else None)
        r.append(float(np.corrcoef(a[ok], b[ok])[0, 1]) if ok.sum() > 2 and a[ok].std() > 0
                 and b[ok].std() > 0 else None)
    from hybridforce.study import registry

    params = next((s.params for s in pspec.features or [] if s.name == "inversion"), None)
    modulus = None
    if params is not None:
        modulus = getattr(registry.build_component("feature", "inversion", params),
                          "modulus_pa", None)
    return {"calibration_slope": slopes, "r_per_component": r, "nominal_modulus_pa": modulus}
