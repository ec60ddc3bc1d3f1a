"""Fault family: outputs that must not be written — special files (a named pipe, a device,
a dangling link) even with ``--force``, what a command reads (its data set, its study
folder), and study folders whose links lead elsewhere or whose sections are forged.

Each case is one line: the command's arguments (with ``{placeholders}`` for the paths made
here) and the one ``error:`` line expected; nothing is written in place of the target.
"""

from __future__ import annotations

import json
import os
import shutil
import stat

import pytest
from fault_checks import assert_one_line_error, run_main


@pytest.fixture
def work(stream_study, tmp_path, monkeypatch):
    """A working folder with a copy of a fitted study, its data set and special files."""
    study_dir, data, _ = stream_study
    monkeypatch.chdir(tmp_path)
    shutil.copytree(study_dir, tmp_path / "study")
    shutil.copy(data, tmp_path / "d.h5")
    for name in ("pipe.csv", "pipe.png", "pipe.h5", "pipe.yaml"):
        os.mkfifo(tmp_path / name)
    (tmp_path / "dangling.csv").symlink_to(tmp_path / "nowhere.csv")
    return tmp_path


CASES = [
    ("predict_onto_a_pipe", ["predict", "d.h5", "--model", "study", "-o", "pipe.csv",
                             "--force"], r"pipe\.csv: is a named pipe"),
    ("predict_onto_a_dangling_link", ["predict", "d.h5", "--model", "study", "-o",
                                      "dangling.csv"], r"dangling\.csv: is a link to nothing"),
    ("predict_onto_its_data_set", ["predict", "d.h5", "--model", "study", "-o", "d.h5",
                                   "--force"], r"d\.h5: is the data set being predicted"),
    ("predict_into_its_study", ["predict", "d.h5", "--model", "study", "-o",
                                "study/results.json", "--force"],
     r"study/results\.json: lies in the study folder study; write the predictions CSV "
     r"elsewhere"),
    ("view_onto_a_pipe", ["view", "d.h5", "--index", "0", "-o", "pipe.png", "--force"],
     r"pipe\.png: is a named pipe"),
    ("simulate_onto_a_pipe", ["simulate", "--shape", "16", "16", "16", "--pairs", "4", "-o",
                              "pipe.h5", "--force"], r"pipe\.h5: is a named pipe"),
    ("init_onto_a_pipe", ["study", "init", "pipe.yaml", "--force"],
     r"pipe\.yaml: is a named pipe"),
    ("bench_repeats_unbounded", ["bench", "simulate", "--repeats", "100000000000"],
     r"--repeats: expected a whole number in 1\.\.10,000"),
    ("bench_samples_unbounded", ["bench", "estimators", "--samples", "10000000000"],
     r"--samples: expected a whole number in 1\.\.1,000,000"),
]


@pytest.mark.parametrize("args, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_an_output_that_must_not_be_written_is_one_line(work, args, pattern, capsys):
    before = {p.name: p.lstat().st_mode for p in work.iterdir()}
    code, _, err = run_main(capsys, *args)
    assert_one_line_error(code, err, 2, pattern)
    after = {p.name: p.lstat().st_mode for p in work.iterdir()}
    assert after == before                      # nothing replaced, nothing new
    assert stat.S_ISFIFO((work / "pipe.csv").lstat().st_mode)


def _forge(study, edit):
    path = study / "results.json"
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


FORGED = [
    ("dataset_shape_text", lambda d: d["dataset"].update(shape="abc"),
     r"dataset 'shape' 'abc' is not three positive whole numbers"),
    ("dataset_spacing_text", lambda d: d["dataset"].update(spacing_mm="abc"),
     r"dataset 'spacing_mm' 'abc' is not three positive numbers"),
    ("dataset_negative_shape", lambda d: d["dataset"].update(shape=[-1, 16, 16]),
     r"dataset 'shape' \[-1, 16, 16\]"),
]


@pytest.mark.parametrize("edit, pattern", [c[1:] for c in FORGED], ids=[c[0] for c in FORGED])
def test_a_forged_results_section_is_one_line(work, edit, pattern, capsys):
    _forge(work / "study", edit)
    code, _, err = run_main(capsys, "predict", "d.h5", "--model", "study", "-o", "p.csv")
    assert_one_line_error(code, err, 2, pattern)


def test_models_linked_out_of_the_study_folder_are_refused(work, capsys):
    elsewhere = work / "elsewhere"
    shutil.move(work / "study" / "models", elsewhere)
    (work / "study" / "models").symlink_to(elsewhere)
    code, _, err = run_main(capsys, "predict", "d.h5", "--model", "study", "-o", "p.csv")
    assert_one_line_error(code, err, 2, r"leads out of the study folder")
    assert not (work / "p.csv").exists()
