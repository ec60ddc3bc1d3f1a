"""A full disk is not bad input: the writers of ``study init``, ``predict``, ``view`` and
``report`` end in one line with exit 1 (the README's promise), not exit 2, and leave no
half-written file behind. The disk fills up by fault injection: the writer's own write
raises ``ENOSPC`` as the kernel would."""

from __future__ import annotations

import errno
import os
import shutil

import pytest
from fault_checks import assert_one_line_error, run_main


def _full(path, *args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def test_study_init_on_a_full_disk_is_exit_1(tmp_path, capsys, monkeypatch):
    from hybridforce.study import template

    monkeypatch.setattr(template, "atomic_write_text", _full)
    code, _, err = run_main(capsys, "study", "init", tmp_path / "s.yaml")
    assert_one_line_error(code, err, 1, r"no space left on the device: .*s\.yaml")
    assert not (tmp_path / "s.yaml").exists()


@pytest.mark.slow
def test_predict_view_and_report_on_a_full_disk_are_exit_1(tmp_path, capsys, monkeypatch,
                                                           stream_study):
    from hybridforce import prediction
    from hybridforce.report import pair_view

    study_dir, data, _ = stream_study
    monkeypatch.setattr(prediction, "atomic_write_text", _full)
    code, _, err = run_main(capsys, "predict", "--model", study_dir, data, "-o",
                            tmp_path / "p.csv")
    assert_one_line_error(code, err, 1, r"no space left on the device: .*p\.csv")
    assert not (tmp_path / "p.csv").exists()

    def full_save(self, path, *args, **kwargs):
        _full(path)

    monkeypatch.setattr(pair_view.Figure, "savefig", full_save, raising=False)
    code, _, err = run_main(capsys, "view", data, "--index", "0", "-o", tmp_path / "v.png")
    assert_one_line_error(code, err, 1, r"no space left on the device")
    assert not list(tmp_path.glob("v*.png"))

    from hybridforce.results.table import Table

    study = tmp_path / "study"
    shutil.copytree(study_dir, study)              # the shared fixture stays as it is
    monkeypatch.setattr(Table, "to_csv", _full)
    code, _, err = run_main(capsys, "report", study)
    assert_one_line_error(code, err, 1, r"no space left on the device")
    assert not (study / "report.pdf").exists()
