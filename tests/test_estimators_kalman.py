"""KalmanForceSmoother: filterpy as the reference, fitted noise, missing frames, streaming."""

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from hybridforce.errors import InputError
from hybridforce.estimators import KalmanForceSmoother


def _irregular_times(n, rng, mean_dt=0.1):
    return np.cumsum(rng.uniform(0.5 * mean_dt, 1.5 * mean_dt, size=n))


def _true_forces(t):
    """A smooth press-and-slide force history (N)."""
    return np.c_[0.01 * np.sin(2 * np.pi * 0.2 * t), 0.008 * np.cos(2 * np.pi * 0.15 * t),
                 0.06 + 0.04 * np.sin(2 * np.pi * 0.3 * t)]


def _reference(model, zs, Rs, ts, q, r, p0):
    """filterpy's batch_filter + rts_smoother on the same model, built independently."""
    d = zs.shape[1]
    dim_x = 2 * d if model == "constant_velocity" else d
    kf = KalmanFilter(dim_x=dim_x, dim_z=d)
    kf.x = np.zeros((dim_x, 1))
    kf.P = np.diag(p0[:dim_x])
    kf.H = np.eye(d, dim_x)
    dts = np.diff(ts, prepend=ts[0])
    if model == "constant_velocity":
        Fs = [np.block([[np.eye(d), dt * np.eye(d)], [np.zeros((d, d)), np.eye(d)]])
              for dt in dts]
        Qs = [Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q, block_size=d,
                                       order_by_dim=False) for dt in dts]
    else:
        Fs = [np.eye(d) for _ in dts]
        Qs = [q * dt * np.eye(d) for dt in dts]
    z_list = [None if np.isnan(z).any() else z.reshape(d, 1) for z in zs]
    R_list = [np.diag(r * R) for R in Rs]
    means, covs, _, _ = kf.batch_filter(z_list, Fs=Fs, Qs=Qs, Rs=R_list)
    smoothed, smoothed_covs, _, _ = kf.rts_smoother(means, covs, Fs=np.array(Fs),
                                                    Qs=np.array(Qs))
    return means[:, :d, 0], covs[:, :d, :d], smoothed[:, :d, 0], smoothed_covs[:, :d, :d]


@pytest.mark.parametrize("model", ["constant_velocity", "random_walk"])
def test_matches_filterpy_batch_filter_and_rts_smoother(model):
    rng = np.random.default_rng(0)
    n = 60
    ts = _irregular_times(n, rng)
    zs = _true_forces(ts) + rng.normal(scale=0.005, size=(n, 3))
    zs[[7, 30, 31]] = np.nan                       # missing frames
    Rs = rng.uniform(0.5, 2.0, size=(n, 3)) * 0.005**2
    q, r = 0.05, 1.3
    smoother = KalmanForceSmoother(model=model, process_noise=q, measurement_noise_scale=r,
                                   initial_force_std=0.5, initial_rate_std=0.2)
    p0 = np.r_[np.full(3, 0.5**2), np.full(3, 0.2**2)]
    ref_mean, ref_cov, ref_smooth, ref_smooth_cov = _reference(model, zs, Rs, ts, q, r, p0)
    mean, cov = smoother.filter(zs, Rs, ts, return_cov=True)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-10, atol=1e-15)
    smooth, smooth_cov = smoother.smooth(zs, Rs, ts, return_cov=True)
    np.testing.assert_allclose(smooth, ref_smooth, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(smooth_cov, ref_smooth_cov, rtol=1e-10, atol=1e-15)
    _, std = smoother.filter(zs, Rs, ts)
    np.testing.assert_allclose(std, np.sqrt(np.diagonal(ref_cov, axis1=1, axis2=2)))


def test_fitted_smoother_beats_the_raw_estimates():
    rng = np.random.default_rng(1)
    sigma = 0.008                                   # 8 mN estimator noise, as a GP would say
    train_t = np.r_[_irregular_times(300, rng), _irregular_times(300, rng)]
    groups = np.repeat([0, 1], 300)
    train_z = _true_forces(train_t) + rng.normal(scale=sigma, size=(600, 3))
    smoother = KalmanForceSmoother().fit(train_z, Rs=np.full((600, 3), sigma**2),
                                         ts=train_t, groups=groups)
    assert smoother.process_noise_.shape == (3,)
    t = _irregular_times(300, rng)
    truth = _true_forces(t)
    z = truth + rng.normal(scale=sigma, size=truth.shape)
    raw = np.abs(z - truth).mean()
    filtered = np.abs(smoother.filter(z, np.full_like(z, sigma**2), t)[0] - truth)[20:].mean()
    smoothed = np.abs(smoother.smooth(z, np.full_like(z, sigma**2), t)[0] - truth).mean()
    assert filtered < 0.6 * raw
    assert smoothed < 0.4 * raw
    assert smoother.set_params(causal=False).transform(z, ts=t, Rs=np.full_like(z, sigma**2)) \
        == pytest.approx(smoother.smooth(z, np.full_like(z, sigma**2), t)[0])


def test_fit_recovers_the_generating_noise_levels():
    rng = np.random.default_rng(2)
    n, q, sigma = 1500, 0.02, 0.01
    t = _irregular_times(n, rng)
    x = np.zeros(2)
    truth = np.empty(n)
    for k, dt in enumerate(np.diff(t, prepend=t[0])):   # simulate the model itself
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q)
        x = F @ x + rng.multivariate_normal(np.zeros(2), Q) if dt else x
        truth[k] = x[0]
    z = (truth + rng.normal(scale=sigma, size=n))[:, None]
    groups = np.arange(n) >= n // 2                  # two sequences (the second restarts)
    smoother = KalmanForceSmoother(process_noise=100 * q, measurement_noise=sigma**2,
                                   measurement_noise_scale=0.05)   # start far off
    smoother.fit(z, ts=t, groups=groups)
    assert 0.5 * q < smoother.process_noise_[0] < 2.0 * q
    assert smoother.measurement_noise_scale_[0] == pytest.approx(1.0, abs=0.15)


