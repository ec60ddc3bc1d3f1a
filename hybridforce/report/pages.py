"""The pages of the study report: one function per page, each a function of the study folder.

Every page function takes a :class:`~hybridforce.results.reader.StudyResults` and returns
a list of :class:`matplotlib.figure.Figure` (A4 landscape) — empty when the study lacks the
data the page shows, so that no page is drawn empty. Values are drawn in the report units of
the study's target (forces in mN; translations in µm and rotations in degrees).
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable
from datetime import UTC, datetime
from functools import partial

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from hybridforce.report.example_page import example_pair_page
from hybridforce.report.layout import (
    COMPONENT_COLORS,
    COMPONENTS,
    PAGE_SIZE,
    TEST_COLOR,
    TRAIN_COLOR,
    draw_table,
    format_vector,
    is_number,
    new_page,
    r2_score,
    shorten,
    to_mN,
    write_key_values,
)
from hybridforce.report.length_scales import (
    length_scale_bars,
    length_scale_bounds,
    length_scale_heatmap,
    length_scale_rows,
    use_heatmap,
)
from hybridforce.report.streaming_page import streaming_pages
from hybridforce.report.tables import (
    PAPER_LABEL,
    PAPER_LATENCY,
    column_errors_table,
    errors_table,
    failures,
    format_number,
    mean_std,
    paper_table,
    ranked_pipelines,
    results_table,
    runs_table,
    test_errors,
)
from hybridforce.report.training_pages import data_efficiency_page, learning_curves_page
from hybridforce.report.verdict_page import verdict_page
from hybridforce.results.format import SPLIT_CODES
from hybridforce.results.reader import PipelineRun, StudyResults

__all__ = [
    "PAGES", "title_page", "results_page", "runs_page", "mae_distribution_page",
    "best_pipelines_page", "error_breakdown_page", "interpretability_pages",
    "example_pair_page", "streaming_pages",
]

#: How many of the best pipelines get the prediction and residual plots.
N_BEST = 2
#: Features shown per interpretability panel (the most influential ones).
MAX_FEATURES = 20


def _evaluation_split(run: PipelineRun) -> tuple[str, tuple[np.ndarray, np.ndarray]] | None:
    """The first of test, val, train that the run has predictions for, with them."""
    for split in ("test", "val", "train"):
        data = run.split_predictions(split)
        if data is not None:
            return split, data
    return None


# --- 1. title ---------------------------------------------------------------------------------
def _label_items(target, data: dict) -> list[tuple[str, str]]:
    """The title page's lines on the labels: force statistics in mN, or the mean and std of
    another target's columns per error group in its report units."""
    if target.name == "force":
        return [("force mean (Fx, Fy, Fz) mN", format_vector(data.get("force_mean_mN"))),
                ("force std mN", format_vector(data.get("force_std_mN"))),
                ("force min mN", format_vector(data.get("force_min_mN"))),
                ("force max mN", format_vector(data.get("force_max_mN")))]
    mean, std = data.get("target_mean"), data.get("target_std")
    items = []
    for group in target.groups:
        labels = ", ".join(target.labels[k] for k in group.columns)
        unit = _group_unit(group)
        for what, values in (("mean", mean), ("std", std)):
            picked = None if values is None else [values[k] for k in group.columns]
            head = f"{group.name} {what} ({labels})" if what == "mean" else \
                f"{group.name} {what}"
            items.append((f"{head} {unit}", format_vector(picked)))
    return items


