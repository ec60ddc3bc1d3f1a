"""The force sensor (ATI Nano43-like): what the label of a sample is.

``label = quantise(C · F + bias(t) + w)``: a calibration matrix C with ≤ 2 % cross-talk,
a bias that is zeroed at the start of each acquisition session and drifts slowly, white
Gaussian noise w of 1–3 mN per axis, and quantisation to the sensor's resolution (about
1/256 N). The noise-free force is kept beside the label: the gap between the two is the
floor that no estimator can beat. Values are engineering estimates [E].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ForceSensor"]


@dataclass(frozen=True)
class ForceSensor:
    """Parameters of the force sensor model (newtons, seconds).

    Attributes
    ----------
    resolution_N : float
        Quantisation step.
    noise_N : float
        Standard deviation of the white noise per axis.
    bias_N : float
        Standard deviation of the residual bias after zeroing, per session.
    drift_N_per_s : float
        Standard deviation of the bias drift rate, per session.
    crosstalk : float
        Largest off-diagonal element of the calibration matrix.
    """

    resolution_N: float = 1.0 / 256.0
    noise_N: float = 0.0015
    bias_N: float = 0.001
    drift_N_per_s: float = 0.0001
    crosstalk: float = 0.02

    def calibration(self, rng: np.random.Generator) -> np.ndarray:
        """A 3 × 3 calibration matrix: identity plus uniform cross-talk in ±crosstalk."""
        c = rng.uniform(-self.crosstalk, self.crosstalk, size=(3, 3))
        np.fill_diagonal(c, 0.0)
        return np.eye(3) + c

    def measure(self, force_N: np.ndarray, rng: np.random.Generator, *,
                calibration: np.ndarray | None = None, elapsed_s=None) -> np.ndarray:
        """Sensor labels of one session's clean forces.

        Parameters
        ----------
        force_N : ndarray of shape (n, 3)
            Clean forces (Fx, Fy, Fz) in N.
        rng : numpy Generator
        calibration : ndarray of shape (3, 3), optional
            Cross-talk matrix (default: identity).
        elapsed_s : ndarray of shape (n,), optional
            Time since the session's zeroing, for the drift (default: no drift).

        Returns
        -------
        ndarray of shape (n, 3)
        """
        f = np.atleast_2d(np.asarray(force_N, dtype=np.float64))
        if calibration is not None:
            f = f @ np.asarray(calibration).T
        bias = rng.normal(0.0, self.bias_N, size=3)
        drift = rng.normal(0.0, self.drift_N_per_s, size=3)
        if elapsed_s is not None:
            bias = bias + np.asarray(elapsed_s, dtype=np.float64)[:, None] * drift
        f = f + bias + rng.normal(0.0, self.noise_N, size=f.shape)
        if self.resolution_N > 0:
            f = np.round(f / self.resolution_N) * self.resolution_N
        return f
