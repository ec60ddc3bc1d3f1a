"""Pickle-free persistence: identical reloads, refusal of tampered, foreign and unknown files."""

import json

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.estimators import (
    GaussianProcessForceEstimator,
    KalmanForceSmoother,
    LinearForceEstimator,
    load_estimator,
    register_model_class,
    save_estimator,
)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(120, 4))
    y = np.c_[0.01 * np.sin(X[:, 0]), 0.02 * X[:, 1], 0.05 + 0.01 * X[:, 2] ** 2]
    return X, y + rng.normal(scale=1e-3, size=y.shape), rng.normal(size=(15, 4))


@pytest.mark.parametrize("estimator", [
    LinearForceEstimator(alpha=0.5, feature_names=["a", "b", "c", "d"]),
    GaussianProcessForceEstimator(random_state=0),
    GaussianProcessForceEstimator(kernel="rbf", max_exact_samples=50, n_inducing=30,
                                  random_state=0),
], ids=["linear", "gp_exact", "gp_dtc"])
def test_reload_gives_identical_predictions(estimator, data, tmp_path):
    X, y, Xt = data
    estimator.fit(X, y)
    save_estimator(estimator, tmp_path / "model")
    assert sorted(p.name for p in (tmp_path / "model").iterdir()) == [
        "model.json", "model.safetensors"]
    document = json.loads((tmp_path / "model" / "model.json").read_text())
    assert document["format"] == "hybridforce.model"
    assert document["class"] == type(estimator).__name__
    assert document["label_scaling"]["mean_N"] == pytest.approx(y.mean(axis=0).tolist())
    loaded = load_estimator(tmp_path / "model")
    assert type(loaded) is type(estimator)
    assert loaded.get_params() == estimator.get_params()
    if isinstance(estimator, GaussianProcessForceEstimator):
        expected, expected_std = estimator.predict(Xt, return_std=True)
        got, got_std = loaded.predict(Xt, return_std=True)
        np.testing.assert_array_equal(got_std, expected_std)
        np.testing.assert_array_equal(loaded.length_scales_, estimator.length_scales_)
    else:
        expected, got = estimator.predict(Xt), loaded.predict(Xt)
        assert list(loaded.feature_names_in_) == ["a", "b", "c", "d"]
        assert document["feature_names"] == ["a", "b", "c", "d"]
    np.testing.assert_array_equal(got, expected)


def test_kalman_smoother_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    z = np.cumsum(rng.normal(scale=0.01, size=(80, 3)), axis=0)
    smoother = KalmanForceSmoother(model="random_walk").fit(z)
    load = load_estimator(save_estimator(smoother, tmp_path / "kalman"))
    np.testing.assert_array_equal(load.process_noise_, smoother.process_noise_)
    np.testing.assert_array_equal(load.smooth(z)[0], smoother.smooth(z)[0])
    unfitted = load_estimator(save_estimator(KalmanForceSmoother(process_noise=[1, 2, 3]),
                                             tmp_path / "unfitted"))
    assert unfitted.process_noise == [1.0, 2.0, 3.0]


def test_calibrated_kalman_smoother_keeps_its_model_error_std(tmp_path):
    rng = np.random.default_rng(2)
    t = np.arange(80) / 20.0
    y = np.c_[0.01 * np.sin(t), 0.02 * t, 0.1 * np.cos(t)]
    bias = np.cumsum(rng.normal(scale=0.004, size=(80, 3)), axis=0)    # slow, not white
    z = y + bias + rng.normal(scale=0.002, size=(80, 3))
    smoother = KalmanForceSmoother().calibrate(z, y, ts=t, groups=np.arange(80) // 20)
    assert smoother.model_error_std_.max() > 0
    load = load_estimator(save_estimator(smoother, tmp_path / "kalman"))
    np.testing.assert_array_equal(load.model_error_std_, smoother.model_error_std_)
    assert load.calibration_ == smoother.calibration_
    for run in ("filter", "smooth"):
        for a, b in zip(getattr(load, run)(z, ts=t), getattr(smoother, run)(z, ts=t)):
            np.testing.assert_array_equal(a, b)


def test_tampered_tensor_file_is_refused(data, tmp_path):
    X, y, _ = data
    directory = save_estimator(LinearForceEstimator().fit(X, y), tmp_path / "model")
    tensors = directory / "model.safetensors"
    payload = bytearray(tensors.read_bytes())
    payload[-1] ^= 0x01                                    # one flipped bit in a coefficient
    tensors.write_bytes(bytes(payload))
    with pytest.raises(InputError, match=r"model.safetensors: sha256 .* does not match"):
        load_estimator(directory)


def test_foreign_and_unknown_files_are_refused(data, tmp_path):
    X, y, _ = data
    directory = save_estimator(LinearForceEstimator().fit(X, y), tmp_path / "model")
    model_file = directory / "model.json"
    document = json.loads(model_file.read_text())

    model_file.write_text(json.dumps({"weights": [1, 2, 3]}))
    with pytest.raises(InputError, match=r"model.json: not a hybridforce model file"):
        load_estimator(directory)
    model_file.write_bytes(b"\x80\x04\x95 pickle bytes")
    with pytest.raises(InputError, match="not a hybridforce model file"):
        load_estimator(model_file)
    model_file.write_text(json.dumps({**document, "class": "LinearForceEstimatr"}))
    with pytest.raises(InputError, match="did you mean 'LinearForceEstimator'"):
        load_estimator(directory)
    model_file.write_text(json.dumps({**document, "class": "os.system"}))
    with pytest.raises(InputError, match="unknown model class 'os.system'"):
        load_estimator(directory)
    with pytest.raises(InputError, match="no such file"):
        load_estimator(tmp_path / "elsewhere")


def test_only_persistable_registered_classes_are_saved(tmp_path):
    class Plain:
        pass

    with pytest.raises(TypeError, match="_get_state"):
        register_model_class(Plain)
    with pytest.raises(InputError, match="neither a registered model class .* nor a "
                       "plugin.s estimator or smoother"):
        save_estimator(Plain(), tmp_path / "plain")
