"""Train / validation / test splits of a dataset's samples.

``random_split`` draws samples independently; ``group_split`` keeps every group (a subject,
a sequence, a reference volume) on one side, so the test set holds only unseen groups, as in
the founding paper's porcine protocol (one unseen subject in test); ``time_split`` trains on
the earliest acquisitions and tests on the latest, as a fitted model meets later
acquisitions of the same set-up (slow drift included).

All return ``(train_idx, val_idx, test_idx)``: sorted ``int64`` arrays that are disjoint and
together cover ``range(n)``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from hybridforce.errors import InputError

__all__ = ["random_split", "group_split", "time_split", "check_ratios"]

logger = logging.getLogger(__name__)


def check_ratios(ratios) -> np.ndarray:
    """Validate split ratios and return them as ``(train, val, test)``.

    Parameters
    ----------
    ratios : sequence of 2 or 3 float
        ``(train, test)`` or ``(train, val, test)``; non-negative, summing to 1, train > 0.

    Returns
    -------
    ndarray of shape (3,), float64

    Raises
    ------
    InputError
        Wrong length, a negative or non-finite value, a sum other than 1 or no training part.
    """
    try:
        r = np.asarray(ratios, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"split ratios must be numbers, got {ratios!r}") from None
    if r.size == 2:
        r = np.array([r[0], 0.0, r[1]])
    if r.size != 3:
        raise InputError(f"split ratios must be (train, val, test) or (train, test), "
                         f"got {list(np.atleast_1d(ratios))}")
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise InputError(f"split ratios must be non-negative, got {r.tolist()}")
    if abs(r.sum() - 1.0) > 1e-6:
        raise InputError(f"split ratios must sum to 1, got {r.tolist()} (sum {r.sum():g})")
    if r[0] == 0:
        raise InputError(f"split ratios leave no training data: {r.tolist()}")
    return r


def _allocate(n: int, ratios: np.ndarray, what: str) -> np.ndarray:
    """Split ``n`` items into counts proportional to ``ratios`` (largest remainder).

    Every part with a positive ratio gets at least one item.
    """
    wanted = int(np.count_nonzero(ratios))
    if n < wanted:
        raise InputError(f"cannot split {n} {what} into {wanted} non-empty parts "
                         f"(ratios {ratios.tolist()})")
    exact = ratios * n
    counts = np.floor(exact).astype(np.int64)
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[: n - counts.sum()]] += 1
    for k in np.flatnonzero((counts == 0) & (ratios > 0)):
        donor = int(np.argmax(counts))
        counts[donor] -= 1
        counts[k] += 1
    return counts


def random_split(n: int, ratios: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0):
    """Split ``range(n)`` at random.

    Parameters
    ----------
    n : int
        Number of samples.
    ratios : sequence of float
        ``(train, val, test)`` fractions (or ``(train, test)``), summing to 1.
    seed : int
        Seed of the permutation; the same seed gives the same split.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        Sorted, disjoint, covering ``range(n)``.
    """
    n = int(n)
    if n < 1:
        raise InputError(f"cannot split {n} samples")
    r = check_ratios(ratios)
    counts = _allocate(n, r, "samples")
    perm = np.random.default_rng(seed).permutation(n)
    bounds = np.cumsum(counts)[:-1]
    return tuple(np.sort(part).astype(np.int64) for part in np.split(perm, bounds))


def time_split(times_s, ratios: Sequence[float] = (0.8, 0.1, 0.1)):
    """Split samples by acquisition time: the earliest to train, then val, the latest to test.

    Parameters
    ----------
    times_s : array-like of shape (n,)
        Acquisition time of each sample (s); finite.
    ratios : sequence of float
        ``(train, val, test)`` fractions (or ``(train, test)``), summing to 1.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        Sorted, disjoint, covering ``range(n)``; every training time is at or before every
        validation time, and those before every test time (ties keep the sample order).

    Raises
    ------
    InputError
        No samples, or a time that is not finite (an importer that did not know it).
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if t.size < 1:
        raise InputError("cannot split 0 samples")
    if not np.all(np.isfinite(t)):
        raise InputError(f"a split by time needs the acquisition time of every sample; "
                         f"{int(np.count_nonzero(~np.isfinite(t)))} of {t.size} are unknown")
    counts = _allocate(t.size, check_ratios(ratios), "samples")
    order = np.argsort(t, kind="stable")
    return tuple(np.sort(part).astype(np.int64)
                 for part in np.split(order, np.cumsum(counts)[:-1]))


def group_split(groups, ratios: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0, *,
                test_groups=None):
    """Split samples so that each group lies on one side only.

    Groups are shuffled with ``seed`` and dealt out whole: the number of groups on each
    side follows ``ratios`` (largest remainder, at least one group per non-empty side), so
    sample fractions follow the ratios only as closely as group sizes allow.

    Parameters
    ----------
    groups : array-like of shape (n,)
        Group label of each sample (``ds.subjects``, ``ds.sequences``,
        ``ds.reference_index``).
    ratios : sequence of float
        ``(train, val, test)`` fractions of the *groups* (or ``(train, test)``).
    seed : int
        Seed of the group shuffle.
    test_groups : sequence, optional
        Put exactly these groups in test (e.g. one held-out subject); the others are
        split between train and val by the renormalised ``ratios[:2]``.

    Returns
    -------
    train_idx, val_idx, test_idx : ndarray of int64
        Sorted, disjoint, covering ``range(n)``; no group appears in two of them.
    """
    groups = np.asarray(groups)
    if groups.ndim != 1 or groups.size == 0:
        raise InputError(f"groups must be a non-empty 1-D array, got shape {groups.shape}")
    r = check_ratios(ratios)
    labels, inverse = np.unique(groups, return_inverse=True)
    rng = np.random.default_rng(seed)
    side = np.empty(len(labels), dtype=np.int64)
    if test_groups is not None:
        test_groups = np.atleast_1d(np.asarray(test_groups))
        unknown = np.setdiff1d(test_groups, labels)
        if unknown.size:
            raise InputError(f"test groups {unknown.tolist()} do not occur (groups: "
                             f"{labels.tolist()})")
        is_test = np.isin(labels, test_groups)
        rest = np.flatnonzero(~is_test)
        if rest.size == 0:
            raise InputError("test_groups leave no group for training")
        side[is_test] = 2
        tv = np.array([r[0], r[1], 0.0]) / (r[0] + r[1])
        counts = _allocate(rest.size, tv, "groups")
        side[rng.permutation(rest)] = np.repeat(np.arange(3), counts)
    else:
        counts = _allocate(len(labels), r, "groups")
        side[rng.permutation(len(labels))] = np.repeat(np.arange(3), counts)
    sample_side = side[inverse]
    logger.debug("group split: %s groups per side", np.bincount(side, minlength=3).tolist())
    return tuple(np.flatnonzero(sample_side == k).astype(np.int64) for k in range(3))
