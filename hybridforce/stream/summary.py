"""The end-of-stream summary: counts, latency percentiles, accuracy raw vs smoothed.

:class:`StreamSummary` accumulates the engine's estimates (a few numbers per frame) and
turns them into one JSON-ready dict (:meth:`StreamSummary.as_dict`)::

    frames, estimates, valid, invalid, dropped, rejected, references, resyncs,
    interrupted, source_error / sink_error (why the source ended early or the sink failed,
    else None), wall_s, rate_hz,
    latency_ms_p50 / _p95 / _max, timings_ms_p50 {stage: ms} (the model's stages,
    ``filter``, and ``cpu``: the process's CPU time per frame, all its threads),
    mae_raw_mN, mae_smoothed_mN, smoothing_ratio, coverage_2sigma, coverage_2sigma_raw,
    raw_error_lag1_autocorrelation, raw_error_rms_mN, raw_error_white_rms_mN,
    smoothing_ratio_bound, n_truth

The accuracy keys are present when the source carries ground truth; they use the valid
frames that have it (MAE: mean over frames of the mean over Fx, Fy, Fz of |F − F̂|, mN;
coverage: share of components whose true force lies within ±2σ of the estimate).

Where the source says which samples its frames are (a dataset source), the summary also
says what the model saw of them (:mod:`hybridforce.results.seen`): ``truth_dataset``
(``study``: the study's own data set, ``other``, or ``unknown``) and, unless unknown,
``n_truth_train`` and ``n_truth_val`` (frames with ground truth in the model's training and
validation splits), ``n_truth_unseen`` and ``mae_raw_mN_unseen``, ``mae_smoothed_mN_unseen``,
``coverage_2sigma_unseen`` on those in neither (None when there is none). The keys above
are of all frames, training ones included; :func:`format_summary` leads with the unseen ones.

The last keys tell how much any smoother could gain on this stream. Write the raw error
as a slowly varying bias plus white noise; consecutive differences cancel the bias, so
``raw_error_white_rms_mN = rms(Δerror) / √2`` estimates the white part (from above: a
bias that changes between frames adds to it), ``raw_error_rms_mN`` is the whole, and
``smoothing_ratio_bound = √(1 − white² / rms²)`` is the RMS error ratio of an ideal
smoother that removes all of the white part and none of the bias — smoothing cannot do
much better than this. The lag-1 autocorrelation of the raw errors (mean over components,
frames in arrival order) says the same in another way: near 0 the errors are white and
average out, near 1 they are a bias that no filter removes.
"""

from __future__ import annotations

import numpy as np

from hybridforce.metrics import coverage, force_metrics

__all__ = ["StreamSummary", "format_summary", "error_whiteness", "MAX_TRUE_FORCE_N"]

#: Largest true force (N, per component) a frame may carry into the accuracy figures: far
#: above any surgical instrument's, far below what overflows a mean.
MAX_TRUE_FORCE_N = 1e6


def _percentile(values, q) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def error_whiteness(err) -> dict:
    """How white the raw errors of one stream are (see the module docstring).

    Parameters
    ----------
    err : ndarray of shape (n, 3)
        Raw estimate − truth (N), frames in arrival order.

    Returns
    -------
    dict
        ``raw_error_lag1_autocorrelation`` (mean over components), ``raw_error_rms_mN``,
        ``raw_error_white_rms_mN``, ``smoothing_ratio_bound``; empty with fewer than 4
        frames.
    """
    err = np.asarray(err, dtype=float)
    if len(err) < 4:
        return {}
    out = {}
    e = err - err.mean(axis=0)
    denom = (e * e).sum(axis=0)
    r1 = (e[1:] * e[:-1]).sum(axis=0) / np.where(denom > 0, denom, np.nan)
    if np.isfinite(r1).any():
        out["raw_error_lag1_autocorrelation"] = float(np.nanmean(r1))
    ms = float(np.mean(err ** 2))
    white_ms = min(float(np.mean(np.diff(err, axis=0) ** 2)) / 2.0, ms)
    out["raw_error_rms_mN"] = float(np.sqrt(ms) * 1e3)
    out["raw_error_white_rms_mN"] = float(np.sqrt(white_ms) * 1e3)
    if ms > 0:
        out["smoothing_ratio_bound"] = float(np.sqrt(1.0 - white_ms / ms))
    return out


