"""Truth-aware tuning of a Kalman force smoother and of its uncertainty band.

The innovation likelihood that :meth:`KalmanForceSmoother.fit
<hybridforce.estimators.KalmanForceSmoother.fit>` maximises models the estimates as the true
force plus *white* noise. A feature-based estimator's errors are not white along a
sequence: part of the error follows the deformation (a bias that persists for many frames),
so the likelihood trusts every measurement and the filtered std describes the measurement
process, not the distance to the true force. When sequences with ground truth are at hand
(a study's validation split), :meth:`KalmanForceSmoother.calibrate
<hybridforce.estimators.KalmanForceSmoother.calibrate>` fits, per force component ``k``:

1. the process noise ``q_k`` and measurement-noise scale ``r_k`` that minimise the
   filtered MAE against the truth, on a log grid, by the one-standard-error rule over
   sequences (the least smoothing within one standard error of the minimum:
   :func:`tune_noise_levels`); the MAE fixes
   their ratio, their common scale (the filter's own variance) is then the smallest whose
   ``±2 std`` band still covers ``coverage`` of the truth (:func:`scale_for_coverage`);
2. a model-error std ``σ_k`` added in quadrature to the smoother's std,
   ``std_out = sqrt(P_kk + σ_k²)``, the smallest that makes the ``±2 std_out`` band cover
   ``coverage`` (95.45 %) of the true forces (:func:`model_error_std_for_coverage`).

This module holds the pure numerical parts; the smoother owns the state.
"""

from __future__ import annotations

import numpy as np

from hybridforce.estimators.kalman_core import KalmanModel, run_filter

__all__ = ["filter_grid", "tune_noise_levels", "scale_for_coverage",
           "model_error_std_for_coverage", "PROCESS_NOISE_GRID", "MEASUREMENT_SCALE_GRID",
           "SCALE_GRID"]

#: Process-noise densities searched (N²/s³ constant velocity, N²/s random walk).
PROCESS_NOISE_GRID = np.logspace(-8, 2, 31)
#: Measurement-noise scales searched, relative to the scale at which the measurement
#: variance equals the raw estimates' mean squared error.
MEASUREMENT_SCALE_GRID = np.logspace(-3, 3, 13)
#: Common factors of ``(q, r)`` searched to narrow a band that covers more than asked.
SCALE_GRID = np.logspace(-6, 0, 61)


def filter_grid(z, var, dt, q, r, *, initial_force_var: float, initial_rate_var: float,
                constant_velocity: bool = True):
    """One component's causal Kalman filter, run for many ``(q, r)`` at once.

    The same model as :class:`~hybridforce.estimators.KalmanForceSmoother` (prior
    ``x = 0``, ``P = diag(initial_force_var, initial_rate_var)``), run by the core
    (:func:`~hybridforce.estimators.kalman_core.run_filter`) with one lane per noise
    level, so that a grid search costs one pass over the sequence.

    Parameters
    ----------
    z : ndarray of shape (n,)
        Measurements (N) of one sequence in time order; NaN is missing (predict only).
    var : ndarray of shape (n,)
        Their variances (N²) before scaling by ``r``.
    dt : ndarray of shape (n,)
        Time steps (s); ``dt[0]`` is ignored.
    q, r : ndarray of shape (m,)
        Process-noise densities and measurement-noise scales to run.
    initial_force_var, initial_rate_var : float
        Prior variances of the force (N²) and rate (N²/s²).
    constant_velocity : bool
        False: random-walk model (force state only).

    Returns
    -------
    means, variances : ndarray of shape (n, m)
        Filtered force (N) and its variance (N²) after each measurement.
    """
    q, r = np.broadcast_arrays(np.atleast_1d(np.asarray(q, float)),
                               np.atleast_1d(np.asarray(r, float)))
    model = KalmanModel(constant_velocity=constant_velocity,
                        initial_force_var=initial_force_var, initial_rate_var=initial_rate_var)
    run = run_filter(np.asarray(z, float)[:, None], np.asarray(var, float)[:, None],
                     np.asarray(dt, float), q, r, model)
    return run.mean, run.var


