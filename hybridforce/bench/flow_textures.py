"""Image textures that can be evaluated at any material point, for flow cases with exact truth.

A texture is defined as the cubic B-spline interpolant of samples on its own grid, so its
value at any point (the inverse map of a deformed-grid voxel) is exact by construction; the
reference volume is the same interpolant at the grid points.

- :class:`SpeckleTexture` — band-limited complex speckle: circular complex Gaussian noise
  filtered by a Gaussian point-spread function (``psf_vox`` voxels, per axis), the complex
  amplitude interpolated (real and imaginary parts), then the OCT image model of the
  material point: attenuation with depth below the surface, air above it, a bright surface
  sheet, fresh complex noise per volume, 20·log10 of the magnitude over a 45 dB range
  scaled to [0, 1].
- :class:`VolumeTexture` — a real OCT volume (the needle acquisitions), block-averaged to
  the case's spacing and interpolated; fresh Gaussian noise per volume.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage as ndi

__all__ = ["SpeckleTexture", "VolumeTexture", "DYNAMIC_RANGE_DB"]

#: Displayed range of the speckle image, dB below its 99.9th percentile.
DYNAMIC_RANGE_DB = 45.0
_PAD = 16


def _spline(samples: np.ndarray) -> np.ndarray:
    return ndi.spline_filter(samples.astype(np.float64), order=3, mode="mirror")


def _evaluate(coefficients, points_vox) -> np.ndarray:
    return ndi.map_coordinates(coefficients, points_vox, order=3, mode="mirror",
                               prefilter=False)


class SpeckleTexture:
    """Complex speckle on a grid of ``shape`` voxels (plus a margin), see the module doc.

    Parameters
    ----------
    shape : tuple of 3 int
        The case's grid (Z, Y, X); the texture covers it with a 16-voxel margin.
    psf_vox : float or tuple of 3 float
        Standard deviation of the point-spread function in voxels (z, y, x): the speckle size.
    seed : int
    attenuation_db : float
        Signal loss over the depth of the grid (material frame).
    snr_db : float
        Mean signal just below the surface over the noise power.
    """

    def __init__(self, shape, psf_vox=1.0, seed: int = 0, attenuation_db: float = 8.0,
                 snr_db: float = 35.0):
        rng = np.random.default_rng(seed)
        self.shape = tuple(int(n) for n in shape)
        padded = tuple(n + 2 * _PAD for n in self.shape)
        noise = rng.standard_normal(padded) + 1j * rng.standard_normal(padded)
        sigma = np.broadcast_to(np.asarray(psf_vox, np.float64), (3,))
        real = ndi.gaussian_filter(noise.real, sigma, mode="wrap")
        imag = ndi.gaussian_filter(noise.imag, sigma, mode="wrap")
        scale = np.sqrt(np.mean(real ** 2 + imag ** 2))
        self._coef = (_spline(real / scale), _spline(imag / scale))
        self.attenuation_db = float(attenuation_db)
        self.noise_power = 10.0 ** (-snr_db / 10.0)

    def render(self, points_vox, depth_vox, rng, surface: bool) -> np.ndarray:
        """Image at material points ``points_vox`` (3, ...) in grid voxels.

        ``depth_vox`` (...) is each point's depth below the surface in axial voxels (used for
        attenuation, the air above the surface and the surface sheet when ``surface``).
        """
        pts = np.asarray(points_vox, np.float64) + _PAD
        amplitude = _evaluate(self._coef[0], pts) + 1j * _evaluate(self._coef[1], pts)
        loss = 10.0 ** (-self.attenuation_db / 20.0 * np.clip(depth_vox, 0, None)
                        / self.shape[0])
        if surface:
            inside = 0.5 * (1.0 + np.tanh(depth_vox / 0.5))
            sheet = 4.0 * np.exp(-0.5 * (depth_vox / 0.7) ** 2)
            amplitude = amplitude * loss * inside + sheet
        else:
            amplitude = amplitude * loss
        noise = (rng.standard_normal(amplitude.shape) + 1j * rng.standard_normal(
            amplitude.shape)) * np.sqrt(self.noise_power / 2.0)
        db = 20.0 * np.log10(np.abs(amplitude + noise) + 1e-12)
        top = 20.0 * np.log10(4.0 if surface else 3.0)
        return np.clip((db - top + DYNAMIC_RANGE_DB) / DYNAMIC_RANGE_DB, 0.0, 1.0)


class VolumeTexture:
    """A real volume (Z, Y, X) as a texture on a grid of the case's shape.

    Parameters
    ----------
    volume : ndarray of shape (Z0, Y0, X0)
        Intensities in [0, 1] on the acquisition grid.
    factors : tuple of 3 int
        Block-averaging factors (z, y, x) to the case's spacing.
    shape : tuple of 3 int
        The case's grid; the axial window with the most signal is kept.
    noise_std : float
        Fresh Gaussian noise per rendered volume.
    """

    def __init__(self, volume, factors, shape, noise_std: float = 0.02):
        v = np.asarray(volume, np.float64)
        f = tuple(int(k) for k in factors)
        v = v[: v.shape[0] // f[0] * f[0], : v.shape[1] // f[1] * f[1],
              : v.shape[2] // f[2] * f[2]]
        v = v.reshape(v.shape[0] // f[0], f[0], v.shape[1] // f[1], f[1],
                      v.shape[2] // f[2], f[2]).mean(axis=(1, 3, 5))
        nz = int(shape[0])
        if v.shape[0] > nz:
            profile = np.convolve(v.sum(axis=(1, 2)), np.ones(nz), mode="valid")
            start = int(np.argmax(profile))
            v = v[start:start + nz]
        if v.shape[:3] != tuple(shape):
            raise ValueError(f"volume texture of shape {v.shape} after averaging does not "
                             f"fit the case grid {tuple(shape)}")
        self.shape = tuple(shape)
        self.samples = v
        self._coef = _spline(v)
        self.noise_std = float(noise_std)

    def render(self, points_vox, depth_vox, rng, surface: bool) -> np.ndarray:
        """Image at material points ``points_vox`` (3, ...) in grid voxels (depth unused)."""
        value = _evaluate(self._coef, np.asarray(points_vox, np.float64))
        value = value + self.noise_std * rng.standard_normal(value.shape)
        return np.clip(value, 0.0, 1.0)
