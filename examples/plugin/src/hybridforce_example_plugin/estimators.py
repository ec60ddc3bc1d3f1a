"""``BayesianRidgeForce``: Bayesian linear regression per force component, with a std."""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.linear_model import BayesianRidge
from sklearn.utils.validation import check_is_fitted

__all__ = ["BayesianRidgeForce"]


class BayesianRidgeForce(RegressorMixin, BaseEstimator):
    """scikit-learn's ``BayesianRidge`` for each target column, on standardised features.

    Parameters
    ----------
    max_iter : int
        Evidence-maximisation iterations of each column's fit.

    The fitted state is arrays only (``mean_``, ``scale_``, ``coef_``, ``intercept_``,
    ``sigma_``, ``alpha_``), so that hybridforce saves the model without pickle: the
    ``BayesianRidge`` objects used while fitting are not kept.
    """

    def __init__(self, max_iter: int = 300):
        self.max_iter = max_iter

    def fit(self, X, y):
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64).reshape(len(X), -1)
        self.mean_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.scale_ = np.where(scale > 0, scale, 1.0)
        Z = (X - self.mean_) / self.scale_
        coef, intercept, sigma, alpha = [], [], [], []
        for column in y.T:
            model = BayesianRidge(max_iter=int(self.max_iter)).fit(Z, column)
            coef.append(model.coef_)
            intercept.append(model.intercept_)
            sigma.append(model.sigma_)
            alpha.append(model.alpha_)
        self.coef_, self.intercept_ = np.asarray(coef), np.asarray(intercept)
        self.sigma_, self.alpha_ = np.asarray(sigma), np.asarray(alpha)
        self.n_features_in_ = X.shape[1]
        return self

    def predict(self, X, return_std: bool = False):
        check_is_fitted(self, "coef_")
        Z = (np.asarray(X, dtype=np.float64) - self.mean_) / self.scale_
        mean = Z @ self.coef_.T + self.intercept_
        if not return_std:
            return mean
        # predictive variance of BayesianRidge: x' Sigma x + 1 / alpha, per column
        variance = np.einsum("nk,mkl,nl->nm", Z, self.sigma_, Z) + 1.0 / self.alpha_
        return mean, np.sqrt(variance)
