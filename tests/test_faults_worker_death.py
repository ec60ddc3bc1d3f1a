"""A worker process that dies in native code mid-cell loses that cell only.

The study runs as a user runs it (``hybridforce study run`` in its own process group, one
worker). While the worker trains the CNN, the test sends it SIGSEGV, as a faulting native
kernel would: the study must go on with a fresh worker, record the CNN as failed with the
signal, keep every other cell, write ``results.json`` and the report, and exit 1; then
``--resume`` must run the failed cell alone and complete the study.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from fault_checks import ROOT

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")]

SIM = {"preset": "phantom", "n_pairs": 36, "shape": [16, 16, 16], "seed": 3}
# a budget-bound CNN: still training when the signal comes, quick when resumed
CNN = {"architecture": "siamcnn", "width": 4, "batch_size": 8, "learning_rate": 1e-3,
       "max_epochs": 10_000, "patience": 10_000, "max_train_time_s": 6.0,
       "mixed_precision": False}


def _workers_of(pid: int) -> list[int]:
    """Spawned multiprocessing workers whose parent is ``pid``."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and b"spawn_main" in cmdline:
            found.append(int(stat.parent.name))
    return found


def _no_core_files():
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


def _hybridforce(args, cwd: Path) -> subprocess.Popen:
    env = {**os.environ,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-m", "hybridforce", *map(str, args)], cwd=cwd,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=_no_core_files)


def _kill_the_worker_during_training(proc: subprocess.Popen, out: Path) -> None:
    """Wait for the features (3 chunks per stage), then for the worker to be well into
    the CNN cell (which the runner starts first), and send it SIGSEGV."""
    deadline = time.monotonic() + 120
    while len(list(out.glob("features/*/chunk-*.npz"))) < 3:
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "no features within 120 s"
        time.sleep(0.1)
    time.sleep(2.5)
    workers = _workers_of(proc.pid)
    assert len(workers) == 1, workers
    assert not (out / "cells" / "siamcnn.json").exists(), "the CNN finished too soon"
    os.kill(workers[0], signal.SIGSEGV)


def test_a_worker_killed_mid_cell_loses_that_cell_only_and_resume_completes(tmp_path):
    study = {"name": "crash", "dataset": {"simulate": SIM, "cache_dir": str(tmp_path)},
             "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
             "pipelines": [{"name": "surface_ridge", "features": ["surface"],
                            "estimator": "ridge"},
                           {"name": "siamcnn", "cnn": CNN}],
             "metrics": {"latency_pairs": 2},
             "executor": {"kind": "local", "workers": 1, "feature_chunk": 12},
             "report": {"enabled": True}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(study, sort_keys=False))
    out = tmp_path / "out"

    proc = _hybridforce(["-q", "study", "run", "s.yaml", "--out", out], tmp_path)
    try:
        _kill_the_worker_during_training(proc, out)
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 1, err
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("error: 1 run(s) failed: siamcnn"), err
    doc = json.loads((out / "results.json").read_text())
    status = {p["name"]: p for p in doc["pipelines"]}
    assert status["surface_ridge"]["status"] == "done"
    assert status["siamcnn"]["status"] == "failed"
    assert "worker process died with SIGSEGV" in status["siamcnn"]["error"]
    assert doc["study"]["status"] == "complete"
    assert (out / "report.pdf").stat().st_size > 0
    ridge_marker = out / "cells" / "surface_ridge.json"
    stamp = ridge_marker.stat().st_mtime_ns

    resumed = subprocess.run([sys.executable, "-m", "hybridforce", "-q", "study", "run",
                              "s.yaml", "--out", out, "--resume"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=180,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert resumed.returncode == 0, resumed.stderr
    doc = json.loads((out / "results.json").read_text())
    assert [p["status"] for p in doc["pipelines"]] == ["done", "done"]
    assert ridge_marker.stat().st_mtime_ns == stamp        # only the failed cell ran again


def test_workers_end_with_their_parent_on_sigterm(tmp_path):
    """SIGTERM (or SIGKILL) of ``study run`` leaves no worker computing for nobody."""
    study = {"name": "term", "dataset": {"simulate": SIM, "cache_dir": str(tmp_path)},
             "split": {"kind": "random", "ratios": [0.6, 0.2, 0.2], "seed": 1},
             "pipelines": [{"name": "a", "cnn": CNN}, {"name": "b", "cnn": CNN}],
             "metrics": {"latency_pairs": 2},
             "executor": {"kind": "local", "workers": 2, "feature_chunk": 12},
             "report": {"enabled": False}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(study, sort_keys=False))
    proc = _hybridforce(["-q", "study", "run", "s.yaml", "--out", tmp_path / "out"], tmp_path)
    try:
        deadline = time.monotonic() + 120
        while len(_workers_of(proc.pid)) < 2:
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no workers within 120 s"
            time.sleep(0.2)
        workers = _workers_of(proc.pid)
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        alive = workers
        while alive and time.monotonic() < deadline:
            time.sleep(0.2)
            alive = [w for w in workers if _running(w)]
        assert not alive, f"workers {alive} outlived their parent"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.network
def test_a_local_dask_cluster_listens_on_loopback_only():
    psutil = pytest.importorskip("psutil")
    from hybridforce.study.executors import DaskExecutor

    with DaskExecutor(workers=1) as executor:
        executor._get_client()
        me = psutil.Process()
        listening = [c for p in [me, *me.children(recursive=True)]
                     for c in p.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
        assert listening, "the cluster opened no socket?"
        assert {c.laddr.ip for c in listening} <= {"127.0.0.1"}, listening
