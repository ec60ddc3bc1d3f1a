"""3D optical flow: known translations and warps, sign convention, robustness, bad input."""

import numpy as np
import pytest
from scipy import ndimage as ndi

from hybridforce.errors import InputError
from hybridforce.features import FlowParameters, FlowReference, flow_confidence, optical_flow_3d


def texture(shape=(32, 32, 32), sigma=1.5, seed=0):
    """Smooth random texture in [0.2, 0.9]."""
    rng = np.random.default_rng(seed)
    t = ndi.gaussian_filter(rng.standard_normal(shape), sigma)
    t = (t - t.min()) / (t.max() - t.min())
    return (0.2 + 0.7 * t).astype(np.float32)


def warp_by(volume, u):
    """The deformed volume of ``reference(p) = deformed(p + u(p))`` for a smooth, small u.

    deformed(q) = reference(q - u(X)) with X = q - u(X), solved by fixed-point iteration.
    """
    grid = np.indices(volume.shape).astype(np.float64)
    x = grid.copy()
    for _ in range(8):
        ux = np.stack([ndi.map_coordinates(u[c], x, order=1, mode="nearest")
                       for c in range(3)])
        x = grid - ux
    return ndi.map_coordinates(volume, x, order=3, mode="nearest").astype(np.float32)


def interior(a, margin=6):
    s = slice(margin, -margin)
    return a[..., s, s, s]


def test_subvoxel_translation_is_recovered():
    ref = texture()
    shift = np.array([0.4, -0.3, 0.6])
    u = np.broadcast_to(shift[:, None, None, None], (3, *ref.shape))
    flow = optical_flow_3d(ref, warp_by(ref, u))
    assert flow.dtype == np.float32 and flow.shape == (3, *ref.shape)
    mean = interior(flow).reshape(3, -1).mean(axis=1)
    np.testing.assert_allclose(mean, shift, atol=0.03)
    assert np.linalg.norm(interior(flow) - shift[:, None, None, None], axis=0).mean() < 0.08


def test_identical_volumes_give_zero_flow():
    ref = texture(seed=1)
    flow = optical_flow_3d(ref, ref.copy())
    assert np.abs(flow).max() < 1e-4


def test_smooth_indentation_field_sign_and_accuracy():
    """A Gaussian bump pushed along +z: the flow must point the same way as the truth."""
    ref = texture(seed=2)
    z, y, x = np.indices(ref.shape)
    bump = 1.5 * np.exp(-((z - 12) ** 2 + (y - 16) ** 2 + (x - 16) ** 2) / (2 * 5.0 ** 2))
    u = np.stack([bump, 0.3 * bump, -0.2 * bump])
    flow = optical_flow_3d(ref, warp_by(ref, u))
    error = np.linalg.norm(interior(flow - u), axis=0).mean()
    zero = np.linalg.norm(interior(u), axis=0).mean()
    assert error < 0.4 * zero
    assert float((interior(flow[0]) * interior(u[0])).sum()) > 0


@pytest.mark.parametrize("method", ["skimage_ilk", "skimage_tvl1"])
def test_skimage_backends_share_the_convention(method):
    ref = texture(seed=3, sigma=2.0)
    shift = np.array([0.5, 0.0, -0.4])
    u = np.broadcast_to(shift[:, None, None, None], (3, *ref.shape))
    deformed = warp_by(ref, u)
    theirs = interior(optical_flow_3d(ref, deformed, method=method)).reshape(3, -1).mean(1)
    ours = interior(optical_flow_3d(ref, deformed)).reshape(3, -1).mean(1)
    np.testing.assert_allclose(theirs, shift, atol=0.1)
    np.testing.assert_allclose(ours, theirs, atol=0.1)


def test_shadow_and_constant_volumes_stay_finite_and_bounded():
    ref = texture(seed=4)
    ref[:8] = 0.0  # air above the surface
    deformed = ref.copy()
    deformed[:, 10:20, 10:20] = 0.0  # the tool's shadow: no signal below the tool
    deformed[9, 10:20, 10:20] = 1.0  # the tool's bright surface
    flow, confidence = optical_flow_3d(ref, deformed, return_confidence=True)
    assert np.isfinite(flow).all() and np.abs(flow).max() < 8
    assert confidence.shape == ref.shape and 0 <= confidence.min() <= confidence.max() <= 1
    assert confidence[12:, 12:18, 12:18].mean() < 0.1  # shadow
    assert confidence[:6].mean() < 0.1  # air
    assert confidence[12:, 24:, 24:].mean() > 0.5  # tissue
    for value in (0.0, 0.5):
        const = np.full((32, 32, 32), value, np.float32)
        flat = optical_flow_3d(const, const)
        assert np.isfinite(flat).all() and np.abs(flat).max() < 1e-6


def test_flow_confidence_matches_the_returned_map_shape():
    ref = texture(seed=5)
    conf = flow_confidence(ref)
    assert conf.shape == ref.shape and conf.dtype == np.float32
    assert np.isfinite(conf).all()


