"""The study folder format as a contract: what the readers read, the study writes.

Every key the report, the stream and ``predict`` read goes through
:mod:`hybridforce.results.reader`, which accepts only keys declared in
:mod:`hybridforce.results.format`; a real study must write each of them. Folders written
before the format's version 2 still load.
"""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

import hybridforce.report
from hybridforce.data import load_dataset
from hybridforce.results import load_pipeline, load_study_results
from hybridforce.results.format import (
    DATASET_KEYS,
    ENTRY_KEYS,
    INTERPRETABILITY_KEYS,
    SPLIT_KEYS,
    STUDY_KEYS,
)
from hybridforce.study import run_study

#: A real (tiny) study runs first: slow.
pytestmark = pytest.mark.slow

SIM = {"preset": "phantom", "n_pairs": 30, "shape": [16, 16, 16], "seed": 5}
FLOW = {"flow": {"flow_params": {"levels": 2}}}
PIPELINES = [
    {"name": "flow_ridge", "features": [FLOW], "estimator": {"ridge": {"alpha": 1.0}}},
    {"name": "flow_gp", "features": [FLOW], "estimator": "gaussian_process"},
    {"name": "flow_inversion", "features": [FLOW, {"inversion": {"flow_params":
                                                                 {"levels": 2}}}],
     "estimator": "ridge"},
    {"name": "siamcnn", "cnn": {"architecture": "siamcnn", "width": 4, "max_epochs": 1,
                                "batch_size": 8, "mixed_precision": False}},
]


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("contract")
    doc = {"name": "contract", "dataset": {"simulate": SIM, "cache_dir": str(tmp / "cache")},
           "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 0},
           "pipelines": PIPELINES, "metrics": {"latency_pairs": 2},
           "executor": {"kind": "local", "workers": 1}, "report": {"enabled": True}}
    path = tmp / "contract.yaml"
    path.write_text(yaml.safe_dump(doc))
    return run_study(path, out=tmp / "out")


def test_every_declared_key_is_written_by_a_study(study_dir):
    doc = json.loads((study_dir / "results.json").read_text())
    for section, declared in (("study", STUDY_KEYS), ("dataset", DATASET_KEYS),
                              ("split", SPLIT_KEYS)):
        assert set(doc[section]) == set(declared), section
    written = set().union(*(entry.keys() for entry in doc["pipelines"]))
    assert written == set(ENTRY_KEYS)
    interpretability = set().union(*(entry["interpretability"].keys()
                                     for entry in doc["pipelines"]))
    assert interpretability == set(INTERPRETABILITY_KEYS)


def test_ridge_writes_standardised_coefficients_and_the_report_ranks_by_them(study_dir):
    study = load_study_results(study_dir)
    run = next(r for r in study.runs if r.name == "flow_ridge")
    pipe = load_pipeline(study_dir, "flow_ridge")
    np.testing.assert_allclose(run.interpretability.get("linear_coef_standardized"),
                               pipe.estimator.standardized_coef_)
    np.testing.assert_allclose(run.interpretability.get("linear_coef"), pipe.estimator.coef_)
    from hybridforce.report.pages import interpretability_pages

    labels = [ax.get_xlabel() for fig in interpretability_pages(study) for ax in fig.axes]
    assert "coefficient (N per standard deviation of the feature)" in labels
    assert "coefficient (N per unit of the feature)" not in labels


def test_readers_refuse_keys_the_format_does_not_declare(study_dir):
    study = load_study_results(study_dir)
    with pytest.raises(KeyError, match="not a key of a pipeline entry"):
        study.runs[0].get("linear_coefficients")
    with pytest.raises(KeyError, match="not a key of an interpretability block"):
        study.runs[0].interpretability.get("coef")
    with pytest.raises(KeyError, match="not a key of the dataset section"):
        study.dataset.get("forces")


def test_the_report_reads_study_folders_only_through_the_reader():
    folder = Path(hybridforce.report.__file__).parent
    for path in folder.glob("*.py"):
        text = path.read_text()
        assert not re.search(r"\.entry\b|\bstudy\.results\b|json\.load", text), path.name


def _as_version_1(study_dir: Path) -> None:
    """Rewrite a study folder as the first format wrote it (no target, no contracts)."""
    path = study_dir / "results.json"
    doc = json.loads(path.read_text())
    doc["schema_version"] = 1
    del doc["target"]
    for entry in doc["pipelines"]:
        entry["interpretability"].pop("linear_coef_standardized", None)
    path.write_text(json.dumps(doc))
    for pipeline_json in study_dir.glob("models/*/pipeline.json"):
        model = json.loads(pipeline_json.read_text())
        spacing = model.pop("contract")["spacing_mm"]
        model["schema_version"] = 1
        for stage in model["features"]:
            stage["params"]["spacing_mm"] = spacing
        pipeline_json.write_text(json.dumps(model))


def test_folders_of_the_first_format_still_load_and_predict_alike(study_dir, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(study_dir, old)
    _as_version_1(old)
    study = load_study_results(old)
    assert study.schema_version == 1 and study.target.name == "force"
    ds = load_dataset(study.dataset.get("path"))
    pairs = ds.pairs(np.arange(4))
    for name in ("flow_gp", "siamcnn"):
        new_pipe, old_pipe = load_pipeline(study_dir, name), load_pipeline(old, name)
        assert old_pipe.contract == new_pipe.contract
        np.testing.assert_allclose(old_pipe.predict(pairs), new_pipe.predict(pairs))
    hybridforce.report.build_report(old)
    assert (old / "report.pdf").stat().st_size > 0
