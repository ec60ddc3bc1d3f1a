"""Flow cases with exact ground truth that the simulator does not produce.

A case is a (reference, deformed) pair, its exact displacement and its evaluation masks. It
is built from an analytic field (:mod:`hybridforce.bench.flow_fields`, defined in mm on the
material point) and a texture that can be evaluated anywhere
(:mod:`hybridforce.bench.flow_textures`): the reference is the texture at the grid points
``p``, the deformed volume the texture at the inverse map ``φ⁻¹(q)`` of every deformed-grid
point ``q`` (``φ(X) = X + u(X)``, solved by fixed-point iteration), so
``reference(p) = deformed(p + u(p))`` holds exactly up to the fresh noise of each volume.

Families (:data:`FAMILIES`), every field scaled with the depth of the box so that a case at
32³ is the 64³ case at half the resolution:

- ``translation`` — (2.3, −1.4, 1.7) finest voxels per 64 rows of depth;
- ``affine`` — a rotation about a tilted axis with a 2 % stretch, at most 3 finest voxels
  per 64 rows;
- ``tilted_load`` — Boussinesq–Cerruti normal + tangential load whose largest lateral
  displacement equals the largest axial one, at most 4 finest voxels per 64 rows, spread
  over 0.3 × the smallest box edge (at least 4 lateral voxels);
- ``deep_indentation`` — a mainly normal load (tangential 0.2 ×), 8 finest voxels per 64
  rows, spread over 0.2 × the smallest box edge (at least 3 lateral voxels).

Textures (:data:`TEXTURES`): complex speckle with a point-spread function of 0.6, 1 and 2
voxels (``speckle_fine``, ``speckle``, ``speckle_coarse``) and ``needle``, real OCT volumes
of a needle (a folder of the 3DOCT 6DoF pose data set's ``.npz`` files with ``data`` uint8
(512, 64, 64) over 3 × 3 × 3 mm: ``HYBRIDFORCE_NEEDLE_DIR``, else the repository's sample
under ``data/needle-poses-sample``; skipped with a logged note when absent).
Anisotropy ``a`` means ``dz = dy / a = dx / a`` (axial voxels finer, as in OCT); the lateral
pitch of the speckle cases is 50 µm.

Masks: ``tissue`` — material voxels (below the surface for the load families, with signal
for the needle) whose target ``p + u(p)`` lies inside the grid; ``contact`` — tissue voxels
whose true |u| is at least a quarter of its largest value in the tissue.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from hybridforce.bench.flow_fields import Affine, HalfSpaceLoad, Translation, inverse_map
from hybridforce.bench.flow_textures import SpeckleTexture, VolumeTexture

__all__ = ["FlowCase", "FAMILIES", "TEXTURES", "make_case", "generalisation_cases",
           "needle_folder", "NEEDLE_SPACING_MM"]

logger = logging.getLogger(__name__)

FAMILIES = ("translation", "affine", "tilted_load", "deep_indentation")
TEXTURES = ("speckle_fine", "speckle", "speckle_coarse", "needle")
_PSF = {"speckle_fine": 0.6, "speckle": 1.0, "speckle_coarse": 2.0}
_LOADED = ("tilted_load", "deep_indentation")
#: Voxel size (dz, dy, dx) in mm of the needle acquisitions (512 × 64 × 64 over 3 mm³).
NEEDLE_SPACING_MM = (3.0 / 512, 3.0 / 64, 3.0 / 64)
_LATERAL_PITCH_MM = 0.05
_SURFACE_FRACTION = 0.15


@dataclass
class FlowCase:
    """One pair with its exact displacement (voxels, (uz, uy, ux)) and evaluation masks."""

    name: str
    family: str
    texture: str
    anisotropy: int
    spacing_mm: tuple[float, float, float]
    reference: np.ndarray
    deformed: np.ndarray
    displacement: np.ndarray
    tissue: np.ndarray
    contact: np.ndarray

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.reference.shape)


#: The needle sample shipped with a source checkout of the project.
SAMPLE_NEEDLE_FOLDER = Path(__file__).resolve().parents[2] / "data" / "needle-poses-sample"


def needle_folder() -> Path | None:
    """Folder of the needle volumes: ``HYBRIDFORCE_NEEDLE_DIR``, else the repository's
    sample; None when neither holds ``.npz`` files."""
    candidates = [os.environ.get("HYBRIDFORCE_NEEDLE_DIR"), SAMPLE_NEEDLE_FOLDER]
    for c in candidates:
        if c and Path(c).is_dir() and any(Path(c).glob("*.npz")):
            return Path(c)
    return None


def _needle_texture(shape, anisotropy: int, seed: int):
    folder = needle_folder()
    if folder is None:
        return None
    files = sorted(folder.glob("*.npz"))
    with np.load(files[(7 * seed) % len(files)], allow_pickle=False) as data:
        raw = data["data"].astype(np.float64) / 255.0
    raw[:8] = 0.0  # the device's reflection artefact
    fz = max(int(round(8 / anisotropy)), 1)
    fy, fx = raw.shape[1] // shape[1], raw.shape[2] // shape[2]
    spacing = (NEEDLE_SPACING_MM[0] * fz, NEEDLE_SPACING_MM[1] * fy, NEEDLE_SPACING_MM[2] * fx)
    return VolumeTexture(raw, (fz, fy, fx), shape), spacing


def _field(family: str, extent_mm, lateral_pitch_mm: float):
    """The family's field for a box of ``extent_mm`` (z, y, x), see the module doc."""
    depth = extent_mm[0]
    per64 = depth / 64.0  # one axial voxel of a 64-row box
    if family == "translation":
        return Translation(tuple(v * per64 for v in (2.3, -1.4, 1.7)))
    if family == "affine":
        centre = tuple(0.5 * e for e in extent_mm)
        trial = Affine(1.0, (0.3, 0.5, 0.8), centre, (1.02, 0.99, 1.0))
        corners = np.array(np.meshgrid(*[(0.0, e) for e in extent_mm], indexing="ij"))
        offsets = corners.reshape(3, -1) - np.asarray(centre)[:, None]
        reach = np.abs(trial.matrix() @ offsets).max()
        return Affine(3.0 * per64 / reach, (0.3, 0.5, 0.8), centre, (1.02, 0.99, 1.0))
    tilted = family == "tilted_load"
    # spread over a fraction of the box, but never narrower than a few lateral voxels
    c = max((0.3 if tilted else 0.2) * min(extent_mm),
            (4.0 if tilted else 3.0) * lateral_pitch_mm)
    centre = (0.45 * extent_mm[1], 0.55 * extent_mm[2])
    z, y, x = _probe_points(extent_mm, depth)
    uz_p = np.abs(HalfSpaceLoad(1.0, 0.0, 35.0, centre, c)(z, y, x)[0]).max()
    lat_q = HalfSpaceLoad(0.0, 1.0, 35.0, centre, c)(z, y, x)
    lat_q = np.hypot(lat_q[1], lat_q[2]).max()
    q = uz_p / lat_q if tilted else 0.2
    field = HalfSpaceLoad(1.0, q, 35.0, centre, c)
    peak = np.linalg.norm(np.stack(field(z, y, x)), axis=0).max()
    scale = (4.0 if tilted else 8.0) * per64 / peak
    return HalfSpaceLoad(scale, scale * q, 35.0, centre, c)


