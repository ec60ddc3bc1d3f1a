"""The report's page "Which differences are real": every pipeline against the best.

One row per pipeline (and error group), best first: the mean test error with its 95 %
bootstrap interval, and the difference from the best pipeline on the same test samples
with its interval and the Holm-corrected paired p-value. A difference whose interval
crosses zero, or whose corrected test does not reach the level, is drawn grey: the data
cannot tell that pipeline from the best. Drawn from ``results.json["verdicts"]`` alone
(:mod:`hybridforce.results.comparison`).
"""

from __future__ import annotations

import textwrap

from matplotlib.figure import Figure

from hybridforce.report.layout import draw_table, new_page
from hybridforce.results.reader import StudyResults
from hybridforce.results.table import describe_verdicts, format_p, verdicts_table

__all__ = ["verdict_page"]

_RESOLVED = "#b2182b"
_TIED = "#9e9e9e"


def _unit(unit: str) -> str:
    return {"um": "µm", "deg": "°"}.get(unit, unit)


def _draw_block(ax, block: dict) -> None:
    rows = block["pipelines"]
    others = [r for r in rows if r.get("vs_best") is not None]
    for y, row in enumerate(reversed(others)):
        vs = row["vs_best"]
        colour = _TIED if row.get("tied_with_best") else _RESOLVED
        ax.errorbar(vs["mean_difference"], y,
                    xerr=[[vs["mean_difference"] - vs["low"]], [vs["high"] -
                                                                vs["mean_difference"]]],
                    fmt="o", color=colour, capsize=4, lw=2)
        ax.text(vs["high"], y, f"  {format_p(vs.get('p_holm'))}", va="center", fontsize=8,
                color=colour)
    ax.axvline(0.0, color="black", lw=1)
    ax.set_yticks(range(len(others)), [r["name"] for r in reversed(others)], fontsize=8)
    ax.set_xlabel(f"test MAE minus that of {block['best']} ({_unit(block['unit'])}), "
                  "95 % interval")
    ax.set_title(f"{block['name']}: difference from the best", fontsize=10)
    ax.grid(axis="x", alpha=0.3)


def verdict_page(study: StudyResults) -> list[Figure]:
    """The differences with intervals, one row per pipeline (module docstring)."""
    verdicts = study.verdicts
    if not verdicts or not verdicts.get("groups"):
        return []
    fig = new_page(study, "Which differences are real")
    table = verdicts_table(verdicts)
    bottom = draw_table(fig, table, left=0.03, top=0.9, width=0.94, max_height=0.36)
    blocks = [b for b in verdicts["groups"] if len(b["pipelines"]) > 1]
    if blocks:
        height = max(0.08, bottom - 0.24)
        for k, block in enumerate(blocks):
            width = 0.86 / len(blocks)
            ax = fig.add_axes([0.12 + k * (width + 0.02), 0.2, width - 0.12, height - 0.02])
            _draw_block(ax, block)
    notes = [describe_verdicts(verdicts),
             "Bold: the pipelines the corrected paired test cannot tell from the best (the "
             "best included). Grey intervals: not distinguishable from the best; red: worse "
             "than the best at that level. An interval of a difference that crosses 0 "
             "means the data do not say which pipeline is better.",
             "With several runs a pipeline's per-sample error is its mean over the runs; "
             "the spread over the runs is on the per-run page."]
    y = 0.13
    for note in notes:
        for line in textwrap.wrap(note, 150):
            fig.text(0.03, y, line, fontsize=8, color="0.3", va="top")
            y -= 0.018
        y -= 0.006
    return [fig]
