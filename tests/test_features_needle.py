"""Needle pose features: known answers on synthetic needles and on the real sample volumes."""

from pathlib import Path

import numpy as np
import pytest

from hybridforce.data import import_dataset, load_dataset
from hybridforce.data.importers import NEEDLE_POSES_MEASURED_SPACING_MM
from hybridforce.errors import InputError
from hybridforce.features.needle import (
    NEEDLE_FAMILIES,
    ODD_LINE_SHIFT_ROWS,
    ODD_LINE_SHIFT_Y_VOX,
    NeedlePoseFeatures,
    artefact_descriptors,
    first_needle_row,
    geometry_feature_names,
    moment_feature_names,
    needle_depth_layers,
    needle_geometry_descriptors,
    needle_moment_descriptors,
    needle_points,
    principal_axes,
    register_needle,
)

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "needle-poses-sample"
SPACING = NEEDLE_POSES_MEASURED_SPACING_MM


def _slab(depth_rows: np.ndarray, n_rows=512, thickness=8) -> np.ndarray:
    """A bright slab per A-scan whose top edge crosses 0.5 at ``depth_rows`` (Y, X)."""
    z = np.arange(n_rows, dtype=np.float64)[:, None, None]
    ramp = np.clip(0.5 + 0.25 * (z - depth_rows[None]), 0.0, 1.0)   # linear through 0.5
    fall = np.clip(0.5 + 0.25 * (depth_rows[None] + thickness - z), 0.0, 1.0)
    return np.minimum(ramp, fall).astype(np.float32)


@pytest.fixture(scope="module")
def sample_volumes():
    files = sorted(SAMPLE.glob("*.npz"))
    assert len(files) == 50, "the real sample data ship with the repository"
    data = [np.load(f) for f in files[:12]]
    return (np.stack([d["data"] for d in data]).astype(np.float32) / 255.0,
            np.stack([d["pos"] for d in data]))


# --- surfaces on synthetic volumes: exact answers -------------------------------------------------
def test_depth_layers_find_a_sub_voxel_edge_and_undo_the_odd_line_shift():
    true = 200.0 + np.linspace(0.0, 0.9, 8)[None, :] + np.zeros((6, 1))
    observed = true - np.where(np.arange(6) % 2 == 1, ODD_LINE_SHIFT_ROWS, 0.0)[:, None]
    layers = needle_depth_layers(_slab(observed))
    np.testing.assert_allclose(layers[0], true, atol=1e-6)
    assert np.isnan(layers[1]).all()                         # one surface per A-scan
    raw = needle_depth_layers(_slab(observed), correct_odd_lines=False)
    np.testing.assert_allclose(raw[0], observed, atol=1e-6)


def test_depth_layers_skip_the_artefact_bands_and_short_runs():
    volume = _slab(np.full((4, 4), 300.0))
    volume[0:8] = 1.0                                          # the device's bands
    volume[20:24] = 1.0
    volume[100, 1, 1] = volume[101, 1, 1] = 1.0                # a two-row speckle
    layers = needle_depth_layers(volume, correct_odd_lines=False)
    np.testing.assert_allclose(layers[0], 300.0, atol=1e-6)
    assert first_needle_row(512) == 26 and first_needle_row(64) == 4


def test_points_are_in_millimetres_with_odd_lines_placed_off_their_index():
    layers = np.full((2, 4, 3), np.nan)
    layers[0] = 100.0
    points, layer = needle_points(layers, SPACING)
    dz, dy, dx = SPACING
    assert len(points) == 12 and (layer == 0).all()
    np.testing.assert_allclose(np.unique(points[:, 0]), np.arange(3) * dx)
    expected_y = np.array([0.0, 1 + ODD_LINE_SHIFT_Y_VOX, 2.0, 3 + ODD_LINE_SHIFT_Y_VOX]) * dy
    np.testing.assert_allclose(np.unique(points[:, 1]), np.sort(expected_y))
    np.testing.assert_allclose(points[:, 2], 100.0 * dz)


