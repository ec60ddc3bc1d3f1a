"""Tune the live Kalman smoother and its uncertainty on held-out sequences with ground truth.

The innovation likelihood that :meth:`KalmanForceSmoother.fit` maximises models the raw
estimates as truth plus *white* noise. A feature-based estimator's errors are not white
along a sequence: part of the error follows the deformation (a bias that persists for
many frames), so the likelihood prefers to trust every measurement and the filtered
std describes the measurement process, not the distance to the true force. When held-out
sequences with ground truth are at hand (a study's validation split), two corrections are
fitted on them instead, per force component ``k``:

1. the process noise ``q_k`` and measurement-noise scale ``r_k`` of the causal filter
   (``R = r_k · std_k²`` with the estimator's std) that minimise the filtered MAE against
   the truth, on a log grid;
2. a model-error std ``σ_k`` added in quadrature to the filter's std,
   ``std_out = sqrt(P_kk + σ_k²)``, the smallest that makes the ``±2 std_out`` band cover
   ``coverage`` (95.45 %) of the true forces.

:class:`~hybridforce.stream.StreamEngine` takes ``model_error_std_N=σ``.
"""

from __future__ import annotations

import logging

import numpy as np

from hybridforce.errors import InputError

__all__ = ["calibrate_smoother", "SmootherCalibration"]

logger = logging.getLogger(__name__)

_Q_GRID = np.logspace(-7, 1, 25)       # N²/s³ (constant velocity)
_R_GRID = np.logspace(-2, 2, 9)


class SmootherCalibration:
    """The result of :func:`calibrate_smoother`.

    Attributes
    ----------
    smoother : KalmanForceSmoother
        With the tuned ``process_noise`` and ``measurement_noise_scale`` (per component).
    model_error_std_N : ndarray of shape (3,)
        ``σ`` to add in quadrature to the filtered std (N).
    mae_raw_mN, mae_filtered_mN : float
        On the calibration sequences.
    coverage_2sigma : float
        Of the corrected band on the calibration sequences.
    """

    def __init__(self, smoother, model_error_std_N, mae_raw_mN, mae_filtered_mN,
                 coverage_2sigma):
        self.smoother = smoother
        self.model_error_std_N = np.asarray(model_error_std_N, dtype=float)
        self.mae_raw_mN = float(mae_raw_mN)
        self.mae_filtered_mN = float(mae_filtered_mN)
        self.coverage_2sigma = float(coverage_2sigma)

    def as_dict(self) -> dict:
        """JSON-ready summary."""
        return {"process_noise": np.asarray(self.smoother.process_noise).tolist(),
                "measurement_noise_scale":
                    np.asarray(self.smoother.measurement_noise_scale).tolist(),
                "model_error_std_N": self.model_error_std_N.tolist(),
                "mae_raw_mN": self.mae_raw_mN, "mae_filtered_mN": self.mae_filtered_mN,
                "coverage_2sigma": self.coverage_2sigma}


def _filter_component(smoother_cls, params, z, var, t, groups, q, r):
    smoother = smoother_cls(**{**params, "process_noise": q, "measurement_noise_scale": r})
    mean, std = smoother.filter(z[:, None], var[:, None], t, groups)
    return mean[:, 0], std[:, 0]


def _extra_std_for_coverage(err, std, coverage) -> float:
    """Smallest σ ≥ 0 with mean(|err| ≤ 2 sqrt(std² + σ²)) ≥ coverage (bisection)."""
    def covered(sigma):
        return np.mean(np.abs(err) <= 2.0 * np.sqrt(std ** 2 + sigma ** 2))

    if covered(0.0) >= coverage:
        return 0.0
    lo, hi = 0.0, max(float(np.abs(err).max()), 1e-9)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if covered(mid) >= coverage else (mid, hi)
    return hi


def calibrate_smoother(y_pred, y_std, y_true, times_s, groups=None, *,
                       coverage: float = 0.9545, model: str = "constant_velocity",
                       **smoother_params) -> SmootherCalibration:
    """Fit the live smoother and a model-error std on sequences with ground truth.

    Parameters
    ----------
    y_pred : ndarray of shape (n, 3)
        Raw estimates (N) of the calibration sequences.
    y_std : ndarray of shape (n, 3) or None
        Their predictive std (N); None uses a constant (the raw error's std).
    y_true : ndarray of shape (n, 3)
        True forces (N).
    times_s : ndarray of shape (n,)
        Acquisition times (s).
    groups : ndarray of shape (n,), optional
        Sequence id of each sample (each is filtered on its own).
    coverage : float
        Target share of true forces inside the ±2σ band.
    model : str
        State model of :class:`~hybridforce.estimators.KalmanForceSmoother`.
    **smoother_params
        Other parameters of the smoother.

    Returns
    -------
    SmootherCalibration
    """
    from hybridforce.estimators import KalmanForceSmoother

    y_pred = np.asarray(y_pred, dtype=float)
    y_true = np.asarray(y_true, dtype=float)
    t = np.asarray(times_s, dtype=float)
    if y_pred.shape != y_true.shape or y_pred.ndim != 2 or y_pred.shape[1] != 3:
        raise InputError(f"calibration needs y_pred and y_true of shape (n, 3), got "
                         f"{y_pred.shape} and {y_true.shape}")
    if len(y_pred) < 10:
        raise InputError(f"calibration needs at least 10 samples with ground truth, got "
                         f"{len(y_pred)}")
    if y_std is None:
        y_std = np.broadcast_to((y_pred - y_true).std(axis=0) + 1e-6, y_pred.shape)
    var = np.maximum(np.asarray(y_std, dtype=float), 1e-6) ** 2
    params = {"model": model, **smoother_params}
    q_best, r_best, sigma = np.empty(3), np.empty(3), np.empty(3)
    mae_f, covered = np.empty(3), np.empty(3)
    for k in range(3):
        best = (np.inf, None, None)
        for q in _Q_GRID:
            for r in _R_GRID:
                mean, _ = _filter_component(KalmanForceSmoother, params, y_pred[:, k],
                                            var[:, k], t, groups, q, r)
                mae = float(np.abs(mean - y_true[:, k]).mean())
                if mae < best[0]:
                    best = (mae, q, r)
        mae_f[k], q_best[k], r_best[k] = best
        mean, std = _filter_component(KalmanForceSmoother, params, y_pred[:, k], var[:, k], t,
                                      groups, q_best[k], r_best[k])
        err = mean - y_true[:, k]
        sigma[k] = _extra_std_for_coverage(err, std, coverage)
        covered[k] = np.mean(np.abs(err) <= 2.0 * np.sqrt(std ** 2 + sigma[k] ** 2))
    smoother = KalmanForceSmoother(**{**params, "process_noise": q_best.tolist(),
                                      "measurement_noise_scale": r_best.tolist()})
    result = SmootherCalibration(smoother, sigma,
                                 mae_raw_mN=np.abs(y_pred - y_true).mean() * 1e3,
                                 mae_filtered_mN=mae_f.mean() * 1e3,
                                 coverage_2sigma=covered.mean())
    logger.info("smoother calibration: %s", result.as_dict())
    return result
