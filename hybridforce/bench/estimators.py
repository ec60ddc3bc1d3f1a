"""``hybridforce bench estimators``: fit time, predict latency and accuracy of the estimators.

The estimators work on descriptor matrices, not on volume grids: the benchmark takes its
training-set sizes as ``samples`` (``--samples 1000 5000``; default 5,000) and its records
have ``size`` None and ``n_train`` the training-set size (30 features each, as a flow +
surface descriptor set).

Names and metrics: ``linear`` and ``gp``, each with ``fit_s`` (median over ``repeats``
fits), ``predict_ms_per_sample`` (median latency of a one-sample prediction, as in a live
stream; the GP with its std) and ``test_mae_mN`` on 1,000 held-out samples of the same
synthetic smooth force map (2 mN label noise).
"""

from __future__ import annotations

import logging

import numpy as np

from hybridforce.bench.records import record
from hybridforce.estimators.gaussian_process import GaussianProcessForceEstimator
from hybridforce.estimators.linear import LinearForceEstimator
from hybridforce.metrics import mean_absolute_error
from hybridforce.timing import time_calls

__all__ = ["run", "synthetic_descriptors"]

logger = logging.getLogger(__name__)

N_FEATURES = 30
N_TEST = 1000
DEFAULT_N = 5000
_LATENCY_CALLS = 200


def synthetic_descriptors(n, n_features=N_FEATURES, *, seed=0, noise_N=0.002):
    """Descriptors and forces of a smooth synthetic force map.

    Returns
    -------
    X : ndarray of shape (n, n_features)
    y : ndarray of shape (n, 3)
        Forces (N) that depend non-linearly on the first five features, plus label noise.
    """
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, n_features))
    y = np.c_[0.02 * np.sin(X[:, 0]) + 0.01 * X[:, 1],
              0.02 * np.tanh(X[:, 2]),
              0.05 + 0.03 * X[:, 3] + 0.01 * X[:, 4] ** 2]
    return X, y + rng.normal(scale=noise_N, size=y.shape)


def _benchmark(name, estimator, n, repeats, data, test):
    X, y = data
    X_test, y_test = test
    fit_s = float(np.median(time_calls(lambda: estimator.fit(X, y), repeats, warmup=0))) / 1e3
    return_std = {"return_std": True} if name == "gp" else {}
    rows = iter(range(10**9))

    def predict_one():
        i = next(rows) % len(X_test)
        estimator.predict(X_test[i: i + 1], **return_std)

    latency_ms = float(np.median(time_calls(predict_one, _LATENCY_CALLS, warmup=1)))
    mae_mN = 1e3 * mean_absolute_error(y_test, estimator.predict(X_test))
    extra = {"n_train": int(n), "n_features": X.shape[1]}
    if name == "gp":
        extra["approximation"] = estimator.approximation_
    logger.info("%s n=%d: fit %.3f s, MAE %.2f mN", name, n, fit_s, mae_mN)
    return [
        record(name, None, "fit_s", fit_s, "s", **extra),
        record(name, None, "predict_ms_per_sample", latency_ms, "ms", batch=1, **extra),
        record(name, None, "test_mae_mN", mae_mN, "mN", n_test=len(X_test), **extra),
    ]


def run(sizes=None, repeats=None, device=None, samples=None) -> list[dict]:
    """Benchmark records for ``linear`` and ``gp``.

    Parameters
    ----------
    sizes : ignored
        The estimators have no volume grid.
    repeats : int, optional
        Fits timed per estimator (default 3).
    device : ignored
        CPU only.
    samples : sequence of int, optional
        Training-set sizes (default 5,000).
    """
    sample_sizes = [int(s) for s in (samples or [DEFAULT_N])]
    repeats = repeats or 3
    test = synthetic_descriptors(N_TEST, seed=1, noise_N=0.0)
    records = []
    for n in sample_sizes:
        data = synthetic_descriptors(n)
        records += _benchmark("linear", LinearForceEstimator(alpha=1.0), n, repeats, data, test)
        records += _benchmark("gp", GaussianProcessForceEstimator(random_state=0), n, repeats,
                              data, test)
    return records
