"""Training made visible: data-efficiency runs on nested subsets, CNN convergence flagged."""

import json

import numpy as np
import pytest
import yaml
from pypdf import PdfReader

from hybridforce.report.training_pages import data_efficiency_page, learning_curves_page
from hybridforce.results import format_results, load_pipeline, load_study_results
from hybridforce.results.table import results_table
from hybridforce.study import run_study

pytestmark = pytest.mark.slow

FLOW = {"flow": {"flow_params": {"levels": 2}}}
CNN = {"width": 4, "batch_size": 4, "learning_rate": 1e-3, "precision": "float32"}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("training")
    doc = {"name": "training",
           "dataset": {"simulate": {"preset": "phantom", "n_pairs": 40, "shape": [16, 16, 16],
                                    "seed": 4}, "cache_dir": str(tmp / "cache")},
           "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 0},
           "train_sizes": [6, 12, "all", 1000],
           "pipelines": [
               {"name": "flow_ridge", "features": [FLOW], "estimator": "ridge"},
               {"name": "cnn_budget", "cnn": {"architecture": "diffcnn_minus", **CNN,
                                              "max_epochs": 500, "max_train_time_s": 1.0}},
               {"name": "cnn_capped", "cnn": {"architecture": "diffcnn_minus", **CNN,
                                              "max_epochs": 1}}],
           "executor": {"kind": "local", "workers": 1}, "report": {"enabled": True}}
    path = tmp / "training.yaml"
    path.write_text(yaml.safe_dump(doc))
    return run_study(path, out=tmp / "out")


def test_one_run_per_training_size_on_nested_subsets(study):
    doc = json.loads((study / "results.json").read_text())
    n_train = doc["split"]["n_train"]
    runs = {e["run"]: e for e in doc["pipelines"]}
    for name in ("flow_ridge", "cnn_budget", "cnn_capped"):
        assert {r: runs[r]["train_size"] for r in runs if runs[r]["name"] == name} == {
            name: n_train, f"{name}.n6": 6, f"{name}.n12": 12}
    # nested: the 6 training pairs are among the 12, which are among all of them
    train = {}
    for run in ("flow_ridge.n6", "flow_ridge.n12", "flow_ridge"):
        with np.load(study / runs[run]["predictions"]) as z:
            train[run] = set(z["index"][z["split"] == 0].tolist())
            test = set(z["index"][z["split"] == 2].tolist())
        assert len(test) == doc["split"]["n_test"]          # the same test set for all
    assert train["flow_ridge.n6"] < train["flow_ridge.n12"] < train["flow_ridge"]
    # the whole-split runs are the study's pipelines; the subsets are not aggregated in
    results = load_study_results(study)
    assert {name: len(r) for name, r in results.groups().items()} == {
        "flow_ridge": 1, "cnn_budget": 1, "cnn_capped": 1}
    assert load_pipeline(study, "flow_ridge").name == "flow_ridge"


def test_the_data_efficiency_page_draws_every_size(study):
    figures = data_efficiency_page(load_study_results(study))
    assert len(figures) == 1
    ax_error, ax_time = figures[0].axes
    lines = {line.get_label(): line.get_xdata() for line in ax_error.get_lines()}
    n_train = json.loads((study / "results.json").read_text())["split"]["n_train"]
    assert set(lines) == {"flow_ridge", "cnn_budget", "cnn_capped"}
    for x in lines.values():
        np.testing.assert_array_equal(x, [6, 12, n_train])
    assert len(ax_time.get_lines()) == 3


def test_a_cnn_stopped_by_its_budget_or_cap_is_flagged_not_converged(study):
    results = load_study_results(study)
    run = {r.run: r for r in results.runs}
    assert run["cnn_budget"].get("stopped_by") == "budget"
    assert run["cnn_capped"].get("stopped_by") == "max_epochs"
    assert run["flow_ridge"].converged is None and run["cnn_budget"].converged is False
    kinds = {row[0]: row[1] for row in results_table(results).rows}
    assert kinds["cnn_budget"] == "cnn, not converged (budget)"
    assert kinds["cnn_capped"] == "cnn, not converged (max epochs)"
    assert kinds["flow_ridge"] == "hybrid"
    assert "not converged: a CNN stopped by its time budget" in format_results(results)
    history = run["cnn_capped"].get("history")
    assert [h["epoch"] for h in history] == [1]
    assert set(history[0]) >= {"train_loss", "val_loss", "lr"}
    titles = [ax.get_title(loc="left") for fig in learning_curves_page(results)
              for ax in fig.axes if ax.get_title(loc="left")]
    assert any(t.startswith("cnn_budget: NOT CONVERGED (budget") for t in titles)
    text = "\n".join(page.extract_text() for page in PdfReader(study / "report.pdf").pages)
    assert "CNN training: loss per epoch" in text and "Data efficiency" in text
    assert "not converged" in text
