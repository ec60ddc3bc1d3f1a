"""GaussianProcessForceEstimator: scikit-learn's GP as the peer, and the shape of its std."""

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, Matern, WhiteKernel

from hybridforce.estimators import GaussianProcessForceEstimator
from hybridforce.estimators.gaussian_process import log_marginal_likelihood


def _sklearn_kernel(kind, nu, k):
    base = RBF(np.ones(k)) if kind == "rbf" else Matern(np.ones(k), nu=nu)
    return ConstantKernel() * base + WhiteKernel()


def _forces(X):
    """A smooth force map: Fx from x0, Fy from x1, Fz from x0 and x2 (N)."""
    return np.c_[0.02 * np.sin(X[:, 0]), 0.01 * X[:, 1],
                 0.05 + 0.03 * np.tanh(X[:, 0] + X[:, 2])]


@pytest.mark.parametrize(("kind", "nu"), [("matern", 2.5), ("matern", 1.5), ("rbf", 2.5)])
def test_log_marginal_likelihood_and_gradient_match_sklearn(kind, nu):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 4))
    y = np.sin(X[:, 0]) + 0.1 * rng.normal(size=30)
    theta = 0.5 * rng.normal(size=6)
    peer = GaussianProcessRegressor(_sklearn_kernel(kind, nu, 4), optimizer=None).fit(X, y)
    expected, expected_gradient = peer.log_marginal_likelihood(theta, eval_gradient=True)
    value, gradient = log_marginal_likelihood(theta, X, y, kind, nu)
    assert value == pytest.approx(expected, rel=1e-10)
    np.testing.assert_allclose(gradient, expected_gradient, rtol=1e-7, atol=1e-9)


def test_exact_posterior_matches_sklearn_with_the_fitted_kernel():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(80, 3))
    y = _forces(X) + rng.normal(scale=1e-3, size=(80, 3))
    est = GaussianProcessForceEstimator(random_state=0).fit(X, y)
    assert est.approximation_ == "exact"
    Xt = rng.normal(size=(20, 3))
    mean, std = est.predict(Xt, return_std=True)
    Xs, Xts = (X - est.x_mean_) / est.x_scale_, (Xt - est.x_mean_) / est.x_scale_
    for j in range(3):
        kernel = _sklearn_kernel("matern", 2.5, 3).clone_with_theta(est.theta_[j])
        ys = (y[:, j] - est.y_mean_[j]) / est.y_scale_[j]
        peer = GaussianProcessRegressor(kernel, optimizer=None).fit(Xs, ys)
        m, s = peer.predict(Xts, return_std=True)
        np.testing.assert_allclose(mean[:, j], m * est.y_scale_[j] + est.y_mean_[j], rtol=1e-8)
        np.testing.assert_allclose(std[:, j], s * est.y_scale_[j], rtol=1e-6)
        assert est.log_marginal_likelihood_value_[j] == pytest.approx(
            peer.log_marginal_likelihood(est.theta_[j]), rel=1e-9)


@pytest.mark.parametrize("max_exact_samples", [1000, 100])
def test_std_shrinks_near_the_data_and_grows_away(max_exact_samples):
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, size=(300, 3))
    y = _forces(X) + rng.normal(scale=1e-3, size=(300, 3))
    est = GaussianProcessForceEstimator(max_exact_samples=max_exact_samples, n_inducing=80,
                                        random_state=0).fit(X, y)
    assert est.approximation_ == ("exact" if max_exact_samples > 300 else "dtc")
    distance = np.r_[0.0, np.logspace(0.5, 6, 8)]   # centre, then outside the data's [-1, 1]
    probes = np.c_[distance, distance, distance]            # from inside the data outwards
    _, std = est.predict(probes, return_std=True)
    assert np.all(np.diff(std, axis=0) >= -1e-12)   # grows with distance, every component
    assert np.all(std[0] < 0.2 * std[-1])
    # near the data: std close to the fitted noise; far away: back to the prior std
    np.testing.assert_allclose(std[0], est.noise_std_, rtol=0.5)
    prior = np.hypot(est.signal_std_, est.noise_std_)
    np.testing.assert_allclose(std[-1], prior, rtol=1e-3)


@pytest.mark.slow
def test_dtc_approximation_tracks_the_exact_posterior():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(400, 4))
    y = _forces(X) + rng.normal(scale=1e-3, size=(400, 3))
    Xt = rng.normal(size=(200, 4))
    exact = GaussianProcessForceEstimator(n_hyperparameter_samples=400, random_state=0)
    exact.fit(X, y)
    approx = GaussianProcessForceEstimator(max_exact_samples=300, n_inducing=150,
                                           n_hyperparameter_samples=400, random_state=0)
    approx.fit(X, y)
    assert approx.approximation_ == "dtc" and approx.basis_.shape == (150, 4)
    np.testing.assert_allclose(approx.theta_, exact.theta_, atol=1e-3)   # same subset
    error_exact = np.abs(exact.predict(Xt) - _forces(Xt)).mean()
    error_approx = np.abs(approx.predict(Xt) - _forces(Xt)).mean()
    assert error_approx < 2.0 * error_exact + 1e-4
    assert error_approx < 0.05 * np.abs(_forces(Xt) - y.mean(0)).mean()


def test_length_scales_mark_the_relevant_features():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(150, 4))          # x3 never matters
    y = _forces(X) + rng.normal(scale=1e-3, size=(150, 3))
    names = ["a", "b", "c", "noise"]
    est = GaussianProcessForceEstimator(feature_names=names, random_state=0).fit(X, y)
    ls = est.length_scales_
    assert ls.shape == (3, 4)
    assert ls[0, 0] < 0.1 * ls[0, 1]       # Fx follows x0, not x1
    assert ls[1, 1] < 0.1 * ls[1, 0]       # Fy follows x1, not x0
    assert np.all(ls[:, 3] > 10 * ls.min(axis=1))
    rows = est.length_scale_table()
    assert rows[-1]["feature"] == "noise"
    assert "Fz" in est.length_scale_table(as_text=True)


def test_one_dimensional_target_shapes():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(40, 3))
    est = GaussianProcessForceEstimator(random_state=0).fit(X, _forces(X)[:, 2])
    mean, std = est.predict(X[:5], return_std=True)
    assert mean.shape == std.shape == (5,)
    assert est.predict(X[:5]).shape == (5,)
