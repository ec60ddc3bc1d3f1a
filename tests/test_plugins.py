"""A researcher's own method in a study: the example plugin package, installed for real.

``examples/plugin`` is installed with pip (``--target``: a folder of its own, found through
``PYTHONPATH`` and its ``.dist-info`` exactly as in a virtual environment); "uninstalled"
is a process without that folder. Its feature, estimator and network run in a study beside
built-ins (locally and under dask), the models reload through ``predict`` and ``stream``
without pickle, and a model whose package is gone is a one-line error naming the package.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from hybridforce import plugins
from hybridforce.cli import main
from hybridforce.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "hybridforce-example-plugin"
SIM = {"preset": "phantom", "n_pairs": 36, "shape": [16, 16, 16], "seed": 3}
PIPELINES = [
    {"name": "profile_bayes", "features": ["axial_profile"], "estimator": "bayesian_ridge"},
    {"name": "surface_bayes", "features": ["surface"], "estimator": "bayesian_ridge"},
    {"name": "surface_ridge", "features": ["surface"], "estimator": "ridge"},
    {"name": "tiny_net", "cnn": {"architecture": "tiny_pair_net",
                                 "network_params": {"channels": 4}, "batch_size": 8,
                                 "learning_rate": 3e-3, "max_epochs": 3}},
]


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """The example plugin installed by pip into a folder of its own."""
    target = tmp_path_factory.mktemp("site")
    source = tmp_path_factory.mktemp("source") / "plugin"   # pip builds in its source tree
    shutil.copytree(ROOT / "examples" / "plugin", source,
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    done = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps",
                           "--no-build-isolation", "--no-index", "--target", str(target),
                           str(source)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return target


@pytest.fixture
def installed(site, monkeypatch):
    """The plugin visible to this process and to the processes it starts."""
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), str(ROOT)]))
    plugins.refresh()
    yield site
    plugins.refresh()


def _hybridforce(*args, cwd, plugin_site=None):
    path = [str(plugin_site)] if plugin_site else []
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path + [str(ROOT)])}
    return subprocess.run([sys.executable, "-m", "hybridforce", *map(str, args)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=300)


def _study(tmp_path, executor=None) -> Path:
    doc = {"name": "plugins", "dataset": {"simulate": SIM, "cache_dir": str(tmp_path)},
           "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
           "pipelines": PIPELINES, "metrics": {"latency_pairs": 2},
           "executor": executor or {"kind": "local", "workers": 1, "feature_chunk": 12},
           "report": {"enabled": True}}
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_the_installed_components_are_listed_with_their_package(installed, capsys):
    assert main(["components", "--json"]) == 0
    rows = {(r["kind"], r["name"]): r for r in json.loads(capsys.readouterr().out)[
        "components"]}
    for key, cls in [(("feature", "axial_profile"), "features:AxialProfileShift"),
                     (("estimator", "bayesian_ridge"), "estimators:BayesianRidgeForce"),
                     (("architecture", "tiny_pair_net"), "network:TinyPairNet")]:
        assert rows[key]["package"] == PACKAGE and rows[key]["version"] == "0.1.0"
        assert rows[key]["class"] == f"hybridforce_example_plugin.{cls}"
    assert rows[("feature", "axial_profile")]["parameters"] == {"max_shift_vox": 6}
    assert rows[("architecture", "tiny_pair_net")]["parameters"] == {"channels": 8}
    assert rows[("estimator", "ridge")]["package"] == "hybridforce"
    assert main(["components", "--kind", "estimator"]) == 0
    text = capsys.readouterr().out
    assert "bayesian_ridge" in text and PACKAGE in text and "axial_profile" not in text


def test_plugins_are_validated_like_built_ins(installed, tmp_path):
    from hybridforce.study.validation import config_from_dict

    def problems(pipeline):
        doc = {"name": "v", "dataset": {"simulate": SIM}, "pipelines": [pipeline]}
        with pytest.raises(InputError) as info:
            config_from_dict(doc)
        return str(info.value)

    assert "did you mean 'bayesian_ridge'" in problems(
        {"name": "p", "features": ["surface"], "estimator": "bayesian_ridg"})
    assert "did you mean 'axial_profile'" in problems(
        {"name": "p", "features": ["axial_profil"], "estimator": "ridge"})
    assert "unknown parameter 'max_iters'" in problems(
        {"name": "p", "features": ["surface"], "estimator": {"bayesian_ridge":
                                                             {"max_iters": 3}}})
    assert "did you mean 'channels'" in problems(
        {"name": "p", "cnn": {"architecture": "tiny_pair_net",
                              "network_params": {"chanels": 3}}})
    assert "parameter 'spacing_mm' is set by the study" in problems(
        {"name": "p", "features": [{"axial_profile": {"spacing_mm": [1, 1, 1]}}],
         "estimator": "ridge"})


@pytest.mark.slow
def test_a_study_with_plugins_runs_reloads_and_streams(installed, tmp_path):
    path = _study(tmp_path)
    out = tmp_path / "out"
    assert main(["-q", "study", "run", str(path), "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    entries = {p["name"]: p for p in doc["pipelines"]}
    assert all(p["status"] == "done" for p in entries.values()), entries
    sources = {(c["kind"], c["name"]): c["package"] for p in entries.values()
               for c in p["components"]}
    assert sources[("estimator", "bayesian_ridge")] == PACKAGE
    assert sources[("feature", "surface")] == "hybridforce"
    assert entries["surface_bayes"]["metrics"]["test"]["coverage_2sigma"] is not None
    assert (out / "report.pdf").stat().st_size > 0
    names = {row["name"] for row in doc["verdicts"]["groups"][0]["pipelines"]}
    assert names == set(entries)

    # the models: arrays and JSON only, reloaded by predict in another process
    for name in ("profile_bayes", "tiny_net"):
        files = {p.suffix for p in (out / "models" / name).rglob("*") if p.is_file()}
        assert files <= {".json", ".safetensors"}, files
    dataset = doc["dataset"]["path"]
    for name in ("profile_bayes", "tiny_net"):
        done = _hybridforce("-q", "predict", "--model", out, "--pipeline", name, dataset,
                            "-o", tmp_path / f"{name}.csv", cwd=tmp_path,
                            plugin_site=installed)
        assert done.returncode == 0, done.stderr
        with np.load(out / "predictions" / f"{name}.npz") as z:
            expected = z["y_pred"][np.argsort(z["index"])]
        rows = np.genfromtxt(tmp_path / f"{name}.csv", delimiter=",", names=True)
        got = np.column_stack([rows["fx_N"], rows["fy_N"], rows["fz_N"]])
        np.testing.assert_allclose(got[np.sort(z["index"])] if len(got) > len(expected)
                                   else got, expected, rtol=1e-5, atol=1e-7)

    # without the package: one line naming it, exit 2
    gone = _hybridforce("predict", "--model", out, "--pipeline", "profile_bayes", dataset,
                        "-o", tmp_path / "gone.csv", cwd=tmp_path)
    assert gone.returncode == 2, gone.stderr
    last = gone.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "Traceback" not in gone.stderr
    assert f"of package {PACKAGE} 0.1.0, which is not installed here; install " \
           f"{PACKAGE}==0.1.0" in last
    assert not (tmp_path / "gone.csv").exists()

    # stream the plugin pipeline over a simulated sequence
    seq = tmp_path / "seq.h5"
    assert main(["-q", "simulate", "--preset", "sequence", "--shape", "16", "16", "16",
                 "-o", str(seq)]) == 0
    streamed = _hybridforce("stream", "--model", out, "--pipeline", "surface_bayes",
                            "--source", f"dataset:{seq}:0", cwd=tmp_path,
                            plugin_site=installed)
    assert streamed.returncode == 0, streamed.stderr
    summary = next(json.loads(line)["summary"] for line in streamed.stderr.splitlines()
                   if line.startswith('{"summary"'))         # estimates on stdout
    assert summary["pipeline"] == "surface_bayes" and summary["estimates"] > 5
    assert len(streamed.stdout.splitlines()) == summary["estimates"]


@pytest.mark.slow
def test_a_study_with_plugins_runs_under_dask(installed, tmp_path):
    path = _study(tmp_path, {"kind": "dask", "workers": 2, "feature_chunk": 12})
    out = tmp_path / "dask"
    assert main(["-q", "study", "run", str(path), "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["environment"]["executor"]["kind"] == "dask"
    assert [p["status"] for p in doc["pipelines"]] == ["done"] * len(PIPELINES)
    assert (out / "report.pdf").is_file()


def test_another_version_of_the_package_is_named(installed, tmp_path):
    from hybridforce.estimators import load_estimator, save_estimator
    from hybridforce.pipeline import registry

    rng = np.random.default_rng(0)
    est = registry.build_component("estimator", "bayesian_ridge").fit(
        rng.random((20, 4)), rng.random((20, 3)))
    save_estimator(est, tmp_path / "m")
    document = json.loads((tmp_path / "m" / "model.json").read_text())
    assert document["class"] == "PluginModel"
    document["config"]["plugin"]["version"] = "9.9"
    (tmp_path / "m" / "model.json").write_text(json.dumps(document))
    with pytest.raises(InputError, match=rf"fitted with estimator 'bayesian_ridge' of "
                       rf"package {PACKAGE} 9\.9, but {PACKAGE} 0\.1\.0 is installed here; "
                       rf"install {PACKAGE}==9\.9"):
        load_estimator(tmp_path / "m")


def test_plugin_models_never_touch_pickle(installed, tmp_path, monkeypatch):
    from hybridforce.estimators import load_estimator, save_estimator
    from hybridforce.pipeline import registry

    def refuse(*args, **kwargs):
        raise AssertionError("pickle used")

    for name in ("dump", "dumps", "load", "loads"):
        monkeypatch.setattr(pickle, name, refuse)
    rng = np.random.default_rng(1)
    X, y = rng.random((30, 5)), rng.random((30, 3))
    est = registry.build_component("estimator", "bayesian_ridge").fit(X, y)
    save_estimator(est, tmp_path / "m")
    again = load_estimator(tmp_path / "m")
    np.testing.assert_array_equal(again.predict(X), est.predict(X))
    mean, std = again.predict(X, return_std=True)
    np.testing.assert_array_equal(std, est.predict(X, return_std=True)[1])


class _Opaque:
    pass


class _RidgeWithHelper:
    """A regressor whose fitted state holds an arbitrary object."""

    def __init__(self, alpha: float = 1.0):
        self.alpha = alpha

    def get_params(self, deep=True):
        return {"alpha": self.alpha}

    def fit(self, X, y):
        self.coef_ = np.zeros((np.shape(y)[1], np.shape(X)[1]))
        self.helper_ = _Opaque()
        return self

    def predict(self, X):
        return np.asarray(X) @ self.coef_.T


def test_a_fitted_state_with_an_object_is_refused_at_save_time(tmp_path):
    from hybridforce.estimators import save_estimator

    with plugins.local_components({"estimators": {"opaque_ridge": _RidgeWithHelper}}):
        est = _RidgeWithHelper().fit(np.ones((4, 2)), np.ones((4, 3)))
        with pytest.raises(InputError, match=r"^cannot save estimator 'opaque_ridge' of "
                           r"package <python>: its fitted attribute 'helper_' is a "
                           r"test_plugins\._Opaque; only arrays, numbers, strings and lists "
                           r"or dicts of them are saved \(no pickle\)$"):
            save_estimator(est, tmp_path / "m")
    assert not (tmp_path / "m" / "model.json").exists()
