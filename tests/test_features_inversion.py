"""Boussinesq–Cerruti inversion against the closed-form half-space field."""

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.features import boussinesq_inversion
from hybridforce.halfspace import point_load_displacement

SPACING = np.array([0.0416, 0.156, 0.156])
SHAPE = (32, 32, 32)
SURFACE = 6.0


def half_space_flow(force, center=(SURFACE, 15.0, 17.0), E=1.0e5, nu=0.45, noise=0.0, seed=0):
    """Flow (voxels) of a point force (Fx, Fy, Fz) at ``center`` (voxels), zero above it."""
    grid = np.indices(SHAPE).astype(np.float64)
    rel = (grid - np.asarray(center)[:, None, None, None]) * SPACING[:, None, None, None]
    depth = np.maximum(rel[0], 0.0)
    ux, uy, uz = point_load_displacement(rel[2], rel[1], depth, force[2], force[0], force[1],
                                         E, nu)
    flow = np.stack([uz, uy, ux]) / SPACING[:, None, None, None]
    flow = np.nan_to_num(flow, posinf=0.0, neginf=0.0)
    flow[:, rel[0] <= 0] = 0.0
    if noise:
        flow += np.random.default_rng(seed).normal(0.0, noise, flow.shape)
    return flow.astype(np.float32)


def angle_deg(a, b):
    cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


SURFACE_MAP = np.full(SHAPE[1:], SURFACE)


@pytest.mark.parametrize("force", [(0.0, 0.0, 0.1), (0.03, -0.02, 0.08), (-0.04, 0.01, 0.05)])
def test_direction_of_a_pure_field_is_recovered(force):
    force = np.asarray(force)
    flow = half_space_flow(force, noise=0.01)
    est = boussinesq_inversion(flow, SPACING, surface_depth=SURFACE_MAP)
    assert angle_deg(est.force, force) < 3.0
    assert est.r2 > 0.9
    np.testing.assert_allclose(est.center_mm[1:], np.array([15.0, 17.0]) * SPACING[1:])


def test_estimate_is_proportional_to_the_load_and_to_one_over_modulus():
    force = np.array([0.02, 0.01, 0.1])
    base = boussinesq_inversion(half_space_flow(force), SPACING, surface_depth=SURFACE_MAP)
    double = boussinesq_inversion(half_space_flow(2 * force), SPACING,
                                  surface_depth=SURFACE_MAP)
    stiffer = boussinesq_inversion(half_space_flow(force, E=2.0e5), SPACING,
                                   surface_depth=SURFACE_MAP)
    np.testing.assert_allclose(base.force, force, rtol=1e-6)
    np.testing.assert_allclose(double.force, 2 * base.force, rtol=1e-6)
    np.testing.assert_allclose(stiffer.force, base.force / 2, rtol=1e-6)


def test_rigid_translation_is_separated_from_the_load():
    force = np.array([0.0, 0.02, 0.1])
    flow = half_space_flow(force)
    shift_vox = np.array([0.5, -0.3, 0.2])
    flow[:, SURFACE_MAP.astype(int)[0, 0] + 1:] += shift_vox[:, None, None, None]
    est = boussinesq_inversion(flow, SPACING, surface_depth=SURFACE_MAP)
    assert angle_deg(est.force, force) < 2.0
    np.testing.assert_allclose(est.translation_mm, shift_vox * SPACING, atol=2e-3)


def test_hertz_disk_load_explains_a_point_field_far_away():
    force = np.array([0.02, 0.0, 0.1])
    est = boussinesq_inversion(half_space_flow(force), SPACING, surface_depth=SURFACE_MAP,
                               contact_radius_mm=0.3, min_distance_mm=0.6)
    assert angle_deg(est.force, force) < 3.0
    np.testing.assert_allclose(np.linalg.norm(est.force), np.linalg.norm(force), rtol=0.1)


def test_bad_flow_is_reported():
    with pytest.raises(InputError, match="shape \\(3, Z, Y, X\\)"):
        boussinesq_inversion(np.zeros((2, 8, 8, 8)), SPACING)
    bad = np.zeros((3, 8, 8, 8))
    bad[0, 1, 1, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        boussinesq_inversion(bad, SPACING)


def test_no_usable_voxel_gives_a_zero_load_not_an_error():
    flow = half_space_flow(np.array([0.0, 0.0, 0.1]))
    est = boussinesq_inversion(flow, SPACING, surface_depth=SURFACE_MAP, min_distance_mm=100.0)
    assert est.n_points == 0 and est.r2 == 0.0
    np.testing.assert_array_equal(est.force, np.zeros(3))
