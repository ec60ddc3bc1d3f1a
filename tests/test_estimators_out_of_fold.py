"""Out-of-fold estimates by group."""

import numpy as np
from sklearn.dummy import DummyRegressor

from hybridforce.estimators.out_of_fold import out_of_fold_estimates


def test_out_of_fold_estimates_never_see_their_own_sequence():
    rng = np.random.default_rng(0)
    groups = np.repeat([3, 7, 8, 11, 20, 21, 40], 5)
    y = rng.normal(size=(groups.size, 3))
    F = rng.normal(size=(groups.size, 2))
    mean, std = out_of_fold_estimates(DummyRegressor(), F, y, groups, n_folds=3)
    assert std is None
    labels = np.unique(groups)
    for k in range(3):   # groups dealt round-robin: fold k holds labels[k::3]
        held = np.isin(groups, labels[k::3])
        np.testing.assert_allclose(mean[held], np.broadcast_to(y[~held].mean(0), mean[held].shape))
    assert out_of_fold_estimates(DummyRegressor(), F[:5], y[:5], groups[:5]) is None
