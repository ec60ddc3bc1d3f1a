"""Parts of the flow against known answers: the spacing-aware pyramid, the OpenCV warp
against torch's grid_sample, the filter matrices, the phase-correlation start, the fill of
unconfident nodes and the signal weight of thin bright structures."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hybridforce.bench.flow_cases import make_case
from hybridforce.features import FlowReference, optical_flow_3d
from hybridforce.features.flow_filters import (
    apply_separable,
    decimating_window_matrices,
    gaussian_matrices,
    resample_matrices,
)
from hybridforce.features.flow_global import phase_correlation_shift
from hybridforce.features.flow_pyramid import plan_pyramid
from hybridforce.features.flow_reference import _fill, _normalised_convolution
from hybridforce.features.flow_warp import VolumeWarper


def test_isotropic_voxels_halve_every_axis():
    plan = plan_pyramid((64, 64, 64), (1.0, 1.0, 1.0), None, 8, 6)
    assert [p.shape for p in plan] == [(64, 64, 64), (32, 32, 32), (16, 16, 16), (8, 8, 8)]


def test_fine_axial_voxels_are_halved_first_until_nearly_cubic():
    plan = plan_pyramid((64, 64, 64), (0.25, 1.0, 1.0), None, 8, 6)
    assert [p.kernel for p in plan[1:4]] == [(2, 1, 1), (2, 1, 1), (2, 2, 2)]
    assert plan[2].spacing == (1.0, 1.0, 1.0)
    assert all(min(p.shape) >= 8 for p in plan)


def test_level_lengths_follow_the_anisotropy():
    level = plan_pyramid((32, 32, 32), (0.25, 1.0, 1.0), 1, 8, 6)[0]
    assert level.voxels(2.0, 1.0) == (8.0, 2.0, 2.0)
    assert level.voxels(2.0, 0.0) == (2.0, 2.0, 2.0)
    assert level.voxels(2.0, 0.5) == (4.0, 2.0, 2.0)


def test_opencv_warp_matches_grid_sample():
    torch.manual_seed(0)
    volume = torch.rand(12, 10, 9)
    flow = torch.randn(3, 12, 10, 9) * 1.5
    warper = VolumeWarper(volume.shape, "cpu")
    assert warper.use_cv
    ours, inside = warper(volume, flow)
    scale = [2.0 / (n - 1) for n in volume.shape]
    axes = [torch.arange(n, dtype=torch.float32) * s - 1 for n, s in zip(volume.shape, scale)]
    zz, yy, xx = torch.meshgrid(*axes, indexing="ij")
    grid = torch.stack([xx + flow[2] * scale[2], yy + flow[1] * scale[1],
                        zz + flow[0] * scale[0]], dim=-1)[None]
    theirs = F.grid_sample(volume[None, None], grid, mode="bilinear", padding_mode="border",
                           align_corners=True)[0, 0]
    np.testing.assert_allclose(ours.numpy(), theirs.numpy(), atol=2e-3)
    coords = np.indices(volume.shape) + flow.numpy()
    expected = np.all([(c >= 0) & (c <= n - 1) for c, n in zip(coords, volume.shape)], axis=0)
    np.testing.assert_array_equal(inside.numpy().astype(bool), expected)


def test_decimating_sums_keep_constants_and_linear_ramps():
    x = torch.arange(16, dtype=torch.float32)
    field = (2.0 + 0.5 * x)[None, :, None, None].expand(1, 16, 8, 8).contiguous()
    mats = decimating_window_matrices((8, 8, 8), (16, 8, 8), (2, 1, 1), 1.5, field, False)
    out = apply_separable(field, mats)[0, 3:-3, 4, 4]  # away from the renormalised borders
    centres = 2 * np.arange(8)[3:-3] + 0.5
    np.testing.assert_allclose(out.numpy(), 2.0 + 0.5 * centres, atol=1e-4)
    up = apply_separable(torch.ones(1, 8, 8, 8), resample_matrices((16, 8, 8), (8, 8, 8),
                                                                    field))
    np.testing.assert_allclose(up.numpy(), 1.0, atol=1e-6)


@pytest.mark.parametrize("shift", [(1.6, -0.7, 2.4), (-3.2, 0.4, 0.0)])
def test_phase_correlation_finds_a_global_shift(shift):
    from scipy import ndimage as ndi

    rng = np.random.default_rng(1)
    tex = ndi.gaussian_filter(rng.standard_normal((32, 32, 32)), 1.5)
    grid = np.indices(tex.shape).astype(np.float64)
    moved = ndi.map_coordinates(tex, grid - np.asarray(shift)[:, None, None, None], order=3,
                                mode="grid-wrap")
    found = phase_correlation_shift(torch.from_numpy(tex.astype(np.float32)),
                                    torch.from_numpy(moved.astype(np.float32)))
    np.testing.assert_allclose(found.numpy(), shift, atol=0.3)


def test_nodes_without_a_confident_neighbour_keep_their_field():
    """A level whose confidence is zero everywhere (texture averaged away) passes its field
    on; it used to come out as zero (0 / eps), losing the global-shift start."""
    flow = torch.randn(3, 8, 8, 8)
    mats = gaussian_matrices((8, 8, 8), 2.0, flow)
    nothing = torch.zeros(8, 8, 8)
    torch.testing.assert_close(_normalised_convolution(flow, nothing, mats), flow)
    torch.testing.assert_close(_fill(flow, nothing, mats), flow)
    half = torch.zeros(8, 8, 8)
    half[:4] = 1.0                      # confident half: its constant field fills the rest
    constant = torch.ones(3, 8, 8, 8)
    torch.testing.assert_close(_fill(constant, half, mats), constant)


@pytest.mark.parametrize("anisotropy", [4, 8])
def test_a_thin_bright_surface_carries_signal(anisotropy):
    """Real needle volumes at fine axial voxels: the needle's surface is a few voxels thick,
    so its window-averaged intensity stays far below its unaveraged peak. The reference's
    signal floor is set on the averaged scale, so the needle counts as signal (it used to
    get a weight of 0.000-0.74 on these cases, and at 1:8 the flow came out zero)."""
    for seed in range(4):
        case = make_case("translation", "needle", (32, 32, 32), anisotropy=anisotropy,
                         seed=seed)
        level = FlowReference(case.reference, spacing_mm=case.spacing_mm).levels[0]
        assert float(level.reference_weight.numpy()[case.tissue].mean()) > 0.95


def test_a_needle_translation_is_found_and_a_false_global_shift_refused():
    """At 1:4 on the real needle texture the flow finds the translation; on seed 3 the
    phase correlation's peak is an artefact of the volume's edges (it disagrees with the
    next coarser level's), and starting from it used to end at 3x the zero field's error."""
    errors = []
    for seed in range(4):
        case = make_case("translation", "needle", (32, 32, 32), anisotropy=4, seed=seed)
        flow = optical_flow_3d(case.reference, case.deformed, spacing_mm=case.spacing_mm)
        error = np.linalg.norm(flow - case.displacement, axis=0)[case.tissue].mean()
        zero = np.linalg.norm(case.displacement, axis=0)[case.tissue].mean()
        errors.append(error / zero)
    assert max(errors) < 0.8 and np.mean(errors) < 0.3
