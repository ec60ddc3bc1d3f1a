"""Rendering a planned reference and its deformed samples into volumes.

One call renders a reference once and then every sample that shares it, which is what
makes the pairs protocol cheap (L deformations per reference). Volumes are rendered on
the working grid directly, or — ``raw=True`` — on the scanner's raw 512 × 128 × 128 grid
and block-averaged onto the working grid, as the paper's preprocessing does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridforce.data.preprocess import block_average
from hybridforce.sim.deformation import deform_region, invert_displacement
from hybridforce.sim.geometry import RAW_SHAPE, Grid
from hybridforce.sim.imaging import render_volume
from hybridforce.sim.material import make_region
from hybridforce.sim.protocols import ReferencePlan, SamplePlan
from hybridforce.sim.tool import cast_rays

__all__ = ["RenderedSample", "render_reference_group", "tool_rays"]


@dataclass
class RenderedSample:
    """A rendered deformed volume with its ground truth."""

    index: int
    deformed: np.ndarray               # (Z, Y, X) float32 in [0, 1]
    displacement: np.ndarray | None    # (3, Z, Y, X) float32 voxels, or None


def tool_rays(preset, grid, sample: SamplePlan):
    """First-hit depth (mm, inf: none) and beam coverage of the tool per A-scan of ``grid``."""
    y_mm, x_mm = grid.lateral_mm()
    subrays = int(np.clip(round(grid.spacing_mm[1] / grid.raw_pitch_mm[1]), 1, 3))
    return cast_rays(preset.tool, sample.tip_centre_mm, sample.axis, y_mm, x_mm,
                     subrays=subrays)


def render_reference_group(preset, reference: ReferencePlan, samples: list[SamplePlan], *,
                           shape, raw: bool = False, with_displacement: bool = False):
    """Render reference volume ``reference`` and the deformed volumes of ``samples``.

    Parameters
    ----------
    preset : Preset
    reference : ReferencePlan
    samples : list of SamplePlan
        Samples whose ``reference`` is this one.
    shape : tuple of 3 int
        Working grid (Z, Y, X).
    raw : bool
        Render on the raw scanner grid and block-average (slow; the working grid must
        divide 512 × 128 × 128).
    with_displacement : bool
        Also return the ground-truth displacement of each sample (on the working grid).

    Returns
    -------
    reference_volume : ndarray of shape (Z, Y, X), float32
    rendered : list of RenderedSample
    """
    working = Grid(tuple(shape))
    grid = Grid(RAW_SHAPE) if raw else working
    factors = grid.block_factors(working.shape) if raw else (1, 1, 1)
    rng = np.random.default_rng(reference.region_seed)
    region = make_region(reference.material, grid, rng, surface_mm=reference.surface_mm)
    optics = preset.optics
    ref_volume = render_volume(region, optics, acquisition_seed=reference.acquisition_seed)
    out = []
    for s in samples:
        deformation = deform_region(region, s.contact, s.contact_centre_yx_mm,
                                    tool=preset.tool, tip_centre_mm=s.tip_centre_mm)
        if s.contact.radius_mm > 0:
            coords = invert_displacement(deformation.displacement)
            strain = deformation.strain
        else:
            coords, strain = None, None
        depth, coverage = tool_rays(preset, grid, s)
        volume = render_volume(region, optics, acquisition_seed=s.acquisition_seed,
                               material_coords=coords, strain=strain, tool_depth_mm=depth,
                               tool_coverage=coverage)
        u = None
        if with_displacement:
            u = deformation.displacement
            if raw:
                u = block_average(u, factors) / np.array(factors, np.float32)[:, None, None,
                                                                               None]
        if raw:
            volume = block_average(volume, factors)
        out.append(RenderedSample(s.index, volume, u))
    if raw:
        ref_volume = block_average(ref_volume, factors)
    return ref_volume, out
