"""The fitted pipelines of a finished study folder."""

from __future__ import annotations

import logging
import math

from hybridforce.errors import InputError, look_up_option
from hybridforce.pipeline import ForcePipeline, InputContract
from hybridforce.results.reader import PipelineRun, StudyResults, load_study_results

__all__ = ["load_pipeline", "choose_run", "study_contract"]

logger = logging.getLogger(__name__)


def study_contract(study: StudyResults) -> InputContract:
    """Grid, spacing and target of the study's data set (for models saved without one)."""
    shape = study.dataset.get("shape")
    spacing = study.dataset.get("spacing_mm")
    return InputContract(tuple(shape) if shape else None,
                         tuple(spacing) if spacing else None, study.target)


def _headline(run: PipelineRun) -> float:
    value = run.metric("test", run.target.headline)
    return math.inf if value is None else float(value)


def choose_run(study: StudyResults, name: str | None = None) -> PipelineRun:
    """The finished run with a saved model named ``name`` (a pipeline or ``<name>.r<k>``),
    best by the target's headline test metric; the best of all when ``name`` is None.

    Raises
    ------
    InputError
        No finished run with a saved model, or none of that name (with the nearest name).
    """
    runs = [run for run in study.runs if run.done and run.model_dir is not None]
    if not runs:
        raise InputError(f"{study.study_dir}: no finished pipeline with a saved model")
    whole = [run for run in runs if not run.subset] or runs   # not data-efficiency subsets
    if name is None:
        return min(whole, key=_headline)
    matches = [run for run in runs if run.run == name] or [run for run in whole
                                                           if run.name == name]
    if not matches:
        look_up_option(name, sorted({run.name for run in runs}), what="pipeline")
    return min(matches, key=_headline)


def load_pipeline(study_dir, name: str | None = None) -> ForcePipeline:
    """A fitted pipeline of a finished study, with its input contract.

    Parameters
    ----------
    study_dir : str or Path
        The study output folder (holds ``results.json`` and ``models/``).
    name : str, optional
        Pipeline name (or run name ``<name>.r<k>`` of a repeat); default: the finished run
        with the best test score (lowest MAE for force).

    Raises
    ------
    InputError
        Not a study folder, no such pipeline, or a damaged model folder.
    """
    study = load_study_results(study_dir)
    run = choose_run(study, name)
    logger.info("loading pipeline %s (test %s %.4g)", run.run, run.target.headline,
                _headline(run))
    return ForcePipeline.load(run.model_dir, contract=study_contract(study))
