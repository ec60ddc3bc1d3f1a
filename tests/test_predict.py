"""``hybridforce predict``: a study's pipeline on a dataset, checked against its contract."""

import csv

import numpy as np
import pytest
import yaml

from hybridforce.cli import main
from hybridforce.data import load_dataset
from hybridforce.data.container import DatasetWriter
from hybridforce.study import run_study

pytestmark = pytest.mark.slow

FLOW = {"flow": {"flow_params": {"levels": 2}}}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("predict")
    doc = {"name": "predict",
           "dataset": {"simulate": {"preset": "phantom", "n_pairs": 30, "shape": [16, 16, 16],
                                    "seed": 2}, "cache_dir": str(tmp / "cache")},
           "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 0},
           "pipelines": [{"name": "flow_gp", "features": [FLOW],
                          "estimator": "gaussian_process"},
                         {"name": "flow_ridge", "features": [FLOW], "estimator": "ridge"}],
           "executor": {"kind": "local", "workers": 1}, "report": {"enabled": False}}
    path = tmp / "predict.yaml"
    path.write_text(yaml.safe_dump(doc))
    out = run_study(path, out=tmp / "out")
    import json

    dataset = json.loads((out / "results.json").read_text())["dataset"]["path"]
    return out, dataset


@pytest.mark.parametrize("name, has_std", [("flow_gp", True), ("flow_ridge", False)])
def test_predict_reproduces_the_study_predictions(study, tmp_path, name, has_std, capsys):
    out, dataset = study
    csv_path = tmp_path / "p.csv"
    assert main(["predict", dataset, "--model", str(out), "--pipeline", name,
                 "-o", str(csv_path)]) == 0
    printed = capsys.readouterr().out
    assert "metrics: " in printed and "mae_mN" in printed
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["index", "name", "fx_N", "fx_N_std", "fy_N", "fy_N_std",
                             "fz_N", "fz_N_std"]
    with np.load(out / "predictions" / f"{name}.npz") as z:
        index, y_pred = z["index"], z["y_pred"]
    got = np.array([[float(r[c]) for c in ("fx_N", "fy_N", "fz_N")] for r in rows])
    np.testing.assert_allclose(got[index], y_pred, atol=1e-6, rtol=0)
    assert all((r["fx_N_std"] != "") is has_std for r in rows)
    assert main(["predict", dataset, "--model", str(out), "-o", str(csv_path)]) == 2
    assert "exists; use --force" in capsys.readouterr().err


def _copy_with(path, source, *, spacing=None, shape=None):
    with load_dataset(source) as ds:
        n = 4
        grid = shape or tuple(ds.shape)
        with DatasetWriter(path, shape=grid, spacing_mm=spacing or tuple(ds.spacing_mm),
                           n_references=1, n_samples=n) as w:
            w.write_reference(0, np.zeros(grid, np.float32) if shape else ds.reference(0))
            for i in range(n):
                volume = np.zeros(grid, np.float32) if shape else ds.deformed(i)
                w.write_sample(i, reference_index=0, deformed=volume, force=ds.forces[i])


@pytest.mark.parametrize("change, message", [
    ({"spacing": (0.5, 0.5, 0.5)}, "voxel spacing"),
    ({"shape": (16, 16, 20)}, "model grid (16, 16, 16)"),
])
def test_a_dataset_of_another_grid_or_spacing_is_refused(study, tmp_path, capsys, change,
                                                         message):
    out, dataset = study
    other = tmp_path / "other.h5"
    _copy_with(other, dataset, **change)
    assert main(["predict", str(other), "--model", str(out), "-o",
                 str(tmp_path / "p.csv")]) == 2
    last = capsys.readouterr().err.splitlines()[-1]       # after the INFO log lines
    assert last.startswith("error: ") and message in last
    assert not (tmp_path / "p.csv").exists()
