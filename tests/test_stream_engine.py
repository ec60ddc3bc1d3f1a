"""The streaming engine: validation, Kalman smoothing with real time steps, dropping, policy."""

import threading
import time

import numpy as np
import pytest

from hybridforce.estimators import KalmanForceSmoother
from hybridforce.pipeline import InputContract
from hybridforce.stream import StreamEngine, TcpSource, send_frames
from hybridforce.stream.protocol import Frame

SHAPE = (4, 4, 4)


class VoxelForceModel:
    """A model that reads its 'measured' force from the first three voxels of the volume.

    Lets a test choose exactly what the estimator measures (true force + known noise) and
    what std it reports, so that the engine's smoothing can be checked against the truth.
    """

    def __init__(self, std_N=0.01, delay_s=0.0, spacing_mm=None):
        self.contract = InputContract(shape=SHAPE, spacing_mm=spacing_mm)
        self.last_timings_ms = {}
        self.std_N = std_N
        self.delay_s = delay_s
        self.prepared = 0

    def prepare_reference(self, reference):
        self.prepared += 1

    def estimate(self, reference, deformed):
        if self.delay_s:
            time.sleep(self.delay_s)
        return deformed.reshape(-1)[:3] - reference.reshape(-1)[:3], np.full(3, self.std_N)


def _volume_with(force):
    v = np.zeros(SHAPE, dtype=np.float32)
    v.reshape(-1)[:3] = force
    return v


def _press_hold_release(n=120, rate_hz=20.0):
    t = np.arange(n) / rate_hz
    # smooth press (0 -> 0.2 N in Fz, small shear) then hold then release
    ramp = np.clip(np.minimum(t, t[-1] - t) / 1.5, 0, 1)
    force = np.stack([0.02 * ramp, -0.01 * ramp, 0.2 * ramp], axis=1)
    return t, force


def _frames(t, measured, truth, reference=None):
    frames = [Frame(np.zeros(SHAPE, np.float32) if reference is None else reference,
                    t=float(t[0]), index=0, reference=True)]
    for i, (ti, z, f) in enumerate(zip(t, measured, truth)):
        frames.append(Frame(_volume_with(z), t=float(ti), index=i + 1, force_N=f,
                            received=time.perf_counter()))
    return frames


def test_smoothing_beats_raw_and_two_sigma_band_is_honest():
    rng = np.random.default_rng(0)
    t, truth = _press_hold_release(n=300)
    noise_std = 0.01
    measured = truth + rng.normal(0, noise_std, truth.shape)
    smoother = KalmanForceSmoother()
    # fit the process noise on one sequence, stream another (as a study would)
    other = truth + rng.normal(0, noise_std, truth.shape)
    smoother.fit(other, truth, ts=t)
    engine = StreamEngine(VoxelForceModel(std_N=noise_std), smoother)
    estimates = [e for e in map(engine.process, _frames(t, measured, truth)) if e is not None]
    summary = engine.summary.as_dict()
    assert summary["valid"] == len(t) == len(estimates)
    assert summary["mae_smoothed_mN"] <= 0.7 * summary["mae_raw_mN"]
    assert 0.85 <= summary["coverage_2sigma"] <= 1.0
    # the raw std is the model's, and the raw MAE is the noise's: E|N(0, s)| = s sqrt(2/pi)
    assert summary["mae_raw_mN"] == pytest.approx(1e3 * noise_std * np.sqrt(2 / np.pi),
                                                  rel=0.1)
    assert summary["coverage_2sigma_raw"] == pytest.approx(0.954, abs=0.03)
    assert abs(summary["raw_error_lag1_autocorrelation"]) < 0.2   # white noise


def _slow_bias(rng, n, rho=0.98, std=0.015):
    """AR(1) estimation error (N), correlated over ~1 / (1 - rho) frames, as from features."""
    bias = np.empty((n, 3))
    bias[0] = rng.normal(0, std, 3)
    for k in range(1, n):
        bias[k] = rho * bias[k - 1] + rng.normal(0, std * np.sqrt(1 - rho**2), 3)
    return bias


