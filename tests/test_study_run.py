"""A tiny study end to end: results, predictions, models, resume, interruption, dask."""

import json
import os

import numpy as np
import pytest
import yaml

from hybridforce.cli import main
from hybridforce.data import load_dataset
from hybridforce.metrics import force_metrics
from hybridforce.results import format_results, load_pipeline, load_study_results
from hybridforce.study import cells, run_study, runner
from hybridforce.study.data import dataset_cache_path
from hybridforce.study.schema import SimulateSpec
from hybridforce.study.validation import load_study_config

SIM = {"preset": "phantom", "n_pairs": 36, "shape": [16, 16, 16], "seed": 3}
TINY_CNN = {"width": 4, "max_epochs": 2, "batch_size": 8, "learning_rate": 1e-3,
            "mixed_precision": False}
# a two-level flow pyramid suits the 16^3 grid of the tests
FLOW = {"flow": {"flow_params": {"levels": 2}}}
INVERSION = {"inversion": {"flow_params": {"levels": 2}}}
PIPELINES = [
    {"name": "flow_ridge", "features": [FLOW], "estimator": {"ridge": {"alpha": 1.0}}},
    {"name": "flow_gp", "features": [FLOW], "estimator": "gaussian_process"},
    {"name": "flow_inversion", "features": [FLOW, INVERSION], "estimator": "ridge"},
    {"name": "surface_gp", "features": ["surface"], "estimator": "gaussian_process"},
    {"name": "siamcnn", "cnn": {"architecture": "siamcnn", **TINY_CNN}},
    {"name": "diffcnn_minus", "cnn": {"architecture": "diffcnn_minus", **TINY_CNN}},
]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def _study(tmp_path, cache_dir, *, pipelines=PIPELINES, name="tiny", executor=None,
           dataset=None, split=None):
    doc = {
        "name": name,
        "dataset": dataset or {"simulate": SIM, "cache_dir": str(cache_dir)},
        "split": split or {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
        "pipelines": pipelines,
        "metrics": {"latency_pairs": 2},
        "executor": executor or {"kind": "local", "workers": 1, "feature_chunk": 12},
        "report": {"enabled": False},
    }
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def finished(tmp_path_factory, cache_dir):
    tmp = tmp_path_factory.mktemp("study")
    path = _study(tmp, cache_dir)
    out = tmp / "out"
    assert main(["study", "run", str(path), "--out", str(out)]) == 0
    return path, out


def test_results_list_every_pipeline_with_the_paper_metrics(finished):
    _, out = finished
    doc = json.loads((out / "results.json").read_text())
    assert doc["schema"] == "hybridforce.results" and doc["schema_version"] == 3
    assert doc["study"]["finished"] and doc["study"]["status"] == "complete"
    assert doc["dataset"]["n_samples"] == SIM["n_pairs"]
    assert doc["dataset"]["shape"] == SIM["shape"]
    # the floor of every MAE against the labels: the sensor's noise on the simulated forces
    with load_dataset(doc["dataset"]["path"]) as ds:
        floor = 1e3 * np.abs(ds.forces - ds.forces_clean).mean()
    assert doc["dataset"]["label_noise_mae_mN"] == pytest.approx(floor)
    assert 0.5 < floor < 5.0      # σ 1–3 mN per axis plus 1/256 N quantisation
    split = doc["split"]
    assert split["n_train"] + split["n_val"] + split["n_test"] == SIM["n_pairs"]
    assert [p["name"] for p in doc["pipelines"]] == [p["name"] for p in PIPELINES]
    for p in doc["pipelines"]:
        assert p["status"] == "done", p.get("error")
        assert p["kind"] == ("cnn" if p["name"].endswith("cnn") or "cnn_" in p["name"]
                             else "hybrid")
        for part in ("train", "val", "test"):
            m = p["metrics"][part]
            for key in ("mae_mN", "mae_std_mN", "acc", "rmae", "r2"):
                assert key in m
            assert m["mae_mN"] > 0
        assert p["train_time_s"] > 0
        assert p["latency_ms_median"] > 0 and p["latency_ms_p95"] >= p["latency_ms_median"]
    for name in ("config.yaml", "environment.json", "study.log"):
        assert (out / name).is_file()
    resolved = load_study_config(out / "config.yaml")
    assert [p.name for p in resolved.pipelines] == [p["name"] for p in PIPELINES]
    assert resolved.executor.kind == "local" and resolved.metrics.latency_pairs == 2
    assert "flow_ridge: test MAE" in (out / "study.log").read_text()


def test_predictions_match_the_recorded_metrics_and_the_data(finished):
    _, out = finished
    doc = json.loads((out / "results.json").read_text())
    ds = load_dataset(doc["dataset"]["path"])
    for p in doc["pipelines"]:
        with np.load(out / p["predictions"]) as z:
            index, split, y_true, y_pred = z["index"], z["split"], z["y_true"], z["y_pred"]
            if p["estimator"] == "gaussian_process":
                assert z["y_std"].shape == y_pred.shape and np.all(z["y_std"] > 0)
            assert ("y_inversion" in z.files) == ("inversion" in p["features"])
        np.testing.assert_array_equal(y_true, ds.forces[index])
        assert set(np.unique(split)) == {0, 1, 2}
        test = split == 2
        recomputed = force_metrics(y_true[test], y_pred[test])
        assert recomputed["mae_mN"] == pytest.approx(p["metrics"]["test"]["mae_mN"])
        assert recomputed["acc"] == pytest.approx(p["metrics"]["test"]["acc"])
    info = {p["name"]: p["interpretability"] for p in doc["pipelines"]}
    assert len(info["flow_ridge"]["feature_names"]) == np.shape(info["flow_ridge"]
                                                                ["linear_coef"])[1]
    assert np.shape(info["flow_gp"]["gp_length_scales"]) == np.shape(info["flow_ridge"]
                                                                     ["linear_coef"])
    assert len(info["flow_inversion"]["inversion"]["calibration_slope"]) == 3


def test_ridge_on_the_cached_features_matches_a_direct_fit(finished):
    from hybridforce.estimators import LinearForceEstimator

    _, out = finished
    doc = json.loads((out / "results.json").read_text())
    ds = load_dataset(doc["dataset"]["path"])
    pipe = load_pipeline(out, "flow_ridge")
    with np.load(out / "predictions" / "flow_ridge.npz") as z:
        index, split, y_pred = z["index"], z["split"], z["y_pred"]
    train, test = index[split == 0], index[split == 2]
    features = pipe.transform(ds.pairs(np.arange(len(ds))))
    direct = LinearForceEstimator(alpha=1.0).fit(features[train], ds.forces[train])
    np.testing.assert_allclose(direct.predict(features[test]), y_pred[split == 2],
                               rtol=1e-6, atol=1e-9)


def test_loaded_pipelines_reproduce_their_predictions(finished):
    _, out = finished
    doc = json.loads((out / "results.json").read_text())
    ds = load_dataset(doc["dataset"]["path"])
    best = min(doc["pipelines"], key=lambda p: p["metrics"]["test"]["mae_mN"])
    assert load_pipeline(out).name == best["name"]
    for name in ("flow_gp", "siamcnn"):
        pipe = load_pipeline(out, name)
        with np.load(out / "predictions" / f"{name}.npz") as z:
            test = z["split"] == 2
            index, y_pred = z["index"][test][:3], z["y_pred"][test][:3]
        mean, std = pipe.predict(ds.pairs(index), return_std=True)
        np.testing.assert_allclose(mean, y_pred, rtol=1e-4, atol=1e-6)
        assert (std is not None) == (name == "flow_gp")


def _in_process(path):
    """The same study with its cells in this process (``isolate: false``), so that the
    test's monkeypatched cell functions are the ones that run."""
    doc = yaml.safe_load(path.read_text())
    doc["executor"] = {**doc["executor"], "isolate": False}
    here = path.with_name(path.stem + "-in-process.yaml")
    here.write_text(yaml.safe_dump(doc, sort_keys=False))
    return here


def _count_calls(monkeypatch):
    calls = {"feature": 0, "pipeline": 0}
    feature_cell, pipeline_body = runner.feature_cell, cells._run_pipeline

    def counted_feature(spec):
        calls["feature"] += 1
        return feature_cell(spec)

    def counted_pipeline(spec):
        calls["pipeline"] += 1
        return pipeline_body(spec)

    monkeypatch.setattr(runner, "feature_cell", counted_feature)
    monkeypatch.setattr(cells, "_run_pipeline", counted_pipeline)
    return calls


def _mtimes(out):
    return {p: p.stat().st_mtime_ns for sub in ("predictions", "models", "features")
            for p in (out / sub).rglob("*") if p.is_file()}


def test_resume_recomputes_nothing_that_finished(finished, monkeypatch):
    path, out = finished
    before = json.loads((out / "results.json").read_text())
    stamps = _mtimes(out)
    calls = _count_calls(monkeypatch)
    run_study(_in_process(path), out=out, resume=True)
    assert calls == {"feature": 0, "pipeline": 0}
    assert _mtimes(out) == stamps
    after = json.loads((out / "results.json").read_text())
    assert [p["metrics"] for p in after["pipelines"]] == [p["metrics"]
                                                          for p in before["pipelines"]]


def test_repeats_fit_each_pipeline_once_per_seed(tmp_path, cache_dir):
    path = _study(tmp_path, cache_dir, pipelines=[PIPELINES[3]], name="repeats")
    doc = yaml.safe_load(path.read_text())
    doc["seeds"] = [4, 7]
    path.write_text(yaml.safe_dump(doc))
    out = run_study(path, out=tmp_path / "out")
    runs = json.loads((out / "results.json").read_text())["pipelines"]
    assert [(p["name"], p["run"], p["repeat"], p["seed"]) for p in runs] == [
        ("surface_gp", "surface_gp", 0, 4), ("surface_gp", "surface_gp.r1", 1, 7)]
    for p in runs:
        assert (out / p["predictions"]).is_file() and (out / p["model"]).is_dir()
    assert load_pipeline(out, "surface_gp.r1").name == "surface_gp"


def test_existing_output_needs_resume(finished):
    path, out = finished
    assert main(["study", "run", str(path), "--out", str(out)]) == 2


def test_an_unwritable_output_is_one_line_with_exit_2(finished, tmp_path, capsys):
    path, _ = finished
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["study", "run", str(path), "--out", str(blocker)]) == 2
    assert capsys.readouterr().err == f"error: {blocker}: --out names a file, not a folder\n"
    assert main(["study", "run", str(path), "--out", str(blocker / "out")]) == 2
    assert capsys.readouterr().err.startswith(f"error: {blocker / 'out'}: cannot create the "
                                              "output folder")


