"""The tissue model, in the material (Lagrangian) frame.

Everything the scanner sees is a property of the material point, so it moves with the
tissue: layer brightness and attenuation (a function of depth below the undeformed
surface), a lognormal backscatter texture with 50–500 µm correlation length, bright
inclusions, and frozen speckle.

Material coordinates are the voxel coordinates of the undeformed (reference) image grid.
Speckle is drawn by hashing the integer lattice cell of the material point with the
region's seed, so the reference and every deformed volume of one region share their
scatterers; strain blends it towards an independent field ("boiling").

On a working grid coarser than the scanner's raw grid a voxel averages K independent
speckle realisations (:attr:`~hybridforce.sim.geometry.Grid.speckle_cells_per_voxel`),
modelled statistically: the voxel stands for the block average of K raw log-compressed
samples (the paper's downsampling), a normal dB value with mean −2.51 dB and standard
deviation 5.57/√K dB drawn from the hashed normal variate. At raw resolution (K = 1) it is
exactly exponential: fully developed speckle with Rayleigh amplitude, 10·log10(I) std
5.57 dB.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter
from scipy.special import log_ndtr

from hybridforce.sim.geometry import Grid

__all__ = ["Layer", "Material", "MaterialRegion", "make_region", "hash_normal",
           "speckle_intensity"]


@dataclass(frozen=True)
class Layer:
    """A tissue layer starting ``top_mm`` (physical depth) below the surface.

    Attributes
    ----------
    top_mm : float
        Depth of its upper boundary below the undeformed surface (mm).
    brightness_db : float
        Backscatter relative to the first layer (dB).
    attenuation_per_mm : float
        Total attenuation coefficient μt (mm⁻¹); intensity falls as exp(−2 μt s).
    """

    top_mm: float
    brightness_db: float
    attenuation_per_mm: float


@dataclass(frozen=True)
class Material:
    """Mechanical and optical parameters of one subject (a phantom or a tissue sample).

    Attributes
    ----------
    youngs_modulus_pa, poisson_ratio : float
        Small-strain elasticity.
    thickness_mm : float
        Thickness of the layer above its bonded (rigid) base.
    friction : float
        Coulomb coefficient against the tool.
    refractive_index : float
        Group index n (1.36–1.44).
    layers : tuple of Layer
        From the surface down; the first has ``top_mm = 0``.
    texture_db : float
        Standard deviation of the lognormal backscatter texture (dB).
    texture_length_mm : tuple of 2 float
        Correlation length (Gaussian σ) of the texture, axial and lateral (mm).
    inclusions_per_mm3, inclusion_radius_mm, inclusion_db : float
        Sparse bright particles (density, Gaussian radius, peak brightness).
    relaxation_fraction, relaxation_time_s : float
        Standard linear solid: E(t) = E∞ + (E0 − E∞) e^{−t/τ} with
        E∞ = (1 − fraction) E0 and E0 = ``youngs_modulus_pa``.
    """

    youngs_modulus_pa: float = 120e3
    poisson_ratio: float = 0.49
    thickness_mm: float = 8.0
    friction: float = 0.8
    refractive_index: float = 1.41
    layers: tuple = (Layer(0.0, 0.0, 1.5),)
    texture_db: float = 4.0
    texture_length_mm: tuple = (0.06, 0.2)
    inclusions_per_mm3: float = 0.5
    inclusion_radius_mm: float = 0.05
    inclusion_db: float = 8.0
    relaxation_fraction: float = 0.05
    relaxation_time_s: float = 1.0

    def layer_maps(self, depth_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Brightness (dB) and attenuation (mm⁻¹) at material depths below the surface."""
        depth = np.asarray(depth_mm)
        bright = np.full(depth.shape, self.layers[0].brightness_db, dtype=np.float32)
        atten = np.full(depth.shape, self.layers[0].attenuation_per_mm, dtype=np.float32)
        for layer in self.layers[1:]:
            below = depth >= layer.top_mm
            bright = np.where(below, np.float32(layer.brightness_db), bright)
            atten = np.where(below, np.float32(layer.attenuation_per_mm), atten)
        return bright, atten


@dataclass
class MaterialRegion:
    """One region of interest of a material, realised on the reference grid.

    Attributes
    ----------
    material : Material
    grid : Grid
    surface_mm : float
        OPL depth of the undeformed surface below the window top (mm).
    texture_db : ndarray of shape (Z, Y, X), float32
        Backscatter texture plus inclusions (dB), on the reference grid.
    seed : int
        Speckle seed of the region.
    """

    material: Material
    grid: Grid
    surface_mm: float
    texture_db: np.ndarray
    seed: int
    _depth: np.ndarray | None = field(default=None, repr=False)

    def depth_below_surface_mm(self) -> np.ndarray:
        """Physical depth of each reference voxel below the surface, shape (Z, 1, 1), mm
        (negative in air)."""
        if self._depth is None:
            z = self.grid.depth_mm()
            self._depth = ((z - self.surface_mm) / self.material.refractive_index
                           ).astype(np.float32)[:, None, None]
        return self._depth


