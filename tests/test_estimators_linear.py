"""LinearForceEstimator: known linear maps and agreement with scikit-learn's Ridge."""

import numpy as np
import pytest
from sklearn.linear_model import Ridge
from sklearn.preprocessing import StandardScaler

from hybridforce.errors import InputError
from hybridforce.estimators import LinearForceEstimator


def _linear_data(n=200, k=5, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, k)) * [1.0, 10.0, 0.1, 3.0, 1e3][:k] + 5.0
    W = rng.normal(size=(3, k))
    b = np.array([0.01, -0.02, 0.05])
    return X, W, b, X @ W.T + b


def test_recovers_known_linear_map():
    X, W, b, y = _linear_data()
    est = LinearForceEstimator(alpha=0.0).fit(X, y)
    np.testing.assert_allclose(est.coef_, W, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.intercept_, b, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(est.predict(X), y, atol=1e-10)
    # the standardised coefficients are the force per feature std
    np.testing.assert_allclose(est.standardized_coef_, W * X.std(axis=0), rtol=1e-9)


def test_matches_sklearn_ridge_on_standardised_features():
    X, _, _, y = _linear_data(n=60, seed=1)
    y = y + np.random.default_rng(2).normal(scale=0.5, size=y.shape)
    est = LinearForceEstimator(alpha=7.0).fit(X, y)
    Z = StandardScaler().fit_transform(X)
    peer = Ridge(alpha=7.0).fit(Z, y)
    np.testing.assert_allclose(est.standardized_coef_, peer.coef_, rtol=1e-9)
    np.testing.assert_allclose(est.predict(X), peer.predict(Z), rtol=1e-9)


def test_one_dimensional_target_and_constant_feature():
    X, W, b, y = _linear_data(k=3)
    X = np.c_[X, np.full(len(X), 2.0)]           # constant column: coefficient 0, no NaN
    est = LinearForceEstimator(alpha=0.0).fit(X, y[:, 2])
    assert est.coef_.shape == (4,) and np.isscalar(est.intercept_)
    np.testing.assert_allclose(est.coef_[:3], W[2], rtol=1e-9)
    assert est.coef_[3] == 0.0
    assert est.predict(X).shape == (len(X),)


def test_feature_names_and_coefficient_table():
    X, W, _, y = _linear_data(k=3)
    names = ["axial_strain", "shear_x", "depth"]
    est = LinearForceEstimator(alpha=0.0, feature_names=names).fit(X, y)
    assert list(est.feature_names_in_) == names
    rows = est.coefficient_table()
    norms = [r["norm"] for r in rows]
    assert norms == sorted(norms, reverse=True)
    by_name = {r["feature"]: r for r in rows}
    std = X.std(axis=0)
    assert by_name["shear_x"]["Fy"] == pytest.approx(1e3 * W[1, 1] * std[1], rel=1e-9)
    assert len(est.coefficient_table(top=1)) == 1
    text = est.coefficient_table(as_text=True)
    assert "axial_strain" in text and "Fz" in text
    with pytest.raises(InputError, match="feature_names has 2 names"):
        LinearForceEstimator(feature_names=names[:2]).fit(X, y)
