"""Fault family: a study's output folder and input file under faults — two runs at once, a
data set file that changes between or during runs, damaged feature chunks, done markers
whose outputs are gone or damaged.

Each case is one line: how the folder (or the data set) is damaged, and what ``study run``
must then do — stop with one ``error:`` line and exit 2 leaving the folder as it was, or
resume, recompute exactly what was damaged and nothing else, and exit 0.

The studies are tiny (24 phantom pairs at 16³, two ridge pipelines sharing one flow stage
in three feature chunks) and run in a workspace of relative paths, so that a finished study
can be copied for each case and resumed there.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from fault_checks import assert_one_line_error, run_main, snapshot

import hybridforce.locking as lock_module
from hybridforce.errors import InputError
from hybridforce.sim import simulate_dataset
from hybridforce.study import cells, runner
from hybridforce.study.executors import local_workers
from hybridforce.study.lock import lock_holder, process_start_ticks, study_lock

FLOW = {"flow": {"flow_params": {"levels": 2}}}
STUDY = {
    "name": "faults",
    "dataset": {"path": "d.h5"},
    "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
    "pipelines": [{"name": "flow_ridge", "features": [FLOW],
                   "estimator": {"ridge": {"alpha": 1.0}}},
                  {"name": "flow_ridge10", "features": [FLOW],
                   "estimator": {"ridge": {"alpha": 10.0}}}],
    "metrics": {"latency_pairs": 2},
    # cells in this process: the tests wrap the runner's cell functions
    "executor": {"kind": "local", "workers": 1, "feature_chunk": 8, "isolate": False},
    "report": {"enabled": False},
}
CHUNKS = 3  # 24 pairs in chunks of 8


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """Two data sets of the same configuration but another seed: the same size, other bytes
    (stored uncompressed, so that the sizes are equal)."""
    folder = tmp_path_factory.mktemp("data")
    paths = [simulate_dataset(folder / f"d{seed}.h5", preset="phantom", n_pairs=24,
                              shape=(16, 16, 16), seed=seed, workers=1, compression="none")
             for seed in (5, 6)]
    assert paths[0].stat().st_size == paths[1].stat().st_size
    return paths


def _workspace(folder: Path, dataset: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy2(dataset, folder / "d.h5")
    (folder / "s.yaml").write_text(yaml.safe_dump(STUDY, sort_keys=False))
    return folder


@pytest.fixture(scope="module")
def finished(tmp_path_factory, datasets):
    """A finished study workspace: ``d.h5``, ``s.yaml``, ``out/``."""
    work = _workspace(tmp_path_factory.mktemp("finished"), datasets[0])
    cwd = os.getcwd()
    os.chdir(work)
    try:
        assert runner.run_study("s.yaml", out="out") == Path("out")
    finally:
        os.chdir(cwd)
    return work


@pytest.fixture
def copy(finished, tmp_path, monkeypatch):
    """A copy of the finished workspace (times kept), as the working directory."""
    work = tmp_path / "work"
    shutil.copytree(finished, work, copy_function=shutil.copy2)
    monkeypatch.chdir(work)
    return work


def _kept(folder: Path) -> dict:
    """:func:`snapshot` of a study folder but its log, which records every run, failed too."""
    return {k: v for k, v in snapshot(folder).items() if k != "study.log"}


def _resume(capsys):
    return run_main(capsys, "study", "run", "s.yaml", "--out", "out", "--resume")


def _results(work: Path) -> dict:
    return json.loads((work / "out" / "results.json").read_text())


# -- two runs into one folder ------------------------------------------------------------------
@pytest.mark.parametrize("resume", [True, False], ids=["resume", "fresh"])
def test_a_second_run_into_a_locked_folder_is_one_line(resume, tmp_path, datasets, capsys,
                                                       monkeypatch):
    work = _workspace(tmp_path / "work", datasets[0])
    monkeypatch.chdir(work)
    (work / "out").mkdir()
    monkeypatch.setattr(runner, "_run_locked", _no_study)
    with study_lock(work / "out"):
        before = snapshot(work)
        code, _, err = run_main(capsys, "study", "run", "s.yaml", "--out", "out",
                                *(["--resume"] if resume else []))
        assert snapshot(work) == before
    assert_one_line_error(code, err, 2, rf"^error: out: another study run \(pid {os.getpid()} "
                          rf"on {socket.gethostname()}, started .*\) is writing this folder; "
                          "wait for it to finish or choose another --out$")
    assert not (work / "out" / "study.lock").exists()           # released with the holder


def test_a_folder_that_cannot_hold_the_lock_is_one_line(tmp_path, datasets, capsys,
                                                         monkeypatch):
    work = _workspace(tmp_path / "work", datasets[0])
    monkeypatch.chdir(work)
    (work / "out" / "study.lock").mkdir(parents=True)
    monkeypatch.setattr(runner, "_run_locked", _no_study)
    code, _, err = run_main(capsys, "study", "run", "s.yaml", "--out", "out", "--resume")
    assert_one_line_error(code, err, 2, r"^error: out: cannot create the lock file study\.lock "
                          r"\(Is a directory\)$")


def _no_study(*args, **kwargs):
    raise AssertionError("the study ran although another run holds its folder")


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _record(**changes) -> str:
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                       "start_ticks": process_start_ticks(os.getpid()),
                       "started": "2026-01-01T00:00:00+00:00", **changes})


def test_a_lock_file_left_by_a_killed_run_does_not_block(tmp_path, datasets, monkeypatch):
    work = _workspace(tmp_path / "work", datasets[0])
    monkeypatch.chdir(work)
    (work / "out").mkdir()
    (work / "out" / "study.lock").write_text(_record(pid=_dead_pid()))
    ran = []
    monkeypatch.setattr(runner, "_run_locked", lambda study, *a: ran.append(
        lock_holder(study.out / "study.lock")))
    runner.run_study("s.yaml", out="out", resume=True)
    assert ran and ran[0]["pid"] == os.getpid()        # the lock was ours while it ran
    assert not (work / "out" / "study.lock").exists()


# without flock (some network file systems), the file itself is the lock: (id, its record,
# whether a new run takes it over)
NO_FLOCK = [
    ("live_process", lambda: _record(), False),
    ("dead_process", lambda: _record(pid=_dead_pid()), True),
    ("pid_reused_by_another_process", lambda: _record(start_ticks=-1), True),
    ("other_host", lambda: _record(host="elsewhere", pid=_dead_pid()), False),
    ("unreadable", lambda: "{", False),
]


@pytest.mark.parametrize("record, taken_over", [c[1:] for c in NO_FLOCK],
                         ids=[c[0] for c in NO_FLOCK])
def test_without_flock_a_stale_lock_is_taken_over_and_a_live_one_refused(record, taken_over,
                                                                         tmp_path,
                                                                         monkeypatch):
    def no_flock(fd, operation):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(lock_module.fcntl, "flock", no_flock)
    written = record()
    (tmp_path / "study.lock").write_text(written)
    if taken_over:
        with study_lock(tmp_path) as path:
            assert lock_holder(path)["pid"] == os.getpid()
        assert not path.exists()
    else:
        with pytest.raises(InputError, match=r"another study run .* is writing this folder"):
            with study_lock(tmp_path):
                pass
        assert (tmp_path / "study.lock").read_text() == written     # left as it was


# -- the data set file changed between a run and --resume ----------------------------------------
def _other_data(work, datasets):
    shutil.copy(datasets[1], work / "d.h5")


def _append(work, datasets):
    with open(work / "d.h5", "ab") as f:
        f.write(b"\0" * 10)


def _flip_a_byte(work, datasets):
    path = work / "d.h5"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def _touch(work, datasets):
    os.utime(work / "d.h5", ns=(1, 10**18))


CHANGED_BETWEEN = [
    ("another_data_set_of_the_same_size", _other_data,
     r"^error: d\.h5: the data set file changed since the previous run of out \(other content "
     r"of the same size, modified .* -> .*\); the results would mix two data sets, so the "
     r"study stopped; restore the file and rerun with --resume, or run into a new --out$"),
    ("bytes_appended", _append, r"d\.h5: the data set file changed since the previous run of "
     r"out \(size (\d+) -> \d+ bytes, modified"),
    ("one_byte_flipped", _flip_a_byte, r"\(other content of the same size"),
]


@pytest.mark.slow
@pytest.mark.parametrize("change, pattern", [c[1:] for c in CHANGED_BETWEEN],
                         ids=[c[0] for c in CHANGED_BETWEEN])
def test_a_data_set_changed_since_the_previous_run_stops_the_resume(change, pattern, copy,
                                                                    datasets, capsys):
    before = _kept(copy / "out")
    change(copy, datasets)
    code, _, err = _resume(capsys)
    assert_one_line_error(code, err, 2, pattern)
    assert _kept(copy / "out") == before


@pytest.mark.slow
def test_a_deleted_data_set_is_reported_by_the_study_file_check(copy, capsys):
    """The study file's check lists its problems, one line each, before anything runs."""
    before = _kept(copy / "out")
    (copy / "d.h5").unlink()
    code, _, err = _resume(capsys)
    assert code == 2 and "Traceback" not in err
    assert err.splitlines() == ["error: s.yaml: 1 problem",
                                f"  line 3, dataset.path: no such dataset file 'd.h5' "
                                f"(relative to {copy})"]
    assert _kept(copy / "out") == before


