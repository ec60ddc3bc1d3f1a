"""Errors while estimates are in use (latency compensation) and the added-noise check."""

import numpy as np
import pytest

from hybridforce.bench.stream import smoothing_with_added_noise
from hybridforce.estimators import KalmanForceSmoother
from hybridforce.stream.evaluation import PHASES, delivery_errors, motion_phases


def _press_hold_release(t):
    """Depth (mm) and force (N): a 1 s press, a 1 s hold, a 1 s release, then rest."""
    depth = np.interp(t, [0, 1, 2, 3, 4], [0.0, 1.0, 1.0, 0.0, 0.0])
    force = np.stack([0.02 * depth, -0.01 * depth, 0.2 * depth], axis=1)
    return depth, force


def test_phases_follow_the_depth_and_the_contact():
    t = np.linspace(0, 4, 401)
    depth, force = _press_hold_release(t)
    phase = motion_phases(t, depth, force)
    at = {name: phase[np.searchsorted(t, when)] for name, when in
          (("press", 0.5), ("hold", 1.5), ("release", 2.5), ("rest", 3.5))}
    assert at == {name: PHASES.index(name) for name in at}


def test_phases_of_a_grid_with_repeated_and_shuffled_times_are_those_of_its_times():
    """An evaluation grid built from segments may repeat a time where two segments meet:
    the rate there is finite and every sample keeps the phase of its time."""
    t = np.linspace(0, 4, 401)
    depth, force = _press_hold_release(t)
    order = np.random.default_rng(0).permutation(np.r_[np.arange(401), [50, 150, 250]])
    with np.errstate(all="raise"):                  # no division by a zero time step
        phase = motion_phases(t[order], depth[order], force[order])
    np.testing.assert_array_equal(phase, motion_phases(t, depth, force)[order])


def test_prediction_beats_holding_the_last_estimate_on_a_ramp():
    t_truth = np.linspace(0, 4, 4001)
    depth, force = _press_hold_release(t_truth)
    frame_t = np.arange(0.1, 4.0, 0.2)                     # 5 volumes/s
    raw = np.stack([np.interp(frame_t, t_truth, force[:, c]) for c in range(3)], axis=1)
    smoother = KalmanForceSmoother(process_noise=10.0, measurement_noise=1e-8)
    errors = delivery_errors(frame_t, np.full(frame_t.size, 0.03), raw, None, smoother,
                             t_truth, force, depth)
    press, hold = errors["press"], errors["hold"]
    # holding a ramp's sample for ~0.2 s misses a slope times the held time; the filter's
    # rate extrapolates it (it lags only at the ramp's ends)
    assert press["n"] > 500 and press["ratio"] < 0.5
    assert hold["hold_last_mN"] < press["hold_last_mN"]
    assert errors["all"]["n"] == sum(errors[p]["n"] for p in PHASES)


def test_an_ideal_case_for_smoothing_comes_near_its_bound():
    rng = np.random.default_rng(0)
    t = np.arange(400) * 0.05
    truth = np.stack([0.01 * np.sin(t), 0.02 * np.cos(0.5 * t), 0.1 + 0.05 * np.sin(0.3 * t)],
                     axis=1)
    groups = np.repeat(np.arange(4), 100)
    fit = (truth + rng.normal(0, 1e-4, truth.shape), None)   # unbiased estimates
    out = smoothing_with_added_noise(KalmanForceSmoother(), fit, truth, t, groups, truth,
                                     None, truth, t, noise_N=0.01)
    # all of the error is white here: the bound is near 0 (up to its sampling error) and
    # the calibrated filter removes most of the error
    assert out["noisy_smoothing_ratio_bound"] == pytest.approx(0.0, abs=0.2)
    assert out["noisy_smoothing_ratio_rms"] < 0.6
    assert out["noisy_bound_gap"] == pytest.approx(out["noisy_smoothing_ratio_rms"]
                                                   - out["noisy_smoothing_ratio_bound"])
    # no causal filter reaches that bound; the calibrated one is close to the best in
    # hindsight (noise levels chosen on the streamed sequence itself)
    assert 0.2 < out["noisy_smoothing_ratio_oracle"] <= out["noisy_smoothing_ratio_rms"]
    assert out["noisy_oracle_gap"] < 0.06