def title_page(study: StudyResults) -> list[Figure]:
    """Study, data set, split and environment summary."""
    info, data, split = study.study, study.dataset, study.split
    fig = Figure(figsize=PAGE_SIZE)
    fig.text(0.05, 0.93, study.name, fontsize=24, fontweight="bold", va="top")
    description = info.get("description") or ""
    y = 0.86
    for line in textwrap.wrap(str(description), width=110)[:4]:
        fig.text(0.05, y, line, fontsize=11, va="top")
        y -= 0.03
    target = study.target
    fig.text(0.05, y - 0.005, f"{target.name.capitalize()} estimation from OCT volumes — "
             "hybridforce study report", fontsize=10, color="0.4", va="top")
    top = y - 0.06
    dataset_items = [
        ("source", data.get("source", "–")),
        ("path", data.get("path", "–")),
        ("samples / references / subjects",
         f"{data.get('n_samples', '–')} / {data.get('n_references', '–')} / "
         f"{data.get('n_subjects', '–')}"),
        ("shape (Z, Y, X)", format_vector(data.get("shape"), 0)),
        ("spacing (dz, dy, dx) mm", format_vector(data.get("spacing_mm"), 4)),
        *_label_items(target, data),
        ("sequences", "yes" if data.get("has_sequences") else "no"),
    ]
    if data.get("label_noise_mae_mN") is not None:
        dataset_items.append(("label noise (MAE vs noise-free) mN",
                              f"{data.get('label_noise_mae_mN'):.2f}"))
    y_left = write_key_values(fig, 0.05, top, "Data set", dataset_items)
    ratios = split.get("ratios")
    split_items = [
        ("kind", split.get("kind", "–")),
        ("ratios", " / ".join(str(r) for r in ratios) if ratios else "–"),
        ("seed", split.get("seed", "–")),
        ("train / val / test samples",
         f"{split.get('n_train', '–')} / {split.get('n_val', '–')} / {split.get('n_test', '–')}"),
    ]
    if split.get("kind") == "subject" and split.get("test_subjects"):
        split_items.append(("test subjects", ", ".join(map(str, split.get("test_subjects")))))
    if split.get("file"):
        split_items.append(("split file", f"{split.get('file')} (sha256 "
                                          f"{str(split.get('file_sha256'))[:12]}…)"))
    write_key_values(fig, 0.05, y_left, "Split", split_items)

    study_items = [
        ("config", info.get("config_file", "–")),
        ("started", info.get("started", "–")),
        ("finished", info.get("finished") or "not finished"),
        ("report built", datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")),
        ("pipelines", f"{len(study.groups())} ({len(study.runs)} runs, "
                      f"{len(study.runs) - len(study.done_runs)} failed)"),
    ]
    plugins = sorted({f"{c['kind']} {c['name']} ({c['package']} {c['version']})".strip()
                      for run in study.runs for c in run.get("components") or []
                      if c.get("package") != "hybridforce"})
    if plugins:
        study_items.append(("components of other packages", "; ".join(plugins)))
    y_right = write_key_values(fig, 0.53, top, "Study", study_items, width=62)
    environment = study.environment
    env_items = []
    for key, value in environment.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k} {v}" for k, v in value.items())
        env_items.append((key, shorten(value, 150)))
    write_key_values(fig, 0.53, y_right, "Environment", env_items[:14], width=62)
    return [fig]


