"""Ctrl-C in a terminal: SIGINT to the whole process group, worker processes included.

The command must end within seconds with one line ``error: interrupted`` and exit code 130,
with no worker's traceback, no worker left running, and no finished file in place of the
``.partial`` one. The interrupt comes at several moments, since a worker interrupted at a
bad moment (holding a lock of the pool's queues) used to hang the whole command.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fault_checks import ROOT

pytestmark = pytest.mark.skipif(not hasattr(os, "killpg"), reason="needs process groups")


def _group_alive(pgid: int) -> list[str]:
    """Processes of group ``pgid`` still running (zombies, already ended, are not)."""
    if not Path("/proc").is_dir():
        return []
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(stat.parent.name)
    return alive


def _interrupt(argv, cwd: Path, started, delay: float):
    """Start ``python -m hybridforce argv`` in a new session, wait until ``started()`` and
    then ``delay`` seconds, send SIGINT to its group; ``(exit code, stderr, seconds)``."""
    env = {**os.environ,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "hybridforce", *map(str, argv)], cwd=cwd,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while not started() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, f"ended before the interrupt: {proc.stderr.read()}"
        time.sleep(delay)
        assert proc.poll() is None, f"ended before the interrupt: {proc.stderr.read()}"
        os.killpg(proc.pid, signal.SIGINT)
        sent = time.monotonic()
        try:
            _, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            pytest.fail(f"no exit within 20 s of Ctrl-C (delay {delay} s)")
        elapsed = time.monotonic() - sent
        time.sleep(0.5)    # workers a clean exit stopped are gone by now
        assert not _group_alive(proc.pid), "worker processes left running"
        return proc.returncode, err, elapsed
    finally:
        if proc.poll() is None or _group_alive(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_ctrl_c_stops_a_simulation_with_workers_at_any_moment(tmp_path):
    # 4,000 pairs take about a minute on 2 cores: far longer than the last interrupt's
    # 1.5 s on any machine, so that the interrupt always finds the simulation running
    # (400 pairs finished before it on a fast machine)
    for attempt, delay in enumerate((0.0, 0.7, 1.5)):   # pool starting, then rendering
        out = tmp_path / f"run{attempt}" / "b.h5"
        out.parent.mkdir()
        partial = out.with_name(out.name + ".partial")
        code, err, elapsed = _interrupt(
            ["simulate", "--shape", 32, 32, 32, "--pairs", 4000, "--workers", 2, "-o", out],
            out.parent, partial.exists, delay)
        assert "Traceback" not in err, err
        assert "Process ForkPoolWorker" not in err, err
        assert code == 130, (code, err)
        assert err.strip().splitlines()[-1] == "error: interrupted", err
        assert elapsed < 20
        assert not out.exists() and partial.exists()    # nothing passes for a finished file


def test_a_recorded_interrupt_in_a_finaliser_is_not_printed(monkeypatch):
    """Ctrl-C that lands in a weakref callback (as it did in the simulation's pool) is
    recorded, not printed as 'Exception ignored ... Traceback'; other errors of finalisers
    still are."""
    import weakref

    from hybridforce import interrupts

    class Thing:
        pass

    def interrupted_callback(ref):
        interrupts._INTERRUPTED.set()            # what the SIGINT handler does first
        raise KeyboardInterrupt

    def broken_callback(ref):
        raise ValueError("a real bug")

    printed = []                                         # what Python would print
    monkeypatch.setattr(sys, "unraisablehook", lambda u: printed.append(u.exc_value))
    with interrupts.recording_interrupts():
        thing = Thing()
        ref = weakref.ref(thing, interrupted_callback)
        del thing
        assert interrupts.interrupted()
        other = Thing()
        ref2 = weakref.ref(other, broken_callback)
        del other
    assert [type(e).__name__ for e in printed] == ["ValueError"]   # a real bug: not hidden
    assert ref() is None and ref2() is None
