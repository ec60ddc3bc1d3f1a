"""KalmanForceSmoother: filterpy as the reference, fitted noise, missing frames, streaming."""

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from hybridforce.errors import InputError
from hybridforce.estimators import KalmanForceSmoother
from hybridforce.estimators.kalman_calibration import (
    MEASUREMENT_SCALE_GRID,
    PROCESS_NOISE_GRID,
    filter_grid,
    tune_noise_levels,
)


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
    live = KalmanForceSmoother().live()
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
    live = smoother.live()
    for k in range(30):
        mean, std = live.step(z[k], R=R[k], t=t[k])
        np.testing.assert_allclose(mean, batch_mean[k], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(std, batch_std[k], rtol=1e-12)
    # forecast: x = F(h) x (force + h rate), P = F P F^T + Q(h), against filterpy
    d, h = 3, 0.25
    kf = KalmanFilter(dim_x=2 * d, dim_z=d)
    kf.x, kf.P, kf.H = np.zeros((2 * d, 1)), np.eye(2 * d), np.eye(d, 2 * d)
    for k, dt in enumerate(np.diff(t, prepend=t[0])):
        kf.predict(F=np.block([[np.eye(d), dt * np.eye(d)], [np.zeros((d, d)), np.eye(d)]]),
                   Q=Q_continuous_white_noise(dim=2, dt=dt, spectral_density=0.1,
                                              block_size=d, order_by_dim=False))
        kf.update(z[k], R=np.diag(R[k]))
    F = np.block([[np.eye(d), h * np.eye(d)], [np.zeros((d, d)), np.eye(d)]])
    Q = Q_continuous_white_noise(dim=2, dt=h, spectral_density=0.1, block_size=d,
                                 order_by_dim=False)
    ahead, ahead_std = live.forecast(h)
    np.testing.assert_allclose(ahead, (F @ kf.x)[:d, 0], rtol=1e-10)
    np.testing.assert_allclose(ahead_std, np.sqrt(np.diag(F @ kf.P @ F.T + Q)[:d]),
                               rtol=1e-10)
    assert np.all(ahead_std > std)
    np.testing.assert_allclose(live.forecast(0.0)[0], mean)
    live.reset()
    np.testing.assert_allclose(live.step(z[0], R=R[0], t=t[0])[0], batch_mean[0])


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
    live = smoother.live()
    live.step(np.zeros(3), t=1.0)
    with pytest.raises(ValueError, match="before the previous"):
        live.step(np.zeros(3), t=0.5)
    with pytest.raises(ValueError, match="needs a step first"):
        smoother.live().forecast(0.1)


# --- calibration against ground truth ----------------------------------------------------
def _sequences_with_autocorrelated_errors(rng, n_sequences=8, n=100, rate_hz=20.0,
                                          rho=0.98, bias_std=0.015, white_std=0.001):
    """Press-hold-release sequences whose estimates carry a slow AR(1) bias (N).

    Like a feature estimator's error that follows the deformation: ``rho`` per frame gives
    a correlation time of ``1 / (1 - rho)`` = 50 frames, half a sequence.
    """
    zs, ys, ts, groups = [], [], [], []
    for s in range(n_sequences):
        t = np.arange(n) / rate_hz
        ramp = np.clip(np.minimum(t, t[-1] - t) / 2.0, 0, 1)
        y = rng.uniform(0.5, 1.5) * np.c_[0.02 * ramp * np.sin(t), -0.01 * ramp, 0.2 * ramp]
        bias = np.empty((n, 3))
        bias[0] = rng.normal(0, bias_std, 3)
        innovations = rng.normal(0, bias_std * np.sqrt(1 - rho**2), (n, 3))
        for k in range(1, n):
            bias[k] = rho * bias[k - 1] + innovations[k]
        zs.append(y + bias + rng.normal(0, white_std, (n, 3)))
        ys.append(y)
        ts.append(t)
        groups.append(np.full(n, s))
    return [np.concatenate(a) for a in (zs, ys, ts, groups)]


def _coverage_2sigma(smoother, z, y, t, groups, R):
    mean, std = smoother.filter(z, R, t, groups)
    return float(np.mean(np.abs(mean - y) <= 2 * std))


def test_calibrated_band_covers_held_out_truth_where_the_likelihood_fit_does_not():
    rng = np.random.default_rng(5)
    z, y, t, g = _sequences_with_autocorrelated_errors(rng)           # validation
    zt, yt, tt, gt = _sequences_with_autocorrelated_errors(rng)       # held out
    R = np.full_like(z, 0.005**2)                   # an overconfident estimator's std, 5 mN
    white = KalmanForceSmoother().fit(z, Rs=R, ts=t, groups=g)
    calibrated = KalmanForceSmoother().calibrate(z, y, Rs=R, ts=t, groups=g)
    assert np.all(white.model_error_std_ == 0)
    assert calibrated.model_error_std_.shape == (3,) and calibrated.model_error_std_.max() > 0
    before = _coverage_2sigma(white, zt, yt, tt, gt, R)
    after = _coverage_2sigma(calibrated, zt, yt, tt, gt, R)
    assert before < 0.4                             # white errors assumed: far too narrow
    assert 0.85 <= after <= 1.0
    assert calibrated.calibration_["coverage_2sigma"] == pytest.approx(0.9545, abs=0.02)
    # tuned against the truth, the filter is no worse than the raw estimates
    mae = np.abs(calibrated.filter(zt, R, tt, gt)[0] - yt).mean()
    assert mae <= 1.05 * np.abs(zt - yt).mean()


def test_model_error_std_is_added_in_quadrature_everywhere():
    rng = np.random.default_rng(6)
    z, y, t, g = _sequences_with_autocorrelated_errors(rng, n_sequences=3, n=60)
    smoother = KalmanForceSmoother().calibrate(z, y, ts=t, groups=g)
    sigma = smoother.model_error_std_
    assert sigma.max() > 0
    plain = KalmanForceSmoother(process_noise=smoother.process_noise_.tolist(),
                                measurement_noise_scale=smoother.measurement_noise_scale_.tolist())
    for run in ("filter", "smooth"):
        mean, std = getattr(smoother, run)(z, ts=t, groups=g)
        mean0, std0 = getattr(plain, run)(z, ts=t, groups=g)
        np.testing.assert_allclose(mean, mean0)
        np.testing.assert_allclose(std, np.sqrt(std0**2 + sigma**2))
        cov = getattr(smoother, run)(z, ts=t, groups=g, return_cov=True)[1]
        np.testing.assert_allclose(np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), std)
    first = g == 0
    batch_mean, batch_std = smoother.filter(z[first], ts=t[first])
    live = smoother.live()
    for k in np.flatnonzero(first):
        mean, std = live.step(z[k], t=t[k])
    np.testing.assert_allclose(mean, batch_mean[-1])
    np.testing.assert_allclose(std, batch_std[-1])
    assert np.all(live.forecast(0.0)[1] >= sigma)
    # a likelihood fit forgets the calibration
    assert np.all(smoother.fit(z, ts=t, groups=g).model_error_std_ == 0)
    assert not hasattr(smoother, "calibration_")