# --- 2. results table -------------------------------------------------------------------------
def results_page(study: StudyResults) -> list[Figure]:
    """Per-pipeline metrics table with the best of each column marked, and the paper's."""
    table = results_table(study)
    if not table.rows:
        return []
    fig = new_page(study, "Results")
    bottom = draw_table(fig, table, left=0.03, top=0.9, width=0.94, max_height=0.5)
    repeated = any(row[2] != "1" for row in table.rows)
    target = study.target
    over = "; ".join(f"mean over {', '.join(target.labels[k] for k in g.columns)}"
                     for g in target.groups)
    notes = [
        ("Bold on green: in the test columns (MAE, aCC, rMAE, R²) every pipeline that the "
         "corrected paired test cannot tell from the best (one row: a resolved winner; "
         "several: a tie, see 'Which differences are real'); in the others the best value."
         if study.verdicts else "Best value of each column in bold on green.")
        + " Test MAE: mean ± std of the per-sample "
        f"MAE over the test set ({over} of the absolute error)"
        + ("; 95 % CI: bootstrap interval of the mean; vs best: the difference from the "
           "best on the same test samples, its interval and the Holm-corrected Wilcoxon "
           "p-value." if study.verdicts else "."),
        "aCC: mean Pearson r over the components; rMAE: MAE / std of the target; R²: mean over "
        "components. Latency: per estimate.",
    ]
    if repeated:
        notes.append("Pipelines with several runs: every value is mean ± std over the runs "
                     "(the per-run values follow on the next page).")
    feature_times = [run.get("feature_time_s_per_pair") for run in study.done_runs
                     if is_number(run.get("feature_time_s_per_pair"))]
    if feature_times:
        notes.append("Train time of hybrid pipelines: the estimator's fit; their feature "
                     f"extraction (mean {np.mean(feature_times):.3f} s per pair) is not in it, "
                     "but is in their latency.")
    if any(run.converged is False for run in study.runs):
        notes.append("Not converged: a CNN stopped by its time budget or epoch cap, not by "
                     "early stopping (learning curves on their own page); its error says "
                     "little about the architecture.")
    notes += [f"Failed: {name}: {error}" for name, error in failures(study)][:4]
    y = bottom - 0.02
    for note in notes:
        for line in textwrap.wrap(note, 170):
            fig.text(0.03, y, line, fontsize=8, color="0.3", va="top")
            y -= 0.02
        y -= 0.005
    if target.name != "force":      # the founding paper's figures are forces
        return [fig]
    y -= 0.015
    fig.text(0.03, y, f"Reference: {PAPER_LABEL}", fontsize=11, fontweight="bold", va="top")
    draw_table(fig, paper_table(), left=0.03, top=y - 0.035, width=0.55,
                max_height=y - 0.07, fontsize=8)
    fig.text(0.62, y - 0.04, "Inference in the paper: "
             f"{PAPER_LATENCY[0]} ± {PAPER_LATENCY[1]} ms per estimate\n"
             "(GTX 1080 Ti). Measured on the paper's data,\n"
             "not on this study's: compare with care.", fontsize=8.5, va="top", color="0.3")
    return [fig]


def runs_page(study: StudyResults) -> list[Figure]:
    """Every run of the pipelines that were repeated with different seeds."""
    if all(len(runs) == 1 for runs in study.groups().values()):
        return []
    table = runs_table(study)
    if not table.rows:
        return []
    fig = new_page(study, "Results per run")
    draw_table(fig, table, left=0.03, top=0.9, width=0.94, max_height=0.85)
    return [fig]


# --- 3. per-sample MAE and training time ------------------------------------------------------
def _group_unit(group) -> str:
    """How a target group's report unit is printed (``"µm"`` for ``"um"``)."""
    return {"um": "µm", "deg": "°"}.get(group.report_unit, group.report_unit)


def _column_colors(target) -> list[str]:
    """One colour per target column; the columns of a group share the three colours."""
    colors = [""] * target.n_columns
    for group in target.groups:
        for i, k in enumerate(group.columns):
            colors[k] = COMPONENT_COLORS[i % len(COMPONENT_COLORS)]
    return colors


def _per_sample_errors(study: StudyResults, group) -> tuple[list, list, list, list]:
    """Per pipeline (ranked): name, train and test per-sample MAE of ``group`` (report
    units), and the training time (mean, std over repeats)."""
    cols = list(group.columns)
    names, train, test, times = [], [], [], []
    for name, runs in ranked_pipelines(study):
        samples = {"train": [], "test": []}
        for run in runs:
            for split in samples:
                data = run.split_predictions(split)
                if data is not None:
                    error = np.abs(data[0][:, cols] - data[1][:, cols]).mean(axis=1)
                    samples[split].append(error * group.report_scale)
        if not samples["train"] and not samples["test"]:
            continue
        names.append(name)
        train.append(np.concatenate(samples["train"]) if samples["train"] else np.array([]))
        test.append(np.concatenate(samples["test"]) if samples["test"] else np.array([]))
        time = [run.get("train_time_s") for run in runs]
        time = [t for t in time if t is not None]
        times.append((np.mean(time), np.std(time)) if time else (np.nan, 0.0))
    return names, train, test, times