@pytest.mark.slow
def test_a_data_set_only_touched_resumes_without_refitting(copy, datasets, capsys):
    markers = snapshot(copy / "out" / "cells")
    _touch(copy, datasets)
    code, _, err = _resume(capsys)
    assert code == 0, err
    assert snapshot(copy / "out" / "cells") == markers


# -- the data set file changed while the study ran ---------------------------------------------
def _replace_after_first(monkeypatch, name, datasets):
    """Wrap the runner's cell function ``name``: after its first call, the data set file is
    replaced by another (as ``mv`` would)."""
    real = getattr(runner, name)
    calls = []

    def cell(spec):
        result = real(spec)
        calls.append(spec)
        if len(calls) == 1:
            shutil.copy(datasets[1], "d.new.h5")
            os.replace("d.new.h5", "d.h5")
        return result

    monkeypatch.setattr(runner, name, cell)
    return calls


@pytest.mark.slow
@pytest.mark.parametrize("stage", ["feature_cell", "pipeline_cell"])
def test_a_data_set_replaced_during_the_run_stops_the_study(stage, tmp_path, datasets, capsys,
                                                            monkeypatch):
    work = _workspace(tmp_path / "work", datasets[0])
    monkeypatch.chdir(work)
    calls = _replace_after_first(monkeypatch, stage, datasets)
    code, _, err = run_main(capsys, "-q", "study", "run", "s.yaml", "--out", "out")
    assert_one_line_error(code, err, 2, r"^error: d\.h5: the data set file changed while the "
                          r"study ran \(other content of the same size, modified .*\); the "
                          "results would mix two data sets, so the study stopped")
    assert len(calls) == 1                                      # no cell after the change
    assert not (work / "out" / "results.json").exists()
    if stage == "pipeline_cell":
        assert len(list((work / "out" / "cells").iterdir())) == 1


