"""CNNForceEstimator: training, determinism, persistence and input checks (16³, width 4)."""

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file
from scipy import ndimage
from sklearn.base import clone

from hybridforce.data import DatasetWriter, load_dataset
from hybridforce.errors import InputError
from hybridforce.estimators import load_estimator, save_estimator
from hybridforce.estimators.nets import ARCHITECTURES, CNNForceEstimator

SIZE = 16


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _pairs(n, seed=0, size=SIZE):
    """Pairs whose deformed volume is the reference translated in proportion to the force.

    Fz (0 to 0.3 N) pushes the texture up to 2.4 voxels along Z, Fx and Fy (±0.05 N) up to
    ±1 voxel laterally: a force the networks can read from the images.
    """
    rng = np.random.default_rng(seed)
    ref = ndimage.gaussian_filter(rng.random((size,) * 3), 1.5)
    ref = ((ref - ref.min()) / (ref.max() - ref.min())).astype(np.float32)
    y = np.column_stack([rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.05, n),
                         rng.uniform(0.0, 0.3, n)])
    X = np.empty((n, 2, size, size, size), np.float32)
    for i, (fx, fy, fz) in enumerate(y):
        X[i, 0] = ref
        X[i, 1] = ndimage.shift(ref, (8 * fz, 20 * fy, 20 * fx), order=1, mode="nearest")
    return X, y


def _tiny(**params):
    base = dict(width=4, batch_size=4, max_epochs=2, learning_rate=3e-3, device="cpu",
                n_threads=1)
    base.update(params)
    return CNNForceEstimator(**base)


def _same_weights(a, b):
    sa, sb = a.network_.state_dict(), b.network_.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.slow
def test_tiny_siamcnn_overfits_16_pairs():
    X, y = _pairs(16)
    est = _tiny(batch_size=8, max_epochs=100, patience=100, lr_patience=100).fit(X, y)
    losses = [h["train_loss"] for h in est.history_]
    assert losses[-1] <= 0.1 * losses[0]  # training loss falls by at least 90 %
    # Eval-mode predictions beat predicting the mean force by a wide margin.
    mse = np.mean(((est.predict(X) - y) / est.y_scale_) ** 2)
    baseline = np.mean(((y - y.mean(axis=0)) / est.y_scale_) ** 2)
    assert mse < 0.3 * baseline
    assert est.train_time_s_ > 0 and est.n_epochs_ == 100


@pytest.mark.parametrize("name", sorted(ARCHITECTURES))
def test_every_variant_fits_and_predicts_forces(name):
    X, y = _pairs(6)
    est = _tiny(architecture=name, max_epochs=1).fit(X, y)
    pred = est.predict(X[:5], batch_size=2)
    assert pred.shape == (5, 3) and pred.dtype == np.float64 and np.all(np.isfinite(pred))
    assert est.volume_shape_ == (SIZE,) * 3


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_two_cpu_runs_with_one_seed_give_identical_weights(precision):
    X, y = _pairs(8)
    a = _tiny(random_state=3, precision=precision).fit(X, y)
    b = _tiny(random_state=3, precision=precision).fit(X, y)
    c = _tiny(random_state=4, precision=precision).fit(X, y)
    assert a.precision_ == b.precision_ == precision
    assert _same_weights(a, b)
    assert not _same_weights(a, c)
    np.testing.assert_array_equal(a.predict(X), b.predict(X))
    assert [h["train_loss"] for h in a.history_] == [h["train_loss"] for h in b.history_]


def test_save_load_gives_identical_predictions(tmp_path):
    X, y = _pairs(8)
    est = _tiny(architecture="diffcnn_minus").fit(X, y)
    save_estimator(est, tmp_path / "cnn")
    document = json.loads((tmp_path / "cnn" / "model.json").read_text())
    assert document["class"] == "CNNForceEstimator"
    weights = load_file(str(tmp_path / "cnn" / "model.safetensors"))
    assert len([k for k in weights if k.startswith("network.")]) == \
        len(est.network_.state_dict())
    loaded = load_estimator(tmp_path / "cnn")
    assert isinstance(loaded, CNNForceEstimator)
    np.testing.assert_array_equal(loaded.predict(X), est.predict(X))
    np.testing.assert_array_equal(loaded.y_scale_, est.y_scale_)
    assert loaded.get_params() == est.get_params()
    assert loaded.history_ == est.history_


def test_best_checkpoint_is_kept_and_validation_drives_it():
    X, y = _pairs(12, seed=1)
    X_val, y_val = _pairs(6, seed=2)
    est = _tiny(max_epochs=5, patience=5, learning_rate=3e-2).fit(X, y, X_val, y_val)
    val = [h["val_loss"] for h in est.history_]
    assert est.best_epoch_ == int(np.argmin(val)) + 1
    mse = np.mean(((est.predict(X_val) - y_val) / est.y_scale_) ** 2)
    np.testing.assert_allclose(mse, min(val), rtol=1e-4)