def _probe_points(extent_mm, depth):
    axes = [np.linspace(0, depth * (1 - _SURFACE_FRACTION), 33),
            np.linspace(0, extent_mm[1], 129), np.linspace(0, extent_mm[2], 129)]
    return np.meshgrid(*axes, indexing="ij")


def make_case(family: str, texture: str, shape=(64, 64, 64), anisotropy: int = 1,
              seed: int = 0) -> FlowCase | None:
    """Build one case (see the module doc); None for ``needle`` when its folder is absent.

    Parameters
    ----------
    family : one of :data:`FAMILIES`
    texture : one of :data:`TEXTURES`
    shape : tuple of 3 int
        Grid (Z, Y, X).
    anisotropy : int
        ``dy / dz`` (1, 4 or 8).
    seed : int
        Texture and noise seed.
    """
    shape = tuple(int(n) for n in shape)
    rng = np.random.default_rng(seed + 1000)
    if texture == "needle":
        made = _needle_texture(shape, anisotropy, seed)
        if made is None:
            logger.info("needle texture skipped: no folder of needle volumes found")
            return None
        tex, spacing = made
    else:
        spacing = (_LATERAL_PITCH_MM / anisotropy, _LATERAL_PITCH_MM, _LATERAL_PITCH_MM)
        tex = SpeckleTexture(shape, _PSF[texture], seed=seed)
    spacing = np.asarray(spacing, np.float64)
    extent = spacing * np.asarray(shape)
    field = _field(family, extent, float(spacing[1]))
    surface_mm = _SURFACE_FRACTION * extent[0] if (family in _LOADED and texture != "needle") \
        else 0.0
    grid_mm = [np.arange(n, dtype=np.float64) * s for n, s in zip(shape, spacing)]
    qz, qy, qx = np.meshgrid(*grid_mm, indexing="ij")
    u_mm = np.stack(field(qz - surface_mm, qy, qx))
    mz, my, mx = inverse_map(lambda z, y, x: field(z - surface_mm, y, x), qz, qy, qx)
    material = np.stack([mz, my, mx]) / spacing[:, None, None, None]
    identity = np.stack([qz, qy, qx]) / spacing[:, None, None, None]
    loaded = family in _LOADED and texture != "needle"
    reference = tex.render(identity, (qz - surface_mm) / spacing[0], rng, loaded)
    deformed = tex.render(material, (mz - surface_mm) / spacing[0], rng, loaded)
    displacement = (u_mm / spacing[:, None, None, None]).astype(np.float32)
    tissue, contact = _masks(reference, displacement, (qz - surface_mm) / spacing[0],
                             loaded, texture == "needle")
    name = f"{family}/{texture}/1:{anisotropy}/{'x'.join(map(str, shape))}"
    return FlowCase(name, family, texture, int(anisotropy), tuple(float(s) for s in spacing),
                    reference.astype(np.float32), deformed.astype(np.float32), displacement,
                    tissue, contact)


