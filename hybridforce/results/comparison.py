"""Which differences between pipelines are real: the verdicts of a study, and of two studies.

Every pipeline is scored on the same test samples by its per-sample error (for force the
per-sample MAE over Fx, Fy, Fz in mN; for a pose, the translation error in µm and the
rotation error in degrees, each an error group of the target). For each error group:

- every pipeline's mean test error gets a 95 % bootstrap interval over the test samples
  (:func:`hybridforce.verdicts.bootstrap_mean_interval`), resampling whole subjects,
  sequences or references when the split dealt them out whole (their samples share errors);
- the best pipeline is the one with the lowest mean error; every other is compared with it
  on the same samples: the mean difference with its bootstrap interval and a paired
  Wilcoxon signed-rank p-value (:func:`~hybridforce.verdicts.paired_difference`), the
  p-values Holm-corrected across the pipelines (:func:`~hybridforce.verdicts.holm`);
- a pipeline is *tied with the best* when its corrected p-value is not below ``alpha``
  (0.05): the data cannot tell the two apart, and a report must not crown either;
- with several runs (``runs: N``, other seeds) a pipeline's per-sample error is its mean
  over the runs, and the spread of the runs' test MAE is given beside
  (:func:`~hybridforce.verdicts.run_spread`).

Pipelines smoothed on sequences take part twice, raw and ``"<name> (smoothed)"``. Runs on
subsets of the training split (``train_sizes``) do not take part.

:func:`compare_studies` does the same for the pipelines of two finished studies on the test
samples they share, after checking that they are the same samples of the same data set
(its fingerprint, the sample indices and their true values).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridforce.errors import InputError
from hybridforce.metrics import per_sample_mae
from hybridforce.results.format import SPLIT_CODES
from hybridforce.results.reader import StudyResults
from hybridforce.targets import Target
from hybridforce.verdicts import bootstrap_mean_interval, holm, paired_difference, run_spread

__all__ = ["CONFIDENCE", "ALPHA", "N_RESAMPLES", "Candidate", "candidates", "compare",
           "study_verdicts", "compare_studies", "compare_study_folders", "tied_with_best",
           "GROUP_LABELS"]

#: Split kind -> the data set's array of the units it deals out whole.
GROUP_LABELS = {"subject": "subjects", "sequence": "sequences", "reference": "reference_index"}

#: Confidence of every interval.
CONFIDENCE = 0.95
#: Level of the Holm-corrected paired tests.
ALPHA = 0.05
#: Bootstrap resamples of every interval.
N_RESAMPLES = 2000


@dataclass
class Candidate:
    """One pipeline's test errors: sample indices, true values and estimates per run."""

    name: str
    kind: str
    index: np.ndarray                # (n,) sample indices, sorted
    y_true: np.ndarray               # (n, m) storage units
    y_pred: list[np.ndarray]         # per run, (n, m)

    def errors(self, target: Target, group: int) -> np.ndarray:
        """Per-sample error of the group, mean over the runs: (n,) in its report unit."""
        return np.mean([per_sample_mae(self.y_true, y, target, group) for y in self.y_pred],
                       axis=0)

    def run_maes(self, target: Target, group: int) -> list[float]:
        return [float(per_sample_mae(self.y_true, y, target, group).mean())
                for y in self.y_pred]

    def restricted(self, index: np.ndarray) -> Candidate:
        """The candidate on the samples ``index`` (a subset of its own)."""
        rows = np.searchsorted(self.index, index)
        return Candidate(self.name, self.kind, index, self.y_true[rows],
                         [y[rows] for y in self.y_pred])


