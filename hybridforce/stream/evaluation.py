"""How well a stream's estimates track the truth *when they are used*, phase by phase.

A control loop uses the latest estimate until the next one arrives. An estimate of the
volume acquired at time ``t_k`` is delivered ``L_k`` seconds later (its processing
latency) and stays the latest until ``t_{k+1} + L_{k+1}``. Over that interval the loop can

* hold the last raw estimate (what a stream without a model of time gives), or
* use the Kalman filter's prediction for the current moment (latency compensation and
  fixed-rate output, :mod:`hybridforce.stream.fixed_rate`).

:func:`delivery_errors` evaluates both on a fine time grid against the true force,
interpolated between the labelled volumes, and splits the errors by the phase of the tool's
motion: ``press`` (indentation depth increasing), ``release`` (decreasing), ``hold`` (in
contact, depth steady) and ``rest`` (no contact).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PHASES", "delivery_errors", "motion_phases"]

#: Phases of a press–hold–release trajectory, in the order of the records.
PHASES = ("press", "hold", "release", "rest")


def motion_phases(t, depth_mm, force_N, *, speed_mm_per_s: float = 0.02,
                  contact_N: float = 0.005) -> np.ndarray:
    """The phase (index into :data:`PHASES`) at each time of a sampled trajectory.

    Parameters
    ----------
    t : ndarray of shape (n,)
        Times (s), in any order; a time that repeats (an evaluation grid whose segments
        meet) has one depth rate, that of its first sample.
    depth_mm : ndarray of shape (n,)
        Indentation depth of the tool along its axis (mm).
    force_N : ndarray of shape (n, 3)
        True force (N); below ``contact_N`` in magnitude is ``rest``.
    speed_mm_per_s : float
        Depth rates below this are steady (``hold``).
    """
    times, first, inverse = np.unique(np.asarray(t, float), return_index=True,
                                      return_inverse=True)
    depth = np.asarray(depth_mm, float)[first]
    rate = (np.gradient(depth, times) if len(times) > 1 else np.zeros(len(times)))[inverse]
    phase = np.full(len(t), PHASES.index("hold"))
    phase[rate > speed_mm_per_s] = PHASES.index("press")
    phase[rate < -speed_mm_per_s] = PHASES.index("release")
    phase[np.linalg.norm(force_N, axis=1) < contact_N] = PHASES.index("rest")
    return phase


def delivery_errors(frame_t, latency_s, raw_N, raw_std_N, smoother, truth_t, truth_N,
                    truth_depth_mm, *, step_s: float = 1e-3) -> dict:
    """Mean absolute error (mN) of held raw and of predicted estimates while they are used.

    Parameters
    ----------
    frame_t, latency_s : ndarray of shape (n,)
        Acquisition time of each volume and its processing latency (s), in time order.
    raw_N, raw_std_N : ndarray of shape (n, 3)
        The model's raw estimates and their std (N; std may be None).
    smoother : KalmanForceSmoother
        The fitted smoother whose live filter predicts.
    truth_t, truth_N, truth_depth_mm : ndarray of shape (m,), (m, 3), (m,)
        The true force and tool depth at known times (interpolated linearly between).
    step_s : float
        Time step of the evaluation grid.

    Returns
    -------
    dict
        Per phase ``{"n", "hold_last_mN", "predicted_mN", "ratio"}`` (ratio = predicted /
        hold_last), and ``"all"`` over every phase.
    """
    frame_t, latency_s = np.asarray(frame_t, float), np.asarray(latency_s, float)
    raw_N = np.asarray(raw_N, float)
    live = smoother.live(raw_N.shape[1])
    delivered = frame_t + latency_s
    period = float(np.median(np.diff(frame_t))) if len(frame_t) > 1 else 0.0
    held, predicted, grid = [], [], []
    for k in range(len(frame_t)):
        live.step(raw_N[k], None if raw_std_N is None else np.asarray(raw_std_N[k]) ** 2,
                  frame_t[k])
        end = delivered[k + 1] if k + 1 < len(frame_t) else delivered[k] + period
        times = np.arange(delivered[k], end, step_s)
        for tau in times:
            predicted.append(live.forecast(tau - frame_t[k])[0])
        held.append(np.broadcast_to(raw_N[k], (len(times), raw_N.shape[1])))
        grid.append(times)
    grid = np.concatenate(grid) if grid else np.zeros(0)
    held = np.concatenate(held) if held else np.zeros((0, raw_N.shape[1]))
    predicted = np.asarray(predicted).reshape(-1, raw_N.shape[1])
    truth = np.stack([np.interp(grid, truth_t, truth_N[:, c]) for c in range(truth_N.shape[1])],
                     axis=1)
    phase = motion_phases(grid, np.interp(grid, truth_t, truth_depth_mm), truth)
    return _by_phase(np.abs(held - truth).mean(axis=1) * 1e3,
                     np.abs(predicted - truth).mean(axis=1) * 1e3, phase)


def _by_phase(held_mN, predicted_mN, phase) -> dict:
    out = {}
    for name, mask in [*((p, phase == i) for i, p in enumerate(PHASES)),
                       ("all", np.ones(len(phase), bool))]:
        n = int(mask.sum())
        hold = float(held_mN[mask].mean()) if n else None
        pred = float(predicted_mN[mask].mean()) if n else None
        out[name] = {"n": n, "hold_last_mN": hold, "predicted_mN": pred,
                     "ratio": pred / hold if n and hold > 0 else None}
    return out
