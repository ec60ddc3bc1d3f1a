"""Comparative studies from pipeline YAMLs: schema, registry, pipelines, runner, executors.

Public API::

    from hybridforce.study import run_study, validate_study_file, load_pipeline
    cfg = validate_study_file("pipelines/quickstart.yaml")   # StudyConfig, or InputError
    out = run_study("pipelines/quickstart.yaml", out="reports/quickstart", resume=True)
    pipe = load_pipeline(out)                                 # best test MAE
    mean, std = pipe.predict(pairs, return_std=True)          # (n, 3) N
"""

from hybridforce.study.metrics import force_metrics, per_sample_mae
from hybridforce.study.pipeline import ForcePipeline, build_pipeline, load_pipeline
from hybridforce.study.runner import failed_runs, format_results_table, run_study
from hybridforce.study.schema import StudyConfig
from hybridforce.study.template import write_template
from hybridforce.study.validation import validate_study_file

__all__ = [
    "run_study", "validate_study_file", "write_template", "load_pipeline", "ForcePipeline",
    "StudyConfig", "build_pipeline", "format_results_table", "failed_runs", "force_metrics",
    "per_sample_mae",
]