def test_unlabelled_samples_are_an_input_error(tmp_path, cache_dir, capsys):
    from hybridforce.data import DatasetWriter

    data = tmp_path / "unlabelled.h5"
    rng = np.random.default_rng(0)
    with DatasetWriter(data, shape=(8, 8, 8), spacing_mm=(0.1, 0.1, 0.1), n_references=1,
                       n_samples=4) as w:
        w.write_reference(0, rng.random((8, 8, 8)))
        for i in range(4):
            force = [0.0, 0.0, 0.1] if i else [np.nan] * 3
            w.write_sample(i, reference_index=0, deformed=rng.random((8, 8, 8)), force=force)
    path = _study(tmp_path, cache_dir, pipelines=PIPELINES[:1], dataset={"path": str(data)})
    assert main(["study", "run", str(path), "--out", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.endswith(
        f"error: {data}: 1 of 4 samples have no force label (NaN); a study needs every "
        "sample labelled\n")


def test_interrupted_study_resumes_where_it_stopped(tmp_path, cache_dir, monkeypatch):
    pipelines = [PIPELINES[0], PIPELINES[3], {"name": "ridge_b", "features": ["surface"],
                                              "estimator": "ridge"}]
    path = _in_process(_study(tmp_path, cache_dir, pipelines=pipelines, name="killed"))
    out = tmp_path / "out"
    body = cells._run_pipeline
    seen = []

    def interrupted_after_one(spec):
        if seen:
            raise KeyboardInterrupt
        seen.append(spec["run"])
        return body(spec)

    monkeypatch.setattr(cells, "_run_pipeline", interrupted_after_one)
    with pytest.raises(KeyboardInterrupt):
        run_study(path, out=out)
    doc = json.loads((out / "results.json").read_text())
    assert doc["study"]["status"] == "interrupted"
    assert [p["name"] for p in doc["pipelines"]] == ["flow_ridge"]
    assert not any(p.name.endswith(".tmp") for p in out.rglob("*"))

    calls = _count_calls(monkeypatch)
    monkeypatch.setattr(cells, "_run_pipeline", lambda spec: (calls.__setitem__(
        "pipeline", calls["pipeline"] + 1), body(spec))[1])
    run_study(path, out=out, resume=True)
    assert calls["pipeline"] == 2 and calls["feature"] == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["study"]["status"] == "complete"
    assert [p["status"] for p in doc["pipelines"]] == ["done"] * 3


@pytest.mark.slow
def test_dask_cluster_gives_the_same_metrics_as_a_local_pool(tmp_path, cache_dir):
    pipelines = [PIPELINES[1], PIPELINES[3], PIPELINES[4]]
    local = run_study(_study(tmp_path, cache_dir, pipelines=pipelines, name="local",
                             executor={"kind": "local", "workers": 2, "feature_chunk": 12}),
                      out=tmp_path / "local")
    dask = run_study(_study(tmp_path, cache_dir, pipelines=pipelines, name="dask",
                            executor={"kind": "dask", "workers": 2, "feature_chunk": 12}),
                     out=tmp_path / "dask")
    a = json.loads((local / "results.json").read_text())
    b = json.loads((dask / "results.json").read_text())
    assert a["environment"]["executor"] == {"kind": "local", "workers": 2,
                                            "threads_per_worker": 1, "isolate": True}
    assert b["environment"]["executor"]["kind"] == "dask"
    assert b["environment"]["executor"]["workers"] == 2
    for pa, pb in zip(a["pipelines"], b["pipelines"]):
        assert pa["name"] == pb["name"] and pb["status"] == "done"
        # cells are seeded and run with one thread everywhere: the same numbers, bit for bit
        assert pb["metrics"] == pa["metrics"]
        with np.load(local / pa["predictions"]) as za, np.load(dask / pb["predictions"]) as zb:
            np.testing.assert_array_equal(za["y_pred"], zb["y_pred"])


def test_a_malformed_scheduler_address_is_an_input_error():
    from hybridforce.errors import InputError
    from hybridforce.study.executors import DaskExecutor

    with pytest.raises(InputError, match="cannot reach dask scheduler 'notanaddress'"):
        DaskExecutor(scheduler="notanaddress")._get_client()


def test_scheduler_address_from_the_command_line(tmp_path, cache_dir, finished):
    from dask.distributed import LocalCluster

    path = _study(tmp_path, cache_dir, pipelines=[PIPELINES[0]], name="remote")
    out = tmp_path / "out"
    with LocalCluster(n_workers=1, processes=False, dashboard_address=":0") as cluster:
        assert main(["study", "run", str(path), "--out", str(out), "--scheduler",
                     cluster.scheduler_address]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["environment"]["executor"]["scheduler"] == cluster.scheduler_address
    reference = json.loads((finished[1] / "results.json").read_text())["pipelines"][0]
    assert doc["pipelines"][0]["metrics"] == reference["metrics"]


def test_streaming_study_smooths_each_sequence(tmp_path, cache_dir):
    # three press-hold-release sequences: to fit on, to calibrate the smoother on, to test
    sim = {"preset": "sequence", "n_pairs": 90, "shape": [16, 16, 16], "seed": 0}
    pipelines = [{"name": "flow_gp_kalman", "features": [FLOW],
                  "estimator": "gaussian_process", "smoother": "kalman"}]
    path = _study(tmp_path, cache_dir, pipelines=pipelines, name="stream",
                  dataset={"simulate": sim, "cache_dir": str(cache_dir)},
                  split={"kind": "sequence", "ratios": [0.34, 0.33, 0.33], "seed": 0})
    out = run_study(path, out=tmp_path / "out")
    doc = json.loads((out / "results.json").read_text())
    assert doc["dataset"]["has_sequences"]
    (p,) = doc["pipelines"]
    assert p["status"] == "done", p.get("error")
    raw, smooth = p["metrics"]["test"], p["metrics"]["test_smoothed"]
    assert smooth["n"] == raw["n"]
    # the smoother was calibrated against the truth of out-of-fold estimates of every
    # train and validation sequence, and the recorded coverage is that of its band,
    # model-error std included
    smoother = load_pipeline(out, "flow_gp_kalman").smoother
    assert smoother.calibration_["n_samples"] == doc["split"]["n_train"] + doc["split"]["n_val"]
    with np.load(out / p["predictions"]) as z:
        assert z["y_smooth"].shape == z["y_pred"].shape
        assert np.all(z["y_smooth_std"] >= smoother.model_error_std_)
        assert np.all(z["y_smooth_std"] > 0)
        seq, t = z["sequence"], z["time_s"]
        assert np.all(seq >= 0) and np.all(np.isfinite(t))
        test = z["split"] == 2
        inside = np.abs(z["y_true"][test] - z["y_smooth"][test]) <= 2 * z["y_smooth_std"][test]
    assert smooth["coverage_2sigma"] == pytest.approx(inside.mean())


def test_simulated_data_set_is_cached_by_configuration(finished, cache_dir):
    cached = dataset_cache_path(SimulateSpec(**SIM), cache_dir)
    assert cached.is_file()
    stamp = cached.stat().st_mtime_ns
    assert os.path.samefile(json.loads((finished[1] / "results.json").read_text())
                            ["dataset"]["path"], cached)
    assert cached.stat().st_mtime_ns == stamp


def test_results_table_names_the_label_noise_floor(finished):
    _, out = finished
    doc = json.loads((out / "results.json").read_text())
    table = format_results(load_study_results(out))
    assert f"MAE {doc['dataset']['label_noise_mae_mN']:.2f} mN" in table.splitlines()[-1]