def _draw_boxes(ax, positions, train, test) -> None:
    for values, offset, color, label in ((train, -0.18, TRAIN_COLOR, "train"),
                                         (test, 0.18, TEST_COLOR, "test")):
        keep = [i for i, v in enumerate(values) if v.size]
        if not keep:
            continue
        box = ax.boxplot([values[i] for i in keep], positions=positions[keep] + offset,
                         widths=0.3, patch_artist=True, showfliers=True,
                         flierprops={"markersize": 2, "markeredgecolor": color})
        for patch in box["boxes"]:
            patch.set(facecolor=color, alpha=0.45, edgecolor=color)
        for part in ("whiskers", "caps", "medians"):
            for line in box[part]:
                line.set_color(color)
        ax.plot([], [], color=color, linewidth=8, alpha=0.45, label=label)


def mae_distribution_page(study: StudyResults) -> list[Figure]:
    """Boxplots of per-sample MAE per error group of the target (train red, test blue) and
    training-time bars."""
    groups = study.target.groups
    per_group = [_per_sample_errors(study, group) for group in groups]
    names, _, _, times = per_group[0]
    if not names:
        return []
    fig = new_page(study, "Per-sample MAE and training time")
    ratios = (*[3.0 / len(groups)] * len(groups), 1.4)
    axes = fig.subplots(len(groups) + 1, 1, sharex=True, gridspec_kw={"height_ratios": ratios})
    fig.subplots_adjust(left=0.08, right=0.97, top=0.88, bottom=0.2, hspace=0.08)
    positions = np.arange(len(names), dtype=float)
    for ax, group, (_, train, test, _) in zip(axes, groups, per_group):
        _draw_boxes(ax, positions, train, test)
        label = "per-sample MAE" if len(groups) == 1 else f"{group.name} MAE"
        ax.set_ylabel(f"{label} ({_group_unit(group)})")
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(loc="upper left", frameon=False)
    ax_time = axes[-1]
    mean, spread = np.array(times).T
    finite = mean[np.isfinite(mean) & (mean > 0)]
    log_scale = bool(finite.size) and finite.max() / finite.min() > 50
    # spread over repeats as error bars, except on a log axis where they would cross zero
    show_spread = np.any(spread > 0) and not log_scale
    ax_time.bar(positions, mean, yerr=spread if show_spread else None, color="0.5", width=0.5)
    if log_scale:
        ax_time.set_yscale("log")
    ax_time.set_ylabel("training time (s, log)" if log_scale else "training time (s)")
    ax_time.grid(axis="y", alpha=0.3)
    ax_time.set_xticks(positions)
    ax_time.set_xticklabels([shorten(n, 28) for n in names], rotation=30, ha="right")
    ax_time.set_xlim(-0.6, len(names) - 0.4)
    return [fig]