def test_calibrated_smoother_gives_an_honest_band_on_autocorrelated_errors():
    rng = np.random.default_rng(3)
    t, truth = _press_hold_release(n=120)
    reported_std = 0.005                            # what the estimator claims: too little
    # eight validation sequences with ground truth, as a study's validation split
    t_val = np.tile(t, 8)
    y_val = np.tile(truth, (8, 1))
    groups = np.repeat(np.arange(8), len(t))
    z_val = y_val + np.concatenate([_slow_bias(rng, len(t)) for _ in range(8)])
    R = np.full_like(z_val, reported_std**2)
    coverage = {}
    for name in ("fit", "calibrate"):
        smoother = KalmanForceSmoother()
        if name == "fit":
            smoother.fit(z_val, Rs=R, ts=t_val, groups=groups)
        else:
            smoother.calibrate(z_val, y_val, Rs=R, ts=t_val, groups=groups)
        frames, inside = 0, 0
        for seed in range(6):                       # six held-out sequences
            measured = truth + _slow_bias(np.random.default_rng(100 + seed), len(t))
            engine = StreamEngine(VoxelForceModel(std_N=reported_std), smoother)
            engine.run(_frames(t, measured, truth))
            summary = engine.summary.as_dict()
            frames += summary["n_truth"]
            inside += summary["coverage_2sigma"] * summary["n_truth"]
        coverage[name] = inside / frames
    assert coverage["fit"] < 0.5, coverage          # white errors assumed: far too narrow
    assert 0.85 <= coverage["calibrate"] <= 1.0, coverage


def test_bad_frames_are_flagged_and_the_run_goes_on():
    t, truth = _press_hold_release(n=12)
    frames = _frames(t, truth, truth)
    frames[4].volume = frames[4].volume.copy()
    frames[4].volume[1, 1, 1] = np.nan                         # NaN
    frames[6].volume = np.zeros((3, 4, 4), np.float32)         # wrong shape
    frames[8].t = float(t[2])                                  # out of order
    frames[9].volume = np.full(SHAPE, np.inf, np.float32)      # inf
    frames[10].volume = frames[10].volume + np.float32(1e30)   # another scale: x 1e30
    engine = StreamEngine(VoxelForceModel(), KalmanForceSmoother())
    out = [engine.process(f) for f in frames]
    assert out[0] is None                                      # the reference
    flagged = {e["frame"]: e["reason"] for e in out[1:] if not e["valid"]}
    assert set(flagged) == {4, 6, 8, 9, 10}
    assert "NaN" in flagged[4] and "shape" in flagged[6] and "timestamp" in flagged[8]
    assert flagged[10].startswith("intensities 1e+30..1e+30 outside the plausible range "
                                  "[-0.5, 1.5] of log-compressed intensities")
    for e in out[1:]:
        if not e["valid"]:
            assert e["raw_force_N"] is None
            assert all(np.isfinite(e["force_N"]))              # a prediction is still given
    # a missing measurement widens the uncertainty
    assert out[4]["std_N"][2] > out[3]["std_N"][2]
    s = engine.summary.as_dict()
    assert (s["valid"], s["invalid"], s["references"]) == (7, 5, 1)
    assert out[-1]["valid"]                                    # the stream went on


def test_new_reference_on_request_and_by_no_contact_policy():
    model = VoxelForceModel()
    engine = StreamEngine(model, KalmanForceSmoother(), rebaseline_after=3,
                          contact_threshold_N=0.005)
    engine.process(Frame(np.zeros(SHAPE, np.float32), t=0.0, reference=True))
    for i in range(1, 4):  # three frames without contact -> the third becomes the reference
        engine.process(Frame(_volume_with([0.0, 0.0, 0.001]), t=0.1 * i, index=i))
    assert model.prepared == 2
    assert engine.reference.reshape(-1)[2] == pytest.approx(0.001)
    e = engine.process(Frame(_volume_with([0.0, 0.0, 0.101]), t=0.4, index=4))
    assert e["raw_force_N"][2] == pytest.approx(0.1)          # measured against the new one
    engine.request_reference()
    assert engine.process(Frame(_volume_with([0, 0, 0.2]), t=0.5, index=5)) is None
    assert model.prepared == 3


@pytest.mark.network
def test_live_source_drops_the_oldest_frames_when_behind():
    source = TcpSource("127.0.0.1", 0, idle_timeout_s=1.0).start()
    engine = StreamEngine(VoxelForceModel(delay_s=0.03), KalmanForceSmoother(), queue_size=2)
    results = {}
    thread = threading.Thread(target=lambda: results.update(engine.run(source)), daemon=True)
    thread.start()
    frames = [(np.zeros(SHAPE, np.float32), 0.0, {"reference": True})]
    frames += [(_volume_with([0, 0, 0.01 * i]), 0.01 * i) for i in range(1, 41)]
    send_frames(source.address, frames)
    thread.join(20)
    assert not thread.is_alive()
    assert results["dropped"] > 0
    assert results["valid"] + results["dropped"] == 40
    assert results["references"] == 1


class _MeanFeatures:
    """A feature stage: the mean intensity difference of each pair."""

    def transform(self, X):
        X = np.asarray(X)
        return (X[:, 1] - X[:, 0]).reshape(len(X), -1).mean(axis=1, keepdims=True)


