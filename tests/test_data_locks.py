"""One writer per output data set: a second ``simulate`` or ``import`` with the same output
(or ``--resume`` beside a running one) is one line naming the holder, and the first run's
file is untouched."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from fault_checks import ROOT, assert_one_line_error, run_main

from hybridforce.data import DatasetWriter, load_dataset
from hybridforce.errors import InputError

SHAPE = (8, 8, 8)


def _writer(path, **kwargs):
    return DatasetWriter(path, shape=SHAPE, spacing_mm=(0.01, 0.05, 0.05), n_references=1,
                         n_samples=1, **kwargs)


def test_a_second_writer_of_the_same_data_set_is_refused(tmp_path):
    path = tmp_path / "d.h5"
    first = _writer(path).open()
    with pytest.raises(InputError, match=rf"^{path}: another process \(pid {os.getpid()} on "
                       r".*\) is writing this data set; wait for it to finish or choose "
                       r"another output$"):
        _writer(path, resume=True).open()
    first.write_reference(0, np.zeros(SHAPE))
    first.write_sample(0, reference_index=0, deformed=np.zeros(SHAPE), force=[0, 0, 0])
    assert first.close() == path and not path.with_name("d.h5.lock").exists()
    with _writer(tmp_path / "e.h5") as w:        # the lock is per data set
        w.write_reference(0, np.zeros(SHAPE))
        w.write_sample(0, reference_index=0, deformed=np.zeros(SHAPE), force=[0, 0, 1])
    assert len(load_dataset(path)) == 1


@pytest.mark.slow
def test_simulate_beside_a_running_simulate_of_the_same_output(tmp_path, capsys):
    out = tmp_path / "s.h5"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get(
        "PYTHONPATH", "")])}
    first = subprocess.Popen([sys.executable, "-m", "hybridforce", "-q", "simulate", "--shape",
                              "32", "32", "32", "--pairs", "4000", "-o", str(out)],
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             start_new_session=True)
    try:
        partial = out.with_name("s.h5.partial")
        deadline = time.monotonic() + 60
        while not partial.exists():
            assert first.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        for extra in ([], ["--resume"], ["--force"]):
            code, _, err = run_main(capsys, "simulate", "--shape", 32, 32, 32, "--pairs",
                                    4000, "-o", out, *extra)
            assert_one_line_error(code, err, 2, r"s\.h5: another process \(pid \d+ on .*\) "
                                  r"is writing this data set")
            assert partial.exists() and first.poll() is None   # the first run goes on
    finally:
        os.killpg(first.pid, signal.SIGKILL)
        first.wait()
