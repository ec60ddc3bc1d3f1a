"""How sure a study's verdict is: bootstrap intervals, paired tests, Holm and run spread.

A study compares pipelines by their per-sample errors (for example the absolute force error
of every sample, in mN). A single mean error hides how much it would move on another draw of
samples; this module puts an interval around it, tests whether two pipelines differ on the
same samples, corrects several such tests at once, and summarises how a metric varies across
training runs (seeds). It is a pure statistics module: numpy and scipy only, plain
JSON-ready dicts, floats and lists out, deterministic given ``seed``.

What scipy already has is used as is: :func:`scipy.stats.bootstrap` (BCa and percentile
intervals) and :func:`scipy.stats.wilcoxon` (paired signed-rank test). Written here is only
what scipy lacks: the grouped (cluster) bootstrap and the Holm step-down correction.

How to read the results
-----------------------
- ``bootstrap_mean_interval(errors)["low"/"high"]`` is a ``confidence`` (default 95 %)
  interval of the *mean* error, in the unit of the errors. It says how far the mean could
  move on another draw of samples of the same kind, not how far single errors scatter.
- Samples are rarely independent: the frames of one sequence or the volumes of one subject
  share their errors. Pass ``groups`` (sequence or subject ids) so that whole groups are
  resampled; the interval is then wider, and honest. An ungrouped interval on correlated
  samples is too narrow and claims more certainty than the data hold. The interval can only
  be as good as the number of groups: with fewer than about 10 groups treat it as rough.
- ``paired_difference(errors_a, errors_b)`` looks at ``d = a - b`` on the same samples.
  A negative ``mean_difference`` means pipeline A has the smaller error. If the interval
  ``[low, high]`` excludes 0, the difference is resolved at that confidence; its width says
  how large the difference could plausibly be, which matters more than the p-value.
- ``p_value`` is a two-sided Wilcoxon signed-rank test of "no difference" (it tests whether
  the differences are symmetric about zero, so it may disagree with the interval of the
  mean when differences are skewed). With ``groups`` it is computed on one mean difference
  per group, because samples within a group are not independent and a test on all samples
  would overstate the evidence. ``None`` means no test could be made (fewer than two
  non-zero differences).
- When several comparisons are made (every pipeline against a baseline, every protocol),
  adjust their p-values together with :func:`holm` and call :func:`significant` on the
  adjusted values; otherwise one in twenty comparisons of equal pipelines looks significant.
- ``run_spread`` of a metric over training seeds shows how much of a difference is only the
  luck of a seed: a difference between pipelines smaller than their run-to-run ``std`` is
  not a verdict, whatever the interval over samples says.

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(1)
>>> base = rng.gamma(2.0, 1.0, size=60)
>>> a, b = base + 0.5 + rng.normal(0, 0.3, 60), base + rng.normal(0, 0.3, 60)
>>> result = paired_difference(a, b, n_resamples=999)
>>> result["low"] > 0 and result["p_value"] < 1e-3
True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Hashable

import numpy as np
import scipy.stats

from hybridforce.errors import InputError

__all__ = [
    "bootstrap_mean_interval",
    "paired_difference",
    "holm",
    "run_spread",
    "significant",
]


# --------------------------------------------------------------------------- validation
def _as_vector(values, name: str) -> np.ndarray:
    """``values`` as a non-empty finite float64 vector of shape (n,), else InputError."""
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise InputError(f"{name} must be numbers: {error}") from None
    if array.ndim != 1:
        raise InputError(f"{name} must be one-dimensional, got shape {array.shape}")
    if array.size == 0:
        raise InputError(f"{name} is empty")
    bad = int(np.count_nonzero(~np.isfinite(array)))
    if bad:
        raise InputError(f"{name} has {bad} non-finite value(s) (NaN or inf) "
                         f"out of {array.size}; remove or fix them first")
    return array


def _group_codes(groups, n: int) -> tuple[np.ndarray, int]:
    """Integer codes of shape (n,) in 0..n_groups-1 (first-seen order) and n_groups."""
    labels = np.asarray(groups, dtype=object)
    if labels.ndim != 1:
        raise InputError(f"groups must be one label per sample, got shape {labels.shape}")
    labels = labels.tolist()  # numpy scalars -> Python scalars, hashable
    if len(labels) != n:
        raise InputError(f"groups has {len(labels)} labels but there are {n} values")
    codes: dict[Hashable, int] = {}
    out = np.empty(n, dtype=np.intp)
    for i, label in enumerate(labels):
        if label is None or (isinstance(label, float) and math.isnan(label)):
            raise InputError(f"groups has a missing label (None or NaN) at position {i}")
        try:
            out[i] = codes.setdefault(label, len(codes))
        except TypeError:
            raise InputError(f"group label {label!r} at position {i} is not hashable") from None
    return out, len(codes)


def _check_options(confidence: float, n_resamples: int) -> tuple[float, int]:
    confidence = float(confidence)
    if not 0.0 < confidence < 1.0:
        raise InputError(f"confidence must lie strictly between 0 and 1, got {confidence}")
    if int(n_resamples) != n_resamples or int(n_resamples) < 1:
        raise InputError(f"n_resamples must be a positive integer, got {n_resamples!r}")
    return confidence, int(n_resamples)


# --------------------------------------------------------------------------- intervals
def _scipy_interval(data: np.ndarray, statistic, *, confidence: float, n_resamples: int,
                    seed, use_bca: bool) -> tuple[float, float, str]:
    """``scipy.stats.bootstrap`` of a vectorised statistic: (low, high, method).

    Tries BCa when ``use_bca``; falls back to the percentile interval where BCa is
    degenerate (scipy then returns NaN with a warning).
    """
    methods = ("BCa", "percentile") if use_bca else ("percentile",)
    for method in methods:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # DegenerateDataWarning et al.
            result = scipy.stats.bootstrap(
                (data,), statistic, n_resamples=n_resamples, vectorized=True,
                confidence_level=confidence, method=method,
                rng=np.random.default_rng(seed))
        low, high = float(result.confidence_interval.low), float(result.confidence_interval.high)
        if math.isfinite(low) and math.isfinite(high):
            return low, high, method
    raise RuntimeError("bootstrap interval is not finite")  # pragma: no cover


def _mean_axis(x, axis=-1):
    return np.mean(x, axis=axis)


def bootstrap_mean_interval(values, groups=None, *, confidence: float = 0.95,
                            n_resamples: int = 2000, seed: int | None = 0) -> dict:
    """Bootstrap confidence interval of the mean of per-sample values.

    Parameters
    ----------
    values : array-like of shape (n,)
        Per-sample values, e.g. the absolute force error of each sample in mN. Must be
        finite; non-finite values are refused (InputError naming how many), not dropped.
    groups : array-like of shape (n,), optional
        Group label of each sample (subject, sequence, ...), for errors that are correlated
        within a group. Whole groups are then resampled with replacement (cluster
        bootstrap); the statistic of a resample is the mean over all samples of the drawn
        groups, and the interval is BCa, with the jackknife over groups, via
        :func:`scipy.stats.bootstrap` applied to the group indices.
    confidence : float, default 0.95
        Confidence level of the two-sided interval, in (0, 1).
    n_resamples : int, default 2000
        Number of bootstrap resamples.
    seed : int or None, default 0
        Seed of the resampling; the same seed gives the same interval.

    Returns
    -------
    dict
        ``{"mean", "low", "high", "confidence", "n", "n_groups", "method"}``: the sample
        mean and the interval in the unit of ``values``; ``n_groups`` is None when
        ungrouped. ``method`` is ``"BCa"`` or ``"percentile"`` (the fallback where BCa is
        degenerate: fewer than 3 samples or groups, or constant data, whose interval is
        ``[mean, mean]``), prefixed ``"cluster "`` when grouped, or suffixed
        ``" (one group: ungrouped)"`` when all samples share a single group.

    Raises
    ------
    InputError
        On empty, non-finite or multi-dimensional values, groups of another length,
        missing group labels, or an impossible ``confidence`` / ``n_resamples``.
    """
    values = _as_vector(values, "values")
    confidence, n_resamples = _check_options(confidence, n_resamples)
    n = int(values.size)
    mean = float(np.mean(values))
    result = {"mean": mean, "low": mean, "high": mean, "confidence": confidence,
              "n": n, "n_groups": None, "method": "percentile"}

    if groups is not None:
        codes, n_groups = _group_codes(groups, n)
        result["n_groups"] = n_groups
        if n_groups == 1:
            inner = bootstrap_mean_interval(values, confidence=confidence,
                                            n_resamples=n_resamples, seed=seed)
            result.update(low=inner["low"], high=inner["high"],
                          method=inner["method"] + " (one group: ungrouped)")
            return result
        sums = np.bincount(codes, weights=values, minlength=n_groups)
        counts = np.bincount(codes, minlength=n_groups).astype(np.float64)
        if np.ptp(values) == 0.0:
            result["method"] = "cluster percentile"
            return result

        def cluster_mean(index, axis=-1):
            index = np.asarray(index).astype(np.intp)
            return sums[index].sum(axis=axis) / counts[index].sum(axis=axis)

        low, high, method = _scipy_interval(
            np.arange(n_groups), cluster_mean, confidence=confidence,
            n_resamples=n_resamples, seed=seed, use_bca=n_groups >= 3)
        result.update(low=low, high=high, method="cluster " + method)
        return result

    if n < 2 or np.ptp(values) == 0.0:
        return result  # constant data: every resample has the same mean
    low, high, method = _scipy_interval(values, _mean_axis, confidence=confidence,
                                        n_resamples=n_resamples, seed=seed, use_bca=n >= 3)
    result.update(low=low, high=high, method=method)
    return result


# --------------------------------------------------------------------------- paired test
def _wilcoxon_p(differences: np.ndarray) -> float | None:
    """Two-sided Wilcoxon signed-rank p-value of ``differences`` (zeros dropped)."""
    nonzero = int(np.count_nonzero(differences))
    if nonzero == 0:
        return 1.0
    if nonzero < 2:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "exact p-value unavailable" on ties
        return float(scipy.stats.wilcoxon(differences).pvalue)


def paired_difference(errors_a, errors_b, groups=None, *, confidence: float = 0.95,
                      n_resamples: int = 2000, seed: int | None = 0) -> dict:
    """Compare two pipelines by their paired per-sample errors on the same samples.

    Parameters
    ----------
    errors_a, errors_b : array-like of shape (n,)
        Per-sample errors (e.g. absolute force error in mN) of pipelines A and B on the
        same samples, in the same order. The difference is ``d = errors_a - errors_b``:
        negative means A has the smaller error.
    groups : array-like of shape (n,), optional
        Group label of each sample (subject, sequence). The interval is then a cluster
        bootstrap (see :func:`bootstrap_mean_interval`) and the test is the Wilcoxon
        signed-rank test of the per-group mean differences: samples of one group are not
        independent, and a test over all samples would count one group's shared error many
        times and overstate the evidence. The group is the independent unit.
    confidence, n_resamples, seed
        As in :func:`bootstrap_mean_interval`.

    Returns
    -------
    dict
        ``{"mean_difference", "low", "high", "p_value", "test", "n", "n_groups"}``:
        mean of ``d`` and its bootstrap interval (unit of the errors); the two-sided
        Wilcoxon signed-rank p-value (:func:`scipy.stats.wilcoxon`, zero differences
        dropped), 1.0 when all differences are zero and None when fewer than 2 are
        non-zero; ``test`` names the test (``"wilcoxon signed-rank"`` or
        ``"wilcoxon signed-rank of group means"``); ``n_groups`` is None when ungrouped.

    Raises
    ------
    InputError
        When the two error vectors differ in length or hold non-finite values, or on the
        invalid inputs of :func:`bootstrap_mean_interval`.
    """
    a = _as_vector(errors_a, "errors_a")
    b = _as_vector(errors_b, "errors_b")
    if a.shape != b.shape:
        raise InputError(f"errors_a and errors_b must be paired on the same samples: "
                         f"{a.size} and {b.size} values")
    d = a - b
    interval = bootstrap_mean_interval(d, groups, confidence=confidence,
                                       n_resamples=n_resamples, seed=seed)
    if groups is None:
        p_value, test = _wilcoxon_p(d), "wilcoxon signed-rank"
    else:
        codes, n_groups = _group_codes(groups, d.size)
        group_means = (np.bincount(codes, weights=d, minlength=n_groups)
                       / np.bincount(codes, minlength=n_groups))
        p_value, test = _wilcoxon_p(group_means), "wilcoxon signed-rank of group means"
    return {"mean_difference": interval["mean"], "low": interval["low"],
            "high": interval["high"], "p_value": p_value, "test": test,
            "n": interval["n"], "n_groups": interval["n_groups"]}


# --------------------------------------------------------------------------- multiple tests
def holm(p_values) -> list[float | None]:
    """Holm–Bonferroni step-down adjusted p-values.

    Sort the m valid p-values ascending, multiply the one of 0-based rank k by ``m - k``,
    take the running maximum (so adjusted values keep the order of the raw ones) and cap
    at 1. Rejecting where the adjusted value is ``<= alpha`` controls the family-wise error
    rate at ``alpha`` under any dependence between the tests.

    Parameters
    ----------
    p_values : sequence of float or None, length k
        Raw p-values in [0, 1]. None entries (no test possible) are passed through as None
        and do not count in m.

    Returns
    -------
    list of float or None, length k
        Adjusted p-values in the input order.

    Raises
    ------
    InputError
        When a p-value is not a number in [0, 1].
    """
    p_values = list(p_values)
    valid = [i for i, p in enumerate(p_values) if p is not None]
    raw = np.empty(len(valid))
    for j, i in enumerate(valid):
        try:
            raw[j] = float(p_values[i])
        except (TypeError, ValueError):
            raise InputError(f"p-value {p_values[i]!r} at position {i} is not a number") \
                from None
        if not 0.0 <= raw[j] <= 1.0:  # also refuses NaN
            raise InputError(f"p-value {p_values[i]!r} at position {i} is not in [0, 1]")
    adjusted: list[float | None] = [None] * len(p_values)
    m = raw.size
    if m == 0:
        return adjusted
    order = np.argsort(raw, kind="stable")
    stepped = np.minimum(np.maximum.accumulate((m - np.arange(m)) * raw[order]), 1.0)
    for rank, j in enumerate(order):
        adjusted[valid[j]] = float(stepped[rank])
    return adjusted


def significant(adjusted_p: float | None, alpha: float = 0.05) -> bool:
    """Whether an (adjusted) p-value rejects "no difference" at level ``alpha``.

    True when ``adjusted_p <= alpha``; False for None (no test could be made). Pass the
    values of :func:`holm` when several comparisons are made.
    """
    alpha = float(alpha)
    if not 0.0 < alpha < 1.0:
        raise InputError(f"alpha must lie strictly between 0 and 1, got {alpha}")
    if adjusted_p is None:
        return False
    adjusted_p = float(adjusted_p)
    if not 0.0 <= adjusted_p <= 1.0:
        raise InputError(f"p-value {adjusted_p!r} is not in [0, 1]")
    return adjusted_p <= alpha


# --------------------------------------------------------------------------- run spread
def run_spread(values) -> dict:
    """Spread of a metric across runs (e.g. the test MAE of several training seeds).

    Parameters
    ----------
    values : array-like of shape (n_runs,)
        One finite value of the metric per run.

    Returns
    -------
    dict
        ``{"n_runs", "mean", "std", "min", "max"}`` in the unit of the metric; ``std`` is the
        sample standard deviation (ddof=1), None for a single run.
    """
    values = _as_vector(values, "values")
    return {"n_runs": int(values.size), "mean": float(np.mean(values)),
            "std": float(np.std(values, ddof=1)) if values.size > 1 else None,
            "min": float(np.min(values)), "max": float(np.max(values))}
