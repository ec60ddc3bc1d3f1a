"""``AxialProfileShift``: how far the tissue moved along the beam, from A-scan profiles."""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin

__all__ = ["AxialProfileShift"]


def _profile_shift(reference: np.ndarray, deformed: np.ndarray, max_shift: int) -> float:
    """Sub-voxel shift (voxels, > 0 deeper) of ``deformed`` against ``reference``, two mean
    A-scan profiles of shape (Z,), by the peak of their normalised cross-correlation with a
    parabola through its three highest values."""
    a = reference - reference.mean()
    b = deformed - deformed.mean()
    shifts = np.arange(-max_shift, max_shift + 1)
    scores = []
    for s in shifts:
        if s >= 0:
            u, v = a[:len(a) - s], b[s:]
        else:
            u, v = a[-s:], b[:len(b) + s]
        denominator = np.sqrt((u * u).sum() * (v * v).sum())
        scores.append(float((u * v).sum() / denominator) if denominator > 0 else 0.0)
    scores = np.asarray(scores)
    k = int(np.argmax(scores))
    if 0 < k < len(scores) - 1:
        left, mid, right = scores[k - 1], scores[k], scores[k + 1]
        curvature = left - 2 * mid + right
        offset = 0.5 * (left - right) / curvature if curvature < 0 else 0.0
    else:
        offset = 0.0
    return float(shifts[k] + offset)


class AxialProfileShift(TransformerMixin, BaseEstimator):
    """Axial displacement of the tissue (mm) in the centre and the rim, and the intensity
    change, from the mean A-scan profiles of a pair.

    Parameters
    ----------
    spacing_mm : tuple of 3 float
        Voxel spacing (dz, dy, dx) in mm; set by the study from the data set.
    max_shift_vox : int
        Largest axial shift searched, in voxels.

    The transform maps pairs ``(n, 2, Z, Y, X)`` (reference, deformed) to ``(n, 3)``:
    ``shift_centre_mm``, ``shift_rim_mm`` (> 0: moved deeper) and ``intensity_change``.
    """

    def __init__(self, spacing_mm=None, max_shift_vox: int = 6):
        self.spacing_mm = spacing_mm
        self.max_shift_vox = max_shift_vox

    def fit(self, X, y=None):
        if self.spacing_mm is None or len(self.spacing_mm) != 3:
            raise ValueError("AxialProfileShift needs spacing_mm (dz, dy, dx) in mm")
        self.n_features_out_ = 3
        return self

    def transform(self, X):
        dz = float(self.spacing_mm[0])
        rows = []
        for i in range(len(X)):
            pair = np.asarray(X[i], dtype=np.float64)
            reference, deformed = pair[0], pair[1]
            _, ny, nx = reference.shape
            y0, y1, x0, x1 = ny // 4, ny - ny // 4, nx // 4, nx - nx // 4
            centre = np.zeros((ny, nx), dtype=bool)
            centre[y0:y1, x0:x1] = True
            shifts = [_profile_shift(reference[:, m].mean(axis=1), deformed[:, m].mean(axis=1),
                                     int(self.max_shift_vox)) * dz
                      for m in (centre, ~centre)]
            rows.append([*shifts, float(deformed.mean() - reference.mean())])
        return np.asarray(rows, dtype=np.float64)

    def get_feature_names_out(self, input_features=None):
        return np.asarray(["shift_centre_mm", "shift_rim_mm", "intensity_change"])
