"""The vectorised Kalman core against filterpy: lanes, concatenated sequences, RTS, live."""

import numpy as np
import pytest
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from hybridforce.estimators.kalman_core import KalmanModel, LiveFilter, rts_smooth, run_filter


def _filterpy_one_lane(z, var, dt, q, r, model):
    """filterpy's filter and RTS smoother of one scalar lane (force [+ rate])."""
    cv = model.constant_velocity
    dim = 2 if cv else 1
    kf = KalmanFilter(dim_x=dim, dim_z=1)
    kf.x = np.zeros((dim, 1))
    kf.P = np.diag([model.initial_force_var, model.initial_rate_var][:dim])
    kf.H = np.eye(1, dim)
    Fs, Qs, zs, Rs = [], [], [], []
    for k, h in enumerate(dt):
        h = h if k else 0.0
        Fs.append(np.array([[1.0, h], [0.0, 1.0]]) if cv else np.eye(1))
        Qs.append(Q_continuous_white_noise(dim=2, dt=h, spectral_density=q) if cv
                  else np.array([[q * h]]))
        zs.append(None if np.isnan(z[k]) else np.array([[z[k]]]))
        Rs.append(np.array([[r * var[k]]]))
    means, covs, _, _ = kf.batch_filter(zs, Fs=Fs, Qs=Qs, Rs=Rs)
    smoothed, smoothed_covs, _, _ = kf.rts_smoother(means, covs, Fs=np.array(Fs),
                                                    Qs=np.array(Qs))
    return means[:, 0, 0], covs[:, 0, 0], smoothed[:, 0, 0], smoothed_covs[:, 0, 0]


@pytest.mark.parametrize("constant_velocity", [True, False])
def test_lanes_and_concatenated_sequences_match_filterpy(constant_velocity):
    rng = np.random.default_rng(0)
    model = KalmanModel(constant_velocity, initial_force_var=0.3, initial_rate_var=0.1)
    lengths = [17, 1, 25]                       # a one-frame sequence in the middle
    dt = np.concatenate([rng.uniform(0.05, 0.3, n) for n in lengths])
    starts = np.zeros(dt.size, bool)
    starts[np.cumsum([0] + lengths[:-1])] = True
    z = np.sin(np.cumsum(dt))[:, None] + rng.normal(0, 0.05, (dt.size, 1))
    z[[4, 30, 31]] = np.nan
    var = rng.uniform(0.5, 2.0, (dt.size, 1)) * 0.05**2
    q, r = np.array([0.02, 0.5, 3.0]), np.array([0.7, 1.0, 1.4])   # three lanes
    run = run_filter(z, var, dt, q, r, model, starts=starts, keep_states=True)
    smooth, smooth_var = rts_smooth(run, q, model)
    for lane in range(3):
        bounds = np.cumsum([0] + lengths)
        for a, b in zip(bounds[:-1], bounds[1:]):
            ref = _filterpy_one_lane(z[a:b, 0], var[a:b, 0], dt[a:b], q[lane], r[lane], model)
            got = (run.mean[a:b, lane], run.var[a:b, lane], smooth[a:b, lane],
                   smooth_var[a:b, lane])
            for mine, theirs in zip(got, ref):
                np.testing.assert_allclose(mine, theirs, rtol=1e-10, atol=1e-14)


def test_innovation_log_likelihood_is_the_gaussian_of_the_innovations():
    rng = np.random.default_rng(1)
    model = KalmanModel(True, 1.0, 1.0)
    dt = np.full(40, 0.1)
    z = rng.normal(0, 0.1, (40, 1))
    q, r = np.array([0.3]), np.array([2.0])
    var = np.full((40, 1), 0.01)
    run = run_filter(z, var, dt, q, r, model)
    # the same filter by filterpy, summing log N(ν; 0, S) of its innovations
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x, kf.P, kf.H = np.zeros((2, 1)), np.eye(2), np.array([[1.0, 0.0]])
    total = 0.0
    for k in range(40):
        h = dt[k] if k else 0.0
        kf.predict(F=np.array([[1.0, h], [0.0, 1.0]]),
                   Q=Q_continuous_white_noise(dim=2, dt=h, spectral_density=0.3))
        kf.update(z[k], R=np.array([[2.0 * 0.01]]))
        S, nu = kf.S[0, 0], kf.y[0, 0]
        total += -0.5 * (np.log(2 * np.pi * S) + nu * nu / S)
    assert run.log_likelihood[0] == pytest.approx(total, rel=1e-10)


def test_live_filter_steps_like_the_batch_filter():
    rng = np.random.default_rng(2)
    model = KalmanModel(True, 0.5, 0.2)
    t = np.cumsum(rng.uniform(0.05, 0.2, 30))
    z = rng.normal(0, 0.02, (30, 3))
    var = np.full((30, 3), 0.02**2)
    q, r = np.array([0.1, 0.2, 0.3]), np.ones(3)
    batch = run_filter(z, var, np.diff(t, prepend=t[0]), q, r, model)
    live = LiveFilter(q, r, model, measurement_var=np.full(3, 1.0), extra_var=np.zeros(3))
    for k in range(30):
        mean, std = live.step(z[k], var[k], t[k])
        np.testing.assert_allclose(mean, batch.mean[k], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(std, np.sqrt(batch.var[k]), rtol=1e-12)
    with pytest.raises(ValueError, match="before the previous"):
        live.step(z[0], var[0], t[0])