def test_missing_measurement_widens_the_covariance():
    rng = np.random.default_rng(3)
    t = np.arange(40) * 0.1
    z = _true_forces(t) + rng.normal(scale=0.005, size=(40, 3))
    z[20] = np.nan
    _, std = KalmanForceSmoother().filter(z, ts=t)
    assert np.all(std[20] > std[19]) and np.all(std[20] > std[21])
    # streaming: a None frame predicts only, and the std grows with each one
    live = KalmanForceSmoother()
    for k in range(20):
        live.step(z[k], t=t[k])
    _, before = live.step(z[19], t=2.0)
    _, gap1 = live.step(None, t=2.1)
    _, gap2 = live.step(None, t=2.2)
    assert np.all(before < gap1) and np.all(gap1 < gap2)


def test_streaming_steps_equal_the_batch_filter_and_forecast_extrapolates():
    rng = np.random.default_rng(4)
    t = _irregular_times(30, rng)
    z = _true_forces(t) + rng.normal(scale=0.005, size=(30, 3))
    R = np.full_like(z, 0.005**2)
    smoother = KalmanForceSmoother(process_noise=0.1)
    batch_mean, batch_std = smoother.filter(z, R, t)
    for k in range(30):
        mean, std = smoother.step(z[k], R=R[k], t=t[k])
        np.testing.assert_allclose(mean, batch_mean[k], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(std, batch_std[k], rtol=1e-12)
    # forecast: x = F(h) x (force + h rate), P = F P F^T + Q(h)
    state = smoother._stream["kf"]
    h = 0.25
    ahead, ahead_std = smoother.forecast(h)
    np.testing.assert_allclose(ahead, state.x[:3, 0] + h * state.x[3:, 0])
    assert np.all(ahead_std > std)
    np.testing.assert_allclose(smoother.forecast(0.0)[0], mean)
    smoother.reset()
    np.testing.assert_allclose(smoother.step(z[0], R=R[0], t=t[0])[0], batch_mean[0])


def test_groups_are_filtered_separately_and_in_time_order():
    rng = np.random.default_rng(5)
    t = np.r_[_irregular_times(25, rng), _irregular_times(25, rng)]
    z = _true_forces(t) + rng.normal(scale=0.005, size=(50, 3))
    groups = np.repeat(["a", "b"], 25)
    smoother = KalmanForceSmoother()
    together = smoother.filter(z, ts=t, groups=groups)[0]
    np.testing.assert_allclose(together[:25], smoother.filter(z[:25], ts=t[:25])[0])
    np.testing.assert_allclose(together[25:], smoother.filter(z[25:], ts=t[25:])[0])
    shuffled = rng.permutation(50)
    again = smoother.filter(z[shuffled], ts=t[shuffled], groups=groups[shuffled])[0]
    np.testing.assert_allclose(again, together[shuffled], rtol=1e-12)


def test_bad_sequences_are_refused():
    smoother = KalmanForceSmoother()
    z = np.zeros((5, 3))
    with pytest.raises(InputError, match=r"Rs has shape \(5, 2\)"):
        smoother.filter(z, Rs=np.ones((5, 2)))
    with pytest.raises(InputError, match="ts must hold 5"):
        smoother.filter(z, ts=np.arange(4.0))
    with pytest.raises(InputError, match="needs a measurement"):
        KalmanForceSmoother().step(None)
    smoother.step(np.zeros(3), t=1.0)
    with pytest.raises(InputError, match="before the previous"):
        smoother.step(np.zeros(3), t=0.5)
