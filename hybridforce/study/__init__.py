"""Comparative studies from pipeline YAMLs: schema, validation, data, cells, runner, executors.

Public API::

    from hybridforce.study import run_study, validate_study_file
    from hybridforce.results import load_pipeline
    cfg = validate_study_file("pipelines/quickstart.yaml")   # StudyConfig, or InputError
    out = run_study("pipelines/quickstart.yaml", out="reports/quickstart", resume=True)
    pipe = load_pipeline(out)                                 # best test MAE
    mean, std = pipe.predict(pairs, return_std=True)          # (n, 3) N

    from hybridforce.study import api                         # notebooks: dicts, objects
    result = api.run({...}, components={"estimators": {"mine": MyRegressor}})
"""

from hybridforce.study import api
from hybridforce.study.runner import run_config, run_study
from hybridforce.study.schema import StudyConfig
from hybridforce.study.template import write_template
from hybridforce.study.validation import validate_study_file

__all__ = ["run_study", "run_config", "validate_study_file", "write_template", "StudyConfig",
           "api"]
