"""The Gaussian-process length-scales of the interpretability pages.

An ARD length-scale is in standard deviations of its (standardised) feature: the shorter,
the faster the estimate changes along that feature, the more relevant the feature. A
length-scale at the kernel's upper bound means the optimiser pushed it as far as it was
allowed: the GP found the estimate flat along that feature, which then hardly enters the
kernel (dropping it would not change the fit). Such values are marked, and explained on
the page, when the bounds are known:

- ``interpretability["gp_length_scale_bounds"]`` when ``results.json`` records it;
- else the ``length_scale_bounds`` parameter of the run's saved estimator
  (``models/<run>/estimator/model.json``), which every study with saved models has;
- else nothing is marked (old or partial study folders).

Two drawings:

- :func:`length_scale_heatmap`: features × target columns (Fx, Fy, Fz; or the needle pose's
  tx, ty, tz, rx, ry, rz) on a log colour scale, the value written in every cell, for a GP
  with one kernel per target column;
- :func:`length_scale_bars`: one bar per feature, for a GP with one kernel shared by all
  columns (or three bars coloured per force component, for callers that want them).
"""

from __future__ import annotations

import logging
import math

import numpy as np
from matplotlib.colors import LogNorm

from hybridforce.errors import InputError
from hybridforce.report.layout import COMPONENT_COLORS, is_number, shorten
from hybridforce.results.reader import PipelineRun

__all__ = ["AT_BOUND_FRACTION", "MAX_HEATMAP_FEATURES", "AT_BOUND_NOTE", "length_scale_bounds",
           "at_upper_bound", "length_scale_rows", "length_scale_bars", "length_scale_heatmap",
           "use_heatmap"]

logger = logging.getLogger(__name__)

#: A length-scale within this fraction of the upper bound counts as at the bound.
AT_BOUND_FRACTION = 0.01
#: Features (rows) of a heat map; the most relevant ones are kept.
MAX_HEATMAP_FEATURES = 40
#: The sentence that explains the marked length-scales (``{bound}``: the upper bound).
AT_BOUND_NOTE = ("{marks} length-scale at (or within 1 % of) the kernel's upper bound "
                 "({bound} feature std): the GP found this feature irrelevant (flat); the fit "
                 "would hardly change if it were dropped.")
#: Where a saved pipeline keeps its estimator, and the estimator's JSON document.
_ESTIMATOR_FILE = ("estimator", "model.json")


def _valid_bounds(value) -> tuple[float, float] | None:
    if (isinstance(value, list | tuple) and len(value) == 2 and all(map(is_number, value))
            and 0 < value[0] < value[1] < math.inf):
        return float(value[0]), float(value[1])
    return None


def length_scale_bounds(run: PipelineRun) -> tuple[float, float] | None:
    """``(low, high)`` of the run's GP length-scales (feature std), or None when unknown.

    From the results entry when it records them, else from the saved estimator's
    parameters; a missing, unreadable or foreign model file gives None (nothing marked).
    """
    recorded = dict(run.interpretability.items()).get("gp_length_scale_bounds")
    if _valid_bounds(recorded):
        return _valid_bounds(recorded)
    try:
        folder = run.model_dir
        if folder is None:
            return None
        path = folder.joinpath(*_ESTIMATOR_FILE)
        if not path.is_file():
            return None
        from hybridforce.jsonfile import read_json_file

        document = read_json_file(path, what="model file")
    except (InputError, OSError) as exc:
        logger.debug("GP length-scale bounds of %s unknown: %s", run.run, exc)
        return None
    config = document.get("config") if isinstance(document, dict) else None
    params = config.get("params") if isinstance(config, dict) else None
    return _valid_bounds(params.get("length_scale_bounds")) if isinstance(params, dict) \
        else None