def test_learning_rate_halves_on_plateau_and_training_stops_early():
    X, y = _pairs(4)
    # Steps too small to gain 1 % per epoch: a plateau from the first epoch on. In float32:
    # under bfloat16 the order of the shuffled batch alone moves a tiny training-mode
    # network's loss by several per cent.
    est = _tiny(max_epochs=20, patience=3, lr_patience=1, learning_rate=1e-9,
                tol=0.01, precision="float32").fit(X, y)
    assert est.n_epochs_ == 4 and est.best_epoch_ == 1
    assert est.stopped_by_ == "early_stopping"
    lrs = [h["lr"] for h in est.history_]
    assert lrs[0] == 1e-9  # the rate each epoch trained with
    assert lrs[-1] < lrs[0] and all(b in (a, a / 2) for a, b in zip(lrs, lrs[1:]))


def test_time_budget_stops_training():
    X, y = _pairs(8)
    est = _tiny(max_epochs=50, patience=50, max_train_time_s=1e-3).fit(X, y)
    assert est.n_epochs_ == 1
    assert est.stopped_by_ == "budget"


def test_what_stopped_training_is_recorded_and_saved(tmp_path):
    X, y = _pairs(8, seed=3)
    X_val, y_val = _pairs(4, seed=4)
    budget = _tiny(max_epochs=50, patience=50, max_train_time_s=1e-3).fit(X, y, X_val, y_val)
    # Too small a learning rate to gain 1 % per epoch: early stopping after `patience`.
    early = _tiny(max_epochs=50, patience=2, learning_rate=1e-9, tol=0.01,
                  precision="float32").fit(X, y, X_val, y_val)
    full = _tiny(max_epochs=3, patience=50).fit(X, y, X_val, y_val)
    assert (budget.stopped_by_, early.stopped_by_, full.stopped_by_) == \
        ("budget", "early_stopping", "max_epochs")
    assert budget.n_epochs_ == 1 and early.n_epochs_ == 3 and full.n_epochs_ == 3
    for est in (budget, early, full):
        assert [h["epoch"] for h in est.history_] == list(range(1, est.n_epochs_ + 1))
        assert all(set(h) == {"epoch", "train_loss", "val_loss", "lr", "time_s"}
                   for h in est.history_)
        assert all(h["val_loss"] is not None and h["lr"] > 0 for h in est.history_)
        times = [h["time_s"] for h in est.history_]
        assert times == sorted(times) and times[-1] <= est.train_time_s_
        save_estimator(est, tmp_path / est.stopped_by_)
        loaded = load_estimator(tmp_path / est.stopped_by_)
        assert loaded.stopped_by_ == est.stopped_by_ and loaded.history_ == est.history_
        assert (loaded.precision_, loaded.memory_format_) == \
            (est.precision_, est.memory_format_)


def test_precision_auto_follows_the_cpu_and_the_measured_plan():
    from hybridforce.estimators.nets import layout_check, runtime

    X, y = _pairs(6)
    for name, plan in runtime.CPU_TRAINING_PLAN.items():
        est = _tiny(architecture=name, max_epochs=1).fit(X, y)
        fast = plan.bf16_faster and runtime.cpu_bf16_support() is not None
        assert est.precision_ == ("bfloat16" if fast else "float32"), name
        checked = layout_check.channels_last_works(ARCHITECTURES[name].spatial_dims)
        assert est.memory_format_ == ("channels_last" if est.precision_ in plan.channels_last
                                      and checked else "contiguous"), name
    assert _tiny(precision="bfloat16", mixed_precision=False).fit(X, y).precision_ == \
        "float32"
    with pytest.raises(InputError, match="did you mean 'bfloat16'"):
        _tiny(precision="bfloat15").fit(X, y)


def _write_dataset(path, X, y):
    with DatasetWriter(path, shape=X.shape[2:], spacing_mm=(0.04, 0.16, 0.16),
                       n_references=len(X), n_samples=len(X)) as w:
        for i, (pair, force) in enumerate(zip(X, y)):
            w.write_reference(i, pair[0])
            w.write_sample(i, reference_index=i, deformed=pair[1], force=force)
    return load_dataset(path)


def test_training_streams_from_the_hdf5_file_with_workers(tmp_path):
    X, y = _pairs(8)
    ds = _write_dataset(tmp_path / "pairs.h5", X, y)
    pairs = ds.pairs()
    in_memory = _tiny().fit(np.asarray(pairs), ds.forces)
    streamed = _tiny(num_workers=2).fit(pairs, ds.forces)
    assert _same_weights(in_memory, streamed)
    np.testing.assert_array_equal(streamed.predict(pairs.subset(slice(2, 6))),
                                  in_memory.predict(np.asarray(pairs)[2:6]))


