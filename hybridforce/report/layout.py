"""Shared layout of the report's pages: A4 landscape figures, tables, text blocks, units.

Everything here draws onto :class:`matplotlib.figure.Figure` objects created without pyplot,
so building a report touches no global figure state.
"""

from __future__ import annotations

import math
import textwrap

import numpy as np
from matplotlib.figure import Figure

from hybridforce.results.reader import StudyResults
from hybridforce.results.table import Table, format_number

__all__ = [
    "PAGE_SIZE", "COMPONENTS", "COMPONENT_COLORS", "TRAIN_COLOR", "TEST_COLOR", "new_page",
    "shorten", "draw_table", "write_key_values", "format_vector", "to_mN", "r2_score",
    "is_number",
]

PAGE_SIZE = (11.69, 8.27)  # A4 landscape, inches
COMPONENTS = ("Fx", "Fy", "Fz")
COMPONENT_COLORS = ("tab:orange", "tab:green", "tab:purple")
TRAIN_COLOR, TEST_COLOR = "tab:red", "tab:blue"
BEST_CELL_COLOR = "#d9f2d9"


def new_page(study: StudyResults, title: str) -> Figure:
    """An empty A4 landscape page with its title and the study's name."""
    fig = Figure(figsize=PAGE_SIZE)
    fig.text(0.03, 0.965, title, fontsize=16, fontweight="bold", va="top")
    fig.text(0.97, 0.965, f"hybridforce study: {study.name}", fontsize=9, color="0.4",
             ha="right", va="top")
    return fig


def shorten(text: str, width: int) -> str:
    """``text`` cut to ``width`` characters by an ellipsis in the middle (ends stay legible)."""
    text = str(text)
    if len(text) <= width:
        return text
    head = (width - 1) // 2
    return text[:head] + "…" + text[len(text) - (width - 1 - head):]


def _text_width_em(text: str, bold: bool) -> float:
    """Rough width of ``text`` in ems (DejaVu Sans digits are 0.64 em wide)."""
    return max(len(line) for line in text.split("\n")) * (0.70 if bold else 0.64)


def draw_table(fig: Figure, table: Table, *, left: float, top: float, width: float,
                max_height: float, fontsize: float = 9.0) -> float:
    """Draw ``table`` below ``top`` (figure fraction): bold header, best cells bold on green.

    The font shrinks until the table fits ``width`` and ``max_height``; returns the bottom of
    the table in figure fraction.
    """
    if not table.rows:
        return top
    header = ["\n".join(textwrap.wrap(h, 14)) or h for h in table.header]
    header_lines = max(h.count("\n") + 1 for h in header)
    ems = np.array([
        max(_text_width_em(header[c], True),
            *(_text_width_em(row[c], (r, c) in table.best) for r, row in enumerate(table.rows)))
        + 1.2 for c in range(len(header))])
    width_pt = width * PAGE_SIZE[0] * 72
    fontsize = min(fontsize, width_pt / ems.sum())
    height_pt = max_height * PAGE_SIZE[1] * 72
    lines = 1.9 * len(table.rows) + 1.25 * header_lines + 0.8
    fontsize = min(fontsize, height_pt / lines)
    row_height = 1.9 * fontsize / 72 / PAGE_SIZE[1]
    header_height = (1.25 * header_lines + 0.8) * fontsize / 72 / PAGE_SIZE[1]
    total = row_height * len(table.rows) + header_height
    ax = fig.add_axes((left, top - total, width, total))
    ax.axis("off")
    drawn = ax.table(cellText=table.rows, colLabels=header, colWidths=list(ems / ems.sum()),
                     bbox=(0, 0, 1, 1), cellLoc="center")
    drawn.auto_set_font_size(False)
    drawn.set_fontsize(fontsize)
    for (row, column), cell in drawn.get_celld().items():
        cell.set_edgecolor("0.75")
        if row == 0:
            cell.set_text_props(fontweight="bold")
            cell.set_facecolor("0.92")
            cell.set_height(header_height / total)
        else:
            cell.set_height(row_height / total)
            if (row - 1, column) in table.best:
                cell.set_text_props(fontweight="bold")
                cell.set_facecolor(BEST_CELL_COLOR)
        if column == 0 and row > 0:
            cell.set_text_props(ha="left")
            cell.PAD = 0.3 / ems[0]
    return top - total


def write_key_values(fig: Figure, x: float, y: float, heading: str, items, *,
                     width: int = 60) -> float:
    """Write ``heading`` and ``key: value`` lines from ``(x, y)`` down; return the next y."""
    fig.text(x, y, heading, fontsize=12, fontweight="bold", va="top")
    y -= 0.035
    for key, value in items:
        lines = textwrap.wrap(f"{key}: {value}", width=width, subsequent_indent="    ") or [""]
        for line in lines:
            if y < 0.04:  # the page is full
                return y
            fig.text(x, y, line, fontsize=9, va="top", family="monospace")
            y -= 0.024
    return y - 0.02


def format_vector(values, digits: int = 2) -> str:
    """``(a, b, c)`` with ``digits`` decimals (an en dash when missing)."""
    if values is None:
        return "–"
    return "(" + ", ".join(format_number(v, digits) for v in values) + ")"


def to_mN(forces_N) -> np.ndarray:
    """Newtons to millinewtons."""
    return np.asarray(forces_N, dtype=float) * 1e3


def r2_score(y_true, y_pred) -> float:
    """Coefficient of determination of one component (NaN for a constant target)."""
    ss_tot = float(((y_true - y_true.mean()) ** 2).sum())
    return 1.0 - float(((y_true - y_pred) ** 2).sum()) / ss_tot if ss_tot > 0 else math.nan


def is_number(value) -> bool:
    """Whether a JSON value is a number (booleans are not)."""
    return isinstance(value, int | float) and not isinstance(value, bool)

