"""Real OCT data end to end: the repository's needle-pose sample imported, a pose study on it
(needle features with ridge and GP, a report in µm and degrees), and ``hybridforce predict``
reproducing the study's test predictions and refusing a force data set."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from hybridforce.cli import main
from hybridforce.data import load_dataset
from hybridforce.data.importers import import_needle_poses
from hybridforce.study import run_study
from hybridforce.targets import POSE

pytestmark = pytest.mark.slow

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "needle-poses-sample"
NEEDLE_SUBSET = 24          # sample volumes used (the zero pose first), to keep the test short


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("needle")
    files = sorted(SAMPLE.glob("*.npz"))[:NEEDLE_SUBSET]
    dataset = import_needle_poses(files, tmp / "needle.h5")
    doc = {"name": "needle_tiny", "target": "pose",
           "dataset": {"path": str(dataset)},
           "split": {"kind": "time", "ratios": [0.6, 0.2, 0.2]},
           "pipelines": [
               {"name": "needle_gp", "features": ["needle_pose"],
                "estimator": "gaussian_process"},
               {"name": "registration_ridge",
                "features": [{"needle_pose": {"families": ["registration"]}}],
                "estimator": {"ridge": {"alpha": 1.0e-3}}}],
           "metrics": {"latency_pairs": 2},
           "executor": {"kind": "local", "workers": 1}, "report": {"enabled": True}}
    path = tmp / "needle.yaml"
    path.write_text(yaml.safe_dump(doc))
    return run_study(path, out=tmp / "out"), dataset


def test_the_study_scores_the_pose_in_micrometres_and_degrees(study):
    out, _ = study
    results = json.loads((out / "results.json").read_text())
    assert results["target"]["columns"] == list(POSE.columns)
    by_name = {e["name"]: e for e in results["pipelines"]}
    assert {e["status"] for e in by_name.values()} == {"done"}
    test = by_name["needle_gp"]["metrics"]["test"]
    # the spread of the sample's poses is 250-280 µm and 1.7-2.4 degrees: a working
    # estimator is far below predicting the mean
    assert test["mae_um"] < 120 and test["mae_deg"] < 1.2
    with np.load(out / "predictions" / "needle_gp.npz") as z:
        split, y_true, y_pred = z["split"], z["y_true"], z["y_pred"]
    error = np.abs(y_true - y_pred)[split == 2]
    np.testing.assert_allclose(test["mae_um"], error[:, :3].mean() * 1e3, rtol=1e-9)
    np.testing.assert_allclose(test["mae_deg"], error[:, 3:].mean(), rtol=1e-9)
    assert (out / "report.pdf").stat().st_size > 10_000
    header = (out / "report" / "table_errors.csv").read_text().splitlines()[0]
    assert "MAE tx (µm)" in header and "MAE rz (°)" in header


def test_a_split_by_time_tests_on_the_latest_acquisitions(study):
    out, dataset = study
    with np.load(out / "predictions" / "needle_gp.npz") as z:
        index, split = z["index"], z["split"]
    with load_dataset(dataset) as ds:
        times = ds.times_s[index]
    assert times[split == 0].max() <= times[split == 1].min()
    assert times[split == 1].max() <= times[split == 2].min()


def test_predict_reproduces_the_pose_predictions(study, tmp_path, capsys):
    out, dataset = study
    csv_path = tmp_path / "p.csv"
    assert main(["predict", str(dataset), "--model", str(out), "--pipeline", "needle_gp",
                 "-o", str(csv_path)]) == 0
    assert "mae_um" in capsys.readouterr().out
    with csv_path.open() as handle:
        rows = list(csv.DictReader(handle))
    columns = [c for name in POSE.columns for c in (name, f"{name}_std")]
    assert list(rows[0]) == ["index", "name", *columns]
    with np.load(out / "predictions" / "needle_gp.npz") as z:
        index, y_pred = z["index"], z["y_pred"]
    got = np.array([[float(r[c]) for c in POSE.columns] for r in rows])
    np.testing.assert_allclose(got[index], y_pred, atol=1e-6, rtol=0)


def test_predict_refuses_a_force_data_set(study, tmp_path, capsys):
    from hybridforce.sim import simulate_dataset

    out, _ = study
    force = simulate_dataset(tmp_path / "force.h5", preset="phantom", n_pairs=4,
                             shape=(16, 16, 16), workers=1)
    assert main(["predict", str(force), "--model", str(out), "-o",
                 str(tmp_path / "p.csv")]) == 2
    last = capsys.readouterr().err.splitlines()[-1]
    assert last.startswith("error: ") and "\n" not in last
    assert not (tmp_path / "p.csv").exists()


def test_the_shipped_demo_runs_on_the_repository_sample_as_its_comment_says(
        tmp_path, monkeypatch, capsys):
    """pipelines/needle_pose_sample.yaml, run from a fresh folder with the two commands of
    its header: every pipeline finishes, and the best is far below predicting the mean."""
    root = Path(__file__).resolve().parents[1]
    shipped = root / "pipelines" / "needle_pose_sample.yaml"
    commands = [line.split("#", 1)[1].split()[1:] for line in shipped.read_text().splitlines()
                if line.startswith("#   hybridforce ")]
    assert [c[0] for c in commands] == ["import", "study"]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    (tmp_path / "pipelines").mkdir()
    (tmp_path / "pipelines" / shipped.name).write_text(shipped.read_text())
    (tmp_path / "data" / SAMPLE.name).symlink_to(SAMPLE)
    for command in commands:
        assert main(command) == 0, capsys.readouterr().err
    out = tmp_path / commands[1][commands[1].index("--out") + 1]
    results = json.loads((out / "results.json").read_text())
    assert {e["status"] for e in results["pipelines"]} == {"done"}
    with load_dataset(tmp_path / commands[0][commands[0].index("-o") + 1]) as ds:
        targets = ds.targets
    spread_um = np.abs(targets[:, :3] - targets[:, :3].mean(axis=0)).mean() * 1e3
    best_um = min(e["metrics"]["test"]["mae_um"] for e in results["pipelines"])
    assert spread_um > 200 and best_um < 0.25 * spread_um
    assert (out / "report.pdf").stat().st_size > 10_000
