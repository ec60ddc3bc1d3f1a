"""Feature transformers: names, sklearn contract, one flow for all families, cache, input."""

import numpy as np
import pytest
from scipy import ndimage as ndi
from sklearn.base import clone
from sklearn.linear_model import Ridge
from sklearn.pipeline import make_pipeline

from hybridforce.data.container import DatasetWriter, load_dataset
from hybridforce.errors import InputError
from hybridforce.features import (
    FLOW_FEATURE_NAMES,
    FeatureCache,
    FlowFeatures,
    HybridFeatures,
    InversionFeatures,
    SurfaceFeatures,
    feature_config_hash,
    flow_descriptors,
)

SHAPE = (32, 32, 32)
SPACING = (0.083, 0.3125, 0.3125)


def oct_pair(amplitude, seed=0, shear=0.0):
    """A textured half-space (surface at z = 8) indented by a smooth bump of ``amplitude``
    voxels along +z (and ``shear`` × amplitude along +x), with the tool's shadow."""
    rng = np.random.default_rng(seed)
    z, y, x = np.indices(SHAPE).astype(np.float64)
    tex = ndi.gaussian_filter(rng.standard_normal(SHAPE), 1.2)
    tex = 0.5 + 0.15 * tex / tex.std()

    def image(zm, ym, xm):
        inside = zm >= 8
        values = ndi.map_coordinates(tex, [zm, ym, xm], order=1, mode="nearest")
        return np.where(inside, values, 0.0) + 0.4 * np.exp(-0.5 * ((zm - 8) / 0.7) ** 2)

    bump = amplitude * np.exp(-((z - 8) ** 2 / 8.0 ** 2 + ((y - 16) ** 2 + (x - 16) ** 2)
                                / (2 * 4.0 ** 2)))
    u = np.stack([bump, np.zeros_like(bump), shear * bump])
    reference = image(z, y, x)
    zm, ym, xm = z.copy(), y.copy(), x.copy()
    for _ in range(6):
        uu = [ndi.map_coordinates(u[c], [zm, ym, xm], order=1, mode="nearest") for c in range(3)]
        zm, ym, xm = z - uu[0], y - uu[1], x - uu[2]
    deformed = image(zm, ym, xm)
    if amplitude > 0:
        shadow = (y[0] - 16) ** 2 + (x[0] - 16) ** 2 < 2.5 ** 2
        deformed[:, shadow] = 0.0
        deformed[4, shadow] = 1.0
    return np.stack([reference, deformed]).astype(np.float32)


@pytest.fixture(scope="module")
def pairs():
    return np.stack([oct_pair(a, seed=i, shear=s)
                     for i, (a, s) in enumerate([(0.0, 0.0), (1.0, 0.0), (2.0, 0.3), (2.5, 0.0)])])


@pytest.fixture(scope="module")
def hybrid_out(pairs):
    hybrid = HybridFeatures(spacing_mm=SPACING).fit(pairs)
    return hybrid, hybrid.transform(pairs)


def test_hybrid_equals_the_families_side_by_side(pairs, hybrid_out):
    hybrid, out = hybrid_out
    names = list(hybrid.get_feature_names_out())
    assert out.shape == (len(pairs), len(names)) and np.isfinite(out).all()
    assert len(set(names)) == len(names)
    parts = [cls(spacing_mm=SPACING).fit_transform(pairs)
             for cls in (FlowFeatures, SurfaceFeatures, InversionFeatures)]
    np.testing.assert_allclose(out, np.hstack(parts), rtol=1e-5, atol=1e-9)
    assert names[:len(FLOW_FEATURE_NAMES)] == list(FLOW_FEATURE_NAMES)


def test_descriptors_follow_the_physics(pairs, hybrid_out):
    hybrid, out = hybrid_out
    col = {n: out[:, i] for i, n in enumerate(hybrid.get_feature_names_out())}
    depth = col["flow_indentation_depth_mm"]
    assert depth[0] < 0.2 * depth[1] and depth[1] < depth[3]  # grows with the indentation
    assert (col["inv_fz_N"][1:] > 0).all()  # pressing in
    assert col["flow_band0_mean_ux_mm"][2] > 0.5 * col["flow_band0_mean_ux_mm"][3] + 1e-3
    assert col["surf_tool_area_mm2"][0] == 0 and (col["surf_tool_area_mm2"][1:] > 0).all()