# --- 4. best pipelines ------------------------------------------------------------------------
def best_pipelines_page(study: StudyResults) -> list[Figure]:
    """Estimated vs true value per target column with R², and residual histograms per
    error group (one row per group and pipeline)."""
    target = study.target
    chosen = []
    for name, runs in ranked_pipelines(study):
        found = _evaluation_split(runs[0])
        if found is not None:
            chosen.append((name, *found))
        if len(chosen) == N_BEST:
            break
    if not chosen:
        return []
    what = "force" if target.name == "force" else target.name
    fig = new_page(study, f"Best {len(chosen)} pipeline{'s' if len(chosen) > 1 else ''}: "
                f"estimated vs true {what}")
    width = max(len(g.columns) for g in target.groups)
    n_rows = len(chosen) * len(target.groups)
    axes = fig.subplots(n_rows, width + 1, squeeze=False)
    fig.subplots_adjust(left=0.07, right=0.98, top=0.86, bottom=0.08, wspace=0.35,
                        hspace=0.45 if n_rows <= 2 else 0.9)
    colors = _column_colors(target)
    for p, (name, split, (y_true, y_pred)) in enumerate(chosen):
        for g, group in enumerate(target.groups):
            row = p * len(target.groups) + g
            unit = _group_unit(group)
            cols = list(group.columns)
            true = np.asarray(y_true)[:, cols] * group.report_scale
            pred = np.asarray(y_pred)[:, cols] * group.report_scale
            for i, k in enumerate(cols):
                ax, label = axes[row, i], target.labels[k]
                lo = min(true[:, i].min(), pred[:, i].min())
                hi = max(true[:, i].max(), pred[:, i].max())
                pad = 0.05 * (hi - lo or 1.0)
                ax.plot([lo - pad, hi + pad], [lo - pad, hi + pad], color="0.6", linewidth=1)
                ax.scatter(true[:, i], pred[:, i], s=6, color=colors[k], alpha=0.7)
                ax.set_xlim(lo - pad, hi + pad)
                ax.set_ylim(lo - pad, hi + pad)
                ax.set_aspect("equal", adjustable="box")
                r2 = format_number(r2_score(true[:, i], pred[:, i]), 3)
                ax.set_title(f"{label}: R² = {r2}", fontsize=10)
                ax.set_xlabel(f"true {label} ({unit})", fontsize=9)
                ax.set_ylabel(f"estimated {label} ({unit})", fontsize=9)
            for i in range(len(cols), width):
                axes[row, i].set_axis_off()
            ax = axes[row, width]
            residual = pred - true
            bins = np.histogram_bin_edges(residual, bins=int(np.clip(np.sqrt(len(true)), 8, 40)))
            for i, k in enumerate(cols):
                ax.hist(residual[:, i], bins=bins, histtype="step", color=colors[k],
                        label=target.labels[k], linewidth=1.3)
            ax.set_xlabel(f"residual estimated − true ({unit})", fontsize=9)
            ax.set_ylabel("samples")
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            ax.legend(fontsize=8, frameon=False)
            ax.set_title("residuals", fontsize=10)
            if g == 0:
                axes[row, 0].annotate(f"{shorten(name, 40)} ({split}, n = {len(true)})",
                                      xy=(0, 1.22 if n_rows <= 2 else 1.45),
                                      xycoords="axes fraction", fontsize=11,
                                      fontweight="bold")
    return [fig]


