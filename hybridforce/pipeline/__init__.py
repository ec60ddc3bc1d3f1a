"""Fitted pipelines: the component registry, the input contract, ``ForcePipeline``.

This floor sits between the components (:mod:`hybridforce.features`,
:mod:`hybridforce.estimators`) and their users (studies, streams, ``hybridforce predict``)::

    from hybridforce.pipeline import ForcePipeline, InputContract, build_pipeline
    contract = InputContract.of_dataset(ds)             # grid, spacing, target
    pipe = build_pipeline({"name": "flow_gp", "features": [{"name": "flow"}],
                           "estimator": {"name": "gaussian_process"}}, contract=contract)
    pipe.fit(ds.pairs(train), ds.forces[train]).save("models/flow_gp")
    ForcePipeline.load("models/flow_gp").predict(ds.pairs(test), return_std=True)
"""

from hybridforce.pipeline.build import build_pipeline
from hybridforce.pipeline.contract import InputContract
from hybridforce.pipeline.force_pipeline import PIPELINE_FILE, ForcePipeline
from hybridforce.pipeline.smoothing import calibrate_smoother_out_of_fold

__all__ = ["ForcePipeline", "InputContract", "build_pipeline", "PIPELINE_FILE",
           "calibrate_smoother_out_of_fold"]
