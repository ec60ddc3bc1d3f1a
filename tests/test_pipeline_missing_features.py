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


def test_the_std_calibrated_on_validation_pairs_matches_their_errors(tmp_path):
    from hybridforce.estimators import GaussianProcessForceEstimator
    from hybridforce.pipeline import InputContract
    from hybridforce.pipeline.force_pipeline import rms_z_scores

    rng = np.random.default_rng(3)
    F = rng.uniform(-1, 1, size=(120, 2))
    y = np.c_[np.sin(2 * F[:, 0]), F[:, 1] ** 2, F.sum(axis=1)] + rng.normal(0, 0.05, (120, 3))
    contract = InputContract(shape=(16, 16, 16), spacing_mm=(0.1, 0.1, 0.1))

    def pipeline(calibration):
        pipe = ForcePipeline([], GaussianProcessForceEstimator(random_state=0),
                             contract=contract, std_calibration=calibration)
        pipe.features = [object()]
        return pipe.fit_features(F[:80], y[:80], F[80:100], y[80:100], widths=[2])

    plain, calibrated = pipeline("none"), pipeline("validation")
    assert plain.std_scale_ is None
    mean, std = plain.predict_features(F[80:100], return_std=True)
    expected = np.sqrt(np.mean(((y[80:100] - mean) / std) ** 2, axis=0))
    np.testing.assert_allclose(calibrated.std_scale_, expected)
    np.testing.assert_allclose(rms_z_scores(y[80:100], mean, std * expected), 1.0)
    m2, s2 = calibrated.predict_features(F[100:], return_std=True)
    m1, s1 = plain.predict_features(F[100:], return_std=True)
    np.testing.assert_allclose(m2, m1)
    np.testing.assert_allclose(s2, s1 * expected)
    with pytest.raises(InputError, match="std_calibration"):
        ForcePipeline([], None, std_calibration="test")


def test_a_saved_std_scale_is_loaded_and_checked(tmp_path):
    import json

    from hybridforce.estimators import GaussianProcessForceEstimator
    from hybridforce.features import FlowFeatures
    from hybridforce.pipeline import InputContract

    rng = np.random.default_rng(4)
    F = rng.normal(size=(60, 2))
    y = np.c_[F[:, 0], F[:, 1], F.sum(axis=1)] + rng.normal(0, 0.1, (60, 3))
    contract = InputContract(shape=(16, 16, 16), spacing_mm=(0.1, 0.1, 0.1))
    pipe = ForcePipeline([FlowFeatures(spacing_mm=(0.1, 0.1, 0.1))],
                         GaussianProcessForceEstimator(random_state=0), contract=contract,
                         std_calibration="validation")
    pipe.fit_features(F[:40], y[:40], F[40:], y[40:], widths=[2])
    pipe.save(tmp_path / "m")
    loaded = ForcePipeline.load(tmp_path / "m")
    np.testing.assert_array_equal(loaded.std_scale_, pipe.std_scale_)
    np.testing.assert_allclose(loaded.predict_features(F[:3], return_std=True)[1],
                               pipe.predict_features(F[:3], return_std=True)[1])
    doc = json.loads((tmp_path / "m" / "pipeline.json").read_text())
    doc["std_scale"] = [1.0, -2.0, 1.0]
    (tmp_path / "m" / "pipeline.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="std_scale must be 3 finite positive"):
        ForcePipeline.load(tmp_path / "m")
