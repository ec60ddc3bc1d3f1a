"""The report's streaming pages: raw, Kalman-smoothed (± 2σ) and true force over time,
per test sequence, for every pipeline smoothed on sequences."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from hybridforce.report.layout import COMPONENTS, is_number, new_page, to_mN
from hybridforce.report.tables import format_number, ranked_pipelines
from hybridforce.results.format import SPLIT_CODES
from hybridforce.results.reader import StudyResults

__all__ = ["streaming_pages", "MAX_SEQUENCES"]

#: Sequences drawn per pipeline.
MAX_SEQUENCES = 3


def streaming_pages(study: StudyResults) -> list[Figure]:
    """Raw, Kalman-smoothed (± 2σ) and true force over time, per sequence."""
    figures = []
    for name, runs in ranked_pipelines(study):
        run = runs[0]
        arrays = run.predictions
        if arrays is None or not {"time_s", "sequence", "y_smooth"} <= arrays.keys():
            continue
        sequences = np.unique(arrays["sequence"][arrays["split"] == SPLIT_CODES["test"]])
        if sequences.size == 0:
            sequences = np.unique(arrays["sequence"])
        sequences = sequences[:MAX_SEQUENCES]
        fig = new_page(study, f"Streaming: {name}")
        axes = fig.subplots(len(sequences), 3, squeeze=False, sharex="row")
        fig.subplots_adjust(left=0.07, right=0.98, top=0.8, bottom=0.08, wspace=0.25,
                            hspace=0.5)
        for row, sequence in enumerate(sequences):
            mask = arrays["sequence"] == sequence
            order = np.argsort(arrays["time_s"][mask])
            t = arrays["time_s"][mask][order]
            true = to_mN(arrays["y_true"][mask][order])
            raw = to_mN(arrays["y_pred"][mask][order])
            smooth = to_mN(arrays["y_smooth"][mask][order])
            std = (to_mN(arrays["y_smooth_std"][mask][order]) if "y_smooth_std" in arrays
                   else None)
            for k, component in enumerate(COMPONENTS):
                ax = axes[row, k]
                if std is not None:
                    ax.fill_between(t, smooth[:, k] - 2 * std[:, k],
                                    smooth[:, k] + 2 * std[:, k], color="tab:blue", alpha=0.2,
                                    linewidth=0, label="smoothed ± 2σ")
                ax.plot(t, raw[:, k], ".", color="0.55", markersize=3, label="raw estimate")
                ax.plot(t, smooth[:, k], color="tab:blue", linewidth=1.4, label="smoothed")
                ax.plot(t, true[:, k], color="black", linewidth=1.0, linestyle="--",
                        label="true")
                ax.set_title(f"sequence {sequence}: {component}", fontsize=10)
                ax.set_ylabel(f"{component} (mN)")
                ax.set_xlabel("time (s)")
                ax.grid(alpha=0.3)
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="upper left", ncols=4, frameon=False,
                   bbox_to_anchor=(0.025, 0.9))
        raw_mae, smooth_mae = run.metric("test", "mae_mN"), run.metric("test_smoothed",
                                                                       "mae_mN")
        summary = (f"test MAE raw {format_number(raw_mae, 2)} mN, smoothed "
                   f"{format_number(smooth_mae, 2)} mN")
        smoothed = (run.get("metrics") or {}).get("test_smoothed") or {}
        for key, value in smoothed.items():  # e.g. coverage_2sigma, a fraction of samples
            if key.startswith("coverage_") and is_number(value):
                band = key.removeprefix("coverage_").replace("sigma", "σ")
                summary += f"; true component inside the ±{band} band: {100 * value:.0f} %"
        fig.text(0.03, 0.915, summary, fontsize=10, va="top")
        figures.append(fig)
    return figures