class _LinearPipeline:
    """ForcePipeline's face: features, predict_features, predict (optionally inconsistent)."""

    def __init__(self, offset=0.0):
        self.features = [_MeanFeatures()]
        self.offset = offset
        self.contract = InputContract(shape=SHAPE)

    def predict_features(self, F, return_std=False):
        mean = np.hstack([0 * F, 0 * F, 2.0 * F])
        return (mean, np.full_like(mean, 0.01)) if return_std else mean

    def predict(self, X, return_std=False):
        mean, std = self.predict_features(self.features[0].transform(X), return_std=True)
        mean = mean + self.offset
        return (mean, std) if return_std else mean


@pytest.mark.parametrize("offset, staged", [(0.0, True), (1e-3, False)])
def test_pipeline_model_checks_its_staged_path(offset, staged):
    from hybridforce.stream import PipelineModel

    model = PipelineModel(_LinearPipeline(offset))
    reference = np.zeros(SHAPE, np.float32)
    force, std = model.estimate(reference, np.full(SHAPE, 0.25, np.float32))
    assert force[2] == pytest.approx(0.5 + (0 if staged else offset))
    np.testing.assert_allclose(std, 0.01)
    assert ("mean" in model.last_timings_ms) is staged
    assert ("pipeline" in model.last_timings_ms) is not staged


# -- voxel spacing ------------------------------------------------------------------------------
SPACING = (0.04, 0.15, 0.15)


def _spaced_model():
    return VoxelForceModel(spacing_mm=SPACING)


def test_frames_of_another_voxel_spacing_are_flagged_and_the_run_goes_on():
    t, truth = _press_hold_release(n=8)
    frames = _frames(t, truth, truth)
    frames[0].spacing_mm = SPACING
    frames[2].spacing_mm = (0.08, 0.15, 0.15)                   # twice as deep voxels
    frames[3].spacing_mm = tuple(s * (1 + 2e-4) for s in SPACING)  # within the tolerance
    frames[5].spacing_mm = (0.04, 0.15, 0.1502)                 # 1.3e-3 off in dx
    engine = StreamEngine(_spaced_model(), KalmanForceSmoother())
    out = [engine.process(f) for f in frames]
    assert out[0] is None and engine.reference is not None
    flagged = {e["frame"]: e["reason"] for e in out[1:] if not e["valid"]}
    assert set(flagged) == {2, 5}
    assert "spacing (0.08, 0.15, 0.15) mm != model spacing (0.04, 0.15, 0.15) mm" in flagged[2]
    assert out[2]["raw_force_N"] is None and all(np.isfinite(out[2]["force_N"]))
    assert engine.summary.as_dict()["valid"] == len(t) - 2     # unknown spacing: not checked
    # a reference of another spacing is refused like one of another shape
    engine = StreamEngine(_spaced_model(), KalmanForceSmoother())
    assert engine.process(Frame(np.zeros(SHAPE, np.float32), t=0.0, reference=True,
                                spacing_mm=(0.08, 0.15, 0.15))) is None
    assert engine.reference is None and engine.summary.rejected == 1
    # a model without a spacing checks none
    engine = StreamEngine(VoxelForceModel(), KalmanForceSmoother())
    assert all(e is None or e["valid"] for e in map(engine.process, frames))


@pytest.mark.network
def test_tcp_frames_of_another_voxel_spacing_are_flagged_and_the_run_goes_on():
    source = TcpSource("127.0.0.1", 0, idle_timeout_s=1.0).start()
    engine = StreamEngine(_spaced_model(), KalmanForceSmoother(), queue_size=50)
    estimates, results = [], {}
    thread = threading.Thread(target=lambda: results.update(
        engine.run(source, on_estimate=estimates.append)), daemon=True)
    thread.start()
    frames = [(np.zeros(SHAPE, np.float32), 0.0, {"reference": True, "spacing_mm": SPACING})]
    for i in range(1, 6):
        spacing = (0.04, 0.3, 0.3) if i == 3 else SPACING
        frames.append((_volume_with([0, 0, 0.01 * i]), 0.1 * i, {"spacing_mm": spacing}))
    send_frames(source.address, frames)
    thread.join(20)
    assert not thread.is_alive()
    assert [e["valid"] for e in estimates] == [True, True, False, True, True]
    assert "spacing (0.04, 0.3, 0.3) mm" in estimates[2]["reason"]
    assert (results["valid"], results["invalid"], results["dropped"]) == (4, 1, 0)


