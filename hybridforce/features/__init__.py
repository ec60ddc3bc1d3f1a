"""Classical features: 3D optical flow, surfaces and their registration, named descriptors.

- :func:`optical_flow_3d` — dense flow ``(3, Z, Y, X)`` with ``reference(p) ≈
  deformed(p + u(p))``, our pyramidal Lucas–Kanade (torch, CPU or GPU) or scikit-image;
- :mod:`~hybridforce.features.surfaces` — depth maps, MIP, open3d point clouds, robust ICP,
  the indentation map;
- :mod:`~hybridforce.features.descriptors` and :mod:`~hybridforce.features.inversion` — named
  flow / surface descriptors and the Boussinesq–Cerruti load inversion;
- transformers taking ``X`` of shape ``(n, 2, Z, Y, X)`` (a study names them through
  :mod:`hybridforce.pipeline.registry`), and a :class:`FeatureCache` so that a study
  computes each pair's features once.
"""

from hybridforce.features.cache import FeatureCache, feature_config_hash, pair_keys
from hybridforce.features.descriptors import (
    FLOW_FEATURE_NAMES,
    INVERSION_FEATURE_NAMES,
    SURFACE_FEATURE_NAMES,
    analyse_surfaces,
    flow_descriptors,
    inversion_descriptors,
    surface_descriptors,
)
from hybridforce.features.flow import FLOW_METHODS, flow_confidence, optical_flow_3d
from hybridforce.features.flow_parameters import FlowParameters
from hybridforce.features.flow_reference import FlowReference
from hybridforce.features.inversion import LoadEstimate, boussinesq_inversion
from hybridforce.features.needle import NeedlePoseFeatures
from hybridforce.features.surfaces import (
    indentation_map,
    max_intensity_projection,
    register_surfaces,
    surface_depth_map,
    surface_point_cloud,
    surface_points,
    tool_shadow_mask,
)
from hybridforce.features.transformers import (
    FlowFeatures,
    HybridFeatures,
    InversionFeatures,
    SurfaceFeatures,
)

__all__ = [
    "FLOW_METHODS", "FLOW_FEATURE_NAMES", "SURFACE_FEATURE_NAMES",
    "INVERSION_FEATURE_NAMES", "FeatureCache", "FlowFeatures", "FlowParameters", "FlowReference",
    "HybridFeatures",
    "InversionFeatures", "LoadEstimate", "NeedlePoseFeatures", "SurfaceFeatures",
    "analyse_surfaces",
    "boussinesq_inversion", "feature_config_hash", "flow_confidence", "flow_descriptors",
    "indentation_map", "inversion_descriptors", "max_intensity_projection", "optical_flow_3d",
    "pair_keys", "register_surfaces", "surface_depth_map", "surface_descriptors",
    "surface_point_cloud", "surface_points", "tool_shadow_mask",
]