# --- 5. error breakdown -----------------------------------------------------------------------
def error_breakdown_page(study: StudyResults) -> list[Figure]:
    """Per-component MAE, force-magnitude and angle errors on the test set (force), or the
    MAE of every target column per error group (other targets)."""
    if study.target.name != "force":
        return _column_errors_page(study)
    table = errors_table(study)
    if not table.rows:
        return []
    fig = new_page(study, "Error per component, force magnitude and direction (test set)")
    summary = test_errors(study)
    names = [shorten(name, 30) for name, _ in summary]
    positions = np.arange(len(names))[::-1]  # best on top
    label_room = min(0.25, 0.01 + 0.0065 * max(len(n) for n in names))
    chart_width = 0.97 - label_room - 0.06
    boxes = ((label_room, 0.5, 0.45 * chart_width, 0.36),
             (label_room + 0.53 * chart_width, 0.5, 0.2 * chart_width, 0.36),
             (label_room + 0.8 * chart_width, 0.5, 0.2 * chart_width, 0.36))
    ax_comp, ax_mag, ax_angle = (fig.add_axes(box) for box in boxes)

    def values(key, k=None):
        return np.array([np.nan if (v := (e[key] if k is None else e[key][k])) is None else v
                         for _, e in summary], dtype=float)

    height = 0.8 / 3
    for k, component in enumerate(COMPONENTS):
        ax_comp.barh(positions - (k - 1) * height, values("mae_per_component_mN", k),
                     height=height, color=COMPONENT_COLORS[k], label=component)
    ax_comp.set_xlabel("MAE (mN)")
    ax_comp.legend(frameon=False, fontsize=8, ncols=3, loc="lower left",
                   bbox_to_anchor=(0.0, 1.0))
    ax_mag.barh(positions, values("magnitude_error_mN"), color="0.45", height=0.6)
    ax_mag.set_xlabel("magnitude error (mN)")
    ax_angle.barh(positions, values("angle_error_deg"), color="0.65", height=0.6)
    ax_angle.set_xlabel("angle error (°)")
    for ax in (ax_comp, ax_mag, ax_angle):
        ax.set_yticks(positions)
        ax.set_yticklabels(names if ax is ax_comp else [], fontsize=7 if len(names) > 8 else 8)
        ax.grid(axis="x", alpha=0.3)
    fig.text(0.03, 0.415, "Angle error: mean angle between F and F̂ over samples with "
             "|F| > 5 mN. Best of each column in bold.", fontsize=8, color="0.3")
    draw_table(fig, table, left=0.03, top=0.4, width=0.94, max_height=0.38)
    return [fig]


def _column_errors_page(study: StudyResults) -> list[Figure]:
    """Test MAE of every target column (report units), one bar chart per error group."""
    target = study.target
    table = column_errors_table(study)
    if not table.rows:
        return []
    summary = [(name, [mean_std(run.metric("test", "mae_per_component")[k]
                                if run.metric("test", "mae_per_component") else None
                                for run in runs)[0] for k in range(target.n_columns)])
               for name, runs in ranked_pipelines(study)]
    fig = new_page(study, f"Test MAE per {target.name} component")
    names = [shorten(name, 30) for name, _ in summary]
    positions = np.arange(len(names))[::-1]  # best on top
    label_room = min(0.25, 0.01 + 0.0065 * max(len(n) for n in names))
    n_groups = len(target.groups)
    chart = (0.97 - label_room - 0.04 * n_groups) / n_groups
    colors = _column_colors(target)
    for g, group in enumerate(target.groups):
        ax = fig.add_axes((label_room + g * (chart + 0.04), 0.5, chart, 0.36))
        height = 0.8 / len(group.columns)
        for i, k in enumerate(group.columns):
            value = np.array([np.nan if v[k] is None else v[k] for _, v in summary])
            ax.barh(positions - (i - (len(group.columns) - 1) / 2) * height, value,
                    height=height, color=colors[k], label=target.labels[k])
        ax.set_xlabel(f"{group.name} MAE ({_group_unit(group)})")
        ax.legend(frameon=False, fontsize=8, ncols=len(group.columns), loc="lower left",
                  bbox_to_anchor=(0.0, 1.0))
        ax.set_yticks(positions)
        ax.set_yticklabels(names if g == 0 else [], fontsize=7 if len(names) > 8 else 8)
        ax.grid(axis="x", alpha=0.3)
    fig.text(0.03, 0.415, "Mean over repeats of each pipeline's test MAE per component. "
             "Best of each column in bold.", fontsize=8, color="0.3")
    draw_table(fig, table, left=0.03, top=0.4, width=0.94, max_height=0.38)
    return [fig]


# --- 6. interpretability ----------------------------------------------------------------------
def _top_features(names, scores, largest: bool):
    order = np.argsort(scores)
    order = order[::-1] if largest else order
    return order[:MAX_FEATURES]


