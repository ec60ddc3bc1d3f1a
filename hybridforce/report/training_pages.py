"""The report's pages on training: CNN learning curves, and error against training pairs.

- :func:`learning_curves_page`: per CNN, the training and validation loss per epoch (log
  scale), the learning rate, the best epoch and what stopped training. A CNN that did not
  stop by early stopping is marked *not converged*: its error says more about its budget
  than about its architecture.
- :func:`data_efficiency_page`: test error against the number of training pairs (log x) for
  every pipeline of a study with ``train_sizes``, and the training time of each point: when
  each approach pays off.

Both are functions of the study folder alone (the entries' ``history``, ``stopped_by``,
``train_size`` and metrics).
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from hybridforce.report.layout import new_page, shorten
from hybridforce.results.reader import PipelineRun, StudyResults
from hybridforce.results.table import error_columns, mean_std

__all__ = ["learning_curves_page", "data_efficiency_page"]

#: CNN runs drawn per page.
CURVES_PER_PAGE = 6


def _cnn_runs(study: StudyResults) -> list[PipelineRun]:
    return [run for run in study.runs
            if run.done and run.kind == "cnn" and not run.subset and run.get("history")]


def _draw_curve(ax, run: PipelineRun) -> None:
    history = run.get("history")
    epochs = np.array([h["epoch"] for h in history], dtype=float)
    train = np.array([np.nan if h["train_loss"] is None else h["train_loss"] for h in history])
    val = np.array([np.nan if h.get("val_loss") is None else h["val_loss"] for h in history])
    ax.semilogy(epochs, train, color="tab:red", label="train loss")
    if np.isfinite(val).any():
        ax.semilogy(epochs, val, color="tab:blue", label="validation loss")
        best = int(np.nanargmin(val))
        ax.axvline(epochs[best], color="0.5", ls=":", lw=1)
    lr_ax = ax.twinx()
    lr_ax.semilogy(epochs, [h["lr"] for h in history], color="0.6", lw=1, ls="--",
                   label="learning rate")
    lr_ax.set_ylabel("learning rate", fontsize=7, color="0.4")
    lr_ax.tick_params(labelsize=6, colors="0.4")
    stopped = str(run.get("stopped_by") or "unrecorded").replace("_", " ")
    verdict = "converged" if run.converged else "NOT CONVERGED"
    ax.set_title(f"{shorten(run.run, 28)}: {verdict} ({stopped}, {len(history)} epochs)",
                 fontsize=9, loc="left", color="black" if run.converged else "tab:red")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (scaled)")


def learning_curves_page(study: StudyResults) -> list[Figure]:
    """Loss and learning-rate curves of every CNN run (see the module docstring)."""
    runs = _cnn_runs(study)
    figures = []
    for start in range(0, len(runs), CURVES_PER_PAGE):
        chunk = runs[start:start + CURVES_PER_PAGE]
        fig = new_page(study, "CNN training: loss per epoch")
        cols = min(3, len(chunk))
        rows = math.ceil(len(chunk) / cols)
        axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
        fig.subplots_adjust(left=0.07, right=0.93, top=0.86, bottom=0.1, hspace=0.55,
                            wspace=0.55)
        for ax, run in zip(axes, chunk):
            _draw_curve(ax, run)
        for ax in axes[len(chunk):]:
            ax.set_axis_off()
        axes[0].legend(fontsize=7, frameon=False, loc="upper right")
        fig.text(0.03, 0.9, "Dotted line: the best validation epoch, whose weights are kept. "
                 "Not converged: stopped by the time budget or the epoch cap, not by early "
                 "stopping.", fontsize=8, color="0.3")
        figures.append(fig)
    return figures


def _points(study: StudyResults, key: str):
    """Per pipeline: sorted ``(train pairs, mean test metric, mean train time s)``."""
    by_name: dict[str, dict[int, list[PipelineRun]]] = {}
    for run in study.runs:
        if run.done and run.train_size is not None:
            by_name.setdefault(run.name, {}).setdefault(run.train_size, []).append(run)
    points = {}
    for name, sizes in by_name.items():
        rows = []
        for size, runs in sorted(sizes.items()):
            error, _ = mean_std(run.metric("test", key) for run in runs)
            seconds, _ = mean_std(run.get("train_time_s") for run in runs)
            if error is not None:
                rows.append((size, error, seconds))
        if len(rows) > 1:
            points[name] = rows
    return points


def data_efficiency_page(study: StudyResults) -> list[Figure]:
    """Test error and training time against training pairs (log x), per pipeline."""
    header, key, _ = error_columns(study.target)[0]
    points = _points(study, key)
    if not points:
        return []
    fig = new_page(study, f"Data efficiency: test {header} against training pairs")
    ax_err, ax_time = fig.subplots(1, 2)
    fig.subplots_adjust(left=0.07, right=0.97, top=0.86, bottom=0.12, wspace=0.25)
    for name, rows in points.items():
        sizes, errors, seconds = (np.array(v, dtype=float) for v in zip(*rows))
        line, = ax_err.semilogx(sizes, errors, marker="o", label=shorten(name, 28))
        ax_time.loglog(sizes, seconds, marker="o", color=line.get_color())
    ax_err.set_xlabel("training pairs (log)")
    ax_err.set_ylabel(f"test {header}")
    ax_err.grid(alpha=0.3, which="both")
    ax_err.legend(fontsize=7, frameon=False)
    ax_time.set_xlabel("training pairs (log)")
    ax_time.set_ylabel("training time (s, log; features excluded for hybrids)")
    ax_time.grid(alpha=0.3, which="both")
    fig.text(0.03, 0.9, "Every pipeline is fitted on nested subsets of the same training "
             "split and scored on the same test set; points are means over repeats.",
             fontsize=8, color="0.3")
    return [fig]
