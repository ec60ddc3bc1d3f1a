"""The networks of hybridforce.estimators.nets: layout, shapes, weight sharing, inputs."""

import numpy as np
import pytest
import torch

from hybridforce.estimators.nets import ARCHITECTURES, ForceResNet, count_parameters
from hybridforce.estimators.nets.architectures import network_input_shape, prepare_input
from hybridforce.estimators.nets.network import _BOTTLENECK_REDUCTION, block_plan
from hybridforce.features.surfaces import max_intensity_projection, surface_depth_map

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _bottleneck_params(cin, cout, stride, dims):
    """Closed-form parameter count of one bottleneck block (no conv bias, BN: 2 / channel)."""
    k = 3 ** dims
    mid = max(cout // _BOTTLENECK_REDUCTION, 1)
    n = cin * mid + 2 * mid + k * mid * mid + 2 * mid + mid * cout + 2 * cout
    if stride != 1 or cin != cout:
        n += cin * cout + 2 * cout
    return n


def test_paper_layout_follows_the_issue():
    # Nine blocks; space halves with doubled channels in the paths; the block after the
    # concatenation keeps the (concatenated) channels while halving space.
    plan = block_plan(16, 9, 5, siamese=True)
    assert len(plan) == 9
    assert [s for _, _, s in plan] == [2, 1, 2, 1, 2, 2, 1, 2, 1]
    path_out = plan[4][1]
    assert plan[5] == (2 * path_out, 2 * path_out, 2)
    for (cin, cout, stride), (next_in, _, _) in zip(plan[:-1], plan[1:]):
        if (cin, cout, stride) != plan[4]:
            assert next_in == cout
    for i, (cin, cout, stride) in enumerate(plan):
        if i != 5:
            assert cout == cin * stride


def test_paper_layout_parameter_count_matches_closed_form():
    for arch in ("siamcnn", "diffcnn_minus"):
        a = ARCHITECTURES[arch]
        net = ForceResNet(3, a.siamese, width=16, n_blocks=9, concat_after=5)
        plan = block_plan(16, 9, 5, a.siamese)
        expected = 27 * 16 + 2 * 16  # initial convolution + its batch norm
        expected += sum(_bottleneck_params(i, o, s, 3) for i, o, s in plan)
        expected += plan[-1][1] * 3 + 3  # fully connected layer
        assert count_parameters(net) == expected
        if arch == "siamcnn":
            paper_layout = expected
    # the default constructor is the paper layout: width 16, 1.7 M parameters
    siam = count_parameters(ForceResNet(3, True))
    assert siam == paper_layout
    assert siam == pytest.approx(1.7e6, rel=0.02)


@pytest.mark.parametrize("name", sorted(ARCHITECTURES))
def test_output_shapes(name):
    a = ARCHITECTURES[name]
    torch.manual_seed(0)
    net = ForceResNet(a.spatial_dims, a.siamese, width=4).eval()
    pairs = np.random.default_rng(0).random((3, 2, 16, 12, 20), dtype=np.float32)
    x = prepare_input(name, pairs)
    assert x.shape == (3, *network_input_shape(name, (16, 12, 20)))
    with torch.no_grad():
        assert net(torch.from_numpy(x)).shape == (3, 3)


def test_paper_grid_reaches_2_cubed_before_pooling():
    net = ForceResNet(3, True, width=2).eval()
    seen = []
    net.trunk.register_forward_hook(lambda m, i, o: seen.append(o.shape))
    with torch.no_grad():
        net(torch.zeros(1, 2, 64, 64, 64))
    assert seen == [(1, 2 * 32, 2, 2, 2)]


def test_siamese_paths_share_one_parameter_set():
    torch.manual_seed(0)
    net = ForceResNet(3, True, width=4).eval()
    one_path = count_parameters(net.path)
    assert count_parameters(net) == one_path + count_parameters(net.trunk) + \
        count_parameters(net.head)
    rng = np.random.default_rng(1)
    r, d = (torch.from_numpy(rng.random((2, 1, 16, 16, 16), dtype=np.float32))
            for _ in range(2))
    seen = []
    net.trunk.register_forward_hook(lambda m, i, o: seen.append(i[0]))
    with torch.no_grad():
        net(torch.cat([r, d], dim=1))
        net(torch.cat([d, r], dim=1))
        fr, fd = net.path(r), net.path(d)
    c = fr.shape[1]
    torch.testing.assert_close(seen[0], torch.cat([fr, fd], dim=1))
    # Swapping the inputs swaps the two halves exactly: the same weights see both.
    torch.testing.assert_close(seen[1][:, :c], seen[0][:, c:])
    torch.testing.assert_close(seen[1][:, c:], seen[0][:, :c])


def test_concatenation_point_is_configurable():
    for concat_after in (0, 3, 9):
        net = ForceResNet(3, True, width=4, n_blocks=9, concat_after=concat_after).eval()
        assert len(net.path) == 1 + concat_after
        with torch.no_grad():
            assert net(torch.rand(2, 2, 16, 16, 16)).shape == (2, 3)


def test_inputs_of_each_variant():
    rng = np.random.default_rng(2)
    pairs = rng.random((2, 2, 10, 8, 6), dtype=np.float32)
    ref, dfm = pairs[:, 0], pairs[:, 1]
    np.testing.assert_array_equal(prepare_input("siamcnn", pairs), pairs)
    np.testing.assert_allclose(prepare_input("diffcnn_minus", pairs)[:, 0], dfm - ref)
    np.testing.assert_allclose(prepare_input("diffcnn_plus", pairs)[:, 0], dfm + ref)
    mip = prepare_input("surfcnn_mip", pairs)
    np.testing.assert_array_equal(mip[1, 0], max_intensity_projection(ref[1]))
    depth = prepare_input("surfcnn_depth", pairs)
    np.testing.assert_allclose(depth[0, 1], surface_depth_map(dfm[0]) / 10, rtol=1e-6)
    assert depth.min() >= 0 and depth.max() <= 1


@pytest.mark.parametrize("spatial_dims", [2, 3])
def test_a_strided_block_on_a_one_voxel_grid_has_true_gradients_under_bfloat16(spatial_dims):
    # Where space has shrunk to one voxel (the last blocks at 16³), oneDNN's bfloat16 weight
    # gradient of a strided 3×3 convolution is garbage; the block must give the float32 one.
    from hybridforce.estimators.nets.network import Bottleneck

    torch.manual_seed(0)
    block = Bottleneck(16, 32, stride=2, spatial_dims=spatial_dims).train()
    x = torch.randn(8, 16, *(1,) * spatial_dims, generator=torch.Generator().manual_seed(1))
    grads = {}
    for bf16 in (False, True):
        block.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = block(x)
        (out.float() * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
        grads[bf16] = {n: p.grad.clone() for n, p in block.named_parameters()}
    for name, ref in grads[False].items():
        torch.testing.assert_close(grads[True][name], ref, msg=name)


def test_bfloat16_training_at_16_cubed_keeps_gradients_finite():
    torch.manual_seed(0)
    net = ForceResNet(3, True, width=4).train()
    x = torch.rand(8, 2, 16, 16, 16, generator=torch.Generator().manual_seed(1))
    for _ in range(3):  # garbage memory is not always non-finite on the first pass
        net.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = net(x)
        out.float().square().mean().backward()
        for name, p in net.named_parameters():
            assert torch.isfinite(p.grad).all(), name


def test_area_averaging_is_the_block_mean():
    from hybridforce.estimators.nets.data import area_average

    rng = np.random.default_rng(3)
    pairs = rng.random((2, 2, 32, 16, 12), dtype=np.float32)
    expected = pairs.reshape(2, 2, 16, 2, 4, 4, 3, 4).mean(axis=(3, 5, 7))
    out = area_average(pairs, (16, 4, 3))
    assert out.shape == (2, 2, 16, 4, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, expected, rtol=1e-6, atol=1e-7)
    assert area_average(pairs, None) is pairs and area_average(pairs, (32, 16, 12)) is pairs


def test_area_averaging_by_fractional_factors_averages_the_covered_voxels():
    from hybridforce.estimators.nets.data import area_average

    rng = np.random.default_rng(4)
    pairs = rng.random((1, 2, 10, 8, 7), dtype=np.float32)
    grid = (4, 4, 3)  # Y by blocks of 2, Z and X by fractional factors

    def bins(n, m):
        return [(i * n // m, -(-(i + 1) * n // m)) for i in range(m)]

    expected = np.empty((1, 2, *grid), np.float32)
    for i, (z0, z1) in enumerate(bins(10, 4)):
        for j, (y0, y1) in enumerate(bins(8, 4)):
            for k, (x0, x1) in enumerate(bins(7, 3)):
                expected[..., i, j, k] = pairs[..., z0:z1, y0:y1, x0:x1].mean(axis=(-3, -2, -1))
    np.testing.assert_allclose(area_average(pairs, grid), expected, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", ["siamcnn", "surfcnn_depth"])
def test_workers_and_the_read_ahead_thread_read_the_same_coarse_inputs(name):
    from hybridforce.estimators.nets.data import PairDataset, area_average, read_batch

    pairs = np.random.default_rng(5).random((3, 2, 16, 8, 8), dtype=np.float32)
    grid = (8, 4, 8)
    batch = read_batch(pairs, name, [2, 0], input_shape=grid)
    samples = PairDataset(pairs, name, input_shape=grid)
    torch.testing.assert_close(batch, torch.stack([samples[2], samples[0]]))
    expected = prepare_input(name, area_average(pairs[[2, 0]], grid))
    torch.testing.assert_close(batch, torch.from_numpy(expected))
    assert batch.shape == (2, *network_input_shape(name, grid))