def _coefficient_panel(ax, names, coef, *, standardized: bool):
    coef = np.asarray(coef, dtype=float).reshape(3, -1)
    keep = _top_features(names, np.abs(coef).max(axis=0), largest=True)[::-1]
    positions = np.arange(len(keep))
    height = 0.8 / 3
    for k, component in enumerate(COMPONENTS):
        ax.barh(positions - (k - 1) * height, coef[k, keep], height=height,
                color=COMPONENT_COLORS[k], label=component)
    ax.set_yticks(positions)
    ax.set_yticklabels([shorten(names[i], 30) for i in keep], fontsize=7)
    ax.axvline(0, color="0.3", linewidth=0.8)
    ax.set_xlabel("coefficient (N per standard deviation of the feature)" if standardized
                  else "coefficient (N per unit of the feature)")
    shown = f"top {len(keep)} of {coef.shape[1]}" if len(keep) < coef.shape[1] else "all"
    ax.set_title(f"linear coefficients ({shown} features)", fontsize=10, loc="left")


def _inversion_panel(ax, run: PipelineRun) -> None:
    arrays = run.predictions
    split = "test" if (arrays["split"] == SPLIT_CODES["test"]).any() else "all"
    mask = np.isfinite(arrays["y_inversion"]).all(axis=1)
    if split == "test":
        mask &= arrays["split"] == SPLIT_CODES["test"]
    true, estimate = to_mN(arrays["y_true"][mask]), to_mN(arrays["y_inversion"][mask])
    lo, hi = min(true.min(), estimate.min()), max(true.max(), estimate.max())
    ax.plot([lo, hi], [lo, hi], color="0.6", linewidth=1)
    for k, component in enumerate(COMPONENTS):
        r = np.corrcoef(true[:, k], estimate[:, k])[0, 1] if len(true) > 1 else np.nan
        r2 = r2_score(true[:, k], estimate[:, k])
        ax.scatter(true[:, k], estimate[:, k], s=6, color=COMPONENT_COLORS[k],
                   label=f"{component}: r = {format_number(r, 3)}, R² = {format_number(r2, 3)}")
    ax.set_xlabel("true force (mN)")
    ax.set_ylabel("Boussinesq–Cerruti estimate (mN)")
    ax.set_title(f"physics inversion vs true force ({split} samples)", fontsize=10, loc="left")
    ax.legend(fontsize=7, frameon=False, loc="upper left")


def _fits(values, n_features: int) -> bool:
    """Whether ``values`` holds one row (or three) of ``n_features`` numbers."""
    try:
        array = np.atleast_2d(np.asarray(values, dtype=float))
    except (TypeError, ValueError):
        return False
    return array.ndim == 2 and n_features in array.shape and array.size > 0


def _summary_items(summary: dict) -> list[str]:
    """``key = value`` strings of a JSON summary: numbers to 4 significant digits, short
    vectors in full, long ones by their length."""
    items = []
    for key, value in summary.items():
        if is_number(value):
            items.append(f"{key} = {value:.4g}")
        elif isinstance(value, list) and len(value) <= 3 and all(map(is_number, value)):
            items.append(f"{key} = (" + ", ".join(f"{v:.4g}" for v in value) + ")")
        elif isinstance(value, list | dict):
            items.append(f"{key}: {len(value)} values")
        else:
            items.append(f"{key} = {shorten(value, 40)}")
    return items


