"""The Kalman filter of a force component: one vectorised core for every use.

Each force component ``f`` is filtered on its own (the force model, the process noise and
the measurement noise are block-diagonal per component, so the components decouple). In the
constant-velocity model the state of a component is ``x = [f, f']`` with

    F(h) = [[1, h], [0, 1]]
    Q(h) = q [[h³/3, h²/2], [h²/2, h]]          (continuous white acceleration, q in N²/s³)

and in the random-walk model ``x = f``, ``F = 1``, ``Q(h) = q h`` (q in N²/s). A measurement
is ``z = f + v``, ``H = [1, 0]``, ``v ~ N(0, r·var)`` with a per-sample variance ``var`` (a
GP's predictive variance) scaled by ``r``.

The core runs many such scalar filters — *lanes* — side by side as NumPy arrays: the three
components of a force, a grid of ``(q, r)`` for calibration, finite-difference neighbours
for the likelihood fit. :func:`run_filter` filters whole sequences (several, concatenated,
each starting again from the prior), with the innovation log likelihood; :func:`rts_smooth`
is the Rauch–Tung–Striebel smoother on its output; :class:`LiveFilter` steps one frame at a
time and forecasts ahead. filterpy's ``KalmanFilter`` and ``rts_smoother`` are the reference
the tests hold this core against (to 1e-10).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KalmanModel", "LaneState", "FilterRun", "run_filter", "rts_smooth",
           "LiveFilter", "predict", "update"]

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass(frozen=True)
class KalmanModel:
    """The force model shared by all lanes.

    Attributes
    ----------
    constant_velocity : bool
        ``[f, f']`` states (True) or a random walk of ``f`` (False).
    initial_force_var : float
        Prior variance of the force (N²) at the start of a sequence, around 0.
    initial_rate_var : float
        Prior variance of the rate (N²/s²), constant-velocity model only.
    """

    constant_velocity: bool = True
    initial_force_var: float = 1.0
    initial_rate_var: float = 1.0


@dataclass
class LaneState:
    """State mean ``(x0, x1)`` and covariance ``(P00, P01, P11)`` of every lane, each (m,)."""

    x0: np.ndarray
    x1: np.ndarray
    P00: np.ndarray
    P01: np.ndarray
    P11: np.ndarray

    @classmethod
    def prior(cls, model: KalmanModel, m: int) -> LaneState:
        rate = model.initial_rate_var if model.constant_velocity else 0.0
        return cls(np.zeros(m), np.zeros(m), np.full(m, float(model.initial_force_var)),
                   np.zeros(m), np.full(m, float(rate)))

    def copy(self) -> LaneState:
        return LaneState(self.x0.copy(), self.x1.copy(), self.P00.copy(), self.P01.copy(),
                         self.P11.copy())


def predict(s: LaneState, h: float, q: np.ndarray, model: KalmanModel) -> LaneState:
    """Propagate ``h`` seconds: ``x = F x``, ``P = F P Fᵀ + Q``."""
    if not model.constant_velocity:
        return LaneState(s.x0, s.x1, s.P00 + q * h, s.P01, s.P11)
    return LaneState(s.x0 + h * s.x1, s.x1,
                     s.P00 + 2 * h * s.P01 + h * h * s.P11 + q * h**3 / 3,
                     s.P01 + h * s.P11 + q * h * h / 2,
                     s.P11 + q * h)


def update(s: LaneState, z: np.ndarray, R: np.ndarray) -> tuple[LaneState, np.ndarray]:
    """Measurement update of the lanes where ``z`` is present (NaN: predict only).

    Returns the updated state and each lane's innovation log likelihood (0 where missing).
    """
    present = ~np.isnan(z)
    S = s.P00 + R                                  # S = H P Hᵀ + R
    with np.errstate(invalid="ignore", divide="ignore"):
        nu = np.where(present, z - s.x0, 0.0)      # ν = z − H x
        K0, K1 = s.P00 / S, s.P01 / S              # K = P Hᵀ S⁻¹
        loglik = np.where(present, -0.5 * (_LOG_2PI + np.log(S) + nu * nu / S), 0.0)
        # P = (I − K H) P, in forms without cancellation
        P00 = np.where(present, s.P00 * R / S, s.P00)
        P01 = np.where(present, s.P01 * R / S, s.P01)
        P11 = np.where(present, np.maximum(s.P11 - K1 * s.P01, 0.0), s.P11)
    x0 = np.where(present, s.x0 + K0 * nu, s.x0)   # x = x + K ν
    x1 = np.where(present, s.x1 + K1 * nu, s.x1)
    return LaneState(x0, x1, P00, P01, P11), loglik


@dataclass
class FilterRun:
    """Output of :func:`run_filter`.

    Attributes
    ----------
    mean, var : ndarray of shape (n, m)
        Filtered force (N) and its variance (N²) after each step.
    log_likelihood : ndarray of shape (m,)
        Innovation log likelihood of each lane over all its measurements.
    filtered, predicted : list of LaneState, optional
        Per step, the filtered and the predicted states (kept for :func:`rts_smooth`).
    dt, starts : ndarray of shape (n,)
        The time steps and sequence starts the run used.
    """

    mean: np.ndarray
    var: np.ndarray
    log_likelihood: np.ndarray
    filtered: list | None = None
    predicted: list | None = None
    dt: np.ndarray | None = None
    starts: np.ndarray | None = None


def run_filter(z, var, dt, q, r, model: KalmanModel, *, starts=None,
               keep_states: bool = False) -> FilterRun:
    """Causal Kalman filter of ``m`` lanes over ``n`` time steps.

    Parameters
    ----------
    z : ndarray of shape (n, m) or (n, 1)
        Measurements (N) in time order; NaN is missing (predict only). One column is shared
        by every lane (a grid of noise levels on one series).
    var : ndarray of shape (n, m) or (n, 1)
        Their variances (N²) before scaling by ``r``.
    dt : ndarray of shape (n,)
        Time step (s) into each step; ignored at a sequence start.
    q, r : ndarray of shape (m,)
        Process-noise density and measurement-noise scale of each lane.
    model : KalmanModel
    starts : ndarray of shape (n,) of bool, optional
        Where a new sequence begins (its state is reset to the prior); default: only the
        first step.
    keep_states : bool
        Keep the states needed by :func:`rts_smooth`.

    Returns
    -------
    FilterRun
    """
    q = np.atleast_1d(np.asarray(q, dtype=float))
    r = np.atleast_1d(np.asarray(r, dtype=float))
    m = np.broadcast(q, r).shape[0]
    z = np.asarray(z, dtype=float).reshape(len(dt), -1)
    var = np.asarray(var, dtype=float).reshape(len(dt), -1)
    n = len(dt)
    starts = np.zeros(n, bool) if starts is None else np.asarray(starts, bool).copy()
    if n:
        starts[0] = True
    mean, variance = np.empty((n, m)), np.empty((n, m))
    loglik = np.zeros(m)
    filtered, predicted = ([], []) if keep_states else (None, None)
    state = LaneState.prior(model, m)
    for k in range(n):
        state = LaneState.prior(model, m) if starts[k] else predict(state, float(dt[k]), q,
                                                                      model)
        if keep_states:
            predicted.append(state)
        zk = np.broadcast_to(z[k], (m,))
        state, ll = update(state, zk, r * np.broadcast_to(var[k], (m,)))
        loglik += ll
        if keep_states:
            filtered.append(state)
        mean[k], variance[k] = state.x0, state.P00
    return FilterRun(mean, variance, loglik, filtered, predicted, np.asarray(dt, float), starts)


def rts_smooth(run: FilterRun, q, model: KalmanModel) -> tuple[np.ndarray, np.ndarray]:
    """Rauch–Tung–Striebel smoothing of a :func:`run_filter` output (``keep_states=True``).

    Each sequence is smoothed back from its last step, where the smoothed state is the
    filtered one.

    Returns
    -------
    mean, var : ndarray of shape (n, m)
        Smoothed force (N) and its variance (N²).
    """
    if run.filtered is None:
        raise ValueError("rts_smooth needs a run_filter output with keep_states=True")
    q = np.atleast_1d(np.asarray(q, dtype=float))
    n = len(run.filtered)
    mean, variance = run.mean.copy(), run.var.copy()
    if n == 0:
        return mean, variance
    nxt = run.filtered[-1]
    for k in range(n - 2, -1, -1):
        f = run.filtered[k]
        if run.starts[k + 1]:          # the last step of a sequence: smoothed = filtered
            nxt = f
            continue
        p = run.predicted[k + 1]       # F P_k Fᵀ + Q, the prediction into k + 1
        h = run.dt[k + 1]
        if model.constant_velocity:
            # C = P_k Fᵀ P_p⁻¹ (2 × 2)
            a, b = f.P00 + h * f.P01, f.P01               # first row of P_k Fᵀ
            c, d = f.P01 + h * f.P11, f.P11               # second row
            det = p.P00 * p.P11 - p.P01 * p.P01
            C00, C01 = (a * p.P11 - b * p.P01) / det, (b * p.P00 - a * p.P01) / det
            C10, C11 = (c * p.P11 - d * p.P01) / det, (d * p.P00 - c * p.P01) / det
            e0, e1 = nxt.x0 - p.x0, nxt.x1 - p.x1         # x_s(k+1) − x_p(k+1)
            D00, D01, D11 = nxt.P00 - p.P00, nxt.P01 - p.P01, nxt.P11 - p.P11
            # x_s = x_f + C e;  P_s = P_f + C D Cᵀ
            x0, x1 = f.x0 + C00 * e0 + C01 * e1, f.x1 + C10 * e0 + C11 * e1
            P00 = f.P00 + C00 * (C00 * D00 + C01 * D01) + C01 * (C00 * D01 + C01 * D11)
            P01 = f.P01 + C00 * (C10 * D00 + C11 * D01) + C01 * (C10 * D01 + C11 * D11)
            P11 = f.P11 + C10 * (C10 * D00 + C11 * D01) + C11 * (C10 * D01 + C11 * D11)
            nxt = LaneState(x0, x1, P00, P01, P11)
        else:
            C = f.P00 / p.P00
            nxt = LaneState(f.x0 + C * (nxt.x0 - p.x0), f.x1,
                            f.P00 + C * C * (nxt.P00 - p.P00), f.P01, f.P11)
        mean[k], variance[k] = nxt.x0, nxt.P00
    return mean, variance


class LiveFilter:
    """The filter of ``m`` lanes (the force components) stepped one frame at a time.

    Parameters
    ----------
    q, r : ndarray of shape (m,)
        Process-noise density and measurement-noise scale per component.
    model : KalmanModel
    measurement_var : ndarray of shape (m,)
        Measurement variance (N²) used when a step gives none.
    extra_var : ndarray of shape (m,)
        Variance (N²) added to every returned variance (a calibrated model error).
    """

    def __init__(self, q, r, model: KalmanModel, measurement_var, extra_var=None):
        self.q = np.asarray(q, dtype=float).copy()
        self.r = np.asarray(r, dtype=float).copy()
        self.model = model
        self.measurement_var = np.broadcast_to(np.asarray(measurement_var, float),
                                               self.q.shape).copy()
        self.extra_var = (np.zeros_like(self.q) if extra_var is None
                          else np.asarray(extra_var, dtype=float).copy())
        self.reset()

    @property
    def n_components(self) -> int:
        return len(self.q)

    @property
    def t(self) -> float | None:
        """Time (s) of the last step, None before the first."""
        return self._t

    def reset(self) -> LiveFilter:
        """Forget the stream: the next step starts a new sequence from the prior."""
        self._state = LaneState.prior(self.model, len(self.q))
        self._t: float | None = None
        return self

    def _output(self, state: LaneState) -> tuple[np.ndarray, np.ndarray]:
        return state.x0.copy(), np.sqrt(np.maximum(state.P00, 0.0) + self.extra_var)

    def step(self, z=None, R=None, t: float | None = None):
        """Advance to time ``t`` and take the measurement ``z`` (None or NaN: none).

        Parameters
        ----------
        z : array-like of shape (m,) or None
            The estimate (N).
        R : array-like of shape (m,), optional
            Its variance (N²); default ``measurement_var``.
        t : float, optional
            Time stamp (s), not before the last step's; default one second later.

        Returns
        -------
        mean, std : ndarray of shape (m,)
            Filtered force (N) and its std (N), ``extra_var`` included.
        """
        t = (0.0 if self._t is None else self._t + 1.0) if t is None else float(t)
        if self._t is not None and t < self._t:
            raise ValueError(f"time stamp {t} s is before the previous step's {self._t} s")
        if self._t is not None:
            self._state = predict(self._state, t - self._t, self.q, self.model)
        if z is not None:
            z = np.asarray(z, dtype=float).reshape(self.q.shape)
            var = self.measurement_var if R is None else np.asarray(R, float).reshape(
                self.q.shape)
            if not np.isnan(z).all():
                self._state, _ = update(self._state, z, self.r * var)
        self._t = t
        return self._output(self._state)

    def forecast(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Force predicted ``h ≥ 0`` seconds after the last step, and its std."""
        if self._t is None:
            raise ValueError("forecast needs a step first")
        if not h >= 0:
            raise ValueError(f"h must be >= 0 seconds, got {h}")
        return self._output(predict(self._state, float(h), self.q, self.model))
