"""Image formation: from the material model to a log-compressed OCT volume.

A voxel of the deformed volume shows the material point X = φ⁻¹(x) behind it (never a
warped reference image, which would carry its speckle along unphysically). Along each
A-scan the intensity is

    I = I0 · 10^((β_layer + texture)/10) · speckle · exp(−2 ∫ μt ds) · roll-off
        + surface sheet + tool reflection + noise,

with s the physical path below the surface (OPL / n), SD-OCT roll-off
−6 dB·(ℓ/z6dB)², the Fresnel surface reflection drawn as a thin sheet 15–30 dB above the
bulk, an opaque tool (bright where the beam meets it, shadow below, edge voxels weighted by
the blocked fraction of the beam) and an additive noise floor with the voxel's own speckle
statistics, independent per acquisition. The display is 10·log10(I) (= 20·log10|A|) in a
fixed dB window scaled to [0, 1]. Levels are engineering estimates [E] in the ranges an
OCT engineer would call realistic (bulk 35–50 dB above the noise floor, surface 15–30 dB
above the bulk): bulk 38 dB above the noise floor, surface sheet 16 dB above the bulk
(its peak stays inside the window, so that argmax along Z lands on it), window 60 dB.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridforce.sim.interpolate import sample_volume
from hybridforce.sim.material import MaterialRegion, hash_normal, speckle_intensity

__all__ = ["Optics", "render_volume"]

_NOISE_SALT = 0x5DEECE66D
_BOIL_SALT = 0x2545F4914F6CDD1D


@dataclass(frozen=True)
class Optics:
    """Scanner and display parameters (dB are intensity decibels, 10·log10).

    Attributes
    ----------
    bulk_snr_db : float
        Bulk backscatter just below the surface, above the noise floor (35–50 dB).
    surface_db : float
        Surface sheet above the bulk (15–30 dB).
    tool_db : float
        Tool reflection above the bulk.
    rolloff_z6db_mm : float
        OPL depth of −6 dB sensitivity roll-off (inf: none).
    axial_resolution_mm : float
        Width of the surface and tool sheets (OPL, mm).
    display_floor_db, display_range_db : float
        The display window: 0 at ``floor`` dB above the mean noise floor, 1 at
        ``floor + range``.
    decorrelation_strain : float
        Strain at which speckle is fully replaced by an independent field [E].
    """

    bulk_snr_db: float = 38.0
    surface_db: float = 16.0
    tool_db: float = 20.0
    rolloff_z6db_mm: float = 2.0
    axial_resolution_mm: float = 0.0075
    display_floor_db: float = -3.0
    display_range_db: float = 60.0
    decorrelation_strain: float = 0.4

    def to_db(self, volume: np.ndarray) -> np.ndarray:
        """Invert the display scaling: [0, 1] → dB above the noise floor."""
        return np.asarray(volume, dtype=np.float32) * np.float32(self.display_range_db) + \
            np.float32(self.display_floor_db)


def render_volume(region: MaterialRegion, optics: Optics, *, acquisition_seed: int,
                  material_coords: np.ndarray | None = None, strain: np.ndarray | None = None,
                  tool_depth_mm: np.ndarray | None = None,
                  tool_coverage: np.ndarray | None = None) -> np.ndarray:
    """Render one volume of ``region``.

    Parameters
    ----------
    region : MaterialRegion
    optics : Optics
    acquisition_seed : int
        Seeds the noise (and the boiled speckle) of this acquisition.
    material_coords : ndarray of shape (3, Z, Y, X), optional
        Reference-grid coordinates of the material behind each voxel
        (:func:`~hybridforce.sim.deformation.invert_displacement`); None for the
        undeformed state.
    strain : ndarray of shape (Z, Y, X), optional
        Strain on the reference grid (decorrelates speckle); None for no decorrelation.
    tool_depth_mm, tool_coverage : ndarray of shape (Y, X), optional
        First-hit OPL depth of the tool per A-scan (inf: missed) and blocked fraction.

    Returns
    -------
    ndarray of shape (Z, Y, X), float32 in [0, 1]
    """
    grid, mat = region.grid, region.material
    nz, ny, nx = grid.shape
    dz = grid.spacing_mm[0]
    n = np.float32(mat.refractive_index)
    k = grid.speckle_cells_per_voxel
    pz, cells, texture, weight = _material_behind_voxels(region, optics, material_coords,
                                                         strain)

    # material depth below the undeformed surface (physical mm), layers
    depth = ((pz + np.float32(0.5)) * np.float32(dz) - np.float32(region.surface_mm)) / n
    depth = np.broadcast_to(depth, grid.shape)
    brightness, mu_t = mat.layer_maps(depth)
    depth_vox = depth * (n / np.float32(dz))                 # OPL voxels
    tissue = np.clip(depth_vox + np.float32(0.5), 0.0, 1.0)

    # Beer–Lambert along the deformed A-scan (physical step dz/n per voxel)
    step = mu_t * tissue * (np.float32(dz) / n)
    optical_depth = np.cumsum(step, axis=0) - np.float32(0.5) * step
    attenuation = np.exp(np.float32(-2.0) * optical_depth)

    normal = hash_normal(cells, region.seed)
    if weight is not None:
        boiled = hash_normal(cells, region.seed ^ (int(acquisition_seed) * _BOIL_SALT
                                                   & 0xFFFFFFFFFFFFFFFF))
        normal = np.sqrt(np.float32(1.0) - weight * weight) * normal + weight * boiled
    speckle = speckle_intensity(normal, k)

    level = np.float32(10.0 ** (optics.bulk_snr_db / 10.0))
    bulk = level * np.power(np.float32(10.0), (brightness + texture) / np.float32(10.0))
    signal = bulk * speckle * attenuation * tissue
    sigma = np.float32(max(optics.axial_resolution_mm / dz, 0.6))
    sheet_gain = level * np.float32(10.0 ** (optics.surface_db / 10.0))
    signal += sheet_gain * np.exp(np.float32(-0.5) * (depth_vox / sigma) ** 2)

    opl = ((np.arange(nz, dtype=np.float32) + np.float32(0.5)) * np.float32(dz))[:, None, None]
    if tool_coverage is not None and np.any(tool_coverage > 0):
        signal = _with_tool(signal, opl, tool_depth_mm, tool_coverage, level, sigma, dz,
                            optics)
    if np.isfinite(optics.rolloff_z6db_mm):
        signal *= np.power(np.float32(10.0), np.float32(-0.6) * (
            opl / np.float32(optics.rolloff_z6db_mm)) ** 2)

    noise = speckle_intensity(hash_normal(np.indices(grid.shape), int(acquisition_seed)
                                          ^ _NOISE_SALT), k)
    db = np.float32(10.0) * np.log10(signal + noise)
    out = (db - np.float32(optics.display_floor_db)) / np.float32(optics.display_range_db)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _material_behind_voxels(region: MaterialRegion, optics: Optics, material_coords, strain):
    """Axial material position (voxels), speckle cells, texture (dB) and the speckle
    decorrelation weight (None without strain) behind every voxel."""
    grid = region.grid
    if material_coords is None:
        pz = np.arange(grid.shape[0], dtype=np.float32)[:, None, None]
        return pz, np.indices(grid.shape), region.texture_db, None
    pz = material_coords[0]
    cells = tuple(np.rint(c).astype(np.int64) for c in material_coords)
    fields = [region.texture_db]
    if strain is not None:
        fields.append(np.minimum(strain / np.float32(optics.decorrelation_strain),
                                 np.float32(1.0)))
    sampled = sample_volume(np.stack(fields), material_coords)
    weight = np.clip(sampled[1], 0.0, 1.0) if strain is not None else None
    return pz, cells, sampled[0], weight


def _with_tool(signal, opl, tool_depth_mm, tool_coverage, level, sigma, dz: float,
               optics: Optics):
    """The opaque tool: its bright surface where the beam meets it, a shadow below."""
    cover = tool_coverage.astype(np.float32)[None]
    hit = tool_depth_mm.astype(np.float32)[None]
    visible = np.isfinite(hit) & (hit >= 0)
    below = opl >= np.where(np.isfinite(hit), hit, np.float32(np.inf))
    signal *= np.where(below, np.float32(1.0) - cover, np.float32(1.0))
    tool_gain = level * np.float32(10.0 ** (optics.tool_db / 10.0))
    with np.errstate(invalid="ignore"):
        profile = np.exp(np.float32(-0.5) * ((opl - hit) / (sigma * np.float32(dz))) ** 2)
    signal += np.where(visible, tool_gain * cover * profile, np.float32(0.0))
    return signal