@pytest.mark.parametrize("model", ["constant_velocity", "random_walk"])
def test_vectorised_grid_filter_matches_the_filterpy_filter(model):
    from hybridforce.estimators.kalman_calibration import filter_grid

    rng = np.random.default_rng(7)
    t = _irregular_times(40, rng)
    z = _true_forces(t)[:, 2] + rng.normal(scale=0.005, size=40)
    z[[5, 6, 20]] = np.nan
    var = rng.uniform(0.5, 2.0, size=40) * 0.005**2
    q, r = np.array([1e-4, 0.05, 3.0]), np.array([0.3, 1.0, 20.0])
    means, variances = filter_grid(z, var, np.diff(t, prepend=t[0]), q, r,
                                   initial_force_var=0.25, initial_rate_var=0.04,
                                   constant_velocity=model == "constant_velocity")
    for m in range(3):
        smoother = KalmanForceSmoother(model=model, process_noise=q[m],
                                       measurement_noise_scale=r[m], initial_force_std=0.5,
                                       initial_rate_std=0.2)
        mean, std = smoother.filter(z[:, None], var[:, None], t)
        np.testing.assert_allclose(means[:, m], mean[:, 0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(variances[:, m], std[:, 0] ** 2, rtol=1e-9, atol=1e-15)


def test_calibration_refuses_bad_truth():
    z = np.zeros((20, 3))
    with pytest.raises(InputError, match=r"y_true has shape \(20, 2\)"):
        KalmanForceSmoother().calibrate(z, np.zeros((20, 2)))
    with pytest.raises(InputError, match="at least 10 estimates with ground truth"):
        KalmanForceSmoother().calibrate(z, np.full((20, 3), np.nan))
    with pytest.raises(InputError, match="coverage must be in"):
        KalmanForceSmoother().calibrate(z, z, coverage=1.5)


def _slow_sequences(rng, n_seq, n=80, dt=0.2):
    t = np.arange(n) * dt
    truth = [0.05 * np.sin(2 * np.pi * t / 8.0 + rng.uniform(0, 6)) for _ in range(n_seq)]
    return truth, [np.full(n, dt) for _ in range(n_seq)]


def test_noise_levels_follow_the_one_standard_error_rule():
    rng = np.random.default_rng(4)
    truth, dts = _slow_sequences(rng, 5)
    # a per-sequence bias plus a little white noise: smoothing barely matters
    z = [y + rng.normal(0, 0.01) + rng.normal(0, 0.002, y.shape) for y in truth]
    var = [np.full(y.shape, 1e-4) for y in truth]
    kw = dict(initial_force_var=1.0, initial_rate_var=1.0)
    q, r, mae = tune_noise_levels(z, var, truth, dts, **kw)
    # the grid's MAE, per sequence and overall, recomputed directly
    zc, yc = np.concatenate(z), np.concatenate(truth)
    scale = np.mean((zc - yc) ** 2) / 1e-4
    qq, rr = np.meshgrid(PROCESS_NOISE_GRID, scale * MEASUREMENT_SCALE_GRID, indexing="ij")
    qq, rr = qq.ravel(), rr.ravel()
    per_seq = np.array([np.abs(filter_grid(zs, vs, dt, qq, rr, **kw)[0] - ys[:, None]).mean(0)
                        for zs, vs, ys, dt in zip(z, var, truth, dts)])
    grid_mae = per_seq.mean(axis=0)          # equal lengths: the pooled MAE
    best = np.argmin(grid_mae)
    limit = grid_mae[best] + per_seq[:, best].std(ddof=1) / np.sqrt(len(z))
    assert mae == pytest.approx(grid_mae[np.argmin(np.abs(qq - q) + np.abs(rr - r))])
    assert mae <= limit + 1e-12
    assert q / r == pytest.approx(np.max((qq / rr)[grid_mae <= limit]))
    assert q / r > 1e3 * (qq / rr)[best]     # the rule moved far from the noisy minimum


def test_calibrated_filter_still_averages_white_noise_away():
    rng = np.random.default_rng(6)
    truth, dts = _slow_sequences(rng, 6, n=200, dt=0.05)
    ts = np.concatenate([np.cumsum(dt) for dt in dts])
    groups = np.repeat(np.arange(6), 200)
    y = np.concatenate(truth)[:, None].repeat(3, axis=1)
    z = y + rng.normal(0, 0.01, y.shape)            # white estimation noise only
    smoother = KalmanForceSmoother().calibrate(z[groups < 4], y[groups < 4], ts=ts[groups < 4],
                                               groups=groups[groups < 4])
    held = groups >= 4
    filtered = smoother.filter(z[held], ts=ts[held], groups=groups[held])
    filtered = filtered[0] if isinstance(filtered, tuple) else filtered
    assert np.abs(filtered - y[held]).mean() <= 0.6 * np.abs(z[held] - y[held]).mean()
