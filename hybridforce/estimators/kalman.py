"""Kalman filtering and Rauch–Tung–Striebel smoothing of force-estimate sequences.

Each force component ``f`` is a state with, in the ``"constant_velocity"`` model, its rate
``f'``, driven by continuous white noise acceleration of spectral density ``q`` (N²/s³):

    x = [f_1..f_d, f'_1..f'_d]
    F(dt) = [[I, dt I], [0, I]]
    Q(dt) = q * [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]

or, in the ``"random_walk"`` model, ``x = f``, ``F = I``, ``Q(dt) = q dt I`` (q in N²/s).
``F`` and ``Q`` are rebuilt from the time stamps for every step, so frames may arrive
irregularly or be missing. A measurement ``z`` (N) is the estimator's force, ``H = [I, 0]``,
with its own noise ``R = r * diag(var)``: the per-sample variance (e.g. the square of the
Gaussian process's predictive std), scaled by ``r``. The filter runs on
:class:`filterpy.kalman.KalmanFilter`; the offline smoother is filterpy's ``rts_smoother``.

``fit`` chooses ``q`` and ``r`` per component by maximising the innovation log likelihood
of training sequences,

    log L = -1/2 sum_k [ log(2 pi S_k) + nu_k^2 / S_k ],  nu_k = z_k - H x_k|k-1,
    S_k = H P_k|k-1 H^T + R_k,

(the components decouple because ``F``, ``Q`` and ``R`` are block-diagonal per component).
That likelihood models the estimates as truth plus *white* noise. When sequences with ground
truth are at hand, ``calibrate`` fits ``q`` and ``r`` by the filtered error against the
truth instead and adds a model-error std ``sigma`` (the estimator's slowly varying error,
which no filter removes) in quadrature to every std the smoother returns,

    std = sqrt(P_ff + sigma^2),

with ``sigma`` the smallest that makes the ±2 std band cover 95.45 % of the true forces
(:mod:`hybridforce.estimators.kalman_calibration`).
"""

from __future__ import annotations

import logging
from numbers import Real

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import minimize
from sklearn.base import BaseEstimator, TransformerMixin, _fit_context
from sklearn.utils._param_validation import Interval, StrOptions
from sklearn.utils.validation import check_array, validate_data

from hybridforce.errors import InputError
from hybridforce.estimators.kalman_calibration import (
    model_error_std_for_coverage,
    scale_for_coverage,
    tune_noise_levels,
)

__all__ = ["KalmanForceSmoother", "transition_matrix", "process_noise_matrix"]

logger = logging.getLogger(__name__)

# The fit searches q within 1e+-10 and r within 1e+-6 of their starting values.
_LOG_RANGE_Q = 10 * np.log(10.0)
_LOG_RANGE_R = 6 * np.log(10.0)


def transition_matrix(dt: float, n_components: int, model: str = "constant_velocity"):
    """State transition ``F(dt)`` of the force model.

    Parameters
    ----------
    dt : float
        Time step (s), ``>= 0``.
    n_components : int
        Force components ``d`` (3 for Fx, Fy, Fz).
    model : {"constant_velocity", "random_walk"}

    Returns
    -------
    F : ndarray of shape (2d, 2d) or (d, d)
    """
    d = n_components
    if model == "random_walk":
        return np.eye(d)
    F = np.eye(2 * d)
    F[:d, d:] = dt * np.eye(d)          # f <- f + dt f'
    return F


def process_noise_matrix(dt: float, q, model: str = "constant_velocity"):
    """Process noise ``Q(dt)`` of continuous white noise acceleration (or force, random walk).

    Parameters
    ----------
    dt : float
        Time step (s).
    q : array-like of shape (d,)
        Spectral density per component: N²/s³ (constant velocity) or N²/s (random walk).
    model : {"constant_velocity", "random_walk"}

    Returns
    -------
    Q : ndarray of shape (2d, 2d) or (d, d)
    """
    q = np.diag(np.asarray(q, dtype=float))
    if model == "random_walk":
        return dt * q                    # Q = q dt
    return np.block([[dt**3 / 3 * q, dt**2 / 2 * q],
                     [dt**2 / 2 * q, dt * q]])