# -- damaged feature chunks are recomputed on --resume -------------------------------------------
def _chunk(work, k=0) -> Path:
    (stage,) = (work / "out" / "features").iterdir()
    return stage / f"chunk-{k:04d}.npz"


def _np_savez_without_names(work):
    with np.load(_chunk(work)) as z:
        np.savez(_chunk(work), index=z["index"], features=z["features"], time_s=z["time_s"])


CHUNK_DAMAGE = [
    ("truncated", lambda w: _chunk(w).write_bytes(_chunk(w).read_bytes()[:300]),
     r"damaged feature chunk \(BadZipFile: File is not a zip file\)"),
    ("emptied", lambda w: _chunk(w).write_bytes(b""),
     r"damaged feature chunk \(EOFError: No data left in file\)"),
    ("garbage", lambda w: _chunk(w).write_bytes(os.urandom(4096)),
     r"damaged feature chunk \(.+\)"),
    ("crc_error", lambda w: _flip_in_the_middle(_chunk(w)), r"damaged feature chunk \(.+\)"),
    ("another_chunk", lambda w: shutil.copy(_chunk(w, 1), _chunk(w)),
     r"it holds other samples than expected"),
    ("an_array_missing", _np_savez_without_names,
     r"damaged feature chunk \(KeyError: 'names is not a file in the archive'\)"),
]


