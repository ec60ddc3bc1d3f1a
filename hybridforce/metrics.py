"""The metrics of the founding paper and its 4D follow-up, for any target.

Every function takes true and estimated targets of shape ``(n, k)`` in their storage units
(forces in newtons, ordered Fx, Fy, Fz) and reports errors in the target's report units
(millinewtons for force, the unit of the paper's tables; see :mod:`hybridforce.targets`).

For force, :func:`target_metrics` gives the keys of the paper's tables::

    n, mae_mN, mae_std_mN, rmse_mN, acc, rmae, r2, mae_per_component_mN, r_per_component,
    magnitude_error_mN, angle_error_deg

- per-sample MAE: mean over Fx, Fy, Fz of |F − F̂|; ``mae_mN`` / ``mae_std_mN`` are its mean
  and std over the samples;
- aCC: mean over components of Pearson's r;
- rMAE: MAE / std of the target per component, averaged; R²: averaged over components;
- magnitude error: mean | |F| − |F̂| |; angle error: mean angle between F and F̂ over samples
  with |F| > 5 mN.

A target with several unit groups (pose: translation in µm, rotation in degrees) gets
``mae_<unit>``, ``mae_std_<unit>``, ``rmse_<unit>`` per group and ``mae_per_component``
(each column in its report unit) instead of one pooled MAE.
"""

from __future__ import annotations

import numpy as np

from hybridforce.targets import FORCE, Target

__all__ = ["per_sample_mae", "target_metrics", "force_metrics", "coverage", "pearson_r",
           "mean_absolute_error", "metric_names", "FORCE_METRIC_NAMES"]

#: Keys of :func:`force_metrics`.
FORCE_METRIC_NAMES = (
    "n", "mae_mN", "mae_std_mN", "acc", "rmae", "r2", "mae_per_component_mN",
    "r_per_component", "magnitude_error_mN", "angle_error_deg", "rmse_mN",
)

#: Below this force magnitude (N) the direction of a force is not scored.
_ANGLE_MIN_FORCE_N = 5e-3


def _check(y_true, y_pred, target: Target) -> tuple[np.ndarray, np.ndarray]:
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    k = target.n_columns
    if y_true.ndim != 2 or y_true.shape[1] != k or y_true.shape != y_pred.shape:
        raise ValueError(f"{target.name} arrays must both have shape (n, {k}); got "
                         f"{y_true.shape} and {y_pred.shape}")
    return y_true, y_pred


def _finite(value) -> float | None:
    value = float(value)
    return value if np.isfinite(value) else None


def pearson_r(a, b) -> float:
    """Pearson's correlation of two 1-D arrays (NaN when either is constant)."""
    a = np.asarray(a, dtype=np.float64) - np.mean(a)
    b = np.asarray(b, dtype=np.float64) - np.mean(b)
    denom = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denom) if denom > 0 else float("nan")


def mean_absolute_error(y_true, y_pred) -> float | None:
    """Mean of |y − ŷ| over every entry where both are finite (None when there is none),
    in the units of the inputs."""
    err = np.abs(np.asarray(y_pred, dtype=np.float64) - np.asarray(y_true, dtype=np.float64))
    err = err[np.isfinite(err)]
    return float(err.mean()) if err.size else None


def per_sample_mae(y_true, y_pred, target: Target = FORCE, group: int = 0) -> np.ndarray:
    """Mean absolute error over the columns of one error group, per sample.

    Returns
    -------
    ndarray of shape (n,)
        In the group's report unit (mN for force).
    """
    y_true, y_pred = _check(y_true, y_pred, target)
    g = target.groups[group]
    columns = list(g.columns)
    return np.abs(y_true[:, columns] - y_pred[:, columns]).mean(axis=1) * g.report_scale


def coverage(y_true, mean, std, k: float = 2.0) -> float | None:
    """Share of true values inside ``mean ± k std`` (None when ``std`` is missing)."""
    if std is None:
        return None
    std = np.asarray(std, dtype=np.float64)
    if std.size == 0 or not np.all(np.isfinite(std)):
        return None
    return float(np.mean(np.abs(np.asarray(y_true) - np.asarray(mean)) <= k * std))


