"""Fault family: a damaged, truncated or forged study folder read back — ``results.json``,
predictions and the example pair — by every reader: ``hybridforce report``, ``hybridforce
stream --model``, :func:`load_study_results` and :func:`load_pipeline`.

Each case is one line: how the folder is damaged and the one ``error:`` line expected; every
reader must give it as exit code 2 (or an InputError) without a traceback.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from fault_checks import assert_one_line_error, run_main

from hybridforce.errors import InputError
from hybridforce.results import load_pipeline, load_study_results
from hybridforce.sim import simulate_dataset

ENTRY = {"name": "flow_ridge", "run": "flow_ridge", "kind": "hybrid", "status": "done",
         "train_time_s": 0.1, "latency_ms_median": 1.0, "model": "models/flow_ridge",
         "metrics": {"test": {"mae_mN": 5.0, "mae_std_mN": 1.0, "acc": 0.9, "rmae": 0.2,
                              "r2": 0.8, "mae_per_component_mN": [4.0, 5.0, 6.0]}}}
DOCUMENT = {"schema": "hybridforce.results", "schema_version": 2,
            "study": {"name": "s", "status": "complete"}, "pipelines": [ENTRY]}


def _text(doc) -> str:
    return json.dumps(doc, indent=1)


def _with_entry(**changes):
    return _text({**DOCUMENT, "pipelines": [{**ENTRY, **changes}]})


# (id, results.json content (text or bytes), environment, expected message after the path)
CASES = [
    ("truncated", _text(DOCUMENT)[:120], {},
     r"results\.json is not valid JSON: .*\(line \d+, column \d+\); the file ends early "
     r"\(truncated\?\)"),
    ("empty", "", {}, r"results\.json is not valid JSON: Expecting value \(line 1, column 1\)"
     r"; the file ends early"),
    ("garbage", "results: yes\n", {}, r"results\.json is not valid JSON: Expecting value"),
    ("not_utf8", b"\xff\xfe{}", {}, r"results\.json: is not a results\.json \(not UTF-8"),
    ("nested_too_deeply", "[" * 100_000 + "]" * 100_000, {},
     r"results\.json: is not a results\.json \(its JSON is nested too deeply"),
    ("a_list", "[]", {}, r"results\.json: schema 'list' is not 'hybridforce\.results'"),
    ("other_schema", _text({**DOCUMENT, "schema": "mlflow"}), {},
     r"results\.json: schema 'mlflow' is not 'hybridforce\.results'"),
    ("newer_version", _text({**DOCUMENT, "schema_version": 99}), {},
     r"results\.json: schema_version 99 is not supported"),
    ("pipelines_not_a_list", _text({**DOCUMENT, "pipelines": {"a": 1}}), {},
     r"results\.json: key 'pipelines' must be a list of pipeline entries"),
    ("entry_not_a_mapping", _text({**DOCUMENT, "pipelines": ["flow_ridge"]}), {},
     r"results\.json: pipelines\[0\] is a str, not a mapping"),
    ("entry_without_a_name", _text({**DOCUMENT, "pipelines": [{"status": "done"}]}), {},
     r"results\.json: pipelines\[0\] has neither a pipeline 'name' nor a 'run'"),
    ("unknown_status", _with_entry(status="great"), {},
     r"pipelines\[0\] status 'great' is not one of done, failed"),
    ("name_not_text", _with_entry(name=["a"]), {}, r"pipelines\[0\] 'name' is a list, not text"),
    ("metrics_a_list", _with_entry(metrics=[1, 2]), {},
     r"pipelines\[0\] 'metrics' is a list, not a mapping of splits"),
    ("metric_not_a_number", _with_entry(metrics={"test": {"mae_mN": "low"}}), {},
     r"pipelines\[0\] metrics\['test'\]\['mae_mN'\] = 'low' is not a number"),
    ("time_not_a_number", _with_entry(train_time_s="fast"), {},
     r"pipelines\[0\] 'train_time_s' 'fast' is not a number"),
    ("model_outside_the_folder", _with_entry(model="../../elsewhere"), {},
     r"pipelines\[0\] 'model' '\.\./\.\./elsewhere' is not a relative path inside the study"),
    ("model_absolute", _with_entry(model="/etc"), {},
     r"pipelines\[0\] 'model' '/etc' is not a relative path inside the study folder"),
    ("section_a_list", _text({**DOCUMENT, "dataset": [1]}), {},
     r"results\.json: section 'dataset' is a list, not a mapping"),
    ("target_name_a_number", _text({**DOCUMENT, "target": {"name": 3}}), {},
     r"results\.json: target 'name' 3 is not text"),
    ("over_the_limit", _text(DOCUMENT), {"HYBRIDFORCE_MAX_JSON_BYTES": "64"},
     r"results\.json: \d+ B exceeds the limit of 64 B \(size of a results\.json, model\.json "
     r"or cell marker\); raise it with HYBRIDFORCE_MAX_JSON_BYTES=N"),
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "d16.h5"
    return simulate_dataset(path, preset="phantom", n_pairs=2, shape=(16, 16, 16), workers=1)


def _folder(tmp_path, content):
    folder = tmp_path / "study"
    folder.mkdir()
    path = folder / "results.json"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return folder


READERS = ["report", "stream", "load_study_results", "load_pipeline"]


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("content, env, pattern", [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_a_damaged_results_file_is_one_line_for_every_reader(content, env, pattern, reader,
                                                            dataset, tmp_path, capsys,
                                                            monkeypatch):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    folder = _folder(tmp_path, content)
    if reader in ("report", "stream"):
        argv = (["report", folder] if reader == "report" else
                ["stream", "--model", folder, "--source", f"dataset:{dataset}"])
        code, _, err = run_main(capsys, *argv)
        line = assert_one_line_error(code, err, 2, pattern)
        assert line.startswith(f"error: {folder}")
        assert not (folder / "report.pdf").exists()
    else:
        load = load_study_results if reader == "load_study_results" else load_pipeline
        with pytest.raises(InputError) as info:
            load(folder)
        assert "\n" not in str(info.value) and re.search(pattern, str(info.value))


def test_a_results_folder_that_is_a_file_or_missing_is_one_line(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "results.json").mkdir()
    for folder, pattern in [(tmp_path / "f", r"f is a file, not a study folder"),
                            (tmp_path / "none", r"study folder .*none does not exist"),
                            (tmp_path / "r", r"results\.json not found: .*r is not a "
                                             r"finished study folder")]:
        code, _, err = run_main(capsys, "report", folder)
        assert_one_line_error(code, err, 2, pattern)


# -- the arrays a report reads: damaged predictions and example pair ---------------------------
def _predictions(folder):
    (folder / "predictions").mkdir()
    np.savez(folder / "predictions" / "flow_ridge.npz", index=np.arange(4),
             split=np.array([0, 1, 2, 2]), y_true=np.zeros((4, 3)), y_pred=np.zeros((4, 3)))
    return folder / "predictions" / "flow_ridge.npz"


def _truncate(path):
    path.write_bytes(path.read_bytes()[:100])


def _object_array(path):
    np.savez(path, index=np.array([{"a": 1}], dtype=object), split=np.zeros(1),
             y_true=np.zeros((1, 3)), y_pred=np.zeros((1, 3)))


def _example_pair(folder):
    path = folder / "example_pair.npz"
    np.savez(path, reference=np.zeros((4, 4, 4)))
    return path


ARRAYS = [
    ("predictions_truncated", _predictions, _truncate,
     r"predictions/flow_ridge\.npz: damaged predictions file \("),
    ("predictions_not_a_zip", _predictions, lambda p: p.write_text("not a zip"),
     r"predictions/flow_ridge\.npz: damaged predictions file \(.*"),
    ("predictions_object_array", _predictions, _object_array,
     r"predictions/flow_ridge\.npz: damaged predictions file \(Object arrays cannot be loaded "
     r"when allow_pickle=False\)"),
    ("example_pair_truncated", _example_pair, _truncate,
     r"example_pair\.npz: damaged example pair \("),
]


@pytest.mark.parametrize("make, damage, pattern", [c[1:] for c in ARRAYS],
                         ids=[c[0] for c in ARRAYS])
def test_a_damaged_array_file_of_the_folder_is_one_line_for_the_report(make, damage, pattern,
                                                                       tmp_path, capsys):
    folder = _folder(tmp_path, _with_entry(predictions="predictions/flow_ridge.npz"))
    damage(make(folder))
    code, _, err = run_main(capsys, "report", folder)
    assert_one_line_error(code, err, 2, pattern)
    assert not (folder / "report.pdf").exists()


def test_the_undamaged_folder_reports(tmp_path, capsys):
    """The control of both families: the same folder, undamaged, builds its report."""
    folder = _folder(tmp_path, _with_entry(predictions="predictions/flow_ridge.npz"))
    _predictions(folder)
    code, out, _ = run_main(capsys, "report", folder)
    assert code == 0 and (folder / "report.pdf").is_file()
