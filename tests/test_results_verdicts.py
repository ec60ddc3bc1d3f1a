"""The verdicts of a study: intervals, paired differences with the best, honest best marks,
the report's differences page, and the comparison of two study folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.report.verdict_page import verdict_page
from hybridforce.results import load_study_results, results_table
from hybridforce.results.comparison import compare_studies, study_verdicts, tied_with_best
from hybridforce.verdicts import bootstrap_mean_interval, holm, paired_difference


def _folder(root, errors_mN: dict, *, fingerprint="f0", test=None, truth_shift=0.0,
            name="v"):
    """A study folder whose pipelines make the given per-sample force errors (mN, along
    Fx) on the test samples ``test``."""
    n = len(next(iter(errors_mN.values())))
    test = np.arange(100, 100 + n) if test is None else np.asarray(test)
    # the true force of a sample is a function of its index: the same sample, the same truth
    y_true = 0.05 * np.sin(np.outer(test, [1.0, 2.0, 3.0])) + truth_shift
    (root / "predictions").mkdir(parents=True)
    entries = []
    for pipeline, errors in errors_mN.items():
        y_pred = y_true.copy()
        y_pred[:, 0] += 3e-3 * np.asarray(errors)          # per-sample MAE = errors / 1
        np.savez(root / "predictions" / f"{pipeline}.npz", index=test,
                 split=np.full(n, 2), y_true=y_true, y_pred=y_pred)
        mae = float(np.mean(np.abs(y_pred - y_true)) * 1e3)
        entries.append({"name": pipeline, "run": pipeline, "kind": "hybrid",
                        "status": "done", "predictions": f"predictions/{pipeline}.npz",
                        "metrics": {"test": {"mae_mN": mae, "acc": 0.9, "rmae": 0.1,
                                             "r2": 0.9}}})
    doc = {"schema": "hybridforce.results", "schema_version": 3,
           "study": {"name": name}, "dataset": {"fingerprint": fingerprint},
           "split": {"kind": "random", "n_test": n}, "pipelines": entries}
    (root / "results.json").write_text(json.dumps(doc))
    return root


def _with_verdicts(root):
    study = load_study_results(root)
    doc = json.loads((root / "results.json").read_text())
    doc["verdicts"] = study_verdicts(study, n_resamples=999)
    (root / "results.json").write_text(json.dumps(doc))
    return load_study_results(root)


def test_a_tie_is_marked_as_a_tie_and_a_resolved_difference_is_not(tmp_path):
    rng = np.random.default_rng(3)
    base = rng.gamma(2.0, 2.0, 60)
    study = _with_verdicts(_folder(tmp_path, {
        "a": base, "b": base + rng.normal(0.0, 0.5, 60),      # a tie
        "c": base + 3.0 + rng.normal(0.0, 0.5, 60)}))          # clearly worse
    block = study.verdicts["groups"][0]
    rows = {r["name"]: r for r in block["pipelines"]}
    best = block["best"]
    assert best in {"a", "b"} and rows[best]["vs_best"] is None
    assert rows["c"]["tied_with_best"] is False and rows["c"]["vs_best"]["p_holm"] < 1e-3
    assert tied_with_best(study.verdicts) == {"a", "b"}
    # the numbers are the statistics module's own, on the per-sample errors
    assert rows["a"]["mae"] == bootstrap_mean_interval(_errors(tmp_path, "a"),
                                                       n_resamples=999)
    assert np.isclose(rows["c"]["mae"]["mean"], _errors(tmp_path, "c").mean())

    table = results_table(study)
    names = [row[0] for row in table.rows]
    mae_column = table.header.index("Test MAE (mN)")
    bold = {names[r] for r, c in table.best if c == mae_column}
    assert bold == {"a", "b"}
    assert "95 % CI" in table.header
    assert table.rows[names.index("c")][mae_column + 2].endswith("p<0.001")
    assert len(verdict_page(study)) == 1


def _errors(root, name):
    with np.load(root / "predictions" / f"{name}.npz") as z:
        return np.abs(z["y_pred"] - z["y_true"]).mean(axis=1) * 1e3


def test_holm_is_applied_across_the_pipelines(tmp_path):
    rng = np.random.default_rng(4)
    base = rng.gamma(2.0, 2.0, 40)
    shifts = {"p0": 0.0, "p1": 0.4, "p2": 0.8, "p3": 2.0}
    study = _with_verdicts(_folder(tmp_path, {k: base + s + rng.normal(0, 1.0, 40)
                                              for k, s in shifts.items()}))
    rows = study.verdicts["groups"][0]["pipelines"]
    best = rows[0]["name"]
    raw = [paired_difference(_errors(tmp_path, r["name"]), _errors(tmp_path, best),
                             n_resamples=999)["p_value"] for r in rows[1:]]
    assert [r["vs_best"]["p_value"] for r in rows[1:]] == pytest.approx(raw)
    assert [r["vs_best"]["p_holm"] for r in rows[1:]] == pytest.approx(holm(raw))


def test_two_studies_are_compared_on_the_samples_they_share(tmp_path):
    rng = np.random.default_rng(5)
    base = rng.gamma(2.0, 2.0, 50)
    a = load_study_results(_folder(tmp_path / "a", {"x": base}, name="a"))
    b = load_study_results(_folder(tmp_path / "b", {"y": base[10:] + 2.0},
                                   test=np.arange(110, 150), name="b"))
    out = compare_studies(a, b, n_resamples=999)
    assert out["n_samples"] == 40 and out["n_test"] == [50, 40]
    rows = {r["name"]: r for r in out["groups"][0]["pipelines"]}
    assert set(rows) == {"a:x", "b:y"} and rows["b:y"]["tied_with_best"] is False

    other = load_study_results(_folder(tmp_path / "c", {"x": base}, fingerprint="f1"))
    with pytest.raises(InputError, match="ran on different data sets"):
        compare_studies(a, other)
    apart = load_study_results(_folder(tmp_path / "d", {"x": base},
                                       test=np.arange(500, 550)))
    with pytest.raises(InputError, match="share no test sample"):
        compare_studies(a, apart)
    shifted = load_study_results(_folder(tmp_path / "e", {"x": base}, truth_shift=1.0))
    with pytest.raises(InputError, match="different true values"):
        compare_studies(a, shifted)


def test_a_p_value_near_the_level_shows_which_side_it_is_on():
    from hybridforce.results.table import format_p

    assert format_p(0.0547) == "p=0.055" and format_p(0.0449) == "p=0.045"   # not both 0.05
    assert format_p(0.23) == "p=0.23" and format_p(0.0004) == "p<0.001"
    assert format_p(None) == "p=–" and format_p(0.23, named=False) == "0.23"