def interpretability_pages(study: StudyResults) -> list[Figure]:
    """Linear coefficients, GP length-scales and Boussinesq–Cerruti estimates, per pipeline.

    GP length-scales at the kernel's upper bound are marked and explained (see
    :mod:`hybridforce.report.length_scales`); a target other than the force gets them as a
    heat map of features × target columns.
    """
    figures = []
    target = study.target
    for name, runs in ranked_pipelines(study):
        run = runs[0]
        info = run.interpretability
        names = [str(n) for n in info.get("feature_names") or []]
        # standardised coefficients rank features of different units; raw ones do not
        standardized = info.get("linear_coef_standardized") is not None
        coef = info.get("linear_coef_standardized" if standardized else "linear_coef")
        scales = info.get("gp_length_scales")
        panels: list[Callable] = []
        notes: list[str] = []
        component_bars = False  # whether some bars are coloured by force component
        if names and coef is not None and np.size(coef) == 3 * len(names):
            panels.append(partial(_coefficient_panel, names=names, coef=coef,
                                  standardized=standardized))
            component_bars = True
        heatmap = False
        if names and scales is not None and _fits(scales, len(names)):
            rows = length_scale_rows(scales, len(names))
            bounds = length_scale_bounds(run)
            if use_heatmap(target, len(rows)):
                heatmap = True
                panels.append(partial(_heatmap_panel, names=names, scales=rows,
                                      target=target, bounds=bounds, notes=notes))
            else:
                panels.append(partial(_bars_panel, names=names, scales=rows,
                                      bounds=bounds, notes=notes))
        if run.predictions is not None and "y_inversion" in run.predictions:
            panels.append(partial(_inversion_panel, run=run))
        inversion = info.get("inversion")
        inversion = inversion if isinstance(inversion, dict) else {}
        if not panels:
            continue
        fig = new_page(study, f"Interpretability: {name}")
        width = 0.97 / max(len(panels), 1)
        top = 0.8 if heatmap else 0.84   # a heat map has its column labels above
        for i, panel in enumerate(panels):
            # room on the left of each panel for the feature names
            panel(fig.add_axes((0.03 + i * width + 0.12, 0.2, width - 0.16, top - 0.2)))
        if component_bars and target.name == "force":
            handles = [Patch(color=color, label=component)
                       for color, component in zip(COMPONENT_COLORS, COMPONENTS, strict=True)]
            fig.legend(handles=handles, loc="upper right", ncols=3, frameon=False, fontsize=8,
                       bbox_to_anchor=(0.97, 0.93), title="bars per force component",
                       title_fontsize=8)
        y = 0.12
        for note in notes:
            lines = textwrap.wrap(note, 160)
            fig.text(0.06, y, "\n".join(lines), fontsize=8.5, va="top", color="0.2")
            y -= 0.022 * len(lines) + 0.008
        if inversion:
            text = "Boussinesq–Cerruti inversion: " + "; ".join(_summary_items(inversion))
            fig.text(0.06, y, "\n".join(textwrap.wrap(text, 150)[:4]), fontsize=9,
                     va="top")
        figures.append(fig)
    return figures


def _bars_panel(ax, *, names, scales, bounds, notes: list[str]) -> None:
    note = length_scale_bars(ax, names, scales, bounds=bounds, max_features=MAX_FEATURES)
    if note:
        notes.append(note)


def _heatmap_panel(ax, *, names, scales, target, bounds, notes: list[str]) -> None:
    # columns of a useful width: at most 0.09 of the page per target column
    box = ax.get_position()
    ax.set_position((box.x0, box.y0, min(box.width, 0.09 * len(scales) + 0.06), box.height))
    notes.extend(length_scale_heatmap(ax, names, scales, target, bounds=bounds))


# --- 7. example pair: hybridforce.report.example_page.example_pair_page -----------------


# --- 8. streaming: hybridforce.report.streaming_page.streaming_pages -------------------


#: The report's pages in order, as ``(file-name slug, page function)``.
PAGES: tuple[tuple[str, Callable[[StudyResults], list[Figure]]], ...] = (
    ("title", title_page),
    ("results", results_page),
    ("differences", verdict_page),
    ("results_per_run", runs_page),
    ("mae_distribution", mae_distribution_page),
    ("learning_curves", learning_curves_page),
    ("data_efficiency", data_efficiency_page),
    ("best_pipelines", best_pipelines_page),
    ("error_breakdown", error_breakdown_page),
    ("interpretability", interpretability_pages),
    ("example_pair", example_pair_page),
    ("streaming", streaming_pages),
)