# --- the real sample volumes --------------------------------------------------------------------
def test_a_needle_registered_onto_itself_is_the_identity(sample_volumes):
    volumes, _ = sample_volumes
    points = needle_points(needle_depth_layers(volumes[3]), SPACING)[0]
    result = register_needle(points, points)
    np.testing.assert_allclose(result.transformation, np.eye(4), atol=1e-9)
    assert result.fitness == 1.0 and result.n_points == len(points) > 200


@pytest.mark.parametrize("rows", [5, -12])
def test_a_needle_moved_by_k_rows_registers_as_a_translation_of_k_dz(sample_volumes, rows):
    volumes, _ = sample_volumes
    volume = volumes[5]
    moved = volume.copy()
    top = first_needle_row(512)
    moved[top:] = np.roll(volume[top:], rows, axis=0)        # the needle only, not the bands
    reference = needle_points(needle_depth_layers(volume), SPACING)[0]
    points = needle_points(needle_depth_layers(moved), SPACING)[0]
    result = register_needle(reference, points)
    np.testing.assert_allclose(result.translation_mm, [0.0, 0.0, -rows * SPACING[0]], atol=1e-9)
    np.testing.assert_allclose(result.rotation_deg, 0.0, atol=1e-7)


def test_geometry_follows_whole_voxel_moves_of_the_needle(sample_volumes):
    volumes, _ = sample_volumes
    volume = volumes[7]
    names = geometry_feature_names()
    base = needle_geometry_descriptors(needle_depth_layers(volume), SPACING)
    deeper = volume.copy()
    deeper[26:] = np.roll(volume[26:], 10, axis=0)
    lateral = np.roll(volume, (2, 3), axis=(1, 2))            # 2 Y lines keep the parity
    dz, dy, dx = SPACING
    moved_z = needle_geometry_descriptors(needle_depth_layers(deeper), SPACING)
    moved_xy = needle_geometry_descriptors(needle_depth_layers(lateral), SPACING)
    at = {n: i for i, n in enumerate(names)}
    assert moved_z[at["layer0_centroid_z_mm"]] == pytest.approx(
        base[at["layer0_centroid_z_mm"]] + 10 * dz, abs=1e-9)
    assert moved_z[at["footprint_centroid_x_mm"]] == base[at["footprint_centroid_x_mm"]]
    assert moved_z[at["upper_surface_c0_mm"]] == pytest.approx(
        base[at["upper_surface_c0_mm"]] + 10 * dz, abs=1e-9)
    for name, shift in (("footprint_centroid_x_mm", 3 * dx), ("footprint_centroid_y_mm",
                                                               2 * dy),
                        ("footprint_tip_x_mm", 3 * dx), ("outline_last_row_y_mm", 2 * dy)):
        assert moved_xy[at[name]] == pytest.approx(base[at[name]] + shift, abs=1e-9), name
    for name in ("layer0_slope_zx", "layer0_slope_zy", "footprint_axis_angle_rad"):
        assert moved_xy[at[name]] == pytest.approx(base[at[name]], abs=1e-9), name


