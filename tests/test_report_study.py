"""A report built by a real (tiny) study run: simulated data, optical flow, ridge and GP."""

import json

import pypdf
import pytest

from hybridforce.study import run_study

STUDY = """\
name: tiny_report
description: A tiny simulated study whose report is read back.
dataset:
  simulate: {{preset: phantom, n_pairs: 12, shape: [16, 16, 16], seed: 0}}
  cache_dir: {cache}
split: {{kind: random, ratios: [0.5, 0.25, 0.25], seed: 0}}
pipelines:
  - {{name: flow_ridge, features: [flow], estimator: {{ridge: {{alpha: 1.0}}}}}}
  - {{name: flow_gp, features: [flow], estimator: gaussian_process}}
metrics: {{latency_pairs: 1}}
executor: {{kind: local, workers: 1, threads_per_worker: 1}}
report: {{enabled: true}}
"""


@pytest.mark.slow
def test_a_real_study_gets_its_report(tmp_path):
    config = tmp_path / "tiny.yaml"
    config.write_text(STUDY.format(cache=tmp_path / "cache"))
    out = run_study(config, out=tmp_path / "out")
    results = json.loads((out / "results.json").read_text())
    pages = [page.extract_text() for page in pypdf.PdfReader(out / "report.pdf").pages]
    for expected in ("Results", "Per-sample MAE and training time", "Best 2 pipelines",
                     "Error per component", "Interpretability: flow_ridge",
                     "Interpretability: flow_gp", "Example pair"):
        assert any(expected in text for text in pages), expected
    assert not any("Streaming" in text for text in pages)
    for entry in results["pipelines"]:
        assert entry["status"] == "done", entry.get("error")
        test = entry["metrics"]["test"]
        assert f"{test['mae_mN']:.2f} ± {test['mae_std_mN']:.2f}" in pages[1]
        assert f"{test['acc']:.3f}" in pages[1]
    assert len(list((out / "report").glob("fig_*.png"))) == len(pages)
