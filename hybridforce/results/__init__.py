"""The study folder format, in one home: what a study writes and how everyone reads it.

- :mod:`~hybridforce.results.format` — file names, schema version, split codes, the keys of
  every section and entry;
- :mod:`~hybridforce.results.entries` — the writer of pipeline entries (interpretability
  included), predictions files and ``results.json``;
- :mod:`~hybridforce.results.reader` — :func:`load_study_results`, the typed reader;
- :mod:`~hybridforce.results.models` — :func:`load_pipeline`, a study's fitted pipelines;
- :mod:`~hybridforce.results.table` — the results table for the terminal, the PDF and CSV;
- :mod:`~hybridforce.results.comparison` — the verdicts: intervals, paired differences with
  the best, the comparison of two studies;
- :mod:`~hybridforce.results.seen` — which samples a fitted model saw in training (so that
  ``predict`` and ``stream`` score the others apart).
"""

from hybridforce.results.format import RESULTS_SCHEMA, RESULTS_SCHEMA_VERSION, SPLIT_CODES
from hybridforce.results.models import choose_run, load_pipeline, study_contract
from hybridforce.results.reader import (
    ExamplePair,
    PipelineRun,
    StudyResults,
    load_study_results,
)
from hybridforce.results.table import failed_runs, format_results, results_table

__all__ = ["RESULTS_SCHEMA", "RESULTS_SCHEMA_VERSION", "SPLIT_CODES", "ExamplePair",
           "PipelineRun", "StudyResults", "load_study_results", "load_pipeline", "choose_run",
           "study_contract", "results_table", "format_results", "failed_runs"]