class StreamSummary:
    """Accumulator of per-frame results; see the module docstring for the keys."""

    def __init__(self):
        self.references = 0
        self.rejected = 0
        self.dropped = 0
        self.resyncs = 0
        self.interrupted = False
        #: Why the source ended before its end (a watched folder gone, a reader failing).
        self.source_error: str | None = None
        #: Why the estimates could not be delivered to the end (a sink that failed).
        self.sink_error: str | None = None
        self.wall_s = 0.0
        self.n_estimates = 0
        self.n_invalid = 0
        self.latency_ms: list[float] = []
        self.timings_ms: dict[str, list[float]] = {}
        self._truth: list[np.ndarray] = []
        self._raw: list[np.ndarray] = []
        self._raw_std: list[np.ndarray] = []
        self._smooth: list[np.ndarray] = []
        self._smooth_std: list[np.ndarray] = []
        self._frames: list[int] = []
        #: What the model saw of the frames (see the module docstring): ``study``,
        #: ``other`` or ``unknown``; None where the source cannot say.
        self.truth_dataset: str | None = None
        #: Frame numbers (n,) -> split codes (n,) of their samples: 0 the model's training
        #: split, 1 its validation split, -1 neither (None where not known).
        self.truth_split = None

    def add(self, estimate: dict, timings: dict | None = None) -> None:
        """Record one estimate dict of the engine (and its stage timings in ms)."""
        self.n_estimates += 1
        if not estimate["valid"]:
            self.n_invalid += 1
            return
        if estimate.get("latency_ms") is not None:
            self.latency_ms.append(float(estimate["latency_ms"]))
        for stage, ms in (timings or {}).items():
            self.timings_ms.setdefault(stage, []).append(float(ms))
        truth = estimate.get("true_force_N")
        if truth is not None and estimate.get("force_N") is not None:
            nan3 = np.full(3, np.nan)
            self._truth.append(np.asarray(truth, float))
            self._raw.append(np.asarray(estimate["raw_force_N"], float))
            raw_std = estimate.get("raw_std_N")
            self._raw_std.append(nan3 if raw_std is None else np.asarray(raw_std, float))
            self._smooth.append(np.asarray(estimate["force_N"], float))
            self._smooth_std.append(np.asarray(estimate["std_N"], float))
            self._frames.append(int(estimate.get("frame", -1)))

    def accuracy(self) -> dict:
        """MAE raw vs smoothed (mN) and 2σ coverage on the frames with ground truth."""
        if not self._truth:
            return {}
        truth = np.stack(self._truth)
        raw = np.stack(self._raw)
        smooth = np.stack(self._smooth)
        # a "true" force beyond any instrument's (a sender's garbage) would overflow the
        # metrics: such frames are left out of the accuracy figures
        ok = np.isfinite(truth).all(axis=1) & (np.abs(truth) <= MAX_TRUE_FORCE_N).all(axis=1)
        truth, raw, smooth = truth[ok], raw[ok], smooth[ok]
        if not len(truth):
            return {}
        smooth_std = np.stack(self._smooth_std)[ok]
        raw_std = np.stack(self._raw_std)[ok]
        mae_raw = force_metrics(truth, raw)["mae_mN"]
        mae_smooth = force_metrics(truth, smooth)["mae_mN"]
        out = {
            "n_truth": int(len(truth)),
            "mae_raw_mN": mae_raw,
            "mae_smoothed_mN": mae_smooth,
            "smoothing_ratio": mae_smooth / mae_raw if mae_raw and mae_smooth is not None
            else None,
            "coverage_2sigma": coverage(truth, smooth, smooth_std, 2.0),
        }
        if np.isfinite(raw_std).all():
            out["coverage_2sigma_raw"] = coverage(truth, raw, raw_std, 2.0)
        out.update(error_whiteness(raw - truth))
        out.update(self._seen_accuracy(np.asarray(self._frames)[ok], truth, raw, smooth,
                                       smooth_std))
        return out

    def _seen_accuracy(self, frames, truth, raw, smooth, smooth_std) -> dict:
        """What the model saw of the frames with truth, and the accuracy of the others."""
        if self.truth_dataset is None:
            return {}
        out = {"truth_dataset": self.truth_dataset}
        if self.truth_split is None:
            return out
        codes = np.asarray(self.truth_split(frames)).reshape(-1)
        unseen = codes < 0
        out.update(n_truth_train=int((codes == 0).sum()), n_truth_val=int((codes == 1).sum()),
                   n_truth_unseen=int(unseen.sum()))
        some = bool(unseen.any())
        out["mae_raw_mN_unseen"] = (force_metrics(truth[unseen], raw[unseen])["mae_mN"]
                                    if some else None)
        out["mae_smoothed_mN_unseen"] = (force_metrics(truth[unseen], smooth[unseen])["mae_mN"]
                                         if some else None)
        out["coverage_2sigma_unseen"] = (coverage(truth[unseen], smooth[unseen],
                                                  smooth_std[unseen], 2.0) if some else None)
        return out

    def as_dict(self) -> dict:
        """The summary as plain Python values (module docstring lists the keys)."""
        lat = self.latency_ms
        out = {
            "frames": self.n_estimates + self.references + self.rejected + self.dropped,
            "estimates": self.n_estimates,
            "valid": self.n_estimates - self.n_invalid,
            "invalid": self.n_invalid,
            "dropped": self.dropped,
            "rejected": self.rejected,
            "references": self.references,
            "resyncs": self.resyncs,
            "interrupted": self.interrupted,
            "source_error": self.source_error,
            "sink_error": self.sink_error,
            "wall_s": round(self.wall_s, 3),
            "rate_hz": (self.n_estimates / self.wall_s) if self.wall_s > 0 else None,
            "latency_ms_p50": _percentile(lat, 50),
            "latency_ms_p95": _percentile(lat, 95),
            "latency_ms_max": float(max(lat)) if lat else None,
            "timings_ms_p50": {k: _percentile(v, 50) for k, v in self.timings_ms.items()},
        }
        out.update(self.accuracy())
        return out


