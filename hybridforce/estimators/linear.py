"""Standardised ridge regression from descriptors to the force vector.

The features are centred and scaled to unit variance, the forces centred, and the ridge
problem is solved in closed form by a singular value decomposition, for all force components
at once:

    beta = V diag(s / (s**2 + alpha)) U^T (y - y_mean),   X_std = U diag(s) V^T

so ``alpha`` acts on standardised features (its effect does not depend on feature units),
and ``alpha=0`` gives the minimum-norm least-squares solution. ``standardized_coef_`` (N per
standard deviation of a feature) ranks the features; ``coef_`` is the same map in the
features' own units.
"""

from __future__ import annotations

from numbers import Real

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin, _fit_context
from sklearn.utils._param_validation import Interval
from sklearn.utils.validation import check_is_fitted, validate_data

from hybridforce.estimators._base import (
    check_state_shapes,
    feature_names,
    set_feature_names,
    standardization,
    validate_predict_X,
)

__all__ = ["LinearForceEstimator"]

_COMPONENTS = ("Fx", "Fy", "Fz")


class LinearForceEstimator(RegressorMixin, BaseEstimator):
    """Ridge regression on standardised features, multi-output (Fx, Fy, Fz).

    Parameters
    ----------
    alpha : float, default=1.0
        L2 penalty on the standardised coefficients (dimensionless, in units of samples:
        ``alpha = n`` shrinks a lone unit-variance feature's coefficient by half).
    feature_names : list of str, default=None
        Names of the columns of ``X`` when it is a plain array (e.g. a feature transformer's
        ``get_feature_names_out()``); DataFrame columns are used otherwise.

    Attributes
    ----------
    coef_ : ndarray of shape (n_targets, n_features) or (n_features,)
        Coefficients in the features' own units (N per feature unit); 1-D when ``y`` was.
    intercept_ : ndarray of shape (n_targets,) or float
        Force at ``X = 0`` (N).
    standardized_coef_ : ndarray, shape as ``coef_``
        Coefficients on standardised features: force change (N) per standard deviation of
        each feature. Comparable across features.
    x_mean_, x_scale_ : ndarray of shape (n_features,)
        Feature standardisation.
    y_mean_ : ndarray of shape (n_targets,)
        Mean training force (N).
    n_features_in_ : int
    feature_names_in_ : ndarray of str, shape (n_features,)
        Present when fitted on a DataFrame or with ``feature_names``.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.normal(size=(50, 4)); y = X @ rng.normal(size=(4, 3))
    >>> est = LinearForceEstimator(alpha=1e-9).fit(X, y)
    >>> bool(np.allclose(est.predict(X), y))
    True
    """

    _parameter_constraints: dict = {
        "alpha": [Interval(Real, 0, None, closed="left")],
        "feature_names": ["array-like", None],
    }

    def __init__(self, alpha=1.0, feature_names=None):
        self.alpha = alpha
        self.feature_names = feature_names

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        return tags

    @_fit_context(prefer_skip_nested_validation=True)
    def fit(self, X, y):
        """Fit the ridge map.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)
            Descriptors.
        y : array-like of shape (n_samples, 3) or (n_samples,)
            Forces (N).

        Returns
        -------
        self
        """
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True,
                             dtype=np.float64)
        set_feature_names(self, X.shape[1])
        Y = y.reshape(len(y), -1)
        self.x_mean_, self.x_scale_ = standardization(X)
        self.y_mean_ = Y.mean(axis=0)
        Z = (X - self.x_mean_) / self.x_scale_
        U, s, Vt = np.linalg.svd(Z, full_matrices=False)
        # beta = V diag(s / (s^2 + alpha)) U^T (y - y_mean); directions with s = 0 get 0
        denominator = s**2 + self.alpha
        shrink = np.divide(s, denominator, out=np.zeros_like(s),
                           where=denominator > s.max(initial=0.0) ** 2 * 1e-12)
        beta = Vt.T @ (shrink[:, None] * (U.T @ (Y - self.y_mean_)))   # (n_features, t)
        standardized = beta.T                                            # (t, n_features)
        coef = standardized / self.x_scale_
        intercept = self.y_mean_ - coef @ self.x_mean_
        if y.ndim == 1:
            self.standardized_coef_, self.coef_ = standardized[0], coef[0]
            self.intercept_ = float(intercept[0])
        else:
            self.standardized_coef_, self.coef_, self.intercept_ = standardized, coef, intercept
        return self

    def predict(self, X):
        """Predict forces.

        Parameters
        ----------
        X : array-like of shape (n_samples, n_features)

        Returns
        -------
        y : ndarray of shape (n_samples, 3) or (n_samples,)
            Forces (N), 1-D when fitted on 1-D ``y``.
        """
        check_is_fitted(self)
        X = validate_predict_X(self, X)
        return X @ self.coef_.T + self.intercept_

    def coefficient_table(self, *, standardized=True, top=None, unit="mN", as_text=False):
        """Coefficients per named feature, largest first, for reports.

        Parameters
        ----------
        standardized : bool, default=True
            Force per standard deviation of the feature (comparable across features);
            False gives force per feature unit.
        top : int, default=None
            Keep only the ``top`` features with the largest coefficient norm.
        unit : {"mN", "N"}, default="mN"
        as_text : bool, default=False
            Return an aligned plain-text table instead of rows.

        Returns
        -------
        rows : list of dict or str
            ``{"feature": name, "Fx": ..., "Fy": ..., "Fz": ..., "norm": ...}`` per feature
            (components named ``y0, y1, ...`` beyond three targets).
        """
        check_is_fitted(self)
        coef = self.standardized_coef_ if standardized else self.coef_
        coef = np.atleast_2d(coef) * (1e3 if unit == "mN" else 1.0)
        targets = list(_COMPONENTS) if len(coef) == 3 else [f"y{i}" for i in range(len(coef))]
        norm = np.linalg.norm(coef, axis=0)
        order = np.argsort(-norm, kind="stable")[:top]
        names = feature_names(self)
        rows = [{"feature": names[j], **{t: float(coef[i, j]) for i, t in enumerate(targets)},
                 "norm": float(norm[j])} for j in order]
        if not as_text:
            return rows
        per = "per std" if standardized else "per unit"
        width = max([len("feature")] + [len(r["feature"]) for r in rows])
        header = f"{'feature':<{width}} " + " ".join(f"{t:>10}" for t in targets + ["norm"])
        lines = [f"coefficients ({unit} {per} of feature)", header]
        for r in rows:
            lines.append(f"{r['feature']:<{width}} "
                         + " ".join(f"{r[t]:>10.4g}" for t in targets + ["norm"]))
        return "\n".join(lines)

    # --- persistence (hybridforce.estimators.persistence) ---------------------------------
    def _get_state(self):
        check_is_fitted(self)
        config = {"params": {"alpha": float(self.alpha),
                             "feature_names": None if self.feature_names is None
                             else [str(n) for n in self.feature_names]},
                  "n_features_in": int(self.n_features_in_),
                  "y_ndim": int(np.ndim(self.coef_)),
                  "feature_names_in": None if not hasattr(self, "feature_names_in_")
                  else [str(n) for n in self.feature_names_in_],
                  "label_scaling": {"mean_N": np.atleast_1d(self.y_mean_).tolist()}}
        arrays = {"coef": np.atleast_2d(self.coef_), "intercept": np.atleast_1d(self.intercept_),
                  "standardized_coef": np.atleast_2d(self.standardized_coef_),
                  "x_mean": self.x_mean_, "x_scale": self.x_scale_, "y_mean": self.y_mean_}
        return config, arrays

    @classmethod
    def _from_state(cls, config, arrays):
        k = int(config["n_features_in"])
        check_state_shapes(arrays, {"coef": ("m", k), "standardized_coef": ("m", k),
                                    "intercept": ("m",), "x_mean": (k,), "x_scale": (k,),
                                    "y_mean": ("m",)}, "LinearForceEstimator")
        est = cls(**config["params"])
        est.n_features_in_ = k
        if config.get("feature_names_in") is not None:
            est.feature_names_in_ = np.asarray(config["feature_names_in"], dtype=object)
        est.x_mean_, est.x_scale_ = arrays["x_mean"], arrays["x_scale"]
        est.y_mean_ = arrays["y_mean"]
        if config["y_ndim"] == 1:
            est.coef_, est.standardized_coef_ = arrays["coef"][0], arrays["standardized_coef"][0]
            est.intercept_ = float(arrays["intercept"][0])
        else:
            est.coef_, est.standardized_coef_ = arrays["coef"], arrays["standardized_coef"]
            est.intercept_ = arrays["intercept"]
        return est