def make_region(material: Material, grid: Grid, rng: np.random.Generator, *,
                surface_mm: float) -> MaterialRegion:
    """Realise a region of ``material`` on ``grid``: texture, inclusions, speckle seed.

    Parameters
    ----------
    material : Material
    grid : Grid
    rng : numpy Generator
        Draws the region's random fields (deterministic for a seeded generator).
    surface_mm : float
        OPL depth of the undeformed surface (mm).
    """
    dz, dy, dx = grid.spacing_mm
    n = material.refractive_index
    phys = np.array([dz / n, dy, dx])                     # physical voxel size, mm
    ax_len, lat_len = material.texture_length_mm
    sigma = np.array([ax_len, lat_len, lat_len]) / phys
    noise = rng.standard_normal(grid.shape, dtype=np.float32)
    texture = gaussian_filter(noise, sigma, mode="wrap", truncate=3.0)
    texture *= np.float32(material.texture_db / max(float(texture.std()), 1e-12))
    if material.inclusions_per_mm3 > 0 and material.inclusion_db != 0:
        volume_mm3 = float(np.prod(phys) * np.prod(grid.shape))
        count = rng.poisson(material.inclusions_per_mm3 * volume_mm3)
        spots = np.zeros(grid.shape, dtype=np.float32)
        idx = tuple(rng.integers(0, s, size=count) for s in grid.shape)
        np.add.at(spots, idx, 1.0)
        s_inc = np.maximum(material.inclusion_radius_mm / phys, 0.5)
        blobs = gaussian_filter(spots, s_inc, mode="wrap", truncate=3.0)
        # peak of a single blob after filtering, to express the brightness in dB
        peak = float(np.prod(1.0 / (np.sqrt(2 * np.pi) * s_inc)))
        texture += np.float32(material.inclusion_db / min(peak, 1.0)) * np.minimum(
            blobs, np.float32(min(peak, 1.0)))
    seed = int(rng.integers(0, 2 ** 62))
    return MaterialRegion(material, grid, float(surface_mm), texture.astype(np.float32), seed)


_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_P = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x165667B19E3779F9))


def _mix(h: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser (in place on a uint64 array)."""
    h ^= h >> np.uint64(30)
    h *= _M1
    h ^= h >> np.uint64(27)
    h *= _M2
    h ^= h >> np.uint64(31)
    return h


def hash_normal(cells: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int) -> np.ndarray:
    """A standard normal variate per integer lattice cell, a pure function of (cell, seed).

    Parameters
    ----------
    cells : tuple of 3 int arrays (broadcastable)
        Lattice indices (iz, iy, ix).
    seed : int

    Returns
    -------
    ndarray, float32, of the broadcast shape
    """
    with np.errstate(over="ignore"):
        h = np.full(np.broadcast_shapes(*(np.shape(c) for c in cells)),
                    np.uint64(seed & 0xFFFFFFFFFFFFFFFF), dtype=np.uint64)
        for c, p in zip(cells, _P):
            h = _mix(h ^ (np.asarray(c).astype(np.int64).astype(np.uint64) * p))
    u1 = ((h >> np.uint64(40)).astype(np.float32) + np.float32(0.5)) * np.float32(2.0 ** -24)
    u2 = ((h & np.uint64(0xFFFFFF)).astype(np.float32)) * np.float32(2.0 ** -24)
    return np.sqrt(np.float32(-2.0) * np.log(u1)) * np.cos(np.float32(2 * np.pi) * u2)


#: Mean and standard deviation of 10·log10 of a unit exponential variate (dB):
#: −10 γ / ln 10 and 10 π / (√6 ln 10).
LOG_SPECKLE_MEAN_DB = -10.0 * 0.5772156649015329 / np.log(10.0)
LOG_SPECKLE_STD_DB = 10.0 * np.pi / (np.sqrt(6.0) * np.log(10.0))


def speckle_intensity(normal: np.ndarray, cells_per_voxel: int) -> np.ndarray:
    """Speckle intensity factor of a voxel that averages K cells, from a normal variate.

    K = 1: exponential with mean 1 (fully developed speckle), exactly, through the normal
    CDF. K > 1: the voxel stands for the block average of K raw log-compressed samples,
    as when raw volumes are downsampled: its dB value is normal with the mean of
    10·log10 of an exponential (−2.51 dB) and a standard deviation of 5.57/√K dB.
    """
    k = int(cells_per_voxel)
    if k <= 1:
        return (-log_ndtr(-normal.astype(np.float64))).astype(np.float32)
    db = np.float32(LOG_SPECKLE_MEAN_DB) + normal * np.float32(LOG_SPECKLE_STD_DB / np.sqrt(k))
    return np.power(np.float32(10.0), db / np.float32(10.0))
