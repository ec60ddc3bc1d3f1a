"""The results table of a study: one implementation for the terminal, the PDF and the CSV.

A :class:`Table` holds the strings exactly as printed (so the CSV beside the PDF and the
table a study prints show the same numbers) plus the cells that are best in their column.
Rows are pipelines, best first by the target's headline test metric (the lowest test MAE for
force); repeats of a pipeline are aggregated as mean ± std over the repeats, and a pipeline
smoothed on sequences gets a second row ``<name> (smoothed)``. Printed precision: errors
with 2 decimals (mN for force), aCC / rMAE / R² with 3, times in s and ms with 2.

Where the study recorded its verdicts (:mod:`~hybridforce.results.comparison`), every test
MAE is followed by its 95 % bootstrap interval and by the difference from the best pipeline
on the same test samples, with that difference's interval and the Holm-corrected paired
p-value. The best cells of the test-error columns are then those of every pipeline that
the paired test cannot tell from the best: one bold row means a resolved winner, several
mean a tie, and a single number never claims more than the test supports.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybridforce.results.reader import PipelineRun, StudyResults
from hybridforce.targets import Target

__all__ = ["Table", "format_number", "mean_std", "plus_minus", "ranked_pipelines",
           "results_table", "format_table", "format_results", "failed_runs", "mark_best",
           "error_columns", "kind_label", "verdicts_table", "describe_verdicts", "format_p"]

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


def mean_std(values) -> tuple[float | None, float | None]:
    """Mean and sample std over repeats of the values that are present."""
    present = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not present:
        return None, None
    std = float(np.std(present, ddof=1)) if len(present) > 1 else None
    return float(np.mean(present)), std


def plus_minus(mean, std, digits: int) -> str:
    """``mean ± std`` (just the mean when there is no std)."""
    if mean is None:
        return _MISSING
    if std is None:
        return format_number(mean, digits)
    return f"{format_number(mean, digits)} ± {format_number(std, digits)}"


def ranked_pipelines(study: StudyResults) -> list[tuple[str, list[PipelineRun]]]:
    """Pipelines with at least one finished run, best (lowest headline test metric) first."""
    headline = study.target.headline
    ranked = []
    for name, runs in study.groups().items():
        done = [run for run in runs if run.done]
        if done:
            score, _ = mean_std(run.metric("test", headline) for run in done)
            ranked.append((math.inf if score is None else score, name, done))
    ranked.sort(key=lambda item: item[0])
    return [(name, runs) for _, name, runs in ranked]


def error_columns(target: Target) -> list[tuple[str, str, int]]:
    """``(header, metric key, decimals)`` of the target's per-sample MAE columns."""
    if len(target.groups) == 1:
        unit = target.groups[0].report_unit
        return [(f"MAE ({_unit_label(unit)})", f"mae_{unit}", 2)]
    return [(f"MAE {g.name} ({_unit_label(g.report_unit)})", f"mae_{g.report_unit}", 2)
            for g in target.groups]


def _unit_label(unit: str) -> str:
    return {"um": "µm", "deg": "°"}.get(unit, unit)


def _columns(target: Target, verdicts: bool = False):
    """(header, split, key, decimals, lower is better or None) of the numeric columns;
    with ``verdicts``, each test MAE is followed by its interval and its difference from
    the best (keys ``ci:<g>`` and ``vs:<g>`` of error group g, not ranked)."""
    columns = []
    for g, (header, key, digits) in enumerate(error_columns(target)):
        columns.append((f"Test {header}", "test", key, digits, True))
        if verdicts:
            columns += [("95 % CI", "verdict", f"ci:{g}", digits, None),
                        ("vs best: Δ [95 % CI], p (Holm)", "verdict", f"vs:{g}", digits,
                         None)]
    columns += [("aCC", "test", "acc", 3, False), ("rMAE", "test", "rmae", 3, True),
                ("R²", "test", "r2", 3, False)]
    header, key, digits = error_columns(target)[0]
    columns += [(f"Train {header}", "train", key, digits, None),
                ("Train time (s)", None, "train_time_s", 2, True),
                ("Latency median / p95 (ms)", None, "latency_ms_median", 2, True)]
    return columns


def _run_value(run: PipelineRun, split, key):
    return run.metric(split, key) if split else run.get(key)


def _verdict_rows(verdicts: dict | None) -> list[dict[str, dict]]:
    """Per error group, the verdict row of every compared pipeline by its table label."""
    if not verdicts:
        return []
    return [{row["name"]: row for row in block["pipelines"]}
            for block in verdicts.get("groups") or []]