@pytest.mark.parametrize("reference, deformed, match", [
    (np.zeros((32, 32, 32)), np.zeros((32, 32, 16)), "same shape"),
    (np.zeros((32, 32)), np.zeros((32, 32)), "shape \\(Z, Y, X\\)"),
    (np.full((32, 32, 32), np.nan), np.zeros((32, 32, 32)), "NaN or infinite"),
    (np.zeros((3, 32, 32)), np.zeros((3, 32, 32)), "too small for a 1-level pyramid"),
])
def test_bad_input_says_what_was_expected(reference, deformed, match):
    with pytest.raises(ValueError, match=match):
        optical_flow_3d(reference, deformed)


def test_volume_smaller_than_the_requested_pyramid():
    with pytest.raises(InputError, match="too small for a 4-level pyramid"):
        optical_flow_3d(np.zeros((16, 32, 32)), np.zeros((16, 32, 32)), params={"levels": 4})


def test_unknown_method_and_parameter_suggest_names():
    ref = texture()
    with pytest.raises(InputError, match="did you mean 'skimage_ilk'"):
        optical_flow_3d(ref, ref, method="skimage_ilkk")
    with pytest.raises(InputError, match="did you mean 'window_sigma'"):
        optical_flow_3d(ref, ref, params={"window_sigm": 2.0})
    with pytest.raises(InputError, match="did you mean 'window_sigma'"):
        FlowParameters.from_mapping({"window_sigm": 2.0})


def test_sign_convention_against_the_simulator_ground_truth():
    from hybridforce.bench.flow import endpoint_errors, evaluation_masks
    from hybridforce.sim import simulate_pair

    pair = simulate_pair("phantom", shape=(32, 32, 32), seed=3)
    truth = pair.displacement
    tissue, contact = evaluation_masks(pair.reference, pair.deformed, truth)
    flow = optical_flow_3d(pair.reference, pair.deformed, spacing_mm=pair.meta["spacing_mm"])
    ours = endpoint_errors(flow, truth, tissue, contact)
    zero = endpoint_errors(np.zeros_like(flow), truth, tissue, contact)
    flipped = endpoint_errors(-flow, truth, tissue, contact)
    assert ours[0] < 0.8 * zero[0] < 0.8 * flipped[0]
    assert ours[1] < zero[1] < flipped[1]
    cosine = (flow * truth)[:, contact].sum() / np.sqrt(
        (flow ** 2)[:, contact].sum() * (truth ** 2)[:, contact].sum())
    assert cosine > 0.5


@pytest.mark.parametrize("spacing, match", [
    ((0.1, 0.1), "one entry per volume axis"),
    ((0.1, 0.1, 0.1, 0.1), "one entry per volume axis"),
    ((0.1, 0.0, 0.1), "finite positive"),
    ((0.1, -0.2, 0.1), "finite positive"),
    ((0.1, float("nan"), 0.1), "finite positive"),
])
def test_bad_spacing_raises_a_value_error_naming_it(spacing, match):
    ref = texture(shape=(16, 16, 16))
    with pytest.raises(ValueError, match="spacing_mm.*" + match):
        optical_flow_3d(ref, ref, spacing_mm=spacing)


def test_flow_parameters_are_validated_and_round_trip():
    params = FlowParameters.from_mapping({"window_sigma": 2.0, "iterations": [3, 2]})
    assert params.iterations == (3, 2) and params.window_sigma == 2.0
    assert FlowParameters.from_mapping(params.to_dict()) == params
    assert params.iterations_for(4) == (3, 3, 3, 2)
    with pytest.raises(InputError, match="window_sigma"):
        FlowParameters(window_sigma=0.0)
    with pytest.raises(InputError, match="gradient"):
        FlowParameters(gradient="forward")


def test_a_prepared_reference_gives_the_same_flow_for_every_frame():
    ref = texture(seed=6)
    shifts = [np.array([0.5, 0.2, -0.3]), np.array([-0.4, 0.0, 0.6])]
    prepared = FlowReference(ref)
    for shift in shifts:
        deformed = warp_by(ref, np.broadcast_to(shift[:, None, None, None], (3, *ref.shape)))
        np.testing.assert_array_equal(prepared.flow(deformed), optical_flow_3d(ref, deformed))


def test_the_gradient_and_trust_region_follow_the_spacing():
    cubic = FlowParameters().resolved_for((0.05, 0.05, 0.05))
    oct_like = FlowParameters().resolved_for((0.04, 0.16, 0.16))
    assert (cubic.gradient, cubic.trust_region) == ("symmetric", True)
    assert (oct_like.gradient, oct_like.trust_region) == ("symmetric_axial", False)
    chosen = FlowParameters(gradient="symmetric", trust_region=True).resolved_for(
        (0.04, 0.16, 0.16))
    assert (chosen.gradient, chosen.trust_region) == ("symmetric", True)


def test_anisotropic_spacing_recovers_a_translation():
    """Axial voxels four times finer: a shift of (2.0, 0.4, -0.3) voxels is found."""
    ref = texture(shape=(32, 24, 24), sigma=(2.0, 1.2, 1.2), seed=7)
    shift = np.array([2.0, 0.4, -0.3])
    u = np.broadcast_to(shift[:, None, None, None], (3, *ref.shape))
    flow = optical_flow_3d(ref, warp_by(ref, u), spacing_mm=(0.025, 0.1, 0.1))
    np.testing.assert_allclose(np.median(interior(flow, 5).reshape(3, -1), axis=1), shift,
                               atol=0.1)
