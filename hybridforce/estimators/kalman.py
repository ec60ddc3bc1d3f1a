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
Gaussian process's predictive std), scaled by ``r``. Every filter here — batch, RTS smoother,
likelihood, calibration grid and the live filter (:meth:`KalmanForceSmoother.live`) — runs
on the one vectorised core :mod:`hybridforce.estimators.kalman_core` (the components
decouple); filterpy's ``KalmanFilter`` and ``rts_smoother`` are the reference it is tested
against.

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
from hybridforce.estimators.kalman_core import (
    KalmanModel,
    LiveFilter,
    rts_smooth,
    run_filter,
)
from hybridforce.metrics import coverage as interval_coverage
from hybridforce.metrics import mean_absolute_error

__all__ = ["KalmanForceSmoother"]

logger = logging.getLogger(__name__)

# The fit searches q within 1e+-10 and r within 1e+-6 of their starting values.
_LOG_RANGE_Q = 10 * np.log(10.0)
_LOG_RANGE_R = 6 * np.log(10.0)
# Forward-difference step of the likelihood gradient, in log q and log r.
_FD_STEP = 1e-8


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

    def _kalman_model(self) -> KalmanModel:
        return KalmanModel(constant_velocity=self._constant_velocity,
                           initial_force_var=float(self.initial_force_std) ** 2,
                           initial_rate_var=float(self.initial_rate_std) ** 2)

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
        series = self._series(Z, R, t, sequences)
        q_fit, r_fit, ll_fit = np.empty(d), np.empty(d), np.empty(d)
        for j in range(d):
            q_fit[j], r_fit[j], ll_fit[j] = self._maximise_likelihood(series, j, q0[j], r0[j])
        self.process_noise_, self.measurement_noise_scale_ = q_fit, r_fit
        self.log_likelihood_ = ll_fit
        self.model_error_std_ = np.zeros(d)
        self.__dict__.pop("calibration_", None)
        logger.debug("Kalman fit: q %s, r %s, log L %s", q_fit, r_fit, ll_fit)
        return self

    def _maximise_likelihood(self, series, j: int, q0: float, r0: float):
        """``(q, r, log L)`` of component ``j`` maximising the innovation likelihood.

        L-BFGS-B on ``log q`` (and ``log r``); the objective and its forward-difference
        gradient come from one pass of the vectorised filter (the point and its neighbours
        as lanes).
        """
        fit_r = bool(self.fit_measurement_scale)
        start = np.log([q0, r0])[: 2 if fit_r else 1]
        steps = np.vstack([np.zeros(len(start)), _FD_STEP * np.eye(len(start))])

        def objective(log_params):
            lanes = log_params[None, :] + steps
            q = np.exp(lanes[:, 0])
            r = np.exp(lanes[:, 1]) if fit_r else np.full(len(lanes), r0)
            value = -self._log_likelihood(series, j, q, r)
            value = np.where(np.isfinite(value), value, 1e300)
            return float(value[0]), (value[1:] - value[0]) / _FD_STEP

        bounds = [(start[0] - _LOG_RANGE_Q, start[0] + _LOG_RANGE_Q),
                  (start[-1] - _LOG_RANGE_R, start[-1] + _LOG_RANGE_R)][: len(start)]
        result = minimize(objective, start, jac=True, method="L-BFGS-B", bounds=bounds)
        return (float(np.exp(result.x[0])), float(np.exp(result.x[1])) if fit_r else r0,
                float(-result.fun))

    @staticmethod
    def _series(Z, R, t, sequences):
        """The sequences concatenated in time order for the core.

        Returns ``(order, z, var, dt, starts)``: the original row of each step, the
        measurements (NaN rows where any component is missing), their variances, the time
        step into each step and where each sequence starts.
        """
        order = np.concatenate(sequences) if sequences else np.zeros(0, dtype=np.int64)
        missing = np.isnan(Z[order]).any(axis=1)
        z = np.where(missing[:, None], np.nan, Z[order])
        dt = np.concatenate([np.diff(t[idx], prepend=t[idx[0]]) for idx in sequences]) \
            if sequences else np.zeros(0)
        starts = np.zeros(len(order), dtype=bool)
        starts[np.cumsum([0] + [len(idx) for idx in sequences[:-1]])] = len(order) > 0
        return order, z, R[order], dt, starts

    def _log_likelihood(self, series, j, q, r):
        """Innovation log likelihood of component ``j`` over all sequences, per lane."""
        _, z, var, dt, starts = series
        return run_filter(z[:, j:j + 1], var[:, j:j + 1], dt, q, r, self._kalman_model(),
                          starts=starts).log_likelihood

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
        y, scored = self._check_truth(Z, y_true, coverage)
        q_fit, r_fit = self._tune_noise_levels(Z, R, t, sequences, y, coverage)
        series = self._series(Z, R, t, sequences)
        self.process_noise_, self.measurement_noise_scale_ = q_fit, r_fit
        self.log_likelihood_ = np.array([self._log_likelihood(series, j, q_fit[j], r_fit[j])[0]
                                         for j in range(len(q_fit))])
        self.model_error_std_ = np.zeros(len(q_fit))
        mean, std = self._run(Z, R, t, groups, smooth=not self.causal, return_cov=False)
        known = np.isfinite(y)
        err = mean - y
        sigma = np.array([model_error_std_for_coverage(err[known[:, j], j],
                                                       std[known[:, j], j], coverage)
                          for j in range(len(q_fit))])
        self.model_error_std_ = sigma
        band = 2.0 * np.sqrt(std**2 + sigma**2)
        self.calibration_ = {
            "n_samples": int(scored.sum()),
            "coverage_target": float(coverage),
            "mae_raw_mN": 1e3 * mean_absolute_error(y[scored], Z[scored]),
            "mae_mN": 1e3 * mean_absolute_error(y[known], mean[known]),
            "coverage_2sigma": interval_coverage(y[known], mean[known], band[known] / 2.0),
        }
        logger.info("Kalman calibration: q %s, r %s, model error std %s N; %s", q_fit, r_fit,
                    sigma, self.calibration_)
        return self

    @staticmethod
    def _check_truth(Z, y_true, coverage):
        """``y_true`` as an array like ``Z``, and the rows both know (InputError if < 10)."""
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
        return y, scored

    def _tune_noise_levels(self, Z, R, t, sequences, y, coverage):
        """``(q, r)`` per component by the filtered MAE, narrowed to the target coverage."""
        d = Z.shape[1]
        pieces = [(np.where(np.isnan(Z[idx]).any(axis=1)[:, None], np.nan, Z[idx]), R[idx],
                   np.diff(t[idx], prepend=t[idx[0]]), y[idx]) for idx in sequences]
        prior = {"initial_force_var": self.initial_force_std**2,
                 "initial_rate_var": self.initial_rate_std**2,
                 "constant_velocity": self._constant_velocity}
        q_fit, r_fit = np.empty(d), np.empty(d)
        for j in range(d):
            columns = ([z[:, j] for z, _, _, _ in pieces], [v[:, j] for _, v, _, _ in pieces],
                       [f[:, j] for _, _, _, f in pieces], [dt for _, _, dt, _ in pieces])
            q, r, _ = tune_noise_levels(*columns, **prior)
            scale = scale_for_coverage(*columns, q, r, coverage=coverage, **prior)
            q_fit[j], r_fit[j] = scale * q, scale * r
        return q_fit, r_fit

    # --- batch filtering -----------------------------------------------------------------
    def _run(self, Z, Rs, ts, groups, *, smooth, return_cov):
        Z, R, t, sequences = self._check_sequences(Z, Rs, ts, groups)
        n, d = Z.shape
        q, r = self._noise_levels(d)
        order, z, var, dt, starts = self._series(Z, R, t, sequences)
        model = self._kalman_model()
        run = run_filter(z, var, dt, q, r, model, starts=starts, keep_states=smooth)
        mean, variance = rts_smooth(run, q, model) if smooth else (run.mean, run.var)
        means, variances = np.empty((n, d)), np.empty((n, d))
        means[order], variances[order] = mean, variance
        variances += self._model_error_var(d)          # sqrt(P + sigma^2)
        if return_cov:
            covs = np.zeros((n, d, d))
            covs[:, np.arange(d), np.arange(d)] = variances   # the components decouple
            return means, covs
        return means, np.sqrt(variances)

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
    def live(self, n_components: int | None = None) -> LiveFilter:
        """A new live filter with this smoother's noise levels, stepped one frame at a time.

        Its ``step(z, R, t)`` takes an estimate (N, or None for a missing or rejected
        volume: predict only) with its variance (N², default ``measurement_noise``) at time
        ``t`` (s) and returns the filtered force and std; ``forecast(h)`` predicts ``h``
        seconds ahead (to hide latency); ``reset()`` starts a new sequence. Every std
        includes ``model_error_std_`` in quadrature.

        Parameters
        ----------
        n_components : int, optional
            Force components (default: the fitted ``n_features_in_``, else 3).
        """
        d = int(n_components or getattr(self, "n_features_in_", 3))
        q, r = self._noise_levels(d)
        return LiveFilter(q, r, self._kalman_model(),
                          self._per_component(self.measurement_noise, d, "measurement_noise"),
                          self._model_error_var(d))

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
