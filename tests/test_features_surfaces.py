"""Surfaces: depth maps in mm, robust ICP of a known rigid motion, indentation, tool shadow."""

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.features import (
    indentation_map,
    register_surfaces,
    surface_depth_map,
    surface_point_cloud,
    surface_points,
    tool_shadow_mask,
)

SPACING = (0.0416, 0.156, 0.156)


def bumpy_surface(shape=(48, 48), dy=0.0, dx=0.0, dz=0.0):
    """Depth map (voxels) of a surface with bumps, shifted by (dy, dx, dz) voxels."""
    yy, xx = np.indices(shape, dtype=np.float64)
    yy, xx = yy - dy, xx - dx
    return 16 + 3 * np.sin(xx / 5) + 2 * np.cos(yy / 4) + 0.01 * (xx - 24) ** 2 + dz


def test_points_are_in_millimetres_with_unit_normals():
    depth = bumpy_surface()
    points, normals = surface_points(depth, SPACING)
    assert points.shape == (depth.size, 3)
    np.testing.assert_allclose(points[1], [SPACING[2], 0.0, depth[0, 1] * SPACING[0]])
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, rtol=1e-6)
    assert (normals[:, 2] > 0).all()
    cloud = surface_point_cloud(depth, SPACING)
    assert cloud.has_normals() and len(cloud.points) == depth.size


@pytest.mark.parametrize("kernel", ["tukey", "huber"])
def test_icp_recovers_a_known_rigid_shift(kernel):
    shift_vox = np.array([0.6, -0.4, 1.5])  # (y, x, z) voxels
    reference = bumpy_surface()
    deformed = bumpy_surface(dy=shift_vox[0], dx=shift_vox[1], dz=shift_vox[2])
    result = register_surfaces(reference, deformed, SPACING, kernel=kernel)
    shift_mm = np.array([shift_vox[1] * SPACING[2], shift_vox[0] * SPACING[1],
                         shift_vox[2] * SPACING[0]])  # (x, y, z)
    np.testing.assert_allclose(result.translation_mm, -shift_mm, atol=0.01)
    assert np.abs(result.rotation_deg).max() < 0.2
    indentation = indentation_map(reference, deformed, SPACING, result.transformation)
    assert np.abs(indentation[4:-4, 4:-4]).max() < 0.2 * SPACING[0] * shift_vox[2]


def test_robust_registration_ignores_a_dimple_and_measures_it():
    reference = bumpy_surface()
    yy, xx = np.indices(reference.shape)
    dimple = 6.0 * np.exp(-((yy - 24) ** 2 + (xx - 24) ** 2) / (2 * 3.0 ** 2))
    deformed = reference + 2.0 + dimple  # rigid sink of 2 voxels plus the indentation
    exclude = dimple > 0.05
    result = register_surfaces(reference, deformed, SPACING, exclude=exclude)
    np.testing.assert_allclose(result.translation_mm[2], -2.0 * SPACING[0], atol=2e-3)
    indentation = indentation_map(reference, deformed, SPACING, result.transformation)
    np.testing.assert_allclose(indentation.max(), 6.0 * SPACING[0], rtol=0.05)
    assert np.unravel_index(np.argmax(indentation), indentation.shape) == (24, 24)


def test_tool_shadow_is_where_the_tissue_signal_vanishes():
    rng = np.random.default_rng(0)
    reference = np.full((32, 24, 24), 0.05, np.float32)
    reference[10] = 1.0  # the surface
    reference[11:] = 0.6 + 0.05 * rng.standard_normal((21, 24, 24))
    deformed = reference.copy()
    deformed[:, 8:13, 10:16] = 0.05  # the opaque tool: noise floor below it
    deformed[4, 8:13, 10:16] = 0.9  # its bright top
    expected = np.zeros((24, 24), bool)
    expected[8:13, 10:16] = True
    np.testing.assert_array_equal(tool_shadow_mask(reference, deformed), expected)
    np.testing.assert_array_equal(tool_shadow_mask(reference, reference), ~expected & False)


def test_bad_depth_maps_are_reported():
    with pytest.raises(InputError, match="shape \\(Y, X\\)"):
        register_surfaces(np.zeros((4, 4, 4)), np.zeros((4, 4, 4)), SPACING)
    with pytest.raises(InputError, match="at least 6"):
        register_surfaces(bumpy_surface(), bumpy_surface(), SPACING,
                          exclude=np.ones((48, 48), bool))
    with pytest.raises(InputError, match="differ in shape"):
        indentation_map(np.zeros((4, 4)), np.zeros((4, 5)), SPACING)
    with pytest.raises(InputError, match="spacing_mm"):
        surface_points(bumpy_surface(), (1.0, -1.0, 1.0))


@pytest.mark.parametrize("nz", [1, 2])
def test_depth_map_of_a_volume_too_thin_for_a_parabola_is_the_argmax(nz):
    volume = np.zeros((nz, 3, 4), np.float32)
    volume[nz - 1, 1, 2] = 1.0
    depth = surface_depth_map(volume)
    np.testing.assert_array_equal(depth, np.argmax(volume, axis=0).astype(np.float32))
