"""The report's tables, built from ``results.json`` alone and written as CSV.

A :class:`Table` holds the strings exactly as printed in the PDF (so the CSV beside the PDF
shows the same numbers) plus the cells that are best in their column. Printed precision:
forces and errors in mN with 2 decimals, aCC / rMAE / R² with 3, times in s and ms with 2,
angles in degrees with 1.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybridforce.report.study_folder import PipelineRun, StudyResults

__all__ = [
    "PAPER_LABEL", "PAPER_RESULTS", "PAPER_LATENCY", "Table", "format_number",
    "results_table", "runs_table", "errors_table", "paper_table", "ranked_pipelines",
    "failures", "test_errors",
]

#: How the founding paper's numbers are labelled wherever they appear.
PAPER_LABEL = "Gessert et al. 2018, phantom/porcine data — other data"
#: (model, data, test MAE mN, std of per-sample MAE mN, aCC) from Gessert et al., IJCARS 2018.
PAPER_RESULTS = (
    ("SIAMCNN", "phantom", 7.70, 4.3, 0.983),
    ("DIFFCNN−", "phantom", 11.76, 6.9, 0.973),
    ("DIFFCNN+", "phantom", 11.59, 6.7, 0.975),
    ("SURFCNN_MIP", "phantom", 29.42, 22.9, 0.870),
    ("SURFCNN_DEPTH", "phantom", 24.38, 22.0, 0.877),
    ("SIAMCNN", "porcine, unseen subject", 11.42, 5.9, 0.977),
    ("DIFFCNN−", "porcine, unseen subject", 14.21, 8.2, 0.969),
)
#: The paper's inference time per estimate (ms, mean ± std, GTX 1080 Ti).
PAPER_LATENCY = (16.9, 1.3)

_MISSING = "–"


@dataclass
class Table:
    """A printed table: header, rows of strings, and the best cells ``(row, column)``."""

    header: list[str]
    rows: list[list[str]]
    best: set[tuple[int, int]] = field(default_factory=set)

    def to_csv(self, path) -> Path:
        path = Path(path)
        with path.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow(self.header)
            writer.writerows(self.rows)
        return path


def format_number(value, digits: int) -> str:
    """``value`` with ``digits`` decimals, or an en dash when it is missing or not finite."""
    if value is None:
        return _MISSING
    value = float(value)
    return f"{value:.{digits}f}" if math.isfinite(value) else _MISSING


def _mean_std(values) -> tuple[float | None, float | None]:
    """Mean and sample std over repeats of the values that are present."""
    present = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not present:
        return None, None
    std = float(np.std(present, ddof=1)) if len(present) > 1 else None
    return float(np.mean(present)), std


def _plus_minus(mean, std, digits: int) -> str:
    if mean is None:
        return _MISSING
    if std is None:
        return format_number(mean, digits)
    return f"{format_number(mean, digits)} ± {format_number(std, digits)}"


def ranked_pipelines(study: StudyResults) -> list[tuple[str, list[PipelineRun]]]:
    """Pipelines with at least one finished run, best (lowest mean test MAE) first."""
    ranked = []
    for name, runs in study.groups().items():
        done = [run for run in runs if run.done]
        if done:
            mae, _ = _mean_std(run.metric("test", "mae_mN") for run in done)
            ranked.append((math.inf if mae is None else mae, name, done))
    ranked.sort(key=lambda item: item[0])
    return [(name, runs) for _, name, runs in ranked]


# (header, split, metric key, decimals, lower is better) of the results table's numeric columns;
# None: not ranked (the lowest training error is no merit)
_RESULT_COLUMNS = (
    ("Test MAE (mN)", "test", "mae_mN", 2, True),
    ("aCC", "test", "acc", 3, False),
    ("rMAE", "test", "rmae", 3, True),
    ("R²", "test", "r2", 3, False),
    ("Train MAE (mN)", "train", "mae_mN", 2, None),
    ("Train time (s)", None, "train_time_s", 2, True),
    ("Latency median / p95 (ms)", None, "latency_ms_median", 2, True),
)


def _run_value(run: PipelineRun, split, key):
    return run.metric(split, key) if split else run.entry.get(key)


def _result_cell(runs: list[PipelineRun], split, key, digits) -> tuple[str, float | None]:
    """The printed cell and the value it is ranked by."""
    mean, std = _mean_std(_run_value(run, split, key) for run in runs)
    if len(runs) == 1 and key == "mae_mN":
        std = runs[0].metric(split, "mae_std_mN")
    if key == "latency_ms_median":
        p95, p95_std = _mean_std(run.entry.get("latency_ms_p95") for run in runs)
        text = f"{_plus_minus(mean, std, digits)} / {_plus_minus(p95, p95_std, digits)}"
    else:
        text = _plus_minus(mean, std, digits)
    return text, mean


def _mark_best(table: Table, ranking: dict[int, list[float | None]], lower: dict[int, bool]):
    for column, values in ranking.items():
        finite = [v for v in values if v is not None and math.isfinite(v)]
        if len(finite) < 2:
            continue
        target = min(finite) if lower[column] else max(finite)
        table.best |= {(row, column) for row, v in enumerate(values) if v == target}


def results_table(study: StudyResults) -> Table:
    """One row per pipeline, best first; repeats aggregated as mean ± std over repeats.

    The test MAE of a single run is printed as mean ± std of its per-sample MAE (the paper's
    convention); for a pipeline run several times, every column is mean ± std over repeats.
    ``Runs`` counts the finished runs. Pipelines with no finished run follow, marked
    ``failed`` (their errors: :func:`failures`).
    """
    header = ["Pipeline", "Kind", "Runs"] + [column[0] for column in _RESULT_COLUMNS]
    table = Table(header=header, rows=[])
    first_numeric = 3
    ranking: dict[int, list[float | None]] = {}
    lower = {}
    for name, runs in ranked_pipelines(study):
        row = [name, str(runs[0].entry.get("kind", "")), str(len(runs))]
        for offset, (_, split, key, digits, lower_is_better) in enumerate(_RESULT_COLUMNS):
            text, value = _result_cell(runs, split, key, digits)
            row.append(text)
            if lower_is_better is not None:
                ranking.setdefault(first_numeric + offset, []).append(value)
                lower[first_numeric + offset] = lower_is_better
        table.rows.append(row)
    _mark_best(table, ranking, lower)
    done = {name for name, _ in ranked_pipelines(study)}
    for name, runs in study.groups().items():
        if name not in done:
            table.rows.append([name, str(runs[0].entry.get("kind", "")), str(len(runs)),
                               "failed"] + [""] * (len(_RESULT_COLUMNS) - 1))
    return table


def failures(study: StudyResults) -> list[tuple[str, str]]:
    """``(run, error)`` of every run that failed, the error cut to one line of 100 characters."""
    failed = []
    for run in study.runs:
        if not run.done:
            error = " ".join(str(run.entry.get("error") or "no error recorded").split())
            label = run.name if run.repeat == 0 else f"{run.name} (repeat {run.repeat})"
            failed.append((label, error if len(error) <= 100 else error[:99] + "…"))
    return failed


def runs_table(study: StudyResults) -> Table:
    """Every finished run on its own row (the numbers the repeats were aggregated from)."""
    header = ["Pipeline", "Repeat", "Seed", "Test MAE (mN)", "aCC", "rMAE", "R²",
              "Train MAE (mN)", "Train time (s)", "Latency median / p95 (ms)"]
    rows = []
    for name, runs in ranked_pipelines(study):
        for run in runs:
            rows.append([
                name, str(run.repeat), str(run.entry.get("seed", "")),
                _plus_minus(run.metric("test", "mae_mN"), run.metric("test", "mae_std_mN"), 2),
                format_number(run.metric("test", "acc"), 3),
                format_number(run.metric("test", "rmae"), 3),
                format_number(run.metric("test", "r2"), 3),
                _plus_minus(run.metric("train", "mae_mN"), run.metric("train", "mae_std_mN"),
                            2),
                format_number(run.entry.get("train_time_s"), 2),
                f"{format_number(run.entry.get('latency_ms_median'), 2)} / "
                f"{format_number(run.entry.get('latency_ms_p95'), 2)}",
            ])
    return Table(header=header, rows=rows)


def test_errors(study: StudyResults) -> list[tuple[str, dict]]:
    """Per pipeline (best first), the test-set error metrics, each the mean over repeats.

    Keys: ``mae_per_component_mN`` and ``r_per_component`` (lists of three),
    ``magnitude_error_mN``, ``angle_error_deg``, ``rmse_mN``; None where not recorded.
    """
    summary = []
    for name, runs in ranked_pipelines(study):
        errors = {}
        for key in ("mae_per_component_mN", "r_per_component"):
            errors[key] = [_mean_std((run.metric("test", key) or [None] * 3)[k]
                                     for run in runs)[0] for k in range(3)]
        for key in ("magnitude_error_mN", "angle_error_deg", "rmse_mN"):
            errors[key] = _mean_std(run.metric("test", key) for run in runs)[0]
        summary.append((name, errors))
    return summary


def errors_table(study: StudyResults) -> Table:
    """Per-component, magnitude and angle errors on the test set (mean over repeats)."""
    header = ["Pipeline", "MAE Fx (mN)", "MAE Fy (mN)", "MAE Fz (mN)", "r Fx", "r Fy", "r Fz",
              "Magnitude error (mN)", "Angle error (°)", "RMSE (mN)"]
    # (value of a pipeline's errors, decimals, lower is better) per numeric column
    columns = [(lambda e, k=k: e["mae_per_component_mN"][k], 2, True) for k in range(3)]
    columns += [(lambda e, k=k: e["r_per_component"][k], 3, False) for k in range(3)]
    columns += [(lambda e, key=key: e[key], digits, True)
                for key, digits in (("magnitude_error_mN", 2), ("angle_error_deg", 1),
                                    ("rmse_mN", 2))]
    summary = test_errors(study)
    table = Table(header=header, rows=[[name] + [format_number(value(errors), digits)
                                                 for value, digits, _ in columns]
                                       for name, errors in summary])
    _mark_best(table, {1 + c: [value(errors) for _, errors in summary]
                       for c, (value, _, _) in enumerate(columns)},
               {1 + c: lower for c, (_, _, lower) in enumerate(columns)})
    return table


def paper_table() -> Table:
    """The founding paper's test results, to be printed beside (never among) the study's."""
    rows = [[model, data, f"{mae:.2f} ± {std:.1f}", f"{acc:.3f}"]
            for model, data, mae, std, acc in PAPER_RESULTS]
    return Table(header=["Model", "Data", "Test MAE (mN)", "aCC"], rows=rows)
