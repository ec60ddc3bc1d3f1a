"""Gaussian-process regression from descriptors to the force vector, with predictive std.

One GP per force component, each with an anisotropic (ARD) Matérn or RBF kernel plus white
noise, on standardised features and standardised targets:

    k(x, x') = s^2 * rho(r) + sigma_n^2 * [x == x'],   r^2 = sum_d (x_d - x'_d)^2 / l_d^2

Hyperparameters ``theta = log [s^2, l_1..l_k, sigma_n^2]`` (the order of scikit-learn's
``ConstantKernel * Matern + WhiteKernel``) maximise the exact log marginal likelihood

    log p(y | X, theta) = -1/2 y^T K^-1 y - 1/2 log|K| - n/2 log 2 pi

with its analytic gradient ``1/2 tr((alpha alpha^T - K^-1) dK/dtheta)``, computed in
``O(n^2 k)`` per evaluation (scikit-learn's kernels build an ``(n, n, k)`` gradient tensor,
about ten times slower for 30 features).

Large training sets stay practical by two approximations, both documented in the class:
the hyperparameters are fitted on a random *subset of data* of ``n_hyperparameter_samples``
samples, and beyond ``max_exact_samples`` the posterior is the *deterministic training
conditional* (DTC, Quiñonero-Candela & Rasmussen 2005) on ``n_inducing`` inducing inputs
drawn from the training set, which uses every sample at cost ``O(n m^2)``:

    Sigma = (K_mm + sigma_n^-2 K_mn K_nm)^-1
    mean(x*) = sigma_n^-2 k_*m Sigma K_mn y
    var(x*)  = k_** - k_*m K_mm^-1 k_m* + k_*m Sigma k_m*    (+ sigma_n^2 for y)

Far from the inducing inputs the DTC variance returns to the prior variance, like the exact GP.
"""

from __future__ import annotations

import logging
from numbers import Integral, Real

import numpy as np
from scipy.linalg import LinAlgError, cho_solve, cholesky, solve_triangular
from scipy.optimize import minimize
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils import check_random_state
from sklearn.utils._param_validation import Interval, Options, StrOptions
from sklearn.utils.validation import check_is_fitted, validate_data

from hybridforce.errors import InputError
from hybridforce.estimators._base import (
    check_state_shapes,
    feature_names,
    set_feature_names,
    standardization,
    validate_predict_X,
)

__all__ = ["GaussianProcessForceEstimator"]

logger = logging.getLogger(__name__)

_COMPONENTS = ("Fx", "Fy", "Fz")
_JITTER = 1e-8          # relative to the signal variance, added to K_mm in the DTC
_AMPLITUDE_BOUNDS = (1e-2, 1e2)
_PREDICT_CHUNK = 4096   # rows of X predicted at once