def _innovation_log_likelihood(z, var, dt, q, r, p0_force, p0_rate, constant_velocity):
    """Innovation log likelihood of one component's sequence (scalar filter, pure Python).

    ``z`` may hold NaN for missing measurements; ``dt[0]`` is ignored.
    """
    x0 = x1 = 0.0
    P00, P01, P11 = p0_force, 0.0, p0_rate
    total = 0.0
    log2pi = np.log(2.0 * np.pi)
    for k in range(len(z)):
        h = dt[k] if k else 0.0
        # predict: x = F x, P = F P F^T + Q
        if constant_velocity:
            x0 += h * x1
            P00 += 2 * h * P01 + h * h * P11 + q * h**3 / 3
            P01 += h * P11 + q * h * h / 2
            P11 += q * h
        else:
            P00 += q * h
        zk = z[k]
        if zk != zk:                      # NaN: missing, predict only
            continue
        Rk = r * var[k]
        S = P00 + Rk                      # S = H P H^T + R
        if not S > 0.0:
            return -np.inf
        nu = zk - x0                      # nu = z - H x
        total -= 0.5 * (log2pi + np.log(S) + nu * nu / S)
        K0, K1 = P00 / S, P01 / S         # K = P H^T S^-1
        x0 += K0 * nu                     # x = x + K nu
        x1 += K1 * nu
        # P = (I - K H) P, in forms without cancellation: P00 R / S, P01 R / S, P11 - K1 P01
        P00, P01, P11 = P00 * Rk / S, P01 * Rk / S, max(P11 - K1 * P01, 0.0)
    return total


