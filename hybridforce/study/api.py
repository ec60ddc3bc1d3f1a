"""The Python face of a study, for notebooks: build it from a dict or a YAML file, run it,
and get the results as objects.

::

    from hybridforce.study import api
    result = api.run("pipelines/quickstart.yaml", out="reports/quickstart")
    result = api.run({"name": "mine", "dataset": {...}, "pipelines": [...]},
                     out="reports/mine", components={"estimators": {"my_ridge": MyRidge}})
    print(result)                        # the results table, with intervals
    result.verdicts                      # which differences are real (comparison module)
    result.predictions("flow_gp")        # per-sample arrays of the test split and the others
    pipe = result.pipeline("flow_gp")    # a fitted ForcePipeline
    api.load("reports/quickstart")       # a finished study folder

``components`` lends classes of the caller's own code under names that the study's
pipelines use, exactly like an installed plugin's (:func:`hybridforce.plugins.
local_components`); such a study runs its cells in this process (a spawned worker could not
import a notebook's classes), and :meth:`StudyResult.pipeline` needs the same
``components`` to rebuild the fitted models.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hybridforce.errors import InputError
from hybridforce.plugins import local_components

__all__ = ["run", "load", "StudyResult"]

logger = logging.getLogger(__name__)


@dataclass
class StudyResult:
    """A finished study folder as objects.

    Attributes
    ----------
    out : Path
        The study folder.
    components : mapping or None
        The caller's classes the study was run with (needed to rebuild their models).
    """

    out: Path
    components: Mapping | None = None
    _results: Any = field(default=None, repr=False)

    @property
    def results(self):
        """The typed reader of the folder (:class:`hybridforce.results.StudyResults`)."""
        if self._results is None:
            from hybridforce.results import load_study_results

            self._results = load_study_results(self.out)
        return self._results

    @property
    def table(self):
        """The results table (:class:`hybridforce.results.table.Table`: header, rows)."""
        from hybridforce.results import results_table

        return results_table(self.results)

    def rows(self) -> list[dict[str, str]]:
        """The results table as one dict per row, keyed by the header."""
        table = self.table
        return [dict(zip(table.header, row)) for row in table.rows]

    @property
    def verdicts(self) -> dict | None:
        """Intervals and paired differences (:mod:`hybridforce.results.comparison`)."""
        return self.results.verdicts

    @property
    def pipelines(self) -> list[str]:
        """Names of the pipelines, best first."""
        from hybridforce.results.table import ranked_pipelines

        return [name for name, _ in ranked_pipelines(self.results)]

    def predictions(self, pipeline: str, repeat: int = 0) -> dict:
        """The per-sample arrays of a run (``index``, ``split``, ``y_true``, ``y_pred``, ...;
        :mod:`hybridforce.results.reader`)."""
        runs = [r for r in self.results.groups().get(pipeline, []) if r.repeat == repeat]
        if not runs:
            from hybridforce.errors import look_up_option

            look_up_option(pipeline, self.pipelines, what="pipeline")
            raise InputError(f"pipeline {pipeline!r} has no repeat {repeat}")
        if runs[0].predictions is None:
            raise InputError(f"pipeline {pipeline!r}: no predictions (it failed: "
                             f"{runs[0].get('error')})")
        return dict(runs[0].predictions)

    def pipeline(self, name: str | None = None):
        """The fitted :class:`~hybridforce.pipeline.ForcePipeline` (default: the best)."""
        from hybridforce.results import load_pipeline

        with local_components(self.components):
            return load_pipeline(self.out, name)

    def __str__(self) -> str:
        from hybridforce.results import format_results

        return format_results(self.results)


def _config(study, components) -> tuple[Any, str]:
    """The validated configuration of a dict or a YAML file, and where it came from."""
    from hybridforce.study.validation import config_from_dict, validate_study_file

    with local_components(components):
        if isinstance(study, Mapping):
            return config_from_dict(dict(study), source="<python>"), "<python>"
        if isinstance(study, (str, os.PathLike)):
            return validate_study_file(Path(study)), str(study)
    raise InputError(f"study: expected a dict or the path of a YAML file, got "
                     f"{type(study).__name__}")


def run(study, *, out=None, resume: bool = False, executor: str | None = None,
        components: Mapping[str, Mapping[str, type]] | None = None) -> StudyResult:
    """Run a study given as a dict or a YAML file; returns its :class:`StudyResult`.

    Parameters
    ----------
    study : dict or str or Path
        The configuration (the YAML's keys) or the YAML file.
    out : str or Path, optional
        Output folder (default ``reports/<name>``).
    resume : bool
        Continue a previous run in ``out``.
    executor : {"local", "dask"}, optional
        Override the configuration's executor (not with ``components``).
    components : mapping, optional
        The caller's classes by kind and name, e.g. ``{"estimators": {"mine": MyRidge}}``.

    Raises
    ------
    InputError
        A bad configuration (one block listing every problem), as for a YAML file.
    """
    from hybridforce.study.runner import run_config

    cfg, source = _config(study, components)
    if components:
        if executor == "dask" or cfg.executor.kind == "dask":
            raise InputError("components: classes of the caller's code run in this process; "
                             "a dask cluster could not import them (register them in a "
                             "package's entry points instead)")
        if cfg.executor.workers > 1 or cfg.executor.isolate:
            logger.info("components given: the study's cells run in this process")
        cfg = cfg.model_copy(update={"executor": cfg.executor.model_copy(
            update={"workers": 1, "isolate": False})})
    with local_components(components):
        folder = run_config(cfg, source, out=out, resume=resume, executor=executor)
    return StudyResult(folder, components)


def load(out, *, components: Mapping[str, Mapping[str, type]] | None = None) -> StudyResult:
    """A finished study folder as a :class:`StudyResult`."""
    result = StudyResult(Path(out), components)
    result.results  # noqa: B018 - read now, so that a bad folder is an error here
    return result
