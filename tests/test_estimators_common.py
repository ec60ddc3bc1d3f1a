"""scikit-learn's common estimator checks for every estimator of hybridforce.estimators."""

import importlib.util
import os
import subprocess
import sys

import pytest
from sklearn.utils.estimator_checks import parametrize_with_checks

from hybridforce.estimators import (
    GaussianProcessForceEstimator,
    KalmanForceSmoother,
    LinearForceEstimator,
)

# A Kalman filter is sequential by design: each output row depends on the rows before it.
_SEQUENTIAL = {
    "check_methods_subset_invariance":
        "a filtered row depends on the earlier rows of its sequence",
    "check_methods_sample_order_invariance":
        "rows are filtered in time order (time stamps default to the row order)",
}


def _expected_failed_checks(estimator):
    return _SEQUENTIAL if isinstance(estimator, KalmanForceSmoother) else {}


# Checks that scikit-learn skips without optional packages this project does not depend on
# (array-API namespaces, pandas) are left out rather than reported as skipped.
_NEEDS = {
    "check_array_api_input": os.environ.get("SCIPY_ARRAY_API") == "1",
    "check_regressor_data_not_an_array": importlib.util.find_spec("pandas") is not None,
}


def _check_name(param):
    values = getattr(param, "values", param)
    check = values[1]
    return getattr(check, "func", check).__name__


def _runnable_checks(estimators):
    mark = parametrize_with_checks(estimators, expected_failed_checks=_expected_failed_checks)
    argnames, params = mark.args
    kept = [p for p in params if _NEEDS.get(_check_name(p), True)]
    return pytest.mark.parametrize(argnames, kept, **mark.kwargs)


@_runnable_checks(
    [LinearForceEstimator(), GaussianProcessForceEstimator(random_state=0),
     KalmanForceSmoother(), KalmanForceSmoother(model="random_walk", causal=False)]
)
def test_sklearn_compatible(estimator, check):
    check(estimator)


def test_importing_the_package_does_not_import_torch():
    code = ("import sys, hybridforce.estimators as e; "
            "from hybridforce.pipeline import registry; "
            "assert registry.component_class('estimator', 'ridge') is e.LinearForceEstimator; "
            "assert registry.names('architecture'); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
