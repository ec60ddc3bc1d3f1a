"""Force-estimation metrics of the founding paper and its 4D follow-up.

All functions take forces in newtons, arrays of shape ``(n, 3)`` ordered (Fx, Fy, Fz), and
report errors in millinewtons (the unit of the paper's tables).
"""

from __future__ import annotations

import numpy as np

__all__ = ["per_sample_mae", "force_metrics", "METRIC_NAMES"]

#: Keys of the dictionary returned by :func:`force_metrics`.
METRIC_NAMES = (
    "n", "mae_mN", "mae_std_mN", "acc", "rmae", "r2", "mae_per_component_mN",
    "r_per_component", "magnitude_error_mN", "angle_error_deg", "rmse_mN",
)


def _check(y_true, y_pred):
    y_true = np.asarray(y_true, dtype=np.float64)
    y_pred = np.asarray(y_pred, dtype=np.float64)
    if y_true.ndim != 2 or y_true.shape[1] != 3 or y_true.shape != y_pred.shape:
        raise ValueError(f"forces must both have shape (n, 3); got {y_true.shape} and "
                         f"{y_pred.shape}")
    return y_true, y_pred


def per_sample_mae(y_true, y_pred) -> np.ndarray:
    """Mean over Fx, Fy, Fz of |F − F̂| per sample.

    Returns
    -------
    ndarray of shape (n,)
        In millinewtons.
    """
    y_true, y_pred = _check(y_true, y_pred)
    return np.abs(y_true - y_pred).mean(axis=1) * 1e3


def _pearson(a, b):
    a = a - a.mean()
    b = b - b.mean()
    denom = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denom) if denom > 0 else float("nan")


def force_metrics(y_true, y_pred) -> dict:
    """Every metric of ARCHITECTURE.md for one set of predictions.

    Parameters
    ----------
    y_true, y_pred : array-like of shape (n, 3)
        True and estimated forces in newtons.

    Returns
    -------
    dict
        ``mae_mN`` / ``mae_std_mN``: mean and std of the per-sample MAE (mN); ``acc``: mean
        Pearson r over the components; ``rmae``: MAE / std of the target (mean over
        components); ``r2``: coefficient of determination, averaged over components;
        ``mae_per_component_mN`` and ``r_per_component``: lists of three; ``magnitude_error_mN``:
        mean | |F| − |F̂| |; ``angle_error_deg``: mean angle between F and F̂ over samples with
        |F| > 5 mN; ``rmse_mN``; ``n``.
    """
    y_true, y_pred = _check(y_true, y_pred)
    n = len(y_true)
    err = y_pred - y_true
    sample_mae = np.abs(err).mean(axis=1) * 1e3
    comp_mae = np.abs(err).mean(axis=0) * 1e3
    std = y_true.std(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rmae = np.where(std > 0, np.abs(err).mean(axis=0) / std, np.nan)
        ss_res = (err ** 2).sum(axis=0)
        ss_tot = ((y_true - y_true.mean(axis=0)) ** 2).sum(axis=0)
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / ss_tot, np.nan)
    r = [_pearson(y_true[:, k], y_pred[:, k]) if n > 1 else float("nan") for k in range(3)]
    mag_t = np.linalg.norm(y_true, axis=1)
    mag_p = np.linalg.norm(y_pred, axis=1)
    ok = (mag_t > 5e-3) & (mag_p > 0)
    if ok.any():
        cos = (y_true[ok] * y_pred[ok]).sum(axis=1) / (mag_t[ok] * mag_p[ok])
        angle = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).mean())
    else:
        angle = float("nan")

    def _f(x):
        return float(x) if np.isfinite(x) else None

    return {
        "n": int(n),
        "mae_mN": _f(sample_mae.mean()) if n else None,
        "mae_std_mN": _f(sample_mae.std()) if n else None,
        "acc": _f(np.nanmean(r)) if np.isfinite(r).any() else None,
        "rmae": _f(np.nanmean(rmae)) if np.isfinite(rmae).any() else None,
        "r2": _f(np.nanmean(r2)) if np.isfinite(r2).any() else None,
        "mae_per_component_mN": [_f(v) for v in comp_mae],
        "r_per_component": [_f(v) for v in r],
        "magnitude_error_mN": _f(np.abs(mag_t - mag_p).mean() * 1e3) if n else None,
        "angle_error_deg": _f(angle),
        "rmse_mN": _f(np.sqrt((err ** 2).mean()) * 1e3) if n else None,
    }
