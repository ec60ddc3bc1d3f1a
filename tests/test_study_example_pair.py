"""The report's example pair shows the flow a pipeline computed: the best flow pipeline's own
feature stage (its spacing and flow parameters), not a flow with defaults on cubic voxels."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from hybridforce.data import load_dataset
from hybridforce.features import optical_flow_3d
from hybridforce.results import load_pipeline, load_study_results
from hybridforce.study import run_study

SIM = {"preset": "phantom", "n_pairs": 36, "shape": [16, 16, 16], "seed": 3}


@pytest.mark.slow
def test_the_example_flow_is_the_pipelines_own(tmp_path):
    # two pyramid levels and one iteration each: far from the default parameters
    flow = {"flow": {"flow_params": {"levels": 2, "iterations": [1, 1]}}}
    doc = {"name": "pair", "dataset": {"simulate": SIM, "cache_dir": str(tmp_path)},
           "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
           "pipelines": [{"name": "flow_ridge", "features": [flow], "estimator": "ridge"},
                         {"name": "surface_ridge", "features": ["surface"],
                          "estimator": "ridge"}],
           "metrics": {"latency_pairs": 1}, "report": {"enabled": True}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(doc))
    out = run_study(tmp_path / "s.yaml", out=tmp_path / "out")
    study = load_study_results(out)
    pair = study.example_pair
    assert pair.flow_pipeline == "flow_ridge"
    stage = load_pipeline(out, "flow_ridge").features[0]
    own, _ = stage.displacement(pair.reference, pair.deformed)
    np.testing.assert_array_equal(pair.flow, own)
    ds = load_dataset(study.dataset.get("path"))
    assert tuple(stage.spacing_mm) == tuple(ds.spacing_mm)
    default = optical_flow_3d(pair.reference, pair.deformed)   # what the page drew before
    assert not np.allclose(pair.flow, default, atol=1e-3)
