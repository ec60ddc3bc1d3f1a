"""Known-answer tests of hybridforce.verdicts: interval coverage, cluster bootstrap, Holm,
Wilcoxon, run spread and input checks."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from hybridforce import verdicts
from hybridforce.errors import InputError
from hybridforce.verdicts import (
    bootstrap_mean_interval,
    holm,
    paired_difference,
    run_spread,
    significant,
)


# --------------------------------------------------------------------------- coverage
def test_paired_interval_covers_known_difference_at_nominal_rate():
    # a = base + delta + noise, b = base + noise' (skewed): the truth is mean(d) = delta.
    # Measured over 3000 repetitions the BCa interval covers ~0.94 (bootstrap intervals
    # are a little short at n = 60); 400 fixed-seed repetitions have a binomial SE of ~0.012.
    rng = np.random.default_rng(20240611)
    delta, n, repetitions = 0.3, 60, 400
    hits = 0
    for repetition in range(repetitions):
        base = rng.gamma(2.0, 1.0, n)
        a = base + delta + rng.normal(0.0, 0.5, n)
        b = base + rng.exponential(0.5, n) - 0.5
        result = paired_difference(a, b, n_resamples=999, seed=repetition)
        hits += result["low"] <= delta <= result["high"]
    coverage = hits / repetitions
    assert 0.93 <= coverage <= 0.97, coverage


def test_grouped_interval_is_wider_and_covers_under_group_effect():
    # 30 groups of 5 samples, random group effect sd 1 and within-group noise sd 1
    # (intra-class correlation 0.5, design effect 3): the ungrouped interval is ~1/sqrt(3)
    # too narrow and under-covers; the cluster bootstrap stays near nominal.
    rng = np.random.default_rng(7)
    n_groups, per_group, truth, repetitions = 30, 5, 1.0, 200
    groups = np.repeat(np.arange(n_groups), per_group)
    grouped_hits = ungrouped_hits = 0
    ratios = []
    for repetition in range(repetitions):
        x = (truth + rng.normal(0.0, 1.0, n_groups)[groups]
             + rng.normal(0.0, 1.0, n_groups * per_group))
        grouped = bootstrap_mean_interval(x, groups, n_resamples=999, seed=repetition)
        ungrouped = bootstrap_mean_interval(x, n_resamples=999, seed=repetition)
        assert grouped["n_groups"] == n_groups and grouped["method"] == "cluster BCa"
        grouped_hits += grouped["low"] <= truth <= grouped["high"]
        ungrouped_hits += ungrouped["low"] <= truth <= ungrouped["high"]
        ratios.append((grouped["high"] - grouped["low"])
                      / (ungrouped["high"] - ungrouped["low"]))
    grouped_coverage = grouped_hits / repetitions
    ungrouped_coverage = ungrouped_hits / repetitions
    assert grouped_coverage >= 0.88, grouped_coverage
    assert ungrouped_coverage <= 0.85, ungrouped_coverage
    assert grouped_coverage - ungrouped_coverage >= 0.1
    assert np.median(ratios) >= 1.4  # expected ~sqrt(3)
    assert np.mean(np.asarray(ratios) > 1.0) >= 0.95


def test_singleton_groups_reproduce_the_ungrouped_interval():
    # One sample per group: resampling groups is resampling samples, with the same draws.
    x = np.random.default_rng(3).normal(2.0, 1.0, 40)
    ungrouped = bootstrap_mean_interval(x, n_resamples=999, seed=5)
    grouped = bootstrap_mean_interval(x, np.arange(40), n_resamples=999, seed=5)
    assert grouped["method"] == "cluster BCa" and ungrouped["method"] == "BCa"
    assert grouped["low"] == pytest.approx(ungrouped["low"], rel=1e-9)
    assert grouped["high"] == pytest.approx(ungrouped["high"], rel=1e-9)


def test_one_group_falls_back_to_ungrouped_and_says_so():
    x = np.random.default_rng(4).normal(size=30)
    fallback = bootstrap_mean_interval(x, ["subject-1"] * 30, n_resamples=500)
    plain = bootstrap_mean_interval(x, n_resamples=500)
    assert fallback["n_groups"] == 1
    assert fallback["method"] == "BCa (one group: ungrouped)"
    assert (fallback["low"], fallback["high"]) == (plain["low"], plain["high"])


def test_string_labels_and_unequal_group_sizes():
    rng = np.random.default_rng(6)
    labels = np.array([f"seq{i}" for i in rng.integers(0, 8, 50)])
    result = bootstrap_mean_interval(rng.normal(size=50), labels, n_resamples=500)
    assert result["n_groups"] == len(set(labels.tolist()))
    assert result["low"] < result["mean"] < result["high"]


def test_degenerate_data_use_percentile_and_constant_data_give_a_point():
    constant = bootstrap_mean_interval(np.full(10, 2.5))
    assert (constant["low"], constant["mean"], constant["high"]) == (2.5, 2.5, 2.5)
    assert constant["method"] == "percentile"
    single = bootstrap_mean_interval([4.0])
    assert (single["low"], single["high"], single["n"]) == (4.0, 4.0, 1)
    two = bootstrap_mean_interval([1.0, 2.0], n_resamples=500)
    assert two["method"] == "percentile" and 1.0 <= two["low"] <= two["high"] <= 2.0
    two_groups = bootstrap_mean_interval([1.0, 1.5, 3.0, 3.5], [0, 0, 1, 1], n_resamples=500)
    assert two_groups["method"] == "cluster percentile"
    constant_groups = bootstrap_mean_interval(np.ones(6), [0, 0, 1, 1, 2, 2])
    assert (constant_groups["low"], constant_groups["high"]) == (1.0, 1.0)


def test_deterministic_given_seed_and_json_ready():
    rng = np.random.default_rng(8)
    a, b = rng.normal(size=50), rng.normal(size=50)
    groups = np.repeat(np.arange(10), 5)
    first = paired_difference(a, b, groups, n_resamples=500, seed=11)
    assert paired_difference(a, b, groups, n_resamples=500, seed=11) == first
    assert paired_difference(a, b, groups, n_resamples=500, seed=12) != first
    interval = bootstrap_mean_interval(a, n_resamples=500)
    json.dumps([first, interval, holm([0.1, None]), run_spread([1, 2])])
    for value in (*first.values(), *interval.values()):
        assert value is None or type(value) in (float, int, str)


# --------------------------------------------------------------------------- paired test
def test_wilcoxon_p_value_equals_scipy():
    rng = np.random.default_rng(9)
    a = rng.gamma(2.0, 1.0, 35)
    b = a + rng.normal(0.2, 0.6, 35)
    result = paired_difference(a, b, n_resamples=500)
    assert result["test"] == "wilcoxon signed-rank"
    assert result["p_value"] == pytest.approx(scipy.stats.wilcoxon(a - b).pvalue, rel=1e-12)
    assert result["mean_difference"] == pytest.approx(np.mean(a - b))
    assert (result["n"], result["n_groups"]) == (35, None)


def test_grouped_test_uses_per_group_mean_differences():
    rng = np.random.default_rng(10)
    groups = np.repeat(np.arange(12), 4)
    a = rng.normal(size=48)
    b = a + rng.normal(0.3, 1.0, 48)
    result = paired_difference(a, b, groups, n_resamples=500)
    group_means = np.array([np.mean((a - b)[groups == g]) for g in range(12)])
    assert result["test"] == "wilcoxon signed-rank of group means"
    assert result["p_value"] == pytest.approx(scipy.stats.wilcoxon(group_means).pvalue)
    assert result["n_groups"] == 12


def test_identical_errors_give_p_one_and_zero_interval():
    a = np.random.default_rng(11).gamma(2.0, 1.0, 40)
    result = paired_difference(a, a.copy())
    assert result["p_value"] == 1.0
    assert (result["mean_difference"], result["low"], result["high"]) == (0.0, 0.0, 0.0)
    grouped = paired_difference(a, a.copy(), np.repeat(np.arange(8), 5))
    assert grouped["p_value"] == 1.0 and (grouped["low"], grouped["high"]) == (0.0, 0.0)


def test_clear_difference_is_detected():
    rng = np.random.default_rng(12)
    base = rng.gamma(2.0, 1.0, 60)
    a = base + 1.0 + rng.normal(0.0, 0.3, 60)
    b = base + rng.normal(0.0, 0.3, 60)
    result = paired_difference(a, b, n_resamples=999)
    assert result["p_value"] < 1e-3
    assert 0.0 < result["low"] < 1.0 < result["high"] < 2.0
    assert significant(holm([result["p_value"], 0.5])[0])


def test_fewer_than_two_nonzero_differences_give_no_p_value():
    a = np.array([1.0, 2.0, 3.0, 4.0])
    b = np.array([1.0, 2.0, 3.0, 3.5])
    assert paired_difference(a, b, n_resamples=200)["p_value"] is None


# --------------------------------------------------------------------------- input checks
def test_input_errors():
    with pytest.raises(InputError, match="4 and 3"):
        paired_difference([1.0, 2, 3, 4], [1.0, 2, 3])
    with pytest.raises(InputError, match="2 non-finite"):
        paired_difference([1.0, np.nan, 3, np.inf], [1.0, 2, 3, 4])
    with pytest.raises(InputError, match="errors_b has 1 non-finite"):
        paired_difference([1.0, 2, 3], [1.0, np.nan, 3])
    with pytest.raises(InputError, match="groups has 2 labels"):
        bootstrap_mean_interval([1.0, 2, 3], [0, 1])
    with pytest.raises(InputError, match="missing label"):
        bootstrap_mean_interval([1.0, 2, 3], [0, None, 1])
    with pytest.raises(InputError, match="empty"):
        bootstrap_mean_interval([])
    with pytest.raises(InputError, match="one-dimensional"):
        bootstrap_mean_interval(np.ones((3, 2)))
    with pytest.raises(InputError, match="confidence"):
        bootstrap_mean_interval([1.0, 2, 3], confidence=95)
    with pytest.raises(InputError, match="n_resamples"):
        bootstrap_mean_interval([1.0, 2, 3], n_resamples=0)
    with pytest.raises(InputError):
        run_spread([1.0, float("nan")])
    assert issubclass(InputError, ValueError)


# --------------------------------------------------------------------------- Holm
def test_holm_matches_hand_computation_with_none_entries():
    p = [0.01, None, 0.04, 0.03, 0.005, None, 0.5]
    # By hand: m = 5 valid values. Sorted: 0.005, 0.01, 0.03, 0.04, 0.5
    # times (m - rank) = 5, 4, 3, 2, 1:   0.025, 0.04, 0.09, 0.08, 0.5
    # cumulative max:                      0.025, 0.04, 0.09, 0.09, 0.5
    # cap at 1 (nothing to cap); back to input order, None passed through.
    expected = [0.04, None, 0.09, 0.09, 0.025, None, 0.5]
    adjusted = holm(p)
    assert [a is None for a in adjusted] == [e is None for e in expected]
    for got, want in zip(adjusted, expected):
        if want is not None:
            assert got == pytest.approx(want, rel=1e-12)


def test_holm_caps_at_one_keeps_order_and_edge_cases():
    # m = 3: sorted 0.3, 0.4, 0.9 -> 0.9, 0.8, 0.9 -> cummax 0.9, 0.9, 0.9
    assert holm([0.4, 0.9, 0.3]) == pytest.approx([0.9, 0.9, 0.9])
    # m = 2: sorted 0.6, 0.7 -> 1.2, 0.7 -> cummax 1.2, 1.2 -> cap 1.0, 1.0
    assert holm([0.7, 0.6]) == [1.0, 1.0]
    assert holm([0.02]) == [0.02]
    assert holm([]) == [] and holm([None, None]) == [None, None]
    raw = np.random.default_rng(13).uniform(size=20)
    adjusted = np.array(holm(raw))
    order = np.argsort(raw)
    assert np.all(np.diff(adjusted[order]) >= 0) and np.all(adjusted >= raw)
    with pytest.raises(InputError):
        holm([0.1, 1.5])
    with pytest.raises(InputError):
        holm([0.1, float("nan")])


def test_significant():
    assert significant(0.01) and significant(0.05) and not significant(0.051)
    assert not significant(None)
    assert significant(0.009, alpha=0.01)
    with pytest.raises(InputError):
        significant(0.01, alpha=0)


# --------------------------------------------------------------------------- run spread
def test_run_spread():
    spread = run_spread([1.0, 2.0, 4.0])
    assert spread == {"n_runs": 3, "mean": pytest.approx(7 / 3),
                      "std": pytest.approx(np.std([1.0, 2.0, 4.0], ddof=1)),
                      "min": 1.0, "max": 4.0}
    assert run_spread([3.5]) == {"n_runs": 1, "mean": 3.5, "std": None, "min": 3.5,
                                 "max": 3.5}


def test_module_imports_only_numpy_scipy_and_errors():
    tree = ast.parse(Path(verdicts.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module)
    third_party = {name for name in imported
                   if name.split(".")[0] not in {"__future__", "math", "warnings",
                                                 "collections"}}
    assert third_party == {"numpy", "scipy.stats", "hybridforce.errors"}