def _masks(reference, displacement, depth_vox, loaded: bool, needs_signal: bool):
    shape = reference.shape
    target_ok = np.ones(shape, bool)
    for axis, n in enumerate(shape):
        coord = np.arange(n).reshape([-1 if a == axis else 1 for a in range(3)])
        target = coord + displacement[axis]
        target_ok &= (target >= 0) & (target <= n - 1)
    tissue = target_ok
    if loaded:
        tissue &= depth_vox > 1.0
    if needs_signal:
        tissue &= ndi.gaussian_filter(reference.astype(np.float64), 1.5) > 0.1
    magnitude = np.linalg.norm(displacement, axis=0)
    peak = magnitude[tissue].max() if tissue.any() else 0.0
    contact = tissue & (magnitude >= 0.25 * peak)
    return tissue, contact


def generalisation_cases(shapes=((64, 64, 64),), anisotropies=(1,), families=FAMILIES,
                         textures=TEXTURES, seed: int = 0) -> Iterator[FlowCase]:
    """Every (shape, anisotropy, family, texture) case, built one at a time."""
    for shape in shapes:
        for anisotropy in anisotropies:
            for family in families:
                for texture in textures:
                    case = make_case(family, texture, shape, anisotropy, seed)
                    if case is not None:
                        yield case
