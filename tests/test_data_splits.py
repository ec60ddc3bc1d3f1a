"""Splits: disjoint, covering, seeded; whole groups on one side; bad ratios rejected."""

import numpy as np
import pytest

from hybridforce.data.splits import group_split, random_split
from hybridforce.errors import InputError


def _check_partition(parts, n):
    joined = np.concatenate(parts)
    assert all(p.dtype == np.int64 for p in parts)
    assert all(np.all(np.diff(p) > 0) for p in parts)             # sorted, no repeats
    np.testing.assert_array_equal(np.sort(joined), np.arange(n))   # disjoint and covering


@pytest.mark.parametrize("n, ratios, sizes", [
    (100, (0.8, 0.1, 0.1), (80, 10, 10)),
    (7, (0.8, 0.1, 0.1), (5, 1, 1)),        # small n: every non-empty side gets a sample
    (10, (0.7, 0.3), (7, 0, 3)),            # (train, test)
    (3, (0.5, 0.25, 0.25), (1, 1, 1)),
])
def test_random_split_sizes_follow_the_ratios(n, ratios, sizes):
    parts = random_split(n, ratios, seed=1)
    _check_partition(parts, n)
    assert tuple(len(p) for p in parts) == sizes


def test_random_split_is_seeded():
    a, b = random_split(50, seed=3), random_split(50, seed=3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    c = random_split(50, seed=4)
    assert not np.array_equal(a[2], c[2])


@pytest.mark.parametrize("ratios, message", [
    ((0.8, 0.3, 0.1), "sum to 1"),
    ((1.1, -0.1, 0.0), "non-negative"),
    ((0.0, 0.5, 0.5), "no training"),
    ((0.5, 0.2, 0.2, 0.1), r"\(train, val, test\)"),
    (("a", 0.5, 0.5), "numbers"),
])
def test_bad_ratios_are_input_errors(ratios, message):
    with pytest.raises(InputError, match=message):
        random_split(10, ratios)
    with pytest.raises(InputError, match=message):
        group_split(np.arange(10), ratios)


def test_group_split_keeps_every_group_on_one_side():
    rng = np.random.default_rng(0)
    subjects = rng.integers(0, 17, 400)                    # 17 subjects, uneven sizes
    parts = group_split(subjects, (0.8, 0.1, 0.1), seed=5)
    _check_partition(parts, 400)
    sides = [set(subjects[p].tolist()) for p in parts]
    assert not (sides[0] & sides[1] or sides[0] & sides[2] or sides[1] & sides[2])
    assert [len(s) for s in sides] == [13, 2, 2]           # largest remainder of 13.6, 1.7, 1.7
    again = group_split(subjects, (0.8, 0.1, 0.1), seed=5)
    assert all(np.array_equal(x, y) for x, y in zip(parts, again))


def test_group_split_with_named_test_subject():
    groups = np.repeat(np.arange(5), 4)
    train, val, test = group_split(groups, (0.75, 0.25, 0.0), test_groups=[3])
    np.testing.assert_array_equal(np.unique(groups[test]), [3])
    assert len(np.unique(groups[train])) == 3 and len(np.unique(groups[val])) == 1
    with pytest.raises(InputError, match=r"\[9\] do not occur"):
        group_split(groups, test_groups=[9])


def test_group_split_needs_a_group_per_side():
    with pytest.raises(InputError, match="cannot split 2 groups"):
        group_split([0, 0, 1, 1], (0.8, 0.1, 0.1))


def test_a_split_by_time_trains_on_the_earliest_and_tests_on_the_latest():
    from hybridforce.data.splits import time_split

    times = np.array([5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 4.0, 6.0, 0.0])
    train, val, test = time_split(times, (0.6, 0.2, 0.2))
    assert sorted(times[train]) == [0, 1, 2, 3, 4, 5]
    assert sorted(times[val]) == [6, 7] and sorted(times[test]) == [8, 9]
    assert np.array_equal(np.sort(np.concatenate([train, val, test])), np.arange(10))
    with pytest.raises(InputError, match="1 of 3 are unknown"):
        time_split([0.0, np.nan, 2.0], (0.6, 0.2, 0.2))
