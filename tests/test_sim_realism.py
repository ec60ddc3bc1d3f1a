"""Realism checks of the simulator: speckle, attenuation, surfaces, tool
shadow, reference/deformed agreement, ground-truth consistency, determinism."""

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from hybridforce.sim import get_preset, simulate_pair
from hybridforce.sim.geometry import FOV_MM, RAW_SHAPE, Grid
from hybridforce.sim.imaging import Optics, render_volume
from hybridforce.sim.material import Layer, Material, make_region
from hybridforce.sim.protocols import pair_sample, reference_plan
from hybridforce.sim.render import render_reference_group, tool_rays

HOMOGENEOUS = dict(texture_db=0.0, inclusions_per_mm3=0.0)


def test_fully_developed_speckle_at_raw_resolution():
    pitch = [f / s for f, s in zip(FOV_MM, RAW_SHAPE)]
    grid = Grid((200, 32, 32), fov_mm=(200 * pitch[0], 32 * pitch[1], 32 * pitch[2]))
    assert grid.speckle_cells_per_voxel == 1
    material = Material(layers=(Layer(0.0, 0.0, 0.0),), **HOMOGENEOUS)
    optics = Optics(rolloff_z6db_mm=np.inf, bulk_snr_db=45.0, display_range_db=75.0)
    region = make_region(material, grid, np.random.default_rng(0), surface_mm=0.1)
    db = optics.to_db(render_volume(region, optics, acquisition_seed=1))[40:]
    intensity = 10.0 ** (db / 10.0)
    # Rayleigh amplitude <=> exponential intensity: 10 log10 I has std 5.57 dB, I std = mean
    assert db.std() == pytest.approx(5.57, abs=0.12)
    assert intensity.std() / intensity.mean() == pytest.approx(1.0, abs=0.03)


def test_working_grid_speckle_is_averaged():
    grid = Grid((64, 64, 64))
    k = grid.speckle_cells_per_voxel
    assert k == 2 * 2 * 8
    material = Material(layers=(Layer(0.0, 0.0, 0.0),), **HOMOGENEOUS)
    optics = Optics(rolloff_z6db_mm=np.inf)
    region = make_region(material, grid, np.random.default_rng(0), surface_mm=0.3)
    db = optics.to_db(render_volume(region, optics, acquisition_seed=1))[20:]
    # the block average of K log-compressed raw samples: std 5.57 / √K dB
    assert db.std() == pytest.approx(5.57 / np.sqrt(k), rel=0.1)


def test_attenuation_slope_matches_mu_t():
    mu_t = 3.0
    grid = Grid((64, 32, 32))
    material = Material(layers=(Layer(0.0, 0.0, mu_t),), **HOMOGENEOUS)
    optics = Optics(rolloff_z6db_mm=np.inf)
    region = make_region(material, grid, np.random.default_rng(0), surface_mm=0.5)
    volume = render_volume(region, optics, acquisition_seed=1)
    signal = (10.0 ** (optics.to_db(volume) / 10.0) - 1.0).mean(axis=(1, 2))  # minus noise
    depth = region.depth_below_surface_mm()[:, 0, 0]
    rows = (depth > 0.05) & (depth < 0.8)
    slope = np.polyfit(depth[rows], np.log(signal[rows]), 1)[0]
    assert slope == pytest.approx(-2.0 * mu_t, rel=0.05)


def test_rolloff_follows_its_law():
    grid = Grid((64, 16, 16))
    material = Material(layers=(Layer(0.0, 0.0, 0.0),), **HOMOGENEOUS)
    optics = Optics(rolloff_z6db_mm=1.5, bulk_snr_db=45.0, display_range_db=75.0)
    region = make_region(material, grid, np.random.default_rng(0), surface_mm=0.2)
    db = optics.to_db(render_volume(region, optics, acquisition_seed=1))
    level = 10 * np.log10((10 ** (db / 10)).mean(axis=(1, 2)))
    opl = grid.depth_mm()
    i, j = 20, 60
    assert level[i] - level[j] == pytest.approx(6.0 * ((opl[j] / 1.5) ** 2 - (opl[i] / 1.5) ** 2),
                                                abs=0.5)


@pytest.fixture(scope="module")
def tilted_press():
    """A 64³ phantom pair with a tilted tool whose rim is inside the imaging window."""
    preset = get_preset("phantom")
    rng = np.random.default_rng(4)
    ref = reference_plan(preset, 0, 0, preset.make_materials(rng), rng)
    sample = pair_sample(preset, ref, [25.0, 5.0, 0.0, 1.4], rng)
    grid = Grid((64, 64, 64))
    reference, (rendered,) = render_reference_group(preset, ref, [sample], shape=grid.shape,
                                                    with_displacement=True)
    hit, coverage = tool_rays(preset, grid, sample)
    y, x = grid.lateral_mm()
    r = np.hypot(y[:, None] - sample.contact_centre_yx_mm[0],
                 x[None, :] - sample.contact_centre_yx_mm[1])
    return dict(grid=grid, ref=ref, sample=sample, reference=reference,
                deformed=rendered.deformed, u=rendered.displacement, hit=hit,
                coverage=coverage, r=r)