def format_p(p, *, named: bool = True) -> str:
    """A p-value as printed: ``p=0.23``, ``p=0.055``, ``p=0.004``, ``p<0.001`` (without
    ``p`` when not ``named``: ``0.23``, ``<0.001``)."""
    if p is None:
        text = "=–"
    elif p < 0.001:
        text = "<0.001"
    else:   # three decimals below 0.1, so that a p-value near the level shows its side
        text = f"={p:.3f}" if p < 0.1 else f"={p:.2f}"
    return "p" + text if named else text.lstrip("=")


def _verdict_cell(rows: list[dict[str, dict]], label: str, key: str, digits: int) -> str:
    kind, _, g = key.partition(":")
    row = rows[int(g)].get(label) if int(g) < len(rows) else None
    if row is None:
        return _MISSING
    if kind == "ci":
        mae = row["mae"]
        return f"[{format_number(mae['low'], digits)}, {format_number(mae['high'], digits)}]"
    vs = row.get("vs_best")
    if vs is None:
        return "best"
    return (f"{float(vs['mean_difference']):+.{digits}f} [{format_number(vs['low'], digits)}, "
            f"{format_number(vs['high'], digits)}], {format_p(vs.get('p_holm'))}")


def _cell(runs: list[PipelineRun], split, key, digits) -> tuple[str, float | None]:
    """The printed cell and the value it is ranked by."""
    mean, std = mean_std(_run_value(run, split, key) for run in runs)
    if len(runs) == 1 and split and key.startswith("mae_"):
        std = runs[0].metric(split, key.replace("mae_", "mae_std_", 1))
    if key == "latency_ms_median":
        p95, p95_std = mean_std(run.get("latency_ms_p95") for run in runs)
        return f"{plus_minus(mean, std, digits)} / {plus_minus(p95, p95_std, digits)}", mean
    return plus_minus(mean, std, digits), mean


def mark_best(table: Table, ranking: dict[int, list[float | None]],
              lower: dict[int, bool]) -> None:
    """Mark the best value of each ranked column (at least two values present)."""
    for column, values in ranking.items():
        finite = [v for v in values if v is not None and math.isfinite(v)]
        if len(finite) < 2:
            continue
        target = min(finite) if lower[column] else max(finite)
        table.best |= {(row, column) for row, v in enumerate(values) if v == target}


def kind_label(runs: list[PipelineRun]) -> str:
    """``hybrid``, ``cnn``, or ``cnn, not converged (budget)`` when some run of a CNN did
    not stop by early stopping (with what stopped it, and how many runs when repeated)."""
    kind = runs[0].kind
    unconverged = [run for run in runs if run.converged is False]
    if not unconverged:
        return kind
    reasons = sorted({str(run.get("stopped_by") or "unrecorded").replace("_", " ")
                      for run in unconverged})
    count = f"{len(unconverged)} of {len(runs)} runs " if len(runs) > 1 else ""
    return f"{kind}, not converged ({count}{', '.join(reasons)})"


def _smoothed(split: str | None) -> str | None:
    return "test_smoothed" if split == "test" else split


def results_table(study: StudyResults) -> Table:
    """One row per pipeline, best first, and one per smoothed pipeline (see the module
    docstring). ``Runs`` counts the finished runs; pipelines with no finished run follow,
    marked ``failed``."""
    verdict_rows = _verdict_rows(study.verdicts)
    columns = _columns(study.target, bool(verdict_rows))
    table = Table(header=["Pipeline", "Kind", "Runs"] + [c[0] for c in columns], rows=[])
    ranking: dict[int, list[float | None]] = {}
    lower = {3 + i: c[4] for i, c in enumerate(columns) if c[4] is not None}
    for name, runs in ranked_pipelines(study):
        variants = [(name, lambda split: split)]
        if any(run.has_metrics("test_smoothed") for run in runs):
            variants.append((f"{name} (smoothed)", _smoothed))
        for label, split_of in variants:
            row = [label, kind_label(runs), str(len(runs))]
            for i, (_, split, key, digits, lower_is_better) in enumerate(columns):
                if split == "verdict":
                    row.append(_verdict_cell(verdict_rows, label, key, digits))
                    continue
                split = split_of(split) if split == "test" else split
                text, value = _cell(runs, split, key, digits)
                row.append(text)
                if lower_is_better is not None:
                    ranking.setdefault(3 + i, []).append(value)
            table.rows.append(row)
    mark_best(table, ranking, lower)
    if verdict_rows:
        _mark_ties(table, columns, verdict_rows)
    done = {name for name, _ in ranked_pipelines(study)}
    for name, runs in study.groups().items():
        if name not in done:
            table.rows.append([name, runs[0].kind, str(len(runs)), "failed"]
                              + [""] * (len(columns) - 1))
    return table