def at_upper_bound(scales, bounds: tuple[float, float] | None) -> np.ndarray:
    """Boolean mask of the length-scales at (or within 1 % of) the upper bound (all False
    when the bounds are unknown)."""
    scales = np.asarray(scales, dtype=float)
    if bounds is None:
        return np.zeros(scales.shape, dtype=bool)
    return scales >= (1.0 - AT_BOUND_FRACTION) * bounds[1]


def length_scale_rows(length_scales, n_features: int) -> np.ndarray:
    """The length-scales as ``(kernels, features)``."""
    scales = np.atleast_2d(np.asarray(length_scales, dtype=float))
    if scales.shape[1] != n_features and scales.shape[0] == n_features:
        scales = scales.T
    return scales


def use_heatmap(target, n_kernels: int) -> bool:
    """A heat map for one kernel per target column (bars would need a colour per column and
    drown the relevant features among the flat ones); bars for one shared kernel."""
    return n_kernels > 1


def _row_labels(target, n_kernels: int) -> list[str]:
    if n_kernels == target.n_columns:
        return list(target.labels)
    if n_kernels == 1:
        return ["all columns (one kernel)"]
    return [f"output {j}" for j in range(n_kernels)]


def _most_relevant(scales: np.ndarray, limit: int) -> np.ndarray:
    """Feature indices by their shortest length-scale over the kernels (most relevant first),
    at most ``limit``; ties keep the feature order."""
    return np.argsort(scales.min(axis=0), kind="stable")[:limit]


def _shown_title(kind: str, n_shown: int, n_features: int) -> str:
    shown = (f"most relevant {n_shown} of {n_features}" if n_shown < n_features
             else f"all {n_features}")
    return f"GP length-scales{kind} ({shown} features)"


def _bound_text(bound: float) -> str:
    return f"{bound:.4g}"


def length_scale_bars(ax, names, length_scales, *, bounds=None,
                      max_features: int = 20) -> str | None:
    """Horizontal bars (log x) of the shortest length-scales, one bar per kernel: coloured
    per force component for three kernels, grey for one. Bars at the upper bound are
    hatched and the bound is drawn as a dashed line.

    Returns
    -------
    str or None
        The sentence explaining the hatched bars, when some are shown.
    """
    scales = length_scale_rows(length_scales, len(names))
    keep = _most_relevant(scales, max_features)[::-1]           # most relevant on top
    positions = np.arange(len(keep))
    height = 0.8 / len(scales)
    flat = at_upper_bound(scales, bounds)
    any_flat = bool(flat[:, keep].any())
    for j, row in enumerate(scales):  # one kernel per force component, or one shared
        color = COMPONENT_COLORS[j] if len(scales) == 3 else "0.4"
        bars = ax.barh(positions - (j - (len(scales) - 1) / 2) * height, row[keep],
                       height=height, color=color)
        for bar, is_flat in zip(bars, flat[j, keep], strict=True):
            if is_flat:
                bar.set_hatch("////")
                bar.set_alpha(0.45)
                bar.set_edgecolor("0.2")
    ax.set_xscale("log")
    if bounds is not None and any_flat:
        ax.axvline(bounds[1], color="0.2", linestyle="--", linewidth=0.9)
        ax.annotate(f"upper bound {_bound_text(bounds[1])}", xy=(bounds[1], 1.0),
                    xycoords=("data", "axes fraction"), xytext=(-3, -3),
                    textcoords="offset points", ha="right", va="top", fontsize=7,
                    color="0.2")
    ax.set_yticks(positions)
    ax.set_yticklabels([shorten(names[i], 30) for i in keep], fontsize=7)
    ax.set_xlabel("GP length-scale (standard deviations of the feature, log; "
                  "shorter = more relevant)")
    ax.set_title(_shown_title("", len(keep), scales.shape[1]), fontsize=10, loc="left")
    return AT_BOUND_NOTE.format(marks="Hatched bars:", bound=_bound_text(bounds[1])) \
        if any_flat else None