def _component_scores(y_true, y_pred):
    n = len(y_true)
    err = y_pred - y_true
    std = y_true.std(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rmae = np.where(std > 0, np.abs(err).mean(axis=0) / std, np.nan)
        ss_res = (err ** 2).sum(axis=0)
        ss_tot = ((y_true - y_true.mean(axis=0)) ** 2).sum(axis=0)
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / ss_tot, np.nan)
    r = np.array([pearson_r(y_true[:, k], y_pred[:, k]) if n > 1 else np.nan
                  for k in range(y_true.shape[1])])
    return r, rmae, r2


def _nanmean(values) -> float | None:
    values = np.asarray(values, dtype=np.float64)
    return _finite(np.nanmean(values)) if np.isfinite(values).any() else None


def _vector_errors(y_true, y_pred, scale: float) -> dict:
    mag_t = np.linalg.norm(y_true, axis=1)
    mag_p = np.linalg.norm(y_pred, axis=1)
    ok = (mag_t > _ANGLE_MIN_FORCE_N) & (mag_p > 0)
    angle = None
    if ok.any():
        cos = (y_true[ok] * y_pred[ok]).sum(axis=1) / (mag_t[ok] * mag_p[ok])
        angle = _finite(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).mean())
    return {"magnitude": _finite(np.abs(mag_t - mag_p).mean() * scale), "angle": angle}


def target_metrics(y_true, y_pred, target: Target = FORCE) -> dict:
    """Every metric of the module docstring for one set of estimates.

    Parameters
    ----------
    y_true, y_pred : array-like of shape (n, k)
        True and estimated targets in storage units (k = ``target.n_columns``).
    target : Target
        Force by default.

    Returns
    -------
    dict
        JSON-ready; None where a metric is undefined (no samples, a constant column).
    """
    y_true, y_pred = _check(y_true, y_pred, target)
    n = len(y_true)
    err = y_pred - y_true
    out: dict = {"n": int(n)}
    for g in target.groups:
        sample = np.abs(err[:, list(g.columns)]).mean(axis=1) * g.report_scale
        unit = g.report_unit
        out[f"mae_{unit}"] = _finite(sample.mean()) if n else None
        out[f"mae_std_{unit}"] = _finite(sample.std()) if n else None
        out[f"rmse_{unit}"] = (_finite(np.sqrt((err[:, list(g.columns)] ** 2).mean())
                                       * g.report_scale) if n else None)
    r, rmae, r2 = _component_scores(y_true, y_pred) if n else ([np.nan] * target.n_columns,) * 3
    out["acc"], out["rmae"], out["r2"] = _nanmean(r), _nanmean(rmae), _nanmean(r2)
    scales = np.array([target.report_scale(k) for k in range(target.n_columns)])
    per_component = [_finite(v) for v in np.abs(err).mean(axis=0) * scales] if n else \
        [None] * target.n_columns
    units = {g.report_unit for g in target.groups}
    key = f"mae_per_component_{units.pop()}" if len(units) == 1 else "mae_per_component"
    out[key] = per_component
    out["r_per_component"] = [_finite(v) for v in r]
    if target.vector:
        g = target.groups[0]
        vector = _vector_errors(y_true, y_pred, g.report_scale) if n else \
            {"magnitude": None, "angle": None}
        out[f"magnitude_error_{g.report_unit}"] = vector["magnitude"]
        out["angle_error_deg"] = vector["angle"]
    return out


def force_metrics(y_true, y_pred) -> dict:
    """:func:`target_metrics` for forces ``(n, 3)`` in newtons (keys: ``FORCE_METRIC_NAMES``)."""
    return target_metrics(y_true, y_pred, FORCE)


def metric_names(target: Target = FORCE) -> tuple[str, ...]:
    """Keys of :func:`target_metrics` for ``target``."""
    return tuple(target_metrics(np.zeros((2, target.n_columns)),
                                np.zeros((2, target.n_columns)), target))