def _test_rows(arrays: dict, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    if key not in arrays:
        return None
    mask = (arrays["split"] == SPLIT_CODES["test"]) & np.isfinite(arrays[key]).all(1)
    if not mask.any():
        return None
    order = np.argsort(arrays["index"][mask], kind="stable")
    return (arrays["index"][mask][order].astype(np.int64), arrays["y_true"][mask][order],
            arrays[key][mask][order])


def candidates(study: StudyResults, *, prefix: str = "") -> list[Candidate]:
    """The pipelines of ``study`` with test predictions (raw, and smoothed where any)."""
    out = []
    for name, runs in study.groups().items():
        runs = [r for r in runs if r.done and not r.subset and r.predictions is not None]
        for key, label in (("y_pred", name), ("y_smooth", f"{name} (smoothed)")):
            rows = [_test_rows(r.predictions, key) for r in runs]
            rows = [r for r in rows if r is not None]
            if not rows:
                continue
            common = rows[0][0]
            for index, _, _ in rows[1:]:
                common = np.intersect1d(common, index)
            if common.size == 0:
                continue
            picks = [np.searchsorted(index, common) for index, _, _ in rows]
            out.append(Candidate(prefix + label, runs[0].kind, common,
                                 rows[0][1][picks[0]],
                                 [pred[p] for (_, _, pred), p in zip(rows, picks)]))
    return out


def _group_labels(groups, index: np.ndarray):
    if groups is None:
        return None
    labels = np.asarray(groups)[index]
    return labels if np.unique(labels).size > 1 else None


def compare(cands: list[Candidate], target: Target, *, groups=None, resampling: str =
            "samples", confidence: float = CONFIDENCE, alpha: float = ALPHA,
            n_resamples: int = N_RESAMPLES, seed: int = 0) -> dict:
    """The verdicts (module docstring) of ``cands`` on the test samples they all share.

    Parameters
    ----------
    cands : list of Candidate
    target : Target
    groups : ndarray of shape (n_samples,), optional
        Group label of every sample of the data set (subject, sequence or reference id);
        whole groups are resampled. None: samples are resampled.
    resampling : str
        What ``groups`` are, for the record (``"subject"``, ...).

    Returns
    -------
    dict
        JSON-ready: ``confidence``, ``alpha``, ``correction``, ``n_resamples``,
        ``resampling``, ``n_samples``, ``n_groups`` and ``groups``, one block per error
        group of the target: ``{name, unit, best, pipelines: [...]}``, pipelines best first,
        each ``{name, kind, n_runs, mae: {mean, low, high, method}, runs, vs_best:
        {mean_difference, low, high, p_value, p_holm, test} or None, tied_with_best}``.
    """
    if not cands:
        return {"confidence": confidence, "alpha": alpha, "correction": "holm",
                "n_resamples": n_resamples, "resampling": resampling, "n_samples": 0,
                "n_groups": None, "groups": []}
    common = cands[0].index
    for c in cands[1:]:
        common = np.intersect1d(common, c.index)
    if common.size == 0:
        raise InputError("the pipelines share no test sample; nothing to compare")
    cands = [c.restricted(common) for c in cands]
    labels = _group_labels(groups, common)
    blocks = []
    for g, group in enumerate(target.groups):
        errors = {c.name: c.errors(target, g) for c in cands}
        ranked = sorted(cands, key=lambda c: float(errors[c.name].mean()))
        best = ranked[0]
        rows, p_values = [], []
        for c in ranked:
            row = {"name": c.name, "kind": c.kind, "n_runs": len(c.y_pred),
                   "mae": bootstrap_mean_interval(errors[c.name], labels, confidence=confidence,
                                                  n_resamples=n_resamples, seed=seed),
                   "runs": run_spread(c.run_maes(target, g)) if len(c.y_pred) > 1 else None,
                   "vs_best": None}
            if c is not best:
                row["vs_best"] = paired_difference(errors[c.name], errors[best.name], labels,
                                                   confidence=confidence,
                                                   n_resamples=n_resamples, seed=seed)
                p_values.append(row["vs_best"]["p_value"])
            rows.append(row)
        for row, p in zip(rows[1:], holm(p_values)):
            row["vs_best"]["p_holm"] = p
        for row in rows:
            row["tied_with_best"] = row["vs_best"] is None or not (
                row["vs_best"]["p_holm"] is not None and row["vs_best"]["p_holm"] < alpha)
        blocks.append({"name": group.name, "unit": group.report_unit, "best": best.name,
                       "pipelines": rows})
    return {"confidence": confidence, "alpha": alpha, "correction": "holm",
            "n_resamples": n_resamples, "resampling": resampling if labels is not None
            else "samples", "n_samples": int(common.size),
            "n_groups": None if labels is None else int(np.unique(labels).size),
            "groups": blocks}


def study_verdicts(study: StudyResults, *, groups=None, resampling: str = "samples",
                   **options) -> dict:
    """:func:`compare` of every pipeline of ``study`` (``groups`` as there)."""
    return compare(candidates(study), study.target, groups=groups, resampling=resampling,
                   **options)


def tied_with_best(verdicts: dict | None, group: int = 0) -> set[str] | None:
    """Names of the pipelines the paired test cannot tell from the best (the best
    included), or None when the study recorded no verdicts."""
    if not verdicts or len(verdicts.get("groups") or []) <= group:
        return None
    return {row["name"] for row in verdicts["groups"][group]["pipelines"]
            if row.get("tied_with_best")}


def compare_studies(a: StudyResults, b: StudyResults, *, groups=None,
                    resampling: str = "samples", **options) -> dict:
    """:func:`compare` of the pipelines of two studies on their shared test samples.

    Pipelines are named ``"<study>:<pipeline>"``. Raises :class:`InputError` unless both
    studies ran on the same data set (fingerprint), with the same target, and their shared
    test samples carry the same true values.
    """
    if a.target.name != b.target.name:
        raise InputError(f"{a.study_dir} estimates {a.target.name}, {b.study_dir} "
                         f"{b.target.name}: nothing to compare")
    fa, fb = a.dataset.get("fingerprint"), b.dataset.get("fingerprint")
    if not fa or fa != fb:
        raise InputError(f"{a.study_dir} and {b.study_dir} ran on different data sets "
                         f"(fingerprints {fa!r} and {fb!r}); a comparison needs the same "
                         "samples")
    names = [a.name, b.name]
    if names[0] == names[1]:                  # one study run twice: name them by folder
        names = [a.study_dir.name, b.study_dir.name]
        if names[0] == names[1]:
            names = [f"{a.name}(A)", f"{b.name}(B)"]
    cands = candidates(a, prefix=f"{names[0]}:") + candidates(b, prefix=f"{names[1]}:")
    if not cands:
        raise InputError("neither study has test predictions to compare")
    common = cands[0].index
    for c in cands[1:]:
        common = np.intersect1d(common, c.index)
    if common.size == 0:
        raise InputError(f"{a.study_dir} and {b.study_dir} share no test sample (their "
                         "splits differ); nothing to compare on the same samples")
    truths = [c.restricted(common).y_true for c in cands]
    if any(not np.allclose(t, truths[0], rtol=0, atol=1e-12) for t in truths[1:]):
        raise InputError(f"{a.study_dir} and {b.study_dir}: the shared test samples have "
                         "different true values; not the same samples")
    out = compare(cands, a.target, groups=groups, resampling=resampling, **options)
    out["studies"] = [str(a.study_dir), str(b.study_dir)]
    out["n_test"] = [int(a.split.get("n_test") or 0), int(b.split.get("n_test") or 0)]
    return out


def _shared_groups(a: StudyResults, b: StudyResults):
    """Group labels for two studies split the same grouped way, read from their data set
    file when it is still where the results say (else samples are resampled alone)."""
    kind = a.split.get("kind")
    if kind != b.split.get("kind") or kind not in GROUP_LABELS:
        return None, "samples"
    path = a.dataset.get("path")
    if not path or not __import__("os").path.isfile(path):
        return None, "samples"
    from hybridforce.data import load_dataset

    ds = load_dataset(path)
    try:
        if ds.fingerprint != a.dataset.get("fingerprint"):
            return None, "samples"
        return np.asarray(getattr(ds, GROUP_LABELS[kind])), kind
    finally:
        ds.close()


def compare_study_folders(a_dir, b_dir, **options) -> dict:
    """:func:`compare_studies` of two study folders, resampling whole groups when both
    split their (shared) data set by the same kind of group."""
    from hybridforce.results.reader import load_study_results

    a, b = load_study_results(a_dir), load_study_results(b_dir)
    groups, resampling = _shared_groups(a, b)
    return compare_studies(a, b, groups=groups, resampling=resampling, **options)
