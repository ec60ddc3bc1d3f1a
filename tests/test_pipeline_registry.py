"""The one component registry: names, context passed explicitly, parameter checks."""

import pytest

from hybridforce.errors import InputError
from hybridforce.estimators import (
    GaussianProcessForceEstimator,
    KalmanForceSmoother,
    LinearForceEstimator,
)
from hybridforce.features import (
    FlowFeatures,
    HybridFeatures,
    InversionFeatures,
    NeedlePoseFeatures,
    SurfaceFeatures,
)
from hybridforce.pipeline import registry


def test_every_name_maps_to_its_class():
    expected = {
        ("feature", "flow"): FlowFeatures, ("feature", "surface"): SurfaceFeatures,
        ("feature", "inversion"): InversionFeatures, ("feature", "hybrid"): HybridFeatures,
        ("feature", "needle_pose"): NeedlePoseFeatures,
        ("estimator", "ridge"): LinearForceEstimator,
        ("estimator", "linear"): LinearForceEstimator,
        ("estimator", "gaussian_process"): GaussianProcessForceEstimator,
        ("smoother", "kalman"): KalmanForceSmoother,
    }
    for (kind, name), cls in expected.items():
        assert registry.component_class(kind, name) is cls
    assert {(k, n) for k in ("feature", "estimator", "smoother")
            for n in registry.names(k)} == set(expected)


def test_the_architectures_are_the_networks_the_nets_package_defines():
    from hybridforce.estimators.nets import ARCHITECTURES, CNNForceEstimator

    assert registry.names("architecture") == sorted(ARCHITECTURES)
    cnn = registry.build_component("architecture", "diffcnn_plus", {"width": 4}, seed=7)
    assert isinstance(cnn, CNNForceEstimator)
    assert (cnn.architecture, cnn.width, cnn.random_state) == ("diffcnn_plus", 4, 7)


def test_feature_stages_get_the_data_spacing_and_may_not_set_their_own():
    stage = registry.build_component("feature", "flow", {}, spacing_mm=(0.04, 0.15, 0.15))
    assert stage.spacing_mm == (0.04, 0.15, 0.15)
    with pytest.raises(InputError, match="needs the voxel spacing"):
        registry.build_component("feature", "surface", {})
    problems = registry.check_params("feature", "flow", {"spacing_mm": [1, 1, 1]}, "flow")
    assert problems and "set by the study" in problems[0]


def test_seeds_reach_seeded_components_only_unless_the_yaml_sets_one():
    gp = registry.build_component("estimator", "gaussian_process", {}, seed=3)
    assert gp.random_state == 3
    gp = registry.build_component("estimator", "gaussian_process", {"random_state": 9},
                                  seed=3)
    assert gp.random_state == 9
    ridge = registry.build_component("estimator", "ridge", {"alpha": 2.0}, seed=3)
    assert ridge.alpha == 2.0 and "random_state" not in ridge.get_params()


def test_unknown_names_and_parameters_say_the_nearest_valid_one():
    with pytest.raises(InputError, match="did you mean 'gaussian_process'"):
        registry.entry("estimator", "gausian_process")
    problems = registry.check_params("estimator", "ridge", {"alpah": 1.0}, "ridge")
    assert problems and "did you mean 'alpha'" in problems[0]
    problems = registry.check_params("estimator", "ridge", {"alpha": -1.0}, "ridge")
    assert problems and "alpha" in problems[0]
    with pytest.raises(InputError, match="not a registered feature"):
        registry.registered_name("feature", LinearForceEstimator())