def test_flow_descriptors_of_the_true_field_match_the_closed_form():
    """On the true field, the indentation depth is the bump's height at the shadow's rim."""
    z, y, x = np.indices(SHAPE).astype(np.float64)
    bump = 2.5 * np.exp(-((z - 8) ** 2 / 8.0 ** 2 + ((y - 16) ** 2 + (x - 16) ** 2)
                          / (2 * 4.0 ** 2)))
    u = np.stack([bump, np.zeros_like(bump), np.zeros_like(bump)])
    surface = np.full(SHAPE[1:], 8.0)
    values = dict(zip(FLOW_FEATURE_NAMES, flow_descriptors(u, SPACING, surface_depth=surface)))
    tissue = bump[9:]
    np.testing.assert_allclose(values["flow_indentation_depth_mm"],
                               np.percentile(tissue, 99.5) * SPACING[0], rtol=1e-5)
    np.testing.assert_allclose(values["flow_integral_uz_mm4"],
                               tissue.sum() * SPACING[0] * np.prod(SPACING), rtol=1e-5)
    np.testing.assert_allclose([values["flow_centroid_y_mm"], values["flow_centroid_x_mm"]],
                               [16 * SPACING[1], 16 * SPACING[2]], rtol=1e-5)
    assert values["flow_contact_mean_ux_mm"] == 0
    assert values["flow_divergence_mean"] < 0  # uz falls with depth below the surface


def test_sklearn_contract(pairs):
    flow = FlowFeatures(spacing_mm=SPACING, flow_params={"window_sigma": 3.0})
    twin = clone(flow)
    assert twin.get_params() == flow.get_params()
    assert feature_config_hash(twin) == feature_config_hash(flow)
    assert feature_config_hash(flow) != feature_config_hash(FlowFeatures(spacing_mm=SPACING))
    y = np.c_[np.zeros(4), np.zeros(4), [0.0, 0.1, 0.2, 0.25]]
    model = make_pipeline(FlowFeatures(spacing_mm=SPACING), Ridge(alpha=1e-6)).fit(pairs, y)
    assert model.predict(pairs).shape == (4, 3)


def test_cache_computes_each_pair_once(pairs, tmp_path, monkeypatch):
    surface = SurfaceFeatures(spacing_mm=SPACING, cache_dir=str(tmp_path))
    first = surface.fit_transform(pairs)
    files = sorted(tmp_path.rglob("*.npz"))
    assert len(files) == len(pairs)

    def boom(*args, **kwargs):
        raise AssertionError("recomputed a cached pair")

    monkeypatch.setattr(SurfaceFeatures, "pair_features", boom)
    np.testing.assert_array_equal(surface.transform(pairs), first)
    cache = FeatureCache(tmp_path)
    assert cache.get("unknown/key") is None
    assert cache.get_or_compute("cfg/a:1", lambda: np.arange(3.0)).tolist() == [0, 1, 2]
    assert "cfg/a:1" in cache and not list(tmp_path.rglob(".partial-*"))


def test_pair_array_input_uses_dataset_spacing_and_keys(pairs, tmp_path):
    path = tmp_path / "tiny.h5"
    with DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=2,
                       n_samples=2) as writer:
        for i in range(2):
            writer.write_reference(i, pairs[i + 1, 0])
            writer.write_sample(i, reference_index=i, deformed=pairs[i + 1, 1],
                                force=np.zeros(3))
    X = load_dataset(path).pairs()
    surface = SurfaceFeatures(cache_dir=str(tmp_path / "cache"))
    assert surface.resolve_spacing(X) == pytest.approx(SPACING)
    from_file = surface.fit_transform(X)
    in_memory = SurfaceFeatures(spacing_mm=SPACING).fit_transform(np.asarray(X))
    np.testing.assert_allclose(from_file, in_memory)
    assert len(list((tmp_path / "cache").rglob("*.npz"))) == 2


@pytest.mark.parametrize("X, match", [
    (np.zeros((2, 32, 32, 32)), "shape \\(n_pairs, 2, Z, Y, X\\)"),
    (np.zeros((1, 3, 32, 32, 32)), "shape \\(n_pairs, 2, Z, Y, X\\)"),
])
def test_bad_input_shapes(X, match):
    with pytest.raises(InputError, match=match):
        FlowFeatures().fit(X)


def test_pairs_without_a_spacing_are_refused_not_given_a_default_field_of_view(pairs):
    for stage in (FlowFeatures(), SurfaceFeatures(), InversionFeatures(), HybridFeatures()):
        with pytest.raises(InputError, match=r"^\w+Features: no voxel spacing: give "
                           r"spacing_mm \(dz, dy, dx\) in mm, or pairs of a data set \(which "
                           r"carries it\); a default field of view would silently give wrong "
                           r"forces$"):
            stage.transform(pairs[:1])


def test_bad_parameters_are_named(pairs):
    with pytest.raises(InputError, match="did you mean 'hertz'"):
        InversionFeatures(load="hertzz").fit(pairs)
    with pytest.raises(InputError, match="did you mean 'surface'"):
        HybridFeatures(families=("flow", "surfac")).fit(pairs)
    bad = pairs[:1].copy()
    bad[0, 1, 0, 0, 0] = np.inf
    with pytest.raises(InputError, match="NaN or infinite"):
        FlowFeatures(spacing_mm=SPACING).transform(bad)