def _write_sequence(path, spacing_mm, n=3):
    from hybridforce.data.container import DatasetWriter

    with DatasetWriter(path, shape=SHAPE, spacing_mm=spacing_mm, n_references=1,
                       n_samples=n) as writer:
        writer.write_reference(0, np.zeros(SHAPE, np.float32))
        for i in range(n):
            writer.write_sample(i, reference_index=0, deformed=_volume_with([0, 0, 0.01 * i]),
                                force=[0, 0, 0.01 * i], sequence=0, time_s=0.1 * (i + 1))
    return path


def test_dataset_source_of_another_voxel_spacing_is_refused_before_the_first_frame(tmp_path):
    from hybridforce.errors import InputError
    from hybridforce.stream import DatasetSource

    path = _write_sequence(tmp_path / "coarse.h5", (0.08, 0.15, 0.15))
    source = DatasetSource(path)
    model = _spaced_model()
    engine = StreamEngine(model, KalmanForceSmoother())
    with pytest.raises(InputError, match=r"coarse\.h5: volumes of voxel spacing "
                       r"\(0\.08, 0\.15, 0\.15\) mm .* trained on \(0\.04, 0\.15, 0\.15\) mm"):
        engine.run(source)
    assert model.prepared == 0 and engine.summary.as_dict()["estimates"] == 0
    # the right spacing (to within the tolerance) streams
    path = _write_sequence(tmp_path / "same.h5", tuple(s * (1 - 5e-4) for s in SPACING))
    summary = StreamEngine(_spaced_model(), KalmanForceSmoother()).run(DatasetSource(path))
    assert (summary["valid"], summary["invalid"], summary["references"]) == (3, 0, 1)


# -- folder source: files are not perishable ----------------------------------------------------
def test_folder_source_never_drops_a_file_for_a_slow_engine(tmp_path):
    """32 files waiting before the start, a queue of one, a model slower than reading."""
    from hybridforce.stream import FolderSource

    n = 32
    np.savez(tmp_path / "f000.npz", volume=np.zeros(SHAPE, np.float32), t=0.0, reference=True)
    for k in range(1, n + 1):
        np.savez(tmp_path / f"f{k:03d}.npz", volume=_volume_with([0, 0, 0.001 * k]),
                 t=0.1 * k)
    source = FolderSource(tmp_path, poll_s=0.01, idle_timeout_s=0.5)
    engine = StreamEngine(VoxelForceModel(delay_s=0.02), KalmanForceSmoother(), queue_size=1)
    estimates = []

    def on_estimate(estimate):
        estimates.append(estimate)
        if len(estimates) == 5:  # one more file, written while the engine runs
            np.savez(tmp_path / ".late.npz", volume=_volume_with([0, 0, 0.5]), t=99.0)
            (tmp_path / ".late.npz").rename(tmp_path / "late.npz")

    summary = engine.run(source, on_estimate=on_estimate)
    assert (summary["dropped"], summary["invalid"], summary["references"]) == (0, 0, 1)
    assert summary["valid"] == len(estimates) == n + 1
    assert [e["t"] for e in estimates] == pytest.approx([0.1 * k for k in range(1, n + 1)]
                                                        + [99.0])
    raw_z = [e["raw_force_N"][2] for e in estimates]
    assert raw_z == pytest.approx([0.001 * k for k in range(1, n + 1)] + [0.5], abs=1e-6)
    assert not source.live                   # pulled on demand: the files wait on disk


def test_error_whiteness_splits_a_slow_bias_from_white_noise():
    from hybridforce.stream.summary import error_whiteness

    rng = np.random.default_rng(5)
    n, rho, bias_std, white_std = 20000, 0.98, 0.015, 0.004
    err = _slow_bias(rng, n, rho=rho, std=bias_std) + rng.normal(0, white_std, (n, 3))
    out = error_whiteness(err)
    # closed forms: E[Δe²] / 2 = σb² (1 − ρ) + σw², E[e²] = σb² + σw²
    white_ms = bias_std**2 * (1 - rho) + white_std**2
    total_ms = bias_std**2 + white_std**2
    assert out["raw_error_rms_mN"] == pytest.approx(1e3 * np.sqrt(total_ms), rel=0.1)
    assert out["raw_error_white_rms_mN"] == pytest.approx(1e3 * np.sqrt(white_ms), rel=0.05)
    assert out["smoothing_ratio_bound"] == pytest.approx(np.sqrt(1 - white_ms / total_ms),
                                                         abs=0.02)
    white = error_whiteness(rng.normal(0, white_std, (n, 3)))
    assert white["smoothing_ratio_bound"] < 0.2          # white noise: all of it can go
    assert white["raw_error_white_rms_mN"] == pytest.approx(1e3 * white_std, rel=0.03)
    assert error_whiteness(err[:3]) == {}