def test_principal_axes_of_a_line_and_a_plane_are_their_directions():
    t = np.linspace(-1.0, 1.0, 201)
    direction = np.array([0.48, 0.8, 0.36])
    line = np.outer(t, direction) + [0.1, 0.2, 0.3]
    centroid, axes, std = principal_axes(line)
    np.testing.assert_allclose(centroid, [0.1, 0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(axes[0], direction, atol=1e-9)      # signed along +y
    assert std[0] == pytest.approx(t.std()) and std[1] < 1e-9
    np.testing.assert_allclose(np.abs(axes @ axes.T), np.eye(3), atol=1e-9)


def test_moments_follow_whole_voxel_moves_and_keep_their_shape(sample_volumes):
    volumes, _ = sample_volumes
    volume = volumes[10]
    faint = volume[26:] >= 0.25
    assert not (faint[:, :, :4].any() or faint[:, -2:].any() or faint[-7:].any())
    moved = np.zeros_like(volume)                     # shifted; nothing bright is cut off
    moved[:26] = volume[:26]
    moved[33:, 2:, :-4] = volume[26:-7, :-2, 4:]
    base = needle_moment_descriptors(volume, SPACING)
    after = needle_moment_descriptors(moved, SPACING)
    at = {n: i for i, n in enumerate(moment_feature_names())}
    dz, dy, dx = SPACING
    for name, shift in (("voxels_centroid_x_mm", -4 * dx), ("voxels_centroid_y_mm", 2 * dy),
                        ("voxels_centroid_z_mm", 7 * dz), ("weighted_centroid_z_mm", 7 * dz)):
        assert after[at[name]] == pytest.approx(base[at[name]] + shift, abs=1e-9), name
    shape = [n for n in at if "axis" in n or "std" in n or "_m3_" in n or "_cov_" in n]
    np.testing.assert_allclose(after[[at[n] for n in shape]], base[[at[n] for n in shape]],
                               atol=1e-9)


def test_artefact_statistics_are_the_band_intensities(sample_volumes):
    volumes, _ = sample_volumes
    values = artefact_descriptors(volumes[0])
    names = NEEDLE_FAMILIES["artefact"]
    at = dict(zip(names, values))
    assert at["artefact_row21_even"] > 0.5 and at["artefact_row21_odd"] > 0.5   # saturated
    blank = volumes[0].copy()
    blank[0:8] = blank[20:24] = 0.0
    zeroed = dict(zip(names, artefact_descriptors(blank)))
    for row in (0, 20, 21, 22, 23):
        assert zeroed[f"artefact_row{row}_even"] == zeroed[f"artefact_row{row}_odd"] == 0.0
    assert zeroed["artefact_row134_odd"] == at["artefact_row134_odd"]


def test_the_transformer_reads_a_dataset_and_tracks_the_hexapod_depth(tmp_path):
    ds = load_dataset(import_dataset("needle_poses", SAMPLE, tmp_path / "sample.h5",
                                     spacing_mm=SPACING))
    X = ds.pairs(np.arange(0, 50, 2))
    features = NeedlePoseFeatures(cache_dir=str(tmp_path / "cache"))
    F = features.fit_transform(X)
    names = list(features.get_feature_names_out())
    assert F.shape == (25, 146) and len(names) == 146 == len(set(names))
    assert np.isfinite(F).all()
    np.testing.assert_allclose(F[0, names.index("icp_tx_mm"):names.index("icp_rz_deg") + 1],
                               0.0, atol=1e-9)                  # sample 0 is the reference
    tz = ds.targets[X.indices, ds.target_names.index("tz_mm")]
    r = np.corrcoef(F[:, names.index("icp_tz_mm")], tz)[0, 1]
    # the registration maps the volume onto the reference: the needle rises (its points get
    # shallower) as the hexapod's z grows, so the translation back down grows with tz
    assert r > 0.9
    np.testing.assert_array_equal(features.transform(X), F)   # from the cache
    only = NeedlePoseFeatures(families=("artefact",)).fit(X)
    assert list(only.get_feature_names_out()) == names[-12:]


def test_bad_parameters_and_inputs_are_input_errors():
    with pytest.raises(InputError, match="needle feature family"):
        NeedlePoseFeatures(families=("geometri",)).get_feature_names_out()
    with pytest.raises(InputError, match="needs spacing_mm"):
        NeedlePoseFeatures().transform(np.zeros((1, 2, 64, 4, 4), np.float32))
    with pytest.raises(InputError, match="too shallow"):
        needle_depth_layers(np.zeros((4, 4, 4)))
    with pytest.raises(InputError, match="need at least 6"):
        register_needle(np.zeros((3, 3)), np.zeros((10, 3)))