def _mark_ties(table: Table, columns, verdict_rows: list[dict[str, dict]]) -> None:
    """Best cells of the test-error columns: every pipeline tied with the best by the paired
    test (module docstring), in place of the bare minimum; aCC, rMAE and R² follow the
    first error group."""
    if len(table.rows) < 2:
        return
    mae = [3 + i for i, c in enumerate(columns) if c[1] == "test" and c[2].startswith("mae_")]
    others = [3 + i for i, c in enumerate(columns)
              if c[1] == "test" and not c[2].startswith("mae_")]
    for g, column in enumerate(mae):
        rows = verdict_rows[min(g, len(verdict_rows) - 1)]
        tied = {r for r, row in enumerate(table.rows)
                if rows.get(row[0], {}).get("tied_with_best")}
        for c in [column] + (others if g == 0 else []):
            table.best = {cell for cell in table.best if cell[1] != c} | {(r, c) for r in tied}


def verdicts_table(verdicts: dict) -> Table:
    """The differences that are real: one row per pipeline and error group, best first,
    with its mean test error and interval, the difference from the best with its interval,
    the corrected p-value, and whether the paired test tells it from the best."""
    table = Table(header=["Pipeline", "Error", "Test MAE", "95 % CI", "Δ vs best",
                          "95 % CI of Δ", "p (Holm)", "verdict"], rows=[])
    for block in verdicts.get("groups") or []:
        unit = _unit_label(block["unit"])
        for row in block["pipelines"]:
            mae, vs = row["mae"], row.get("vs_best")
            if vs is None:
                verdict = "best"
            elif row.get("tied_with_best"):
                verdict = "not distinguishable from the best"
            else:
                verdict = "worse than the best"
            cells = [row["name"], f"{block['name']} ({unit})", format_number(mae["mean"], 2),
                     f"[{format_number(mae['low'], 2)}, {format_number(mae['high'], 2)}]"]
            if vs is None:
                cells += ["–", "–", "–"]
            else:
                cells += [f"{float(vs['mean_difference']):+.2f}",
                          f"[{format_number(vs['low'], 2)}, {format_number(vs['high'], 2)}]",
                          format_p(vs.get("p_holm"), named=False)]
            table.rows.append(cells + [verdict])
            if row.get("tied_with_best"):
                table.best.add((len(table.rows) - 1, 0))
    return table


def describe_verdicts(verdicts: dict) -> str:
    """One sentence on how the verdicts were made (intervals, resampling, test)."""
    unit = "samples" if verdicts.get("resampling") in (None, "samples") else \
        f"whole {verdicts['resampling']}s ({verdicts.get('n_groups')} of them)"
    return (f"{verdicts.get('n_samples')} test samples shared by every pipeline; "
            f"{verdicts.get('confidence', 0.95):.0%} bootstrap intervals "
            f"({verdicts.get('n_resamples')} resamples of {unit}); differences paired on "
            "the same samples, two-sided Wilcoxon signed-rank test, Holm-corrected across "
            f"pipelines, level {verdicts.get('alpha', 0.05):g}.")


def format_table(table: Table) -> str:
    """``table`` as aligned plain text (first column left, the others right)."""
    widths = [max(len(str(cell)) for cell in column)
              for column in zip(table.header, *table.rows)]
    lines = []
    for i, row in enumerate([table.header, *table.rows]):
        cells = [str(cell).ljust(w) if j == 0 else str(cell).rjust(w)
                 for j, (cell, w) in enumerate(zip(row, widths))]
        lines.append("  ".join(cells).rstrip())
        if i == 0:
            lines.append("-" * len(lines[0]))
    return "\n".join(lines)


def failed_runs(study: StudyResults) -> list[str]:
    """Run names of the runs that did not finish (``status != "done"``)."""
    return [run.run for run in study.runs if not run.done]


def format_results(study: StudyResults) -> str:
    """The results table as text, with failures and the label-noise floor below it."""
    lines = [format_table(results_table(study))]
    for run in study.runs:
        if not run.done:
            lines.append(f"{run.run}: failed: {run.get('error')}")
    if any(run.converged is False for run in study.runs):
        lines.append("not converged: a CNN stopped by its time budget or epoch cap, not by "
                     "early stopping; its error says little about the architecture")
    if study.verdicts and study.verdicts.get("groups"):
        lines.append(describe_verdicts(study.verdicts))
        for block in study.verdicts["groups"]:
            tied = [r["name"] for r in block["pipelines"] if r.get("tied_with_best")]
            if len(tied) > 1:
                lines.append(f"{block['name']}: the paired test cannot tell "
                             f"{', '.join(tied[1:])} from the best ({tied[0]})")
    floor = study.dataset.get("label_noise_mae_mN")
    if floor is not None:
        lines.append(f"label noise (labels vs noise-free forces): MAE {floor:.2f} mN, "
                     "the floor of every MAE above")
    return "\n".join(lines)
