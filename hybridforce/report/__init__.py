"""Figures, tables and the PDF report of a finished study.

``build_report(study_dir)`` reads the study output folder only (``results.json``,
``predictions/*.npz``, ``example_pair.npz``; see :mod:`hybridforce.results.reader`; and,
for the bounds of GP length-scales, the saved estimator's ``models/<run>/estimator/model.json``
when there is one) and writes ``report.pdf`` plus ``report/fig_*.png`` and
``report/table_*.csv``.
"""

from hybridforce.report.build import build_report, report_tables
from hybridforce.results.reader import StudyResults, load_study_results

__all__ = ["build_report", "report_tables", "load_study_results", "StudyResults"]
