"""``hybridforce bench estimators``: fit time, predict latency and accuracy of the estimators.

The estimators work on descriptor matrices, not on volume grids, so the records' ``size``
is the number of training samples ``n`` (30 features each, as a flow + surface descriptor
set). Entries of ``sizes`` of at least 100 are read as such training-set sizes
(``--sizes 1000 5000``); the grid-edge defaults (32, 64) are replaced by ``n = 5000``.

Names and metrics: ``linear`` and ``gp``, each with ``fit_s`` (median over ``repeats``
fits), ``predict_ms_per_sample`` (median latency of a one-sample prediction, as in a live
stream; the GP with its std) and ``test_mae_mN`` on 1,000 held-out samples of the same
synthetic smooth force map (2 mN label noise).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from hybridforce.benchmarks import record
from hybridforce.estimators.gaussian_process import GaussianProcessForceEstimator
from hybridforce.estimators.linear import LinearForceEstimator

__all__ = ["run", "synthetic_descriptors"]

logger = logging.getLogger(__name__)

N_FEATURES = 30
N_TEST = 1000
DEFAULT_N = 5000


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


def _median_time(function, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def _benchmark(name, estimator, n, repeats, data, test):
    X, y = data
    X_test, y_test = test
    fit_s = _median_time(lambda: estimator.fit(X, y), repeats)
    return_std = {"return_std": True} if name == "gp" else {}
    estimator.predict(X_test[:1], **return_std)                  # warm-up
    latencies = []
    for i in range(200):
        start = time.perf_counter()
        estimator.predict(X_test[i: i + 1], **return_std)
        latencies.append(time.perf_counter() - start)
    mae_mN = 1e3 * float(np.abs(estimator.predict(X_test) - y_test).mean())
    extra = {"n_features": X.shape[1]}
    if name == "gp":
        extra["approximation"] = estimator.approximation_
    logger.info("%s n=%d: fit %.3f s, MAE %.2f mN", name, n, fit_s, mae_mN)
    return [
        record(name, n, "fit_s", fit_s, "s", **extra),
        record(name, n, "predict_ms_per_sample", 1e3 * float(np.median(latencies)), "ms",
               batch=1, **extra),
        record(name, n, "test_mae_mN", mae_mN, "mN", n_test=len(X_test), **extra),
    ]


def run(sizes=None, repeats=None, device=None):
    """Benchmark records for ``linear`` and ``gp`` (``device`` is ignored: CPU only)."""
    sample_sizes = [int(s) for s in (sizes or []) if int(s) >= 100] or [DEFAULT_N]
    repeats = repeats or 3
    test = synthetic_descriptors(N_TEST, seed=1, noise_N=0.0)
    records = []
    for n in sample_sizes:
        data = synthetic_descriptors(n)
        records += _benchmark("linear", LinearForceEstimator(alpha=1.0), n, repeats, data, test)
        records += _benchmark("gp", GaussianProcessForceEstimator(random_state=0), n, repeats,
                              data, test)
    return records
