"""The flow inside the feature transformers: the dataset's spacing reaches the flow, the
flow parameters are checked, and the streaming path (prepared reference) gives the same
features as ``transform``."""

import numpy as np
import pytest
from scipy import ndimage as ndi

from hybridforce.errors import InputError
from hybridforce.features import FlowFeatures, HybridFeatures, optical_flow_3d

SHAPE = (24, 24, 24)
SPACING = (0.05, 0.2, 0.2)


def pair(shift, seed=0):
    rng = np.random.default_rng(seed)
    tex = ndi.gaussian_filter(rng.standard_normal(SHAPE), 1.5)
    tex = (0.5 + 0.15 * tex / tex.std()).astype(np.float32)
    grid = np.indices(SHAPE).astype(np.float64)
    deformed = ndi.map_coordinates(tex, grid - np.asarray(shift)[:, None, None, None],
                                   order=3, mode="nearest")
    return np.stack([tex, deformed.astype(np.float32)])


def test_the_flow_runs_in_the_transformers_spacing(monkeypatch):
    seen = []
    import hybridforce.features.flow_reference as flow_reference

    original = flow_reference.FlowReference.__init__

    def spy(self, reference, *, spacing_mm=None, params=None, device=None):
        seen.append(spacing_mm)
        original(self, reference, spacing_mm=spacing_mm, params=params, device=device)

    monkeypatch.setattr(flow_reference.FlowReference, "__init__", spy)
    X = pair((0.6, 0.0, 0.3))[None]
    FlowFeatures(spacing_mm=SPACING).fit(X).transform(X)
    assert seen and np.allclose(seen[-1], SPACING)


def test_unknown_flow_parameter_names_the_nearest_one():
    X = pair((0.5, 0.0, 0.0))[None]
    with pytest.raises(InputError, match="did you mean 'window_sigma'"):
        FlowFeatures(spacing_mm=SPACING, flow_params={"window_sigmaa": 2.0}).fit(X)


def test_prepared_reference_gives_the_features_of_transform():
    frames = [pair((s, 0.2 * s, -0.3 * s), seed=1) for s in (0.4, 0.9, 1.3)]
    transformer = HybridFeatures(families=("flow",), spacing_mm=SPACING)
    expected = transformer.fit(np.stack(frames)).transform(np.stack(frames))
    staged = HybridFeatures(families=("flow",), spacing_mm=SPACING)
    staged.prepare_reference(frames[0][0])
    got = np.concatenate([staged.transform_deformed(f[1]) for f in frames])
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9)


def test_pairs_sharing_a_reference_reuse_its_preparation():
    frames = [pair((s, 0.0, 0.0), seed=2) for s in (0.5, 1.0)]
    X = np.stack(frames)
    transformer = FlowFeatures(spacing_mm=SPACING).fit(X)
    transformer.transform(X)
    prepared = transformer._prepared_reference
    transformer.transform(X[1:])
    assert transformer._prepared_reference is prepared
    flow = optical_flow_3d(X[1, 0], X[1, 1], spacing_mm=SPACING)
    np.testing.assert_array_equal(prepared.flow.flow(X[1, 1]), flow)