class KalmanForceSmoother(TransformerMixin, BaseEstimator):
    """Kalman filter / RTS smoother for force sequences, with fitted process noise.

    Its scikit-learn face is a transformer: ``fit(Z, ts=, groups=, Rs=)`` learns the noise
    levels from training sequences of force estimates ``Z`` (n, d) by the innovation
    likelihood; ``calibrate(Z, y_true, ...)`` learns them, and a model-error std, from
    sequences with ground truth (use it when the truth is known: the estimators' errors are
    autocorrelated and the likelihood's band is then far too narrow). ``transform`` returns
    the filtered (``causal=True``) or smoothed force means. ``filter`` and ``smooth`` also
    return the std; ``step`` runs it live, one frame at a time. Every std (or covariance)
    they return includes ``model_error_std_`` in quadrature. It works unfitted, with the
    noise levels given as parameters (hence the ``requires_fit=False`` tag).

    Parameters
    ----------
    model : {"constant_velocity", "random_walk"}, default="constant_velocity"
        State = force and rate per component, or force only.
    process_noise : float or array-like of shape (d,), default=0.01
        ``q``: white-acceleration spectral density (N²/s³), or random-walk diffusion (N²/s).
    measurement_noise : float or array-like of shape (d,), default=1e-4
        Measurement variance (N²) used when no per-sample ``Rs`` are given (1e-4 N² is a
        10 mN std).
    measurement_noise_scale : float or array-like of shape (d,), default=1.0
        ``r``: multiplies the measurement variance (per-sample ``Rs`` or ``measurement_noise``).
    initial_force_std : float, default=1.0
        Prior std of the force at the start of a sequence (N), around 0.
    initial_rate_std : float, default=1.0
        Prior std of the force rate (N/s), constant-velocity model only.
    fit_measurement_scale : bool, default=True
        Fit ``r`` along with ``q``; otherwise keep ``measurement_noise_scale``.
    causal : bool, default=True
        ``transform`` returns the filtered means (causal, as live); False: RTS-smoothed.

    Attributes
    ----------
    process_noise_ : ndarray of shape (d,)
        Fitted ``q`` per component.
    measurement_noise_scale_ : ndarray of shape (d,)
        Fitted ``r`` per component.
    log_likelihood_ : ndarray of shape (d,)
        Innovation log likelihood of the training sequences at the fitted values.
    model_error_std_ : ndarray of shape (d,)
        Std (N) of the estimator's error that the filter cannot remove, added in quadrature
        to the returned std: ``std = sqrt(P_ff + model_error_std_**2)``. Fitted by
        :meth:`calibrate`; zero after :meth:`fit` (white errors) and when unfitted.
    calibration_ : dict
        After :meth:`calibrate`: ``n_samples``, ``coverage_target``, ``mae_raw_mN``,
        ``mae_mN`` (of the smoother's output) and ``coverage_2sigma`` (of its ±2 std band)
        on the calibration sequences.
    n_features_in_ : int
        Force components ``d``.
    """

    _parameter_constraints: dict = {
        "model": [StrOptions({"constant_velocity", "random_walk"})],
        "process_noise": [Interval(Real, 0, None, closed="neither"), "array-like"],
        "measurement_noise": [Interval(Real, 0, None, closed="neither"), "array-like"],
        "measurement_noise_scale": [Interval(Real, 0, None, closed="neither"), "array-like"],
        "initial_force_std": [Interval(Real, 0, None, closed="neither")],
        "initial_rate_std": [Interval(Real, 0, None, closed="neither")],
        "fit_measurement_scale": ["boolean"],
        "causal": ["boolean"],
    }

    def __init__(self, model="constant_velocity", process_noise=0.01, measurement_noise=1e-4,
                 measurement_noise_scale=1.0, initial_force_std=1.0, initial_rate_std=1.0,
                 fit_measurement_scale=True, causal=True):
        self.model = model
        self.process_noise = process_noise
        self.measurement_noise = measurement_noise
        self.measurement_noise_scale = measurement_noise_scale
        self.initial_force_std = initial_force_std
        self.initial_rate_std = initial_rate_std
        self.fit_measurement_scale = fit_measurement_scale
        self.causal = causal

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.requires_fit = False
        tags.input_tags.allow_nan = True          # NaN row = missing measurement
        tags.transformer_tags.preserves_dtype = ["float64"]
        return tags

    # --- parameters ----------------------------------------------------------------------
    def _per_component(self, value, d, name):
        value = np.broadcast_to(np.asarray(value, dtype=float), (d,)) if np.ndim(value) == 0 \
            else np.asarray(value, dtype=float)
        if value.shape != (d,) or not np.all(np.isfinite(value)) or np.any(value <= 0):
            raise InputError(f"KalmanForceSmoother: {name} must be one positive number or "
                             f"{d} (one per force component), got {value.tolist()}")
        return value.copy()

    def _noise_levels(self, d):
        """``(q, r)`` per component: fitted values when fitted, else the parameters."""
        if hasattr(self, "process_noise_"):
            return self.process_noise_, self.measurement_noise_scale_
        return (self._per_component(self.process_noise, d, "process_noise"),
                self._per_component(self.measurement_noise_scale, d, "measurement_noise_scale"))

    def _model_error_var(self, d):
        """``model_error_std_ ** 2`` (N²) per component; zero when not calibrated."""
        sigma = getattr(self, "model_error_std_", None)
        return np.zeros(d) if sigma is None else np.asarray(sigma, dtype=float) ** 2

    @property
    def _constant_velocity(self):
        return self.model == "constant_velocity"

    def _new_filter(self, d):
        """A filterpy filter at the prior: ``x = 0``, ``P = diag(force var, rate var)``."""
        dim_x = 2 * d if self._constant_velocity else d
        kf = KalmanFilter(dim_x=dim_x, dim_z=d)
        kf.x = np.zeros((dim_x, 1))
        p0 = np.full(dim_x, self.initial_rate_std**2)
        p0[:d] = self.initial_force_std**2
        kf.P = np.diag(p0)
        kf.H = np.eye(d, dim_x)             # z = H x: the force part of the state
        return kf

    # --- input checking ------------------------------------------------------------------
    def _check_sequences(self, Z, Rs, ts, groups, *, reset=False):
        if reset:
            Z = validate_data(self, Z, dtype=np.float64, ensure_all_finite="allow-nan")
        elif hasattr(self, "n_features_in_"):
            Z = validate_data(self, Z, reset=False, dtype=np.float64,
                              ensure_all_finite="allow-nan")
        else:
            Z = check_array(Z, dtype=np.float64, ensure_all_finite="allow-nan")
        n, d = Z.shape
        if Rs is None:
            R = np.broadcast_to(
                self._per_component(self.measurement_noise, d, "measurement_noise"), (n, d))
        else:
            R = np.asarray(Rs, dtype=float)
            R = np.broadcast_to(R, (n, d)) if R.ndim < 2 else R
            if R.shape != (n, d):
                raise InputError(f"KalmanForceSmoother: Rs has shape {R.shape}, expected "
                                 f"({n}, {d}) measurement variances (N^2), one per component")
            if not np.all(R[~np.isnan(Z).any(axis=1)] > 0):
                raise InputError("KalmanForceSmoother: Rs must be positive variances (N^2) "
                                 "for every measurement that is present")
        if ts is None:
            t = np.arange(n, dtype=float)
        else:
            t = np.asarray(ts, dtype=float).ravel()
            if t.shape != (n,) or not np.all(np.isfinite(t)):
                raise InputError(f"KalmanForceSmoother: ts must hold {n} finite time stamps "
                                 f"(s), got shape {np.shape(ts)}")
        if groups is None:
            sequences = [np.argsort(t, kind="stable")]
        else:
            g = np.asarray(groups).ravel()
            if g.shape != (n,):
                raise InputError(f"KalmanForceSmoother: groups must hold {n} sequence labels, "
                                 f"got shape {np.shape(groups)}")
            sequences = []
            for label in dict.fromkeys(g.tolist()):       # in order of first appearance
                idx = np.flatnonzero(g == label)
                sequences.append(idx[np.argsort(t[idx], kind="stable")])
        return Z, R, t, sequences

    # --- fitting -------------------------------------------------------------------------
    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y=None, *, Rs=None, ts=None, groups=None):
        """Fit ``q`` (and ``r``) per component by maximising the innovation likelihood.

        Parameters
        ----------
        X : array-like of shape (n_samples, d)
            Force estimates ``z`` (N) of one or more training sequences; NaN rows are missing.
        y : ignored
            The innovation likelihood needs only the measurements.
        Rs : array-like of shape (n_samples, d), default=None
            Per-sample measurement variances (N²), e.g. a GP's ``std ** 2``.
        ts : array-like of shape (n_samples,), default=None
            Time stamps (s); default one second apart.
        groups : array-like of shape (n_samples,), default=None
            Sequence label per sample; each sequence is filtered on its own, in time order.

        Returns
        -------
        self
        """
        Z, R, t, sequences = self._check_sequences(X, Rs, ts, groups, reset=True)
        d = Z.shape[1]
        q0 = self._per_component(self.process_noise, d, "process_noise")
        r0 = self._per_component(self.measurement_noise_scale, d, "measurement_noise_scale")
        pieces = self._pieces(Z, R, t, sequences)
        q_fit, r_fit, ll_fit = np.empty(d), np.empty(d), np.empty(d)
        for j in range(d):

            def negative_log_likelihood(log_params, j=j):
                q = np.exp(log_params[0])
                r = np.exp(log_params[1]) if self.fit_measurement_scale else r0[j]
                value = -self._log_likelihood(pieces, j, q, r)
                return value if np.isfinite(value) else 1e300

            start = np.log([q0[j], r0[j]])[: 2 if self.fit_measurement_scale else 1]
            bounds = [(start[0] - _LOG_RANGE_Q, start[0] + _LOG_RANGE_Q),
                      (start[-1] - _LOG_RANGE_R, start[-1] + _LOG_RANGE_R)][: len(start)]
            # log q and log r: smooth, low-dimensional; finite-difference gradients suffice
            result = minimize(negative_log_likelihood, start, method="L-BFGS-B",
                              bounds=bounds)
            q_fit[j] = np.exp(result.x[0])
            r_fit[j] = np.exp(result.x[1]) if self.fit_measurement_scale else r0[j]
            ll_fit[j] = -result.fun
        self.process_noise_, self.measurement_noise_scale_ = q_fit, r_fit
        self.log_likelihood_ = ll_fit
        self.model_error_std_ = np.zeros(d)
        self.__dict__.pop("calibration_", None)
        logger.debug("Kalman fit: q %s, r %s, log L %s", q_fit, r_fit, ll_fit)
        return self

    @staticmethod
    def _pieces(Z, R, t, sequences):
        """Per sequence (time order): measurements with NaN for missing rows, R, dt."""
        missing = np.isnan(Z).any(axis=1)
        return [(np.where(missing[idx, None], np.nan, Z[idx]), R[idx],
                 np.diff(t[idx], prepend=t[idx[0]])) for idx in sequences]

    def _log_likelihood(self, pieces, j, q, r):
        """Innovation log likelihood of component ``j`` over all sequences."""
        return sum(_innovation_log_likelihood(
            z[:, j].tolist(), v[:, j].tolist(), dt.tolist(), q, r,
            self.initial_force_std**2, self.initial_rate_std**2, self._constant_velocity)
            for z, v, dt in pieces)

    @_fit_context(prefer_skip_nested_validation=True)
    def calibrate(self, zs, y_true, *, Rs=None, ts=None, groups=None, coverage=0.9545):
        """Fit the noise levels and the model-error std on sequences with ground truth.

        Per component, ``q`` and ``r`` are chosen on a log grid to minimise the MAE of the
        causal filter against ``y_true`` and then scaled down together while the filter's
        ±2 std band still covers ``coverage`` of the truth (the gain, hence the forces, stay
        the same); then ``model_error_std_`` is the smallest std that,
        added in quadrature to the std of the smoother's output (the filter, or the RTS
        smoother when ``causal=False``), makes the ±2 std band hold ``coverage`` of the true
        forces. Use it instead of :meth:`fit` whenever the truth is known: it does not
        assume white estimation errors
        (:mod:`~hybridforce.estimators.kalman_calibration`).

        Parameters
        ----------
        zs : array-like of shape (n_samples, d)
            Force estimates (N) on data the estimator was not fitted on; NaN rows missing.
        y_true : array-like of shape (n_samples, d)
            True forces (N); NaN where unknown (not scored).
        Rs : array-like of shape (n_samples, d), default=None
            Per-sample measurement variances (N²), e.g. a GP's ``std ** 2``; default
            ``measurement_noise`` (``r`` absorbs the scale either way).
        ts : array-like of shape (n_samples,), default=None
            Time stamps (s); default one second apart.
        groups : array-like of shape (n_samples,), default=None
            Sequence label per sample; each sequence is filtered on its own, in time order.
        coverage : float, default=0.9545
            Target share of true forces inside the ±2 std band, in (0, 1].

        Returns
        -------
        self
        """
        Z, R, t, sequences = self._check_sequences(zs, Rs, ts, groups, reset=True)
        n, d = Z.shape
        y = np.asarray(y_true, dtype=float)
        if y.shape != (n, d):
            raise InputError(f"KalmanForceSmoother.calibrate: y_true has shape {y.shape}, "
                             f"expected ({n}, {d}) true forces (N) like the estimates")
        if not 0.0 < coverage <= 1.0:
            raise InputError(f"KalmanForceSmoother.calibrate: coverage must be in (0, 1], "
                             f"got {coverage}")
        scored = np.isfinite(y).all(axis=1) & ~np.isnan(Z).any(axis=1)
        if scored.sum() < 10:
            raise InputError(f"KalmanForceSmoother.calibrate needs at least 10 estimates with "
                             f"ground truth, got {int(scored.sum())}")
        pieces = self._pieces(Z, R, t, sequences)
        truth = [y[idx] for idx in sequences]
        q_fit, r_fit, ll_fit = np.empty(d), np.empty(d), np.empty(d)
        for j in range(d):
            q_fit[j], r_fit[j], _ = tune_noise_levels(
                [z[:, j] for z, _, _ in pieces], [v[:, j] for _, v, _ in pieces],
                [f[:, j] for f in truth], [dt for _, _, dt in pieces],
                initial_force_var=self.initial_force_std**2,
                initial_rate_var=self.initial_rate_std**2,
                constant_velocity=self._constant_velocity)
            scale = scale_for_coverage(
                [z[:, j] for z, _, _ in pieces], [v[:, j] for _, v, _ in pieces],
                [f[:, j] for f in truth], [dt for _, _, dt in pieces], q_fit[j], r_fit[j],
                coverage=coverage, initial_force_var=self.initial_force_std**2,
                initial_rate_var=self.initial_rate_std**2,
                constant_velocity=self._constant_velocity)
            q_fit[j], r_fit[j] = scale * q_fit[j], scale * r_fit[j]
            ll_fit[j] = self._log_likelihood(pieces, j, q_fit[j], r_fit[j])
        self.process_noise_, self.measurement_noise_scale_ = q_fit, r_fit
        self.log_likelihood_ = ll_fit
        self.model_error_std_ = np.zeros(d)
        mean, std = self._run(Z, R, t, groups, smooth=not self.causal, return_cov=False)
        known = np.isfinite(y)
        err = mean - y
        sigma = np.array([model_error_std_for_coverage(err[known[:, j], j],
                                                       std[known[:, j], j], coverage)
                          for j in range(d)])
        self.model_error_std_ = sigma
        band = 2.0 * np.sqrt(std**2 + sigma**2)
        self.calibration_ = {
            "n_samples": int(scored.sum()),
            "coverage_target": float(coverage),
            "mae_raw_mN": float(np.abs(Z[scored] - y[scored]).mean() * 1e3),
            "mae_mN": float(np.abs(err[known]).mean() * 1e3),
            "coverage_2sigma": float(np.mean(np.abs(err[known]) <= band[known])),
        }
        logger.info("Kalman calibration: q %s, r %s, model error std %s N; %s", q_fit, r_fit,
                    sigma, self.calibration_)
        return self

    # --- batch filtering -----------------------------------------------------------------
    def _run(self, Z, Rs, ts, groups, *, smooth, return_cov):
        Z, R, t, sequences = self._check_sequences(Z, Rs, ts, groups)
        n, d = Z.shape
        q, r = self._noise_levels(d)
        means, covs = np.empty((n, d)), np.empty((n, d, d))
        for idx in sequences:
            kf = self._new_filter(d)
            xs, Ps, Fs, Qs = [], [], [], []
            previous = t[idx[0]]
            for i in idx:
                dt = t[i] - previous
                previous = t[i]
                F = transition_matrix(dt, d, self.model)
                Q = process_noise_matrix(dt, q, self.model)
                kf.predict(F=F, Q=Q)                    # x = F x;  P = F P F^T + Q
                z = None if np.isnan(Z[i]).any() else Z[i]
                kf.update(z, R=np.diag(r * R[i]))       # x = x + K (z - H x); P = (I-KH)P..
                xs.append(kf.x.copy())
                Ps.append(kf.P.copy())
                Fs.append(F)
                Qs.append(Q)
            xs, Ps = np.asarray(xs), np.asarray(Ps)
            if smooth and len(idx) > 1:
                xs, Ps, _, _ = kf.rts_smoother(xs, Ps, Fs=np.asarray(Fs), Qs=np.asarray(Qs))
            means[idx] = xs[:, :d, 0]
            covs[idx] = Ps[:, :d, :d]
        covs += np.diag(self._model_error_var(d))      # sqrt(P + sigma^2) on the diagonal
        if return_cov:
            return means, covs
        return means, np.sqrt(np.diagonal(covs, axis1=1, axis2=2))

    def filter(self, zs, Rs=None, ts=None, groups=None, *, return_cov=False):
        """Causal Kalman filter over one or more sequences.

        Parameters
        ----------
        zs : array-like of shape (n_samples, d)
            Force estimates (N); rows with NaN are missing (predict only).
        Rs : array-like of shape (n_samples, d), default=None
            Measurement variances (N²), e.g. a GP's ``std ** 2``; default ``measurement_noise``.
        ts : array-like of shape (n_samples,), default=None
            Time stamps (s); default one second apart.
        groups : array-like of shape (n_samples,), default=None
            Sequence labels.
        return_cov : bool, default=False
            Return the force covariance (n, d, d) instead of the std.

        Returns
        -------
        means : ndarray of shape (n_samples, d)
            Filtered forces (N), in the rows' original order.
        std : ndarray of shape (n_samples, d), or covs of shape (n_samples, d, d)
            The filter's std (N), with ``model_error_std_`` added in quadrature (its square
            on the covariance's diagonal).
        """
        return self._run(zs, Rs, ts, groups, smooth=False, return_cov=return_cov)

    def smooth(self, zs, Rs=None, ts=None, groups=None, *, return_cov=False):
        """Offline Rauch–Tung–Striebel smoother; arguments and returns as :meth:`filter`."""
        return self._run(zs, Rs, ts, groups, smooth=True, return_cov=return_cov)

    def transform(self, X, *, Rs=None, ts=None, groups=None):
        """Filtered (``causal=True``) or smoothed force means, shape (n_samples, d)."""
        run = self.filter if self.causal else self.smooth
        return run(X, Rs=Rs, ts=ts, groups=groups)[0]

    def fit_transform(self, X, y=None, *, Rs=None, ts=None, groups=None):
        """Fit, then transform the same sequences (time stamps and groups passed to both)."""
        return self.fit(X, y, Rs=Rs, ts=ts, groups=groups).transform(X, Rs=Rs, ts=ts,
                                                                       groups=groups)

    # --- streaming -----------------------------------------------------------------------
    def step(self, z, R=None, t=None):
        """Advance the live filter by one frame.

        Parameters
        ----------
        z : array-like of shape (d,) or None
            Force estimate (N); None (or NaN) for a missing or rejected volume: the state is
            only predicted and its covariance widens.
        R : array-like of shape (d,), default=None
            Measurement variance (N²), e.g. the GP's ``std ** 2``; default ``measurement_noise``.
        t : float, default=None
            Time stamp (s); default one second after the previous frame.

        Returns
        -------
        mean, std : ndarray of shape (d,)
            Filtered force (N) and its std (N) at time ``t``, ``model_error_std_`` included
            in quadrature.
        """
        state = getattr(self, "_stream", None)
        if z is not None:
            z = np.asarray(z, dtype=float).ravel()
            if np.isnan(z).any():
                z = None
        if state is None:
            d = (len(z) if z is not None else getattr(self, "n_features_in_", None))
            if d is None:
                raise InputError("KalmanForceSmoother.step: the first frame of a stream needs a "
                                 "measurement (or a fitted smoother) to know its components")
            q, r = self._noise_levels(d)
            state = self._stream = {"kf": self._new_filter(d), "t": None, "d": d, "q": q, "r": r}
        d = state["d"]
        if z is not None and z.shape != (d,):
            raise InputError(f"KalmanForceSmoother.step: z has {z.size} components, the stream "
                             f"has {d}")
        previous = state["t"]
        t = (0.0 if previous is None else previous + 1.0) if t is None else float(t)
        if previous is not None and t < previous:
            raise InputError(f"KalmanForceSmoother.step: time stamp {t} s is before the previous "
                             f"frame's {previous} s")
        dt = 0.0 if previous is None else t - previous
        kf = state["kf"]
        kf.predict(F=transition_matrix(dt, d, self.model),
                   Q=process_noise_matrix(dt, state["q"], self.model))
        if z is not None:
            variance = (self._per_component(self.measurement_noise, d, "measurement_noise")
                        if R is None else self._per_component(R, d, "R"))
            kf.update(z, R=np.diag(state["r"] * variance))
        else:
            kf.update(None)
        state["t"] = t
        return kf.x[:d, 0].copy(), np.sqrt(np.diag(kf.P)[:d] + self._model_error_var(d))

    def forecast(self, h):
        """Force predicted ``h`` seconds after the last :meth:`step`, to hide latency.

        Returns
        -------
        mean, std : ndarray of shape (d,)
            Predicted force (N) and its std (N), ``model_error_std_`` included.
        """
        state = getattr(self, "_stream", None)
        if state is None or state["t"] is None:
            raise InputError("KalmanForceSmoother.forecast: no frame streamed yet; call step()")
        if not h >= 0:
            raise InputError(f"KalmanForceSmoother.forecast: h must be >= 0 seconds, got {h}")
        d, kf = state["d"], state["kf"]
        F = transition_matrix(h, d, self.model)
        x = F @ kf.x                                                        # x = F x
        P = F @ kf.P @ F.T + process_noise_matrix(h, state["q"], self.model)  # F P F^T + Q
        return x[:d, 0], np.sqrt(np.diag(P)[:d] + self._model_error_var(d))

    def reset(self):
        """Forget the live stream (the next :meth:`step` starts a new sequence)."""
        self.__dict__.pop("_stream", None)
        return self

    # --- persistence (hybridforce.estimators.persistence) ---------------------------------
    def _get_state(self):
        params = self.get_params(deep=False)
        for key in ("process_noise", "measurement_noise", "measurement_noise_scale"):
            params[key] = np.asarray(params[key], dtype=float).tolist()
        config = {"params": params,
                  "n_features_in": getattr(self, "n_features_in_", None),
                  "calibration": getattr(self, "calibration_", None)}
        arrays = {}
        if hasattr(self, "process_noise_"):
            arrays = {"process_noise": self.process_noise_,
                      "measurement_noise_scale": self.measurement_noise_scale_,
                      "log_likelihood": self.log_likelihood_,
                      "model_error_std": self._model_error_var(len(self.process_noise_))
                      ** 0.5}
        return config, arrays

    @classmethod
    def _from_state(cls, config, arrays):
        est = cls(**config["params"])
        if config.get("n_features_in") is not None:
            est.n_features_in_ = int(config["n_features_in"])
        if arrays:
            est.process_noise_ = arrays["process_noise"]
            est.measurement_noise_scale_ = arrays["measurement_noise_scale"]
            est.log_likelihood_ = arrays["log_likelihood"]
            # folders saved before the calibration existed: white errors, no model error
            est.model_error_std_ = arrays.get("model_error_std",
                                              np.zeros(len(est.process_noise_)))
        if config.get("calibration") is not None:
            est.calibration_ = dict(config["calibration"])
        return est