def test_argmax_finds_surface_outside_shadow_and_tool_inside(tilted_press):
    t = tilted_press
    dz = t["grid"].spacing_mm[0]
    surface_row = t["ref"].surface_mm / dz - 0.5
    assert np.abs(np.argmax(t["reference"], axis=0) - surface_row).max() <= 0.6
    deformed_argmax = np.argmax(t["deformed"], axis=0)
    # outside the shadow and the steep rim of the dimple: the displaced surface
    expected = surface_row + t["u"][0, int(round(surface_row))]
    outside = (t["coverage"] == 0) & (t["r"] > 2.5 * t["sample"].contact.radius_mm)
    assert np.abs(deformed_argmax - expected)[outside].max() <= 1.0
    # inside the shadow, where the tool meets the beam within the window: the tool
    on_tool = (t["coverage"] == 1) & np.isfinite(t["hit"]) & (t["hit"] > 0)
    assert on_tool.sum() >= 10
    assert np.abs(deformed_argmax - (t["hit"] / dz - 0.5))[on_tool].max() <= 1.0
    # and below the tool nothing but noise
    below = np.arange(64)[:, None, None] > (t["hit"] / dz + 3)[None]
    assert t["deformed"][below & (t["coverage"] == 1)[None]].max() < 0.25


def test_reference_and_deformed_agree_far_and_decorrelate_near(tilted_press):
    t = tilted_press
    dz = t["grid"].spacing_mm[0]
    row = t["ref"].surface_mm / dz
    z = np.arange(64)[:, None, None]
    tissue = (z > row + 2) & (z < row + 20)
    a = t["sample"].contact.radius_mm
    far = tissue & (t["r"] > 3.5)[None]
    near = tissue & ((t["r"] > a) & (t["r"] < 2 * a) & (t["coverage"] == 0))[None]
    ref, dfm = t["reference"], t["deformed"]
    assert np.corrcoef(ref[far], dfm[far])[0, 1] > 0.95
    assert np.corrcoef(ref[near], dfm[near])[0, 1] < 0.5


def test_ground_truth_displacement_explains_the_deformed_image():
    pair = simulate_pair("phantom", shape=(32, 32, 32), seed=3)
    ref, dfm, u = pair.reference, pair.deformed, pair.displacement
    assert u.shape == (3, 32, 32, 32) and u.dtype == np.float32
    grid = np.indices(ref.shape).astype(np.float32)
    warped = map_coordinates(dfm, grid + u, order=1, mode="nearest")   # deformed(p + u(p))
    tissue = (ref > 0.3) & (dfm.max(axis=0) > 0.5)[None]               # imaged, unshadowed
    moved = tissue & (np.linalg.norm(u, axis=0) > 1.0)
    assert moved.sum() > 200
    for mask, ratio in ((tissue, 0.7), (moved, 0.7)):
        err_gt = np.abs(warped - ref)[mask].mean()
        err_zero = np.abs(dfm - ref)[mask].mean()
        assert err_gt < ratio * err_zero


def test_apparent_axial_shift_under_the_indented_surface():
    # points deep below an indented surface appear to move by n·Δz − (n − 1)·Δz_surf
    pair = simulate_pair("phantom", shape=(32, 32, 32), seed=5, pose=[0.0, 0.0, 0.0, 1.0])
    u = pair.displacement
    assert u[0].max() * pair.meta["spacing_mm"][0] == pytest.approx(1.0, rel=0.1)   # OPL, mm
    assert np.abs(u[1:]).max() < np.abs(u[0]).max()


def test_same_seed_same_pair_and_other_seed_differs():
    a = simulate_pair("tissue", shape=(16, 16, 16), seed=11)
    b = simulate_pair("tissue", shape=(16, 16, 16), seed=11)
    c = simulate_pair("tissue", shape=(16, 16, 16), seed=12)
    for name in ("reference", "deformed", "force", "displacement"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert np.isnan(a.meta["time_s"]) and np.isnan(b.meta["time_s"])
    assert {k: v for k, v in a.meta.items() if k != "time_s"} == \
        {k: v for k, v in b.meta.items() if k != "time_s"}
    assert not np.array_equal(a.deformed, c.deformed)
    for pair in (a, c):
        assert pair.reference.min() >= 0 and pair.reference.max() <= 1
        assert pair.force[2] > 0 and np.all(np.isfinite(pair.deformed))
