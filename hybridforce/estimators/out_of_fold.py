"""Out-of-fold estimates by group: every row estimated by a model that never saw its group.

A smoother's calibration needs the errors an estimator makes on sequences it was not fitted
on; the estimates of its own training rows are overfit. scikit-learn's
``cross_val_predict`` cannot pass ``return_std`` to ``predict``, hence this small helper.
"""

from __future__ import annotations

import numpy as np
from sklearn.base import clone

__all__ = ["out_of_fold_estimates"]


def out_of_fold_estimates(estimator, F, y, groups, *, n_folds: int = 5,
                          return_std: bool = False):
    """Estimates of every row by a clone of ``estimator`` fitted without its group.

    The groups (whole sequences) are dealt round-robin into ``n_folds`` folds; each fold is
    predicted by a clone fitted on the others, so the estimates carry the errors of unseen
    sequences, which is what a smoother's calibration needs.

    Parameters
    ----------
    estimator : scikit-learn regressor
        Unfitted or fitted; it is cloned, never changed.
    F : ndarray of shape (n, k)
        Features.
    y : ndarray of shape (n, 3)
        Forces (N).
    groups : ndarray of shape (n,)
        Sequence label of each row.
    n_folds : int
        At most this many folds (fewer with fewer groups).
    return_std : bool
        Also return the predictive std (the estimator must support ``return_std``).

    Returns
    -------
    (mean, std) : ndarrays of shape (n, 3), or None
        ``std`` is None unless ``return_std``; None altogether with fewer than two groups.
    """
    labels = np.unique(groups)
    n_folds = min(int(n_folds), labels.size)
    if n_folds < 2:
        return None
    fold_of = {g: i % n_folds for i, g in enumerate(labels)}
    fold = np.array([fold_of[g] for g in groups])
    mean = np.empty((len(F), 3))
    std = np.empty((len(F), 3)) if return_std else None
    for k in range(n_folds):
        held = fold == k
        model = clone(estimator).fit(F[~held], y[~held])
        if return_std:
            mean[held], std[held] = model.predict(F[held], return_std=True)
        else:
            mean[held] = model.predict(F[held])
    return mean, std
