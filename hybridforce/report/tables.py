"""The report's own tables (per run, error breakdown, the founding paper's), as CSV too.

The results table itself is :func:`hybridforce.results.table.results_table`, the one the
study prints. Printed precision: forces and errors in mN with 2 decimals, aCC / rMAE / R²
with 3, times in s and ms with 2, angles in degrees with 1.
"""

from __future__ import annotations

from hybridforce.results.reader import StudyResults
from hybridforce.results.table import (
    Table,
    format_number,
    mark_best,
    mean_std,
    plus_minus,
    ranked_pipelines,
    results_table,
)

__all__ = [
    "PAPER_LABEL", "PAPER_RESULTS", "PAPER_LATENCY", "Table", "format_number",
    "results_table", "runs_table", "errors_table", "column_errors_table", "paper_table",
    "ranked_pipelines",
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


def failures(study: StudyResults) -> list[tuple[str, str]]:
    """``(run, error)`` of every run that failed, the error cut to one line of 100 characters."""
    failed = []
    for run in study.runs:
        if not run.done:
            error = " ".join(str(run.get("error") or "no error recorded").split())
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
                name, str(run.repeat), str(run.get("seed", "")),
                plus_minus(run.metric("test", "mae_mN"), run.metric("test", "mae_std_mN"), 2),
                format_number(run.metric("test", "acc"), 3),
                format_number(run.metric("test", "rmae"), 3),
                format_number(run.metric("test", "r2"), 3),
                plus_minus(run.metric("train", "mae_mN"), run.metric("train", "mae_std_mN"),
                            2),
                format_number(run.get("train_time_s"), 2),
                f"{format_number(run.get('latency_ms_median'), 2)} / "
                f"{format_number(run.get('latency_ms_p95'), 2)}",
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
            errors[key] = [mean_std((run.metric("test", key) or [None] * 3)[k]
                                     for run in runs)[0] for k in range(3)]
        for key in ("magnitude_error_mN", "angle_error_deg", "rmse_mN"):
            errors[key] = mean_std(run.metric("test", key) for run in runs)[0]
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
    mark_best(table, {1 + c: [value(errors) for _, errors in summary]
                       for c, (value, _, _) in enumerate(columns)},
               {1 + c: lower for c, (_, _, lower) in enumerate(columns)})
    return table


def column_errors_table(study: StudyResults) -> Table:
    """Test MAE and Pearson r of every target column in its report unit (mean over
    repeats), for targets other than force."""
    target = study.target
    units = [{"um": "µm", "deg": "°"}.get(target.report_unit(k), target.report_unit(k))
             for k in range(target.n_columns)]
    header = (["Pipeline"]
              + [f"MAE {label} ({unit})" for label, unit in zip(target.labels, units)]
              + [f"r {label}" for label in target.labels])
    summary = []
    for name, runs in ranked_pipelines(study):
        values = []
        for key in ("mae_per_component", "r_per_component"):
            per_run = [run.metric("test", key) or [None] * target.n_columns for run in runs]
            values += [mean_std(v[k] for v in per_run)[0] for k in range(target.n_columns)]
        summary.append((name, values))
    width = target.n_columns
    table = Table(header=header, rows=[[name] + [format_number(v, 2 if c < width else 3)
                                                 for c, v in enumerate(values)]
                                       for name, values in summary])
    mark_best(table, {1 + c: [values[c] for _, values in summary] for c in range(2 * width)},
              {1 + c: c < width for c in range(2 * width)})
    return table


def paper_table() -> Table:
    """The founding paper's test results, to be printed beside (never among) the study's."""
    rows = [[model, data, f"{mae:.2f} ± {std:.1f}", f"{acc:.3f}"]
            for model, data, mae, std, acc in PAPER_RESULTS]
    return Table(header=["Model", "Data", "Test MAE (mN)", "aCC"], rows=rows)
