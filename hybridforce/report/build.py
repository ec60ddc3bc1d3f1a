"""Build ``DIR/report.pdf`` from a finished study folder, with every figure and table beside it.

The PDF is assembled page by page (:data:`hybridforce.report.pages.PAGES`) with matplotlib's
``PdfPages`` on the Agg backend; each page is also written as ``DIR/report/fig_NN_<page>.png``
and each table as ``DIR/report/table_<name>.csv``. The PDF is written to a temporary file and
renamed, so a failed build never leaves a half-written report.
"""

from __future__ import annotations

import logging
from datetime import UTC, datetime
from pathlib import Path

import matplotlib

from hybridforce import __version__
from hybridforce.atomic import atomic_path
from hybridforce.errors import write_failure
from hybridforce.report.pages import PAGES
from hybridforce.report.tables import (
    Table,
    column_errors_table,
    errors_table,
    paper_table,
    results_table,
    runs_table,
)
from hybridforce.results.reader import StudyResults, load_study_results

__all__ = ["build_report", "report_tables"]

logger = logging.getLogger(__name__)

#: Figures and tables go into this folder of the study folder.
FIGURE_FOLDER = "report"
PNG_DPI = 120
_STYLE = {
    "pdf.fonttype": 42,  # TrueType: the PDF's text can be searched and extracted
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.spines.top": False,
    "axes.spines.right": False,
}


def report_tables(study: StudyResults) -> dict[str, Table]:
    """The report's tables by CSV name (tables without rows are left out)."""
    force = study.target.name == "force"
    tables = {"results": results_table(study),
              "errors": errors_table(study) if force else column_errors_table(study)}
    if force:  # the founding paper's figures are forces
        tables["paper_gessert2018"] = paper_table()
    if any(len(runs) > 1 for runs in study.groups().values()):
        tables["results_per_run"] = runs_table(study)
    return {name: table for name, table in tables.items() if table.rows}


def _clear_previous(folder: Path) -> None:
    for path in [*folder.glob("fig_*.png"), *folder.glob("table_*.csv")]:
        path.unlink()


def build_report(study_dir) -> Path:
    """Write ``study_dir/report.pdf`` and its figures (PNG) and tables (CSV).

    Parameters
    ----------
    study_dir : str or Path
        A study output folder holding ``results.json`` (schema ``hybridforce.results``
        version 1), ``predictions/*.npz`` and optionally ``example_pair.npz``.

    Returns
    -------
    Path
        The PDF written.

    Raises
    ------
    InputError
        When ``results.json`` is missing or of another schema or version.
    """
    study = load_study_results(study_dir)
    folder = study.study_dir / FIGURE_FOLDER
    try:
        folder.mkdir(exist_ok=True)
        _clear_previous(folder)
        for name, table in report_tables(study).items():
            table.to_csv(folder / f"table_{name}.csv")
    except OSError as exc:
        raise write_failure(exc, f"{folder}: cannot write the report's figures and tables "
                            f"here ({exc.strerror or exc})") from None

    from matplotlib.backends.backend_pdf import PdfPages

    pdf_path = study.study_dir / "report.pdf"
    metadata = {"Title": f"hybridforce study report: {study.name}",
                "Creator": f"hybridforce {__version__}",
                "CreationDate": datetime.now(UTC)}
    number = 0
    with atomic_path(pdf_path, suffix=".pdf") as partial, matplotlib.rc_context(_STYLE), \
            PdfPages(partial, metadata=metadata) as pdf:
        for slug, page in PAGES:
            for figure in page(study):
                number += 1
                figure.savefig(folder / f"fig_{number:02d}_{slug}.png", dpi=PNG_DPI)
                pdf.savefig(figure)
                logger.debug("report page %d: %s", number, slug)
    logger.info("wrote %s (%d pages) and its figures and tables in %s", pdf_path, number,
                folder)
    return pdf_path