def _squared_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances between the rows of ``A`` (n, k) and ``B`` (m, k)."""
    d2 = (A**2).sum(1)[:, None] + (B**2).sum(1)[None, :] - 2.0 * A @ B.T
    return np.maximum(d2, 0.0, out=d2)


def _kernel(A, B, amplitude, kind, nu, *, with_gradient_factor=False):
    """Signal kernel ``s^2 rho(r)`` between length-scaled inputs ``A`` and ``B``.

    With ``with_gradient_factor`` also returns ``G`` such that
    ``dk/dlog l_d = G * (a_d - b_d)^2``.
    """
    r2 = _squared_distances(A, B)
    if kind == "rbf":
        k = amplitude * np.exp(-0.5 * r2)                # s^2 exp(-r^2 / 2)
        G = k
    elif nu == 1.5:
        r = np.sqrt(r2)
        e = np.exp(-np.sqrt(3.0) * r)
        k = amplitude * (1.0 + np.sqrt(3.0) * r) * e     # s^2 (1 + sqrt3 r) exp(-sqrt3 r)
        G = amplitude * 3.0 * e if with_gradient_factor else None
    else:
        r = np.sqrt(r2)
        e = np.exp(-np.sqrt(5.0) * r)
        k = amplitude * (1.0 + np.sqrt(5.0) * r + 5.0 / 3.0 * r2) * e
        G = amplitude * 5.0 / 3.0 * (1.0 + np.sqrt(5.0) * r) * e if with_gradient_factor \
            else None
    return (k, G) if with_gradient_factor else k


def log_marginal_likelihood(theta, X, y, kind="matern", nu=2.5):
    """Exact GP log marginal likelihood and its gradient with respect to ``theta``.

    Parameters
    ----------
    theta : ndarray of shape (n_features + 2,)
        ``log [s^2, l_1..l_k, sigma_n^2]``.
    X : ndarray of shape (n_samples, n_features)
    y : ndarray of shape (n_samples,) or (n_samples, n_targets)
        Targets; several columns share the kernel and their likelihoods add up.
    kind : {"matern", "rbf"}
    nu : {1.5, 2.5}

    Returns
    -------
    value : float
    gradient : ndarray of shape (n_features + 2,)
    """
    Y = y.reshape(len(y), -1)
    n, t = Y.shape
    amplitude, lengths, noise = np.exp(theta[0]), np.exp(theta[1:-1]), np.exp(theta[-1])
    A = X / lengths
    Kf, G = _kernel(A, A, amplitude, kind, nu, with_gradient_factor=True)
    K = Kf + noise * np.eye(n)                                   # K = K_f + sigma_n^2 I
    try:
        L = cholesky(K, lower=True)
    except LinAlgError:
        return -np.inf, np.zeros_like(theta)
    alpha = cho_solve((L, True), Y)                              # alpha = K^-1 y
    value = (-0.5 * np.sum(Y * alpha) - t * np.log(np.diag(L)).sum()
             - 0.5 * n * t * np.log(2 * np.pi))
    W = alpha @ alpha.T - t * cho_solve((L, True), np.eye(n))   # alpha alpha^T - K^-1
    M = W * G
    s = M.sum(axis=1)
    gradient = np.empty_like(theta)
    gradient[0] = 0.5 * np.sum(W * Kf)                           # dK/dlog s^2 = K_f
    gradient[1:-1] = (A**2).T @ s - np.sum(A * (M @ A), axis=0)  # 1/2 sum W G (a_d - b_d)^2
    gradient[-1] = 0.5 * noise * np.trace(W)                     # dK/dlog sigma_n^2 = s_n^2 I
    return value, gradient


class GaussianProcessForceEstimator(RegressorMixin, BaseEstimator):
    """Gaussian-process regression of forces with ARD kernels and predictive std.

    **One GP per force component**, not a shared kernel: Fz follows axial compression
    descriptors while Fx and Fy follow lateral shear, and their signal-to-noise ratios
    differ, so a shared kernel would impose one set of feature relevances and one noise
    ratio on all three. Three GPs cost three times one; the subset-of-data hyperparameter fit
    keeps that to seconds, and ``length_scales_`` then reads per component.

    Features are standardised (length-scales are in units of each feature's std) and each
    force component is standardised before fitting; ``predict`` returns newtons.

    Approximations for large training sets (``n`` samples):

    - the hyperparameters maximise the exact marginal likelihood of a random subset of
      ``min(n, n_hyperparameter_samples)`` samples (subset of data);
    - for ``n <= max_exact_samples`` the posterior is exact (Cholesky of ``K + s_n^2 I``);
      beyond, it is the DTC approximation on ``n_inducing`` inducing inputs drawn at random
      from the training set, ``O(n m^2)`` time and ``O(n m)`` memory. On 2 CPU cores,
      5,000 samples x 30 features fit in a few seconds (``hybridforce bench estimators``).

    Parameters
    ----------
    kernel : {"matern", "rbf"}, default="matern"
    nu : {1.5, 2.5}, default=2.5
        Matérn smoothness (ignored for "rbf").
    max_exact_samples : int, default=1000
        Largest training set with an exact posterior.
    n_inducing : int, default=500
        Inducing inputs of the DTC posterior beyond ``max_exact_samples``.
    n_hyperparameter_samples : int, default=500
        Size of the subset on which the hyperparameters are fitted.
    n_restarts_optimizer : int, default=0
        Extra optimiser starts from log-uniform random hyperparameters.
    length_scale_bounds : tuple of float, default=(1e-2, 1e3)
        In units of feature std; a length-scale at the upper bound marks an irrelevant feature.
    noise_level_bounds : tuple of float, default=(1e-6, 1.0)
        White-noise variance, as a fraction of the target variance.
    feature_names : list of str, default=None
        Names of the columns of a plain-array ``X``.
    random_state : int, RandomState or None, default=None
        Subset draws and optimiser restarts.

    Attributes
    ----------
    length_scales_ : ndarray of shape (n_targets, n_features)
        Fitted ARD length-scales (feature std units), one row per force component.
    signal_std_, noise_std_ : ndarray of shape (n_targets,)
        Kernel amplitude and white-noise std, in newtons.
    theta_ : ndarray of shape (n_targets, n_features + 2)
        Log hyperparameters on the standardised problem.
    log_marginal_likelihood_value_ : ndarray of shape (n_targets,)
        On the hyperparameter subset.
    approximation_ : {"exact", "dtc"}
    x_mean_, x_scale_ : ndarray of shape (n_features,)
    y_mean_, y_scale_ : ndarray of shape (n_targets,)
        Label scaling (N).
    n_features_in_ : int
    feature_names_in_ : ndarray of str
    """

    _parameter_constraints: dict = {
        "kernel": [StrOptions({"matern", "rbf"})],
        "nu": [Options(Real, {1.5, 2.5})],
        "max_exact_samples": [Interval(Integral, 1, None, closed="left")],
        "n_inducing": [Interval(Integral, 1, None, closed="left")],
        "n_hyperparameter_samples": [Interval(Integral, 1, None, closed="left")],
        "n_restarts_optimizer": [Interval(Integral, 0, None, closed="left")],
        "length_scale_bounds": ["array-like"],
        "noise_level_bounds": ["array-like"],
        "feature_names": ["array-like", None],
        "random_state": ["random_state"],
    }

    def __init__(self, kernel="matern", nu=2.5, max_exact_samples=1000, n_inducing=500,
                 n_hyperparameter_samples=500, n_restarts_optimizer=0,
                 length_scale_bounds=(1e-2, 1e3), noise_level_bounds=(1e-6, 1.0),
                 feature_names=None, random_state=None):
        self.kernel = kernel
        self.nu = nu
        self.max_exact_samples = max_exact_samples
        self.n_inducing = n_inducing
        self.n_hyperparameter_samples = n_hyperparameter_samples
        self.n_restarts_optimizer = n_restarts_optimizer
        self.length_scale_bounds = length_scale_bounds
        self.noise_level_bounds = noise_level_bounds
        self.feature_names = feature_names
        self.random_state = random_state

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        return tags

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y):
        """Fit hyperparameters and posterior.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        y : array-like of shape (n_samples, 3) or (n_samples,)
            Forces (N).

        Returns
        -------
        self
        """
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True,
                             dtype=np.float64)
        set_feature_names(self, X.shape[1])
        rng = check_random_state(self.random_state)
        self._y_ndim = y.ndim
        Y = y.reshape(len(y), -1)
        self.x_mean_, self.x_scale_ = standardization(X)
        self.y_mean_, self.y_scale_ = standardization(Y)
        Xs = (X - self.x_mean_) / self.x_scale_
        Ys = (Y - self.y_mean_) / self.y_scale_
        n = len(Xs)
        order = rng.permutation(n)
        subset = order[: min(n, self.n_hyperparameter_samples)]
        self.approximation_ = "exact" if n <= self.max_exact_samples else "dtc"
        basis = Xs if self.approximation_ == "exact" else Xs[order[: min(n, self.n_inducing)]]
        thetas, lmls, posteriors = [], [], []
        for j in range(Ys.shape[1]):
            theta, lml = self._optimise(Xs[subset], Ys[subset, j], rng)
            thetas.append(theta)
            lmls.append(lml)
            posteriors.append(self._posterior(theta, Xs, Ys[:, j], basis))
        self.theta_ = np.asarray(thetas)
        self.log_marginal_likelihood_value_ = np.asarray(lmls)
        self.basis_ = basis
        self.posterior_weights_ = np.stack([p[0] for p in posteriors], axis=1)   # (m, t)
        self.posterior_cholesky_ = np.stack([p[1] for p in posteriors])          # (t, m, m)
        self.dtc_cholesky_ = (np.stack([p[2] for p in posteriors])
                              if self.approximation_ == "dtc" else None)
        self._set_readable_hyperparameters()
        logger.debug("GP fit: %d samples, %s posterior on %d points, lml %s", n,
                     self.approximation_, len(basis), self.log_marginal_likelihood_value_)
        return self

    def _check_params(self) -> None:
        """scikit-learn's declarative checks and the hyperparameter bounds (so that a study's
        validation catches them before any fit)."""
        try:
            self._validate_params()
        except ValueError as exc:
            raise InputError(str(exc)) from None
        self._log_bounds(1)

    def _log_bounds(self, n_features):
        bounds = {}
        for name in ("length_scale_bounds", "noise_level_bounds"):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.shape != (2,) or not (0 < value[0] < value[1] < np.inf):
                raise InputError(f"GaussianProcessForceEstimator: {name} must be two numbers "
                                 f"0 < low < high, got {getattr(self, name)!r}")
            bounds[name] = value
        length, noise = bounds["length_scale_bounds"], bounds["noise_level_bounds"]
        low = np.r_[_AMPLITUDE_BOUNDS[0], np.full(n_features, length[0]), noise[0]]
        high = np.r_[_AMPLITUDE_BOUNDS[1], np.full(n_features, length[1]), noise[1]]
        return np.log(low), np.log(high)

    def _optimise(self, X, y, rng):
        """Maximise the log marginal likelihood; returns ``(theta, value)``."""
        k = X.shape[1]
        low, high = self._log_bounds(k)
        # Start: unit amplitude, length-scale sqrt(k) (so r ~ 1 between typical points), 10 %
        # noise; clipped into the bounds.
        start = np.clip(np.r_[0.0, np.full(k, 0.5 * np.log(k)), np.log(0.1)], low, high)
        starts = [start] + [rng.uniform(low, high) for _ in range(self.n_restarts_optimizer)]
        best_theta, best_value = start, -np.inf
        kind, nu = self.kernel, float(self.nu)

        def objective(theta):
            value, gradient = log_marginal_likelihood(theta, X, y, kind, nu)
            return -value, -gradient

        for theta0 in starts:
            result = minimize(objective, theta0, jac=True, method="L-BFGS-B",
                              bounds=list(zip(low, high)))
            if not result.success:
                logger.debug("GP optimiser: %s", result.message)
            if -result.fun > best_value:
                best_theta, best_value = result.x, -result.fun
        return best_theta, float(best_value)

    def _posterior(self, theta, X, y, basis):
        """Weights and Cholesky factors of the exact or DTC posterior for one component."""
        amplitude, lengths, noise = np.exp(theta[0]), np.exp(theta[1:-1]), np.exp(theta[-1])
        kind, nu = self.kernel, float(self.nu)
        if self.approximation_ == "exact":
            A = X / lengths
            K = _kernel(A, A, amplitude, kind, nu) + noise * np.eye(len(A))
            L = cholesky(K, lower=True)                          # K + s_n^2 I = L L^T
            return cho_solve((L, True), y), L, None              # alpha = K^-1 y
        B, A = basis / lengths, X / lengths
        Kmm = _kernel(B, B, amplitude, kind, nu) + _JITTER * amplitude * np.eye(len(B))
        Lmm = cholesky(Kmm, lower=True)                          # K_mm = L L^T
        V = solve_triangular(Lmm, _kernel(B, A, amplitude, kind, nu), lower=True)  # L^-1 K_mn
        LA = cholesky(noise * np.eye(len(B)) + V @ V.T, lower=True)  # s_n^2 I + V V^T
        beta = cho_solve((LA, True), V @ y)
        weights = solve_triangular(Lmm.T, beta, lower=False)     # mean = k_*m L^-T A^-1 V y
        return weights, Lmm, LA

    def _set_readable_hyperparameters(self):
        self.length_scales_ = np.exp(self.theta_[:, 1:-1])
        self.signal_std_ = np.sqrt(np.exp(self.theta_[:, 0])) * self.y_scale_
        self.noise_std_ = np.sqrt(np.exp(self.theta_[:, -1])) * self.y_scale_

    def predict(self, X, return_std=False):
        """Predict forces and, optionally, their predictive std.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
        return_std : bool, default=False

        Returns
        -------
        mean : ndarray of shape (n_samples, 3) or (n_samples,)
            Forces (N).
        std : ndarray, shape as ``mean``
            Predictive std of the measured force (N), white noise included. Only with
            ``return_std=True``.
        """
        check_is_fitted(self)
        X = validate_predict_X(self, X)
        Xs = (X - self.x_mean_) / self.x_scale_
        t = self.theta_.shape[0]
        mean = np.empty((len(Xs), t))
        var = np.empty((len(Xs), t))
        for start in range(0, len(Xs), _PREDICT_CHUNK):        # bounded (chunk, m) memory
            rows = slice(start, start + _PREDICT_CHUNK)
            for j in range(t):
                mean[rows, j], var[rows, j] = self._predict_component(j, Xs[rows], return_std)
        mean = mean * self.y_scale_ + self.y_mean_
        if self._y_ndim == 1:
            mean = mean[:, 0]
        if not return_std:
            return mean
        std = np.sqrt(np.maximum(var, 0.0)) * self.y_scale_
        return mean, (std[:, 0] if self._y_ndim == 1 else std)

    def _predict_component(self, j, Xs, return_std):
        """Standardised mean and variance (NaN unless ``return_std``) of component ``j``."""
        theta = self.theta_[j]
        amplitude, lengths, noise = np.exp(theta[0]), np.exp(theta[1:-1]), np.exp(theta[-1])
        Ks = _kernel(Xs / lengths, self.basis_ / lengths, amplitude, self.kernel,
                     float(self.nu))                                  # (n*, m)
        mean = Ks @ self.posterior_weights_[:, j]                     # k*^T alpha
        if not return_std:
            return mean, np.nan
        v = solve_triangular(self.posterior_cholesky_[j], Ks.T, lower=True)
        var = amplitude + noise - np.sum(v**2, axis=0)                # k** - k*^T K^-1 k*
        if self.dtc_cholesky_ is not None:                            # + s_n^2 |LA^-1 L^-1 k*|^2
            w = solve_triangular(self.dtc_cholesky_[j], v, lower=True)
            var += noise * np.sum(w**2, axis=0)
        return mean, var

    def length_scale_table(self, *, top=None, as_text=False):
        """Length-scales per named feature, most relevant (shortest) first, for reports.

        Parameters
        ----------
        top : int, default=None
            Keep the ``top`` features with the shortest length-scale over the components.
        as_text : bool, default=False
            Return an aligned plain-text table instead of rows.

        Returns
        -------
        rows : list of dict or str
            ``{"feature": name, "Fx": l, "Fy": l, "Fz": l}`` in feature-std units.
        """
        check_is_fitted(self)
        scales = self.length_scales_
        targets = list(_COMPONENTS) if len(scales) == 3 else [f"y{i}" for i in range(len(scales))]
        order = np.argsort(scales.min(axis=0), kind="stable")[:top]
        names = feature_names(self)
        rows = [{"feature": names[j], **{c: float(scales[i, j]) for i, c in enumerate(targets)}}
                for j in order]
        if not as_text:
            return rows
        width = max([len("feature")] + [len(r["feature"]) for r in rows])
        lines = ["ARD length-scales (feature std; short = relevant)",
                 f"{'feature':<{width}} " + " ".join(f"{c:>10}" for c in targets)]
        lines += [f"{r['feature']:<{width}} " + " ".join(f"{r[c]:>10.4g}" for c in targets)
                  for r in rows]
        return "\n".join(lines)

    # --- persistence (hybridforce.estimators.persistence) ---------------------------------
    def _get_state(self):
        check_is_fitted(self)
        params = self.get_params(deep=False)
        params["length_scale_bounds"] = [float(v) for v in self.length_scale_bounds]
        params["noise_level_bounds"] = [float(v) for v in self.noise_level_bounds]
        params["feature_names"] = (None if self.feature_names is None
                                   else [str(n) for n in self.feature_names])
        if not (params["random_state"] is None or isinstance(params["random_state"], int)):
            params["random_state"] = None
        config = {"params": params, "n_features_in": int(self.n_features_in_),
                  "y_ndim": int(self._y_ndim), "approximation": self.approximation_,
                  "feature_names_in": None if not hasattr(self, "feature_names_in_")
                  else [str(n) for n in self.feature_names_in_],
                  "label_scaling": {"mean_N": self.y_mean_.tolist(),
                                    "scale_N": self.y_scale_.tolist()}}
        arrays = {"theta": self.theta_,
                  "log_marginal_likelihood": self.log_marginal_likelihood_value_,
                  "basis": self.basis_, "posterior_weights": self.posterior_weights_,
                  "posterior_cholesky": self.posterior_cholesky_,
                  "x_mean": self.x_mean_, "x_scale": self.x_scale_,
                  "y_mean": self.y_mean_, "y_scale": self.y_scale_}
        if self.dtc_cholesky_ is not None:
            arrays["dtc_cholesky"] = self.dtc_cholesky_
        return config, arrays

    @classmethod
    def _from_state(cls, config, arrays):
        params = dict(config["params"])
        for name in ("length_scale_bounds", "noise_level_bounds"):
            params[name] = tuple(params[name])
        k = int(config["n_features_in"])
        check_state_shapes(arrays, {
            "theta": ("m", k + 2), "log_marginal_likelihood": ("m",), "basis": ("b", k),
            "posterior_weights": ("b", "m"), "posterior_cholesky": ("m", "b", "b"),
            "dtc_cholesky": ("m", "b", "b"), "x_mean": (k,), "x_scale": (k,),
            "y_mean": ("m",), "y_scale": ("m",)}, "GaussianProcessForceEstimator")
        est = cls(**params)
        est.n_features_in_ = k
        if config.get("feature_names_in") is not None:
            est.feature_names_in_ = np.asarray(config["feature_names_in"], dtype=object)
        est._y_ndim = int(config["y_ndim"])
        est.approximation_ = config["approximation"]
        est.theta_ = arrays["theta"]
        est.log_marginal_likelihood_value_ = arrays["log_marginal_likelihood"]
        est.basis_ = arrays["basis"]
        est.posterior_weights_ = arrays["posterior_weights"]
        est.posterior_cholesky_ = arrays["posterior_cholesky"]
        est.dtc_cholesky_ = arrays.get("dtc_cholesky")
        est.x_mean_, est.x_scale_ = arrays["x_mean"], arrays["x_scale"]
        est.y_mean_, est.y_scale_ = arrays["y_mean"], arrays["y_scale"]
        est._set_readable_hyperparameters()
        return est
