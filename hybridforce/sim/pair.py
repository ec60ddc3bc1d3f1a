"""One simulated pair in memory: :func:`simulate_pair`."""

from __future__ import annotations

import numpy as np

from hybridforce.data.reader import Pair
from hybridforce.errors import InputError
from hybridforce.grid import check_grid_shape
from hybridforce.sim.geometry import Grid
from hybridforce.sim.presets import Preset, get_preset
from hybridforce.sim.protocols import draw_pose, pair_sample, reference_plan
from hybridforce.sim.render import render_reference_group

__all__ = ["simulate_pair", "check_seed", "resolve_preset"]


def check_seed(seed) -> int:
    """A seed as a non-negative int, or an InputError."""
    try:
        value = int(seed)
    except (TypeError, ValueError):
        raise InputError(f"seed must be a non-negative integer, got {seed!r}") from None
    if value < 0 or value != seed:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    return value


def resolve_preset(preset) -> Preset:
    """A Preset from a name or a Preset."""
    return preset if isinstance(preset, Preset) else get_preset(str(preset))


def _check_pose(preset: Preset, pose) -> np.ndarray:
    try:
        pose = np.asarray(pose, dtype=np.float64).reshape(4)
    except (TypeError, ValueError):
        raise InputError(f"pose must be four numbers (θx, θy, θz in degrees, d in mm), got "
                         f"{pose!r}") from None
    if not np.all(np.isfinite(pose)) or np.any(np.abs(pose[:3]) >= 80.0) or pose[3] < 0 \
            or pose[3] > 3.0 * preset.tool.radius_mm:
        raise InputError(f"impossible pose {pose.tolist()}: angles must lie within ±80° and "
                         f"the depth d in [0, {3 * preset.tool.radius_mm:g}] mm")
    return pose


def simulate_pair(preset="phantom", *, shape=(64, 64, 64), seed: int = 0, pose=None,
                  raw: bool = False) -> Pair:
    """Simulate one reference/deformed pair with its force and ground-truth displacement.

    Parameters
    ----------
    preset : str or Preset
        ``"phantom"``, ``"tissue"`` or ``"sequence"`` (the latter two give a pair of their
        material; every preset uses the quasi-static pairs protocol here).
    shape : tuple of 3 int
        Working grid (Z, Y, X); at least
        :data:`~hybridforce.grid.MIN_GRID_EDGE` (4) voxels per axis (16³ and up
        is realistic).
    seed : int
        Everything random follows from it: the same seed gives identical output.
    pose : array_like of 4 float, optional
        Tool pose (θx, θy, θz in degrees, d in mm); drawn from the preset's ranges if None.
        The tip's small sideways jitter is still drawn from the seed.
    raw : bool
        Render on the raw 512 × 128 × 128 grid and block-average (slow).

    Returns
    -------
    Pair
        ``reference`` and ``deformed`` float32 (Z, Y, X) in [0, 1]; ``force`` the sensor
        label (N); ``displacement`` the apparent ground truth (3, Z, Y, X) in voxels
        (uz, uy, ux); ``meta`` with ``force_clean``, ``pose``, ``subject``, ``spacing_mm``,
        ``contact_radius_mm`` and the usual sample fields.
    """
    shape = check_grid_shape(shape)
    preset = resolve_preset(preset)
    seed = check_seed(seed)
    rng = np.random.default_rng(seed)
    materials = preset.make_materials(rng)
    subject = int(rng.integers(0, len(materials)))
    calibration = preset.sensor.calibration(rng)
    ref = reference_plan(preset, 0, subject, materials, rng)
    pose = draw_pose(preset, rng) if pose is None else _check_pose(preset, pose)
    sample = pair_sample(preset, ref, pose, rng)
    sample.force = preset.sensor.measure(sample.force_clean[None], rng,
                                         calibration=calibration)[0]
    grid = Grid(tuple(shape))
    reference, rendered = render_reference_group(preset, ref, [sample], shape=grid.shape,
                                                 raw=raw, with_displacement=True)
    meta = {"index": 0, "reference_index": 0, "subject": subject, "roi": 0, "sequence": -1,
            "time_s": float("nan"), "pose": sample.pose.tolist(),
            "force_clean": sample.force_clean.tolist(), "spacing_mm": grid.spacing_mm,
            "contact_radius_mm": sample.contact.radius_mm, "preset": preset.name,
            "seed": seed}
    return Pair(reference=reference, deformed=rendered[0].deformed,
                force=np.asarray(sample.force, dtype=np.float64), meta=meta,
                displacement=rendered[0].displacement)
