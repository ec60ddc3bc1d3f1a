"""Build an unfitted :class:`ForcePipeline` from a pipeline description.

The description is the plain-data form of a study YAML's pipeline entry (what
``PipelineSpec.model_dump()`` gives, and what a study cell receives)::

    {"name": "flow_gp",
     "features": [{"name": "flow", "params": {}}],          # hybrid
     "estimator": {"name": "gaussian_process", "params": {}},
     "smoother": {"name": "kalman", "params": {}} | None,
     "cnn": None, "std_calibration": "none" | "validation"}      # optional
    {"name": "siamcnn", "features": None, "estimator": None, "smoother": None,
     "cnn": {"architecture": "siamcnn", "width": 16, ...}}    # CNN

Components are looked up in :mod:`hybridforce.pipeline.registry`; feature stages get the
contract's voxel spacing and seeded components the ``seed``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hybridforce.errors import InputError
from hybridforce.pipeline.contract import InputContract
from hybridforce.pipeline.force_pipeline import ForcePipeline
from hybridforce.pipeline.registry import build_component

__all__ = ["build_pipeline"]


def _component(block: Mapping[str, Any]) -> tuple[str, dict]:
    return str(block["name"]), dict(block.get("params") or {})


def build_pipeline(description: Mapping[str, Any], *, contract: InputContract,
                   seed: int = 0) -> ForcePipeline:
    """A fresh, unfitted pipeline (see the module docstring for ``description``).

    Parameters
    ----------
    description : mapping
        Plain-data pipeline entry.
    contract : InputContract
        Grid, spacing and target of the data it will be fitted on; feature stages compute
        in its ``spacing_mm``.
    seed : int
        ``random_state`` of seeded components that do not set one.

    Raises
    ------
    InputError
        Unknown component names, or a hybrid pipeline without a voxel spacing.
    """
    name = description.get("name")
    cnn = description.get("cnn")
    if cnn is not None:
        params = {k: v for k, v in cnn.items() if k != "architecture"}
        estimator = build_component("architecture", cnn["architecture"], params, seed=seed)
        return ForcePipeline([], estimator, name=name, contract=contract,
                             std_calibration=description.get("std_calibration") or "none")
    if not description.get("features") or not description.get("estimator"):
        raise InputError(f"pipeline {name!r}: needs 'features' and 'estimator', or 'cnn'")
    features = [build_component("feature", *_component(stage), spacing_mm=contract.spacing_mm)
                for stage in description["features"]]
    estimator = build_component("estimator", *_component(description["estimator"]), seed=seed)
    smoother = None
    if description.get("smoother"):
        smoother = build_component("smoother", *_component(description["smoother"]))
    return ForcePipeline(features, estimator, smoother, name=name, contract=contract,
                         std_calibration=description.get("std_calibration") or "none")