def _ms(value) -> str:
    return "-" if value is None else f"{value:.1f}"


def format_summary(summary: dict) -> str:
    """A few human-readable lines of a summary dict (for the end of ``hybridforce stream``)."""
    lines = [
        f"frames {summary['frames']}: {summary['valid']} estimated, {summary['invalid']} "
        f"invalid, {summary['dropped']} dropped, {summary['rejected']} rejected, "
        f"{summary['references']} references",
        f"latency ms: p50 {_ms(summary['latency_ms_p50'])}, p95 "
        f"{_ms(summary['latency_ms_p95'])}, max {_ms(summary['latency_ms_max'])}",
    ]
    seen = summary.get("n_truth_train", 0) + summary.get("n_truth_val", 0)
    if summary.get("mae_raw_mN") is not None and summary.get("mae_smoothed_mN") is not None:
        lines.extend(_accuracy_lines(summary) if seen else [_mae_line(summary)])
        if summary.get("truth_dataset") is not None and not seen:
            lines.append(_seen_statement(summary))
    if "raw_error_white_rms_mN" in summary:
        lines.append(
            f"raw error rms {summary['raw_error_rms_mN']:.2f} mN, of which white (frame to "
            f"frame) {summary['raw_error_white_rms_mN']:.2f} mN: no smoother can reduce "
            f"the rms much below {summary.get('smoothing_ratio_bound', 1.0):.2f} × raw"
            + (f" (all {summary['n_truth']} frames, training ones included)" if seen else ""))
    return "\n".join(lines)


def _mae_line(summary: dict) -> str:
    ratio = summary.get("smoothing_ratio")
    return (f"MAE raw {summary['mae_raw_mN']:.2f} mN, smoothed {summary['mae_smoothed_mN']:.2f} "
            f"mN (ratio {'-' if ratio is None else f'{ratio:.2f}'}), 2-sigma coverage "
            f"{100 * summary['coverage_2sigma']:.1f} % over {summary['n_truth']} frames")


def _seen_statement(summary: dict) -> str:
    from hybridforce.results.seen import seen_statement

    counts = {"dataset": summary["truth_dataset"], "n": summary["n_truth"],
              "n_train": summary.get("n_truth_train", 0), "n_val": summary.get("n_truth_val", 0)}
    return seen_statement(counts, "frames with ground truth")


def _accuracy_lines(summary: dict) -> list[str]:
    """Where some frames were in the model's training or validation split: how many, the
    accuracy on the others, then that of all frames, labelled as including them."""
    n = summary["n_truth_unseen"]
    if n:
        raw, smooth = summary["mae_raw_mN_unseen"], summary["mae_smoothed_mN_unseen"]
        headline = (f"MAE raw {raw:.2f} mN, smoothed {smooth:.2f} mN (ratio "
                    f"{f'{smooth / raw:.2f}' if raw else '-'}), 2-sigma coverage "
                    f"{100 * summary['coverage_2sigma_unseen']:.1f} % over the {n} frames "
                    "unseen in fitting")
    else:
        headline = "MAE: none of the frames with ground truth was unseen in fitting"
    included = " and ".join(f"{k} {what}" for k, what in (
        (summary["n_truth_train"], "training"), (summary["n_truth_val"], "validation")) if k)
    return [_seen_statement(summary), headline,
            f"MAE of all {summary['n_truth']} frames, including the {included} frames: "
            f"raw {summary['mae_raw_mN']:.2f} mN, smoothed {summary['mae_smoothed_mN']:.2f} mN"]
