"""A missing feature (NaN) is replaced by its mean over the training pairs, saved with the
pipeline, and the estimator never sees a NaN."""

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.estimators import LinearForceEstimator
from hybridforce.pipeline import ForcePipeline
from hybridforce.pipeline.force_pipeline import training_means


def _features(rng, n=40):
    F = rng.normal(size=(n, 3))
    y = F @ np.array([[1.0, 0.0, 0.5], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]])
    return F, y


def test_training_means_ignore_missing_rows_and_an_empty_column_gives_zero():
    F = np.array([[1.0, np.nan, np.nan], [3.0, 4.0, np.nan]])
    np.testing.assert_array_equal(training_means(F), [2.0, 4.0, 0.0])


def test_missing_features_are_filled_by_the_training_means(tmp_path):
    rng = np.random.default_rng(0)
    F, y = _features(rng)
    F_missing = F.copy()
    F_missing[::5, 1] = np.nan
    pipe = ForcePipeline([], LinearForceEstimator(alpha=1e-6))
    pipe.features = [object()]                  # a hybrid pipeline fitted on features
    pipe.fit_features(F_missing, y, widths=[3])
    mean = np.nanmean(F_missing[:, 1])
    np.testing.assert_allclose(pipe.feature_fill_[1], mean)
    filled = F_missing.copy()
    filled[::5, 1] = mean
    reference = LinearForceEstimator(alpha=1e-6).fit(filled, y)
    query = np.array([[0.3, np.nan, -0.2]])
    np.testing.assert_allclose(pipe.predict_features(query),
                               reference.predict(np.array([[0.3, mean, -0.2]])))
    with pytest.raises(InputError, match="fitted on 3 features"):
        pipe.predict_features(np.array([[np.nan, 1.0]]))


def test_the_fill_values_are_saved_with_the_pipeline(tmp_path):
    from hybridforce.features import FlowFeatures

    rng = np.random.default_rng(1)
    F, y = _features(rng)
    F[3, 2] = np.nan
    from hybridforce.pipeline import InputContract

    contract = InputContract(shape=(16, 16, 16), spacing_mm=(0.1, 0.1, 0.1))
    pipe = ForcePipeline([FlowFeatures(spacing_mm=(0.1, 0.1, 0.1))],
                         LinearForceEstimator(alpha=1e-3), contract=contract)
    pipe.fit_features(F, y, widths=[3])
    pipe.save(tmp_path / "m")
    loaded = ForcePipeline.load(tmp_path / "m")
    np.testing.assert_array_equal(loaded.feature_fill_, pipe.feature_fill_)
    query = np.array([[np.nan, 0.1, np.nan]])
    np.testing.assert_allclose(loaded.predict_features(query), pipe.predict_features(query))
