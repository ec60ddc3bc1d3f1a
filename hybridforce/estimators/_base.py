"""Helpers shared by the feature-matrix estimators: standardisation and feature names.

The estimators of this package take descriptor matrices ``X`` of shape
``(n_samples, n_features)`` and forces ``y`` of shape ``(n_samples, 3)`` in newtons. Feature
names come either from a :class:`pandas.DataFrame` (scikit-learn's ``feature_names_in_``) or
from the estimator's ``feature_names`` parameter, for plain arrays produced by the feature
transformers (``get_feature_names_out()``).
"""

from __future__ import annotations

import warnings

import numpy as np
from sklearn.utils.validation import validate_data

from hybridforce.errors import InputError

__all__ = ["standardization", "set_feature_names", "validate_predict_X",
           "feature_names", "check_state_shapes"]


def standardization(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and scales of ``X``; constant columns get scale 1 (not 0).

    Parameters
    ----------
    X : ndarray of shape (n_samples, n_columns)

    Returns
    -------
    mean, scale : ndarray of shape (n_columns,)
    """
    mean = X.mean(axis=0)
    scale = X.std(axis=0)
    scale[scale < 10 * np.finfo(scale.dtype).eps * np.maximum(1.0, np.abs(mean))] = 1.0
    return mean, scale


def set_feature_names(estimator, n_features: int) -> None:
    """Set ``estimator.feature_names_in_`` from its ``feature_names`` parameter, if given.

    Call right after ``validate_data(..., reset=True)``, which sets ``feature_names_in_``
    for DataFrames (and deletes it for arrays).
    """
    names = getattr(estimator, "feature_names", None)
    if names is None:
        return
    names = np.asarray([str(name) for name in names], dtype=object)
    if names.shape != (n_features,):
        raise InputError(
            f"{type(estimator).__name__}: feature_names has {names.size} names but X has "
            f"{n_features} features; give one name per column of X"
        )
    from_frame = getattr(estimator, "feature_names_in_", None)
    if from_frame is not None and not np.array_equal(from_frame, names):
        raise InputError(
            f"{type(estimator).__name__}: feature_names {list(names)} differ from the "
            f"DataFrame columns {list(from_frame)}; pass one or the other"
        )
    estimator.feature_names_in_ = names


def validate_predict_X(estimator, X) -> np.ndarray:
    """Validate ``X`` at predict time, as ``validate_data(reset=False)`` does.

    When the names came from the ``feature_names`` parameter, plain arrays are the expected
    input, so scikit-learn's "X does not have valid feature names" warning is not raised.
    """
    if getattr(estimator, "feature_names", None) is None:
        return validate_data(estimator, X, reset=False)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="X does not have valid feature names")
        return validate_data(estimator, X, reset=False)


def feature_names(estimator) -> list[str]:
    """The fitted feature names, or ``x0, x1, ...`` when none were given."""
    names = getattr(estimator, "feature_names_in_", None)
    if names is None:
        return [f"x{i}" for i in range(estimator.n_features_in_)]
    return [str(name) for name in names]


def check_state_shapes(arrays: dict, expected: dict, what: str) -> None:
    """Raise ValueError unless every array has its expected shape.

    ``expected`` maps array names to shapes whose entries are ints or names; a name takes
    its value from the first array that uses it, and every other use must agree (so that a
    coefficient matrix and the feature means cannot disagree on the number of features).
    """
    sizes: dict[str, int] = {}
    for name, shape in expected.items():
        if name not in arrays:
            continue
        actual = np.shape(arrays[name])
        if len(actual) != len(shape):
            raise ValueError(f"{what}: array {name!r} has shape {actual}, expected "
                             f"{len(shape)} dimensions")
        for size, dim in zip(actual, shape):
            want = sizes.setdefault(dim, size) if isinstance(dim, str) else dim
            if size != want:
                raise ValueError(f"{what}: array {name!r} has shape {actual}; its dimension "
                                 f"{dim!r} should be {want}")
