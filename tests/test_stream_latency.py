"""Latency compensation and fixed-rate output: Kalman predictions between and ahead of volumes."""

import time

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.estimators import KalmanForceSmoother
from hybridforce.pipeline import InputContract
from hybridforce.stream import StreamEngine
from hybridforce.stream.fixed_rate import FixedRatePublisher
from hybridforce.stream.protocol import Frame

SHAPE = (4, 4, 4)


class ExactModel:
    """Measures the force written into the first three voxels (a known, exact estimator)."""

    def __init__(self):
        self.contract = InputContract(shape=SHAPE)
        self.last_timings_ms = {}

    def prepare_reference(self, reference):
        pass

    def estimate(self, reference, deformed):
        return deformed.reshape(-1)[:3].astype(float), np.full(3, 1e-4)


def _frame(force, t, index, reference=False):
    v = np.zeros(SHAPE, np.float32)
    v.reshape(-1)[:3] = force
    return Frame(v, t=t, index=index, reference=reference, received=time.perf_counter())


def _ramp_engine(slope, predict_to=None, n=40, dt=0.2):
    """An engine fed a force ramp F = slope * t (N) at 1/dt volumes per second."""
    smoother = KalmanForceSmoother(process_noise=1e-3, measurement_noise=1e-8)
    engine = StreamEngine(ExactModel(), smoother, predict_to=predict_to)
    engine.process(_frame(np.zeros(3), 0.0, 0, reference=True))
    estimates = [engine.process(_frame(slope * (k * dt), k * dt, k)) for k in range(1, n)]
    return engine, estimates


def test_the_prediction_extrapolates_a_ramp_to_the_set_horizon():
    slope = np.array([0.01, -0.02, 0.05])          # N/s
    _, estimates = _ramp_engine(slope, predict_to=0.5)
    last = estimates[-1]
    predicted = last["predicted"]
    assert predicted["horizon_s"] == 0.5 and predicted["t"] == pytest.approx(last["t"] + 0.5)
    # the filter has learnt the rate: it predicts the force half a second later, which
    # holding the last estimate misses by slope * 0.5
    truth = slope * predicted["t"]
    np.testing.assert_allclose(predicted["force_N"], truth, atol=2e-4)
    assert np.all(np.abs(np.asarray(last["force_N"]) - truth) > 0.4 * np.abs(slope) * 0.5)
    assert np.all(np.asarray(predicted["std_N"]) > np.asarray(last["std_N"]))


def test_delivery_prediction_uses_the_frame_latency():
    _, estimates = _ramp_engine(np.array([0.0, 0.0, 0.05]), predict_to="delivery", n=5)
    for e in estimates:
        assert e["predicted"]["horizon_s"] == pytest.approx(e["latency_ms"] / 1e3, rel=0.5,
                                                            abs=5e-3)


def test_a_bad_horizon_is_refused():
    with pytest.raises(InputError, match="predict_to must be 'delivery' or a horizon"):
        StreamEngine(ExactModel(), predict_to=-1)
    with pytest.raises(InputError, match="publishing rate"):
        FixedRatePublisher(None, None, 0)


class _Collect:
    def __init__(self):
        self.records = []

    def write(self, record):
        self.records.append(record)

    def close(self):
        pass


def test_fixed_rate_ticks_are_measured_then_predicted_with_growing_uncertainty():
    slope = np.array([0.0, 0.01, 0.05])
    engine, estimates = _ramp_engine(slope, n=10)
    sink = _Collect()
    publisher = FixedRatePublisher(engine, sink, rate_hz=1000)
    publisher.notify(estimates[-1])
    _, received = engine._clock
    ticks = [publisher.tick(received + h) for h in (0.001, 0.05, 0.1)]
    assert [t["kind"] for t in ticks] == ["measured", "predicted", "predicted"]
    assert [t["frame"] for t in ticks] == [estimates[-1]["frame"]] * 3
    horizons = [t["horizon_s"] for t in ticks]
    assert horizons == pytest.approx([0.001, 0.05, 0.1], abs=1e-6)
    stds = [t["std_N"][2] for t in ticks]
    assert stds[0] < stds[1] < stds[2]
    for tick in ticks:       # the filter's own forecast, to the tick's source time
        expected, _ = engine.filter.forecast(tick["horizon_s"])
        np.testing.assert_allclose(tick["force_N"], expected)
        np.testing.assert_allclose(tick["force_N"], slope * tick["t"], atol=2e-4)


def test_fixed_rate_publisher_runs_beside_the_engine():
    smoother = KalmanForceSmoother(process_noise=1e-3, measurement_noise=1e-8)
    engine = StreamEngine(ExactModel(), smoother)
    sink = _Collect()

    def frames():
        yield _frame(np.zeros(3), 0.0, 0, reference=True)
        for k in range(1, 6):
            time.sleep(0.05)
            yield _frame(np.array([0.0, 0.0, 0.01 * k]), 0.05 * k, k)

    summary = engine.run(frames(), sink, rate_hz=200)
    kinds = [r["kind"] for r in sink.records]
    assert summary["fixed_rate"]["sent"] == len(sink.records) >= 10
    assert 1 <= kinds.count("measured") <= 5 and "predicted" in kinds
    times = [r["t"] for r in sink.records]
    assert times == sorted(times)
