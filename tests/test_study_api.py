"""The Python API: a study from a dict, the caller's own class as a component, results as
objects (table, verdicts, per-sample predictions, fitted pipelines)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.linear_model import Ridge

from hybridforce.errors import InputError
from hybridforce.metrics import target_metrics
from hybridforce.study import api

SIM = {"preset": "phantom", "n_pairs": 36, "shape": [16, 16, 16], "seed": 3}


class ShrunkRidge(Ridge):
    """The caller's own regressor (a notebook's class): scikit-learn's Ridge, stronger."""

    def __init__(self, alpha: float = 10.0):
        super().__init__(alpha=alpha)


def _study(tmp_path, pipelines):
    return {"name": "api", "dataset": {"simulate": SIM, "cache_dir": str(tmp_path)},
            "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
            "pipelines": pipelines, "metrics": {"latency_pairs": 2},
            "executor": {"kind": "local", "workers": 2},
            "report": {"enabled": False}}


@pytest.mark.slow
def test_a_dict_study_with_the_callers_class_gives_results_as_objects(tmp_path):
    pipelines = [{"name": "mine", "features": ["surface"], "estimator": {"shrunk":
                                                                         {"alpha": 5.0}}},
                 {"name": "ridge", "features": ["surface"], "estimator": "ridge"}]
    result = api.run(_study(tmp_path, pipelines), out=tmp_path / "out",
                     components={"estimators": {"shrunk": ShrunkRidge}})
    assert set(result.pipelines) == {"mine", "ridge"}
    rows = {row["Pipeline"]: row for row in result.rows()}
    assert rows["mine"]["95 % CI"].startswith("[")
    names = [r["name"] for r in result.verdicts["groups"][0]["pipelines"]]
    assert sorted(names) == ["mine", "ridge"]

    arrays = result.predictions("mine")
    test = arrays["split"] == 2
    recorded = result.results.groups()["mine"][0].metric("test", "mae_mN")
    assert target_metrics(arrays["y_true"][test], arrays["y_pred"][test])["mae_mN"] == \
        pytest.approx(recorded)

    pipe = result.pipeline("mine")
    assert type(pipe.estimator) is ShrunkRidge and pipe.estimator.alpha == 5.0
    from hybridforce.data import load_dataset

    ds = load_dataset(result.results.dataset.get("path"))
    np.testing.assert_allclose(pipe.predict(ds.pairs(arrays["index"][test])),
                               arrays["y_pred"][test], rtol=1e-6, atol=1e-9)
    with pytest.raises(InputError, match=r"fitted with estimator 'shrunk', the caller's own "
                       r"class test_study_api:ShrunkRidge; pass it again with components="):
        api.load(result.out).pipeline("mine")


def test_a_bad_dict_is_one_error_block_and_dask_refuses_local_classes(tmp_path):
    with pytest.raises(InputError, match=r"(?s)<python>: 1 problem.*unknown estimator 'shrunk'"):
        api.run(_study(tmp_path, [{"name": "p", "features": ["surface"],
                                   "estimator": "shrunk"}]), out=tmp_path / "o")
    study = _study(tmp_path, [{"name": "p", "features": ["surface"], "estimator": "shrunk"}])
    study["executor"] = {"kind": "dask"}
    with pytest.raises(InputError, match="a dask cluster could not import them"):
        api.run(study, out=tmp_path / "o", components={"estimator": {"shrunk": ShrunkRidge}})
    assert not (tmp_path / "o").exists()