def test_wrong_shapes_and_names_are_refused_clearly():
    X, y = _pairs(4)
    est = _tiny(max_epochs=1).fit(X, y)
    with pytest.raises(InputError, match=r"trained on \(16, 16, 16\).*\(n, 2, 16, 16, 16\)"):
        est.predict(np.zeros((2, 2, 16, 16, 8), np.float32))
    with pytest.raises(InputError, match=r"expected pairs of volumes of shape"):
        est.predict(X[:, 1])
    with pytest.raises(InputError, match=r"expected pairs"):
        _tiny().fit(X[:, :1], y)
    with pytest.raises(InputError, match=r"y: expected targets of shape \(4, m\)"):
        _tiny().fit(X, y[:3])
    with pytest.raises(InputError, match=r"y_val: expected targets of shape \(4, 3\)"):
        _tiny().fit(X, y, X, y[:, :2])
    with pytest.raises(InputError, match="did you mean 'siamcnn'"):
        _tiny(architecture="siamcn").fit(X, y)
    with pytest.raises(InputError, match="concat_after"):
        _tiny(concat_after=12).fit(X, y)
    with pytest.raises(InputError, match="X_val"):
        _tiny().fit(X, y, X_val=X)


def test_inference_layout_does_not_change_the_estimates():
    # Multi-threaded CPU inference switches to channels-last memory; same forces.
    X, y = _pairs(4)
    est = _tiny(max_epochs=1).fit(X, y)
    one_thread = est.predict(X)
    est.set_params(n_threads=2)
    np.testing.assert_allclose(est.predict(X), one_thread, rtol=1e-4, atol=1e-6)
    est.set_params(n_threads=1)
    np.testing.assert_allclose(est.predict(X), one_thread, rtol=1e-4, atol=1e-6)


def test_a_cuda_model_loads_on_a_machine_without_cuda(monkeypatch, caplog):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    X, y = _pairs(4)
    est = _tiny(max_epochs=1).fit(X, y)
    config, arrays = est._get_state()
    config["params"]["device"] = "cuda"
    loaded = CNNForceEstimator._from_state(config, arrays)
    assert loaded.device_ == "cpu" and "loading it on the CPU" in caplog.text
    np.testing.assert_array_equal(loaded.predict(X), est.predict(X))
    with pytest.raises(InputError, match="CUDA is not available"):
        _tiny(device="cuda").fit(X, y)
    with pytest.raises(InputError, match="device 'tpu'"):
        _tiny(device="tpu").fit(X, y)


def test_input_shape_area_averages_every_pair_before_the_network(tmp_path):
    from hybridforce.estimators.nets.data import area_average

    X, y = _pairs(6, size=32)
    X = np.ascontiguousarray(X[..., :16, :16])  # a tall grid: 32 x 16 x 16
    est = _tiny(input_shape=(16, 16, 16), max_epochs=1).fit(X, y, X[:2], y[:2])
    assert (est.volume_shape_, est.grid_shape_, est.input_shape_) == \
        ((32, 16, 16), (16, 16, 16), (2, 16, 16, 16))
    pred = est.predict(X, batch_size=4)
    assert pred.shape == (6, 3) and np.all(np.isfinite(pred))
    # The same as training and predicting on the area-averaged pairs themselves.
    coarse = area_average(X, (16, 16, 16))
    plain = _tiny(max_epochs=1).fit(coarse, y, coarse[:2], y[:2])
    assert _same_weights(est, plain)
    np.testing.assert_array_equal(pred, plain.predict(coarse, batch_size=4))
    with pytest.raises(InputError, match=r"trained on \(32, 16, 16\)"):
        est.predict(coarse)
    save_estimator(est, tmp_path / "cnn")
    loaded = load_estimator(tmp_path / "cnn")
    assert loaded.input_shape == (16, 16, 16) and loaded.get_params() == est.get_params()
    assert loaded.grid_shape_ == (16, 16, 16)
    np.testing.assert_array_equal(loaded.predict(X), est.predict(X))
    assert clone(est).get_params() == est.get_params()


def test_a_model_saved_before_input_shape_loads_on_its_own_grid():
    X, y = _pairs(4)
    est = _tiny(max_epochs=1).fit(X, y)
    config, arrays = est._get_state()
    assert config["params"].pop("input_shape") is None
    loaded = CNNForceEstimator._from_state(config, arrays)
    assert loaded.input_shape is None and loaded.grid_shape_ == (SIZE,) * 3
    np.testing.assert_array_equal(loaded.predict(X), est.predict(X))