def tune_noise_levels(z, var, y_true, dts, *, initial_force_var: float,
                      initial_rate_var: float, constant_velocity: bool = True,
                      q_grid=PROCESS_NOISE_GRID, r_grid=MEASUREMENT_SCALE_GRID):
    """The ``(q, r)`` of the grid whose filtered forces are closest to the truth (MAE).

    With a few sequences the grid's minimum is itself noisy, and the heavily smoothing
    corners of the grid can win by chance (a filter that lags behind every later press).
    The one-standard-error rule of cross-validation guards against that: among the grid
    points whose MAE is within one standard error of the minimum (the spread of the
    per-sequence MAEs at the minimum, over √(number of sequences)), the one that smooths
    least — the largest ``q / r``, hence the largest Kalman gain — is returned.

    Parameters
    ----------
    z, var, y_true : list of ndarray of shape (n_s,)
        One component's measurements (N, NaN missing), variances (N²) and true forces
        (N, NaN unknown), one array per sequence in time order.
    dts : list of ndarray of shape (n_s,)
        Time steps (s) per sequence.
    initial_force_var, initial_rate_var, constant_velocity
        As :func:`filter_grid`.
    q_grid : ndarray of shape (a,)
        Process-noise densities to try.
    r_grid : ndarray of shape (b,)
        Measurement-noise scales to try, relative to ``mean((z - y)²) / mean(var)``.

    Returns
    -------
    q, r : float
        The best process noise and measurement-noise scale (absolute).
    mae : float
        Filtered MAE (N) at ``(q, r)``.
    """
    zc, vc, yc = (np.concatenate(a) for a in (z, var, y_true))
    both = np.isfinite(zc) & np.isfinite(yc)
    ratio = np.mean((zc[both] - yc[both]) ** 2) / np.mean(vc[both]) if both.any() else 1.0
    ratio = ratio if np.isfinite(ratio) and ratio > 0 else 1.0
    qq, rr = np.meshgrid(np.asarray(q_grid, float), ratio * np.asarray(r_grid, float),
                         indexing="ij")
    qq, rr = qq.ravel(), rr.ravel()
    abs_error, count, per_sequence = np.zeros(qq.size), 0, []
    for zs, vs, ys, dt in zip(z, var, y_true, dts):
        means, _ = filter_grid(zs, vs, dt, qq, rr, initial_force_var=initial_force_var,
                               initial_rate_var=initial_rate_var,
                               constant_velocity=constant_velocity)
        known = np.isfinite(ys)
        if not known.any():
            continue
        errors = np.abs(means[known] - ys[known, None])
        abs_error += errors.sum(axis=0)
        count += int(known.sum())
        per_sequence.append(errors.mean(axis=0))
    mae = abs_error / max(count, 1)
    best = int(np.argmin(mae))
    if len(per_sequence) > 1:
        spread = np.asarray(per_sequence)[:, best]
        limit = mae[best] + spread.std(ddof=1) / np.sqrt(len(spread))
        candidates = np.flatnonzero(mae <= limit)
        best = int(candidates[np.argmax(qq[candidates] / rr[candidates])])
    return float(qq[best]), float(rr[best]), float(mae[best])


def scale_for_coverage(z, var, y_true, dts, q: float, r: float, *, coverage: float = 0.9545,
                       n_sigma: float = 2.0, initial_force_var: float,
                       initial_rate_var: float, constant_velocity: bool = True,
                       scales=SCALE_GRID) -> float:
    """Smallest common factor ``c ≤ 1`` of ``(q, r)`` whose filter band still covers.

    Scaling ``q`` and ``r`` together leaves the Kalman gain, hence the filtered forces,
    unchanged once the prior is forgotten, and scales the filter's variance by ``c``. The
    MAE fixes only the ratio ``q / r``; where the band at ``c = 1`` covers more than
    ``coverage`` of the truth, the smallest ``c`` of ``scales`` that still covers it is
    returned (1 otherwise: a model-error std must widen the band instead).

    Parameters
    ----------
    z, var, y_true, dts
        As :func:`tune_noise_levels`.
    q, r : float
        The tuned noise levels.
    coverage, n_sigma : float
        Target share inside the ``±n_sigma std`` band.
    initial_force_var, initial_rate_var, constant_velocity
        As :func:`filter_grid`.
    scales : ndarray of shape (m,)
        Factors tried, in (0, 1].

    Returns
    -------
    float
    """
    scales = np.asarray(scales, dtype=float)
    inside, count = np.zeros(scales.size), 0
    for zs, vs, ys, dt in zip(z, var, y_true, dts):
        means, variances = filter_grid(zs, vs, dt, q * scales, r * scales,
                                       initial_force_var=initial_force_var,
                                       initial_rate_var=initial_rate_var,
                                       constant_velocity=constant_velocity)
        known = np.isfinite(ys)
        err = np.abs(means[known] - ys[known, None])
        inside += (err <= n_sigma * np.sqrt(variances[known])).sum(axis=0)
        count += int(known.sum())
    ok = inside / max(count, 1) >= coverage
    return float(scales[ok].min()) if ok.any() else 1.0


def model_error_std_for_coverage(err, std, coverage: float = 0.9545,
                                 n_sigma: float = 2.0) -> float:
    """Smallest ``σ ≥ 0`` with ``mean(|err| ≤ n_sigma sqrt(std² + σ²)) ≥ coverage``.

    Parameters
    ----------
    err : ndarray of shape (n,)
        Errors of the smoothed forces against the truth (N).
    std : ndarray of shape (n,)
        The smoother's std (N) for the same samples.
    coverage : float
        Target share of the errors inside the band, in (0, 1].
    n_sigma : float
        Half-width of the band in stds.

    Returns
    -------
    float
        ``σ`` (N), found by bisection to 1e-12 relative precision of the largest error.
    """
    err, std = np.abs(np.asarray(err, float)), np.asarray(std, float)

    def covered(sigma):
        return np.mean(err <= n_sigma * np.sqrt(std**2 + sigma**2))

    if err.size == 0 or covered(0.0) >= coverage:
        return 0.0
    lo, hi = 0.0, max(float(err.max()) / n_sigma, 1e-12)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if covered(mid) >= coverage else (mid, hi)
    return hi