def length_scale_heatmap(ax, names, length_scales, target, *, bounds=None,
                         max_features: int = MAX_HEATMAP_FEATURES) -> list[str]:
    """Features (rows, the most relevant first) × target columns, log colour scale, the
    value in each cell; cells at the upper bound are grey and read "flat".

    Returns
    -------
    list of str
        Notes for the page: which features are shown, and what "flat" means.
    """
    fig = ax.figure
    scales = length_scale_rows(length_scales, len(names))
    n_kernels, n_features = scales.shape
    keep = _most_relevant(scales, max_features)
    shown = scales[:, keep].T                                    # (features, kernels)
    flat = at_upper_bound(shown, bounds)
    finite = shown[np.isfinite(shown) & (shown > 0)]
    low = float(finite.min()) if finite.size else 1.0
    high = float(finite.max()) if finite.size else 10.0
    if bounds is not None:
        high = max(high, bounds[1])
    if high <= low:
        low, high = low / 10.0, high * 10.0
    norm = LogNorm(vmin=low, vmax=high)
    cmap = _heatmap_cmap()
    rows = len(keep)
    fontsize = float(np.clip(300.0 / max(rows, 1), 5.0, 8.0))
    labels = [shorten(names[i], 30) for i in keep]
    # room on the left of the axes for the longest name (DejaVu Sans: ~0.6 em per character)
    room = (max(map(len, labels), default=0) * 0.6 * fontsize + 8) / 72 / fig.get_figwidth()
    box = ax.get_position()
    if box.x0 < room + 0.01:
        shift = room + 0.01 - box.x0
        ax.set_position((box.x0 + shift, box.y0, max(box.width - shift, 0.05), box.height))
    image = ax.imshow(np.ma.masked_array(shown, mask=flat | ~np.isfinite(shown)), cmap=cmap,
                      norm=norm, aspect="auto", interpolation="nearest")
    fig.colorbar(image, ax=ax, fraction=0.05, pad=0.02, aspect=40,
                 label="GP length-scale (feature std, log; shorter = more relevant)")
    ax.set_yticks(np.arange(rows))
    ax.set_yticklabels(labels, fontsize=fontsize)
    ax.set_xticks(np.arange(n_kernels))
    ax.set_xticklabels(_row_labels(target, n_kernels), fontsize=9)
    ax.xaxis.tick_top()
    ax.tick_params(axis="x", length=0)
    ax.set_xlabel("target column (one GP each)" if n_kernels > 1 else "")
    ax.xaxis.set_label_position("top")
    ax.spines[:].set_visible(False)
    cell_font = min(fontsize, 7.0)
    for r in range(rows):
        for c in range(n_kernels):
            value = shown[r, c]
            if flat[r, c]:
                ax.text(c, r, "flat", ha="center", va="center", fontsize=cell_font,
                        color="0.45", style="italic")
            elif np.isfinite(value):
                dark = norm(value) < 0.45
                ax.text(c, r, f"{value:.3g}", ha="center", va="center", fontsize=cell_font,
                        color="white" if dark else "black")
    ax.set_title(_shown_title(" per target column", rows, n_features), fontsize=10,
                 loc="left", pad=22)
    notes = []
    if rows < n_features:
        rest = np.setdiff1d(np.arange(n_features), keep)
        note = (f"Shown: the {rows} of {n_features} features with the shortest length-scale "
                "for some target column (rows, most relevant on top).")
        if bounds is not None:
            all_flat = int(at_upper_bound(scales[:, rest], bounds).all(axis=0).sum())
            note += (f" {all_flat} of the {len(rest)} others are at the upper bound for every "
                     "column.")
        notes.append(note)
    if flat.any():
        notes.append(AT_BOUND_NOTE.format(marks='Grey "flat" cells:',
                                          bound=_bound_text(bounds[1])))
    return notes


def _heatmap_cmap():
    from matplotlib import colormaps

    return colormaps["viridis"].with_extremes(bad="0.9")