def _flip_in_the_middle(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


@pytest.mark.slow
@pytest.mark.parametrize("damage, logged", [c[1:] for c in CHUNK_DAMAGE],
                         ids=[c[0] for c in CHUNK_DAMAGE])
def test_a_damaged_feature_chunk_is_recomputed_on_resume(damage, logged, copy, finished,
                                                         capsys):
    damage(copy)
    code, _, err = _resume(capsys)
    assert code == 0, err
    log = (copy / "out" / "study.log").read_text()
    assert re.search(re.escape(str(_chunk(copy).relative_to(copy))) + ": " + logged +
                     "; recomputing it", log), log[-2000:]
    chunks = [cells.feature_chunk_problem(_chunk(copy, k), range(8 * k, 8 * k + 8))
              for k in range(CHUNKS)]
    assert chunks == [None] * CHUNKS
    with np.load(_chunk(copy)) as got, np.load(_chunk(finished)) as expected:
        np.testing.assert_array_equal(got["features"], expected["features"])
    assert "features: 1 chunk cells to compute" in log


# -- done markers whose outputs are gone or damaged: that run is refitted, no other ------------
def _out(work, relative):
    return work / "out" / relative


MARKER_DAMAGE = [
    ("model_folder_deleted", lambda w: shutil.rmtree(_out(w, "models/flow_ridge")),
     "models/flow_ridge is missing"),
    ("model_manifest_deleted", lambda w: _out(w, "models/flow_ridge/pipeline.json").unlink(),
     "models/flow_ridge/pipeline.json is missing"),
    ("predictions_deleted", lambda w: _out(w, "predictions/flow_ridge.npz").unlink(),
     "predictions/flow_ridge.npz is missing"),
    ("predictions_truncated", lambda w: _out(w, "predictions/flow_ridge.npz").write_bytes(
        _out(w, "predictions/flow_ridge.npz").read_bytes()[:200]),
     r"predictions/flow_ridge.npz is damaged \(BadZipFile\)"),
    ("estimator_tensors_truncated", lambda w: _out(
        w, "models/flow_ridge/estimator/model.safetensors").write_bytes(_out(
            w, "models/flow_ridge/estimator/model.safetensors").read_bytes()[:100]),
     r"models/flow_ridge is damaged"),
    ("estimator_manifest_truncated", lambda w: _out(
        w, "models/flow_ridge/estimator/model.json").write_text('{"class": '),
     r"models/flow_ridge is damaged"),
    ("estimator_tensors_deleted", lambda w: _out(
        w, "models/flow_ridge/estimator/model.safetensors").unlink(),
     r"models/flow_ridge is damaged"),
    ("marker_truncated", lambda w: _out(w, "cells/flow_ridge.json").write_text('{"key": "a'),
     r"cells/flow_ridge.json is not valid JSON: Unterminated string"),
    ("marker_a_list", lambda w: _out(w, "cells/flow_ridge.json").write_text("[]"),
     "flow_ridge: configuration changed or run failed; refitting"),
]


@pytest.mark.slow
@pytest.mark.parametrize("damage, logged", [c[1:] for c in MARKER_DAMAGE],
                         ids=[c[0] for c in MARKER_DAMAGE])
def test_a_run_whose_saved_outputs_are_damaged_is_refitted_on_resume(damage, logged, copy,
                                                                     capsys):
    untouched = snapshot(copy / "out" / "models" / "flow_ridge10")
    before = _results(copy)
    damage(copy)
    code, _, err = _resume(capsys)
    assert code == 0, err
    log = (copy / "out" / "study.log").read_text()
    assert re.search(logged, log), log[-2000:]
    assert "pipelines: 1 cells to run, 1 already finished" in log
    assert snapshot(copy / "out" / "models" / "flow_ridge10") == untouched
    assert cells.saved_outputs_problem(copy / "out", _results(copy)["pipelines"][0]) is None
    for old, new in zip(before["pipelines"], _results(copy)["pipelines"]):
        assert new["metrics"]["test"]["mae_mN"] == pytest.approx(old["metrics"]["test"]
                                                                 ["mae_mN"], rel=1e-12)


# -- what a study may ask of this machine ---------------------------------------------------------
@pytest.mark.parametrize("asked", [10_000, 3])
def test_local_workers_are_capped_at_the_cpus_available(asked, caplog):
    available = len(os.sched_getaffinity(0))
    assert local_workers(asked) == min(asked, available)
    assert ("CPUs available" in caplog.text) == (asked > available)


# -- --resume pointed at another data set or into another study's folder ----------------------
def _edited_copy_of_the_data(work: Path) -> None:
    """d2.h5: a copy of d.h5 (the same HDF5 file uid) whose volumes were changed."""
    import h5py

    shutil.copy(work / "d.h5", work / "d2.h5")
    with h5py.File(work / "d2.h5", "r+") as f:
        f["deformed"][...] = np.roll(f["deformed"][()], 3, axis=2)


@pytest.mark.slow
def test_resume_on_an_edited_copy_of_the_data_recomputes_its_features(copy, capsys):
    """The copy keeps the file's uid; the features and fits follow its content instead."""
    _edited_copy_of_the_data(copy)
    before = _results(copy)["pipelines"][0]["metrics"]["test"]["mae_mN"]
    doc = yaml.safe_load((copy / "s.yaml").read_text())
    doc["dataset"]["path"] = "d2.h5"
    (copy / "s.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    code, _, err = _resume(capsys)
    assert code == 0, err
    resumed = _results(copy)["pipelines"][0]["metrics"]["test"]["mae_mN"]
    # a fresh study on the edited copy scores what the resumed one scores
    code, _, err = run_main(capsys, "study", "run", "s.yaml", "--out", "fresh")
    assert code == 0, err
    fresh = json.loads((copy / "fresh" / "results.json").read_text())
    assert resumed == pytest.approx(fresh["pipelines"][0]["metrics"]["test"]["mae_mN"])
    assert resumed != pytest.approx(before)


def test_resume_into_the_folder_of_another_study_is_one_line(copy, capsys):
    before = _kept(copy / "out")
    doc = yaml.safe_load((copy / "s.yaml").read_text())
    doc["name"] = "another"
    (copy / "s.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    code, _, err = _resume(capsys)
    assert_one_line_error(code, err, 2, r"^error: out: holds the study 'faults', not "
                                        r"'another'; --resume continues the same study")
    assert _kept(copy / "out") == before