@pytest.mark.parametrize("bad", [(8, 8), (8, 8, 8, 8), (8, 0, 8), (8, -1, 8), (8.0, 8, 8),
                                 (True, 8, 8), "888", 8])
def test_bad_input_shapes_are_refused(bad):
    X, y = _pairs(4)
    with pytest.raises(InputError, match="'input_shape' parameter of CNNForceEstimator"):
        _tiny(input_shape=bad).fit(X, y)


@pytest.mark.parametrize("grid", [(32, 16, 16), (16, 16, 17)])
def test_input_shape_may_not_upsample(grid):
    X, y = _pairs(4)
    with pytest.raises(InputError, match=r"must not exceed the data's grid \(16, 16, 16\)"):
        _tiny(input_shape=grid).fit(X, y)
    # a list, as a study YAML gives it, is a grid as well
    assert _tiny(input_shape=[8, 16, 4], max_epochs=1).fit(X, y).input_shape_ == (2, 8, 16, 4)


# -- the memory layout: measured, checked on this CPU, overridable ------------------------------
def test_a_layout_that_fails_the_self_check_is_never_chosen(monkeypatch):
    from hybridforce.estimators.nets import layout_check

    monkeypatch.setattr(layout_check, "channels_last_works", lambda dims: False)
    X, y = _pairs(6)
    for name in ("siamcnn", "surfcnn_mip"):      # both in channels-last by the plan
        est = _tiny(architecture=name, max_epochs=1).fit(X, y)
        assert est.memory_format_ == "contiguous", name
        with pytest.raises(InputError, match="^memory_format 'channels_last': the [23]D "
                           "channels-last kernels failed this CPU's self-check .*use 'auto' "
                           "or 'contiguous'$"):
            _tiny(architecture=name, max_epochs=1, memory_format="channels_last").fit(X, y)


def test_the_layout_can_be_fixed_by_the_caller(monkeypatch):
    from hybridforce.estimators.nets import layout_check

    monkeypatch.setattr(layout_check, "channels_last_works", lambda dims: True)
    X, y = _pairs(6)
    fixed = _tiny(architecture="diffcnn_minus", max_epochs=1,   # contiguous by the plan
                  memory_format="channels_last").fit(X, y)
    assert fixed.memory_format_ == "channels_last"
    plain = _tiny(architecture="siamcnn", max_epochs=1, memory_format="contiguous").fit(X, y)
    assert plain.memory_format_ == "contiguous"
    with pytest.raises(InputError, match="did you mean 'channels_last'"):
        _tiny(memory_format="channel_last").fit(X, y)


def test_the_self_check_reads_a_crash_or_a_mismatch_as_no():
    import signal
    import sys

    from hybridforce.estimators.nets.layout_check import run_probe

    abort = [sys.executable, "-c", "import os; print('free(): invalid next size'); "
             "os.abort()"]
    verdict = run_probe(abort)
    assert verdict["works"] is False
    assert verdict["reason"] == (f"the check died with {signal.SIGABRT.name} "
                                 "(free(): invalid next size)")
    assert run_probe([sys.executable, "-c", "raise SystemExit(3)"])["works"] is False
    assert run_probe([sys.executable, "-c", "import time; time.sleep(5)"],
                     timeout=0.5)["reason"] == "the check did not finish within 0.5 s"
    assert run_probe([sys.executable, "-c", "pass"])["works"] is True


def test_the_self_check_runs_once_per_machine(tmp_path, monkeypatch):
    from hybridforce.estimators.nets import layout_check

    monkeypatch.setenv("HYBRIDFORCE_CACHE_DIR", str(tmp_path))
    runs = []
    monkeypatch.setattr(layout_check, "run_probe", lambda command: runs.append(command) or {
        "works": False, "reason": "the check died with SIGSEGV"})
    layout_check.channels_last_works.cache_clear()
    try:
        assert layout_check.channels_last_works(2) is False
        layout_check.channels_last_works.cache_clear()       # a new process
        assert layout_check.channels_last_works(2) is False
        assert len(runs) == 1 and "_probe(2)" in runs[0][-1]
        saved = json.loads((tmp_path / "layout-checks.json").read_text())
        assert [v["works"] for v in saved.values()] == [False]
    finally:
        layout_check.channels_last_works.cache_clear()


def test_the_probe_itself_agrees_on_the_default_layout():
    """The child's comparison is sound: two runs in the default layout agree exactly."""
    import torch

    from hybridforce.estimators.nets.layout_check import _agree, _gradients
    from hybridforce.estimators.nets.network import ForceResNet

    net = ForceResNet(spatial_dims=2, siamese=True, width=4).eval()
    x = torch.rand(2, 2, 16, 16)
    a = _gradients(net, x, torch.contiguous_format)
    assert _agree(a, _gradients(net, x, torch.contiguous_format))
    assert not _agree(a, [g * 1.01 for g in a])
