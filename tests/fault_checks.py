"""What every fault case asserts: the exit code, one ``error:`` line, no traceback.

Shared by the ``test_faults_*`` families. A command is run in this process through
:func:`hybridforce.cli.main` (fast; an uncaught exception fails the test, which is the
traceback a user would see) or, where the process itself matters (a closed pipe), as a
subprocess of this checkout.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from hybridforce.cli import main

#: The checkout under test, put first on the path of subprocesses started elsewhere.
ROOT = Path(__file__).resolve().parents[1]


def run_main(capsys, *argv) -> tuple[int, str, str]:
    """``main(argv)`` in this process: ``(exit code, stdout, stderr)``.

    A usage error (argparse's ``SystemExit``) is returned as its code like any other.
    """
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def run_subprocess(*argv, cwd=None, env=None, close_stdout=False) -> tuple[int, str, str]:
    """``python -m hybridforce argv`` of this checkout: ``(exit code, stdout, stderr)``.

    ``close_stdout`` closes the reading end of its standard output at once, as ``| head``
    does when it has read what it wanted.
    """
    env = {**os.environ, **(env or {}),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "hybridforce", *map(str, argv)], cwd=cwd,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    if close_stdout:
        proc.stdout.close()
        err = proc.stderr.read()
        proc.wait()
        return proc.returncode, "", err
    out, err = proc.communicate()
    return proc.returncode, out, err


def assert_one_line_error(code, err: str, expected_code: int, pattern: str) -> str:
    """The command exited ``expected_code`` with exactly one ``error:`` line matching
    ``pattern`` (a regular expression) and no traceback; returns that line."""
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, err
    assert code == expected_code, (code, err)
    assert re.search(pattern, errors[0]), (pattern, errors[0])
    # nothing of the message spills onto further lines
    after = err.splitlines()[err.splitlines().index(errors[0]) + 1:]
    assert not any(line.startswith(" ") for line in after), err
    return errors[0]


def snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    """``{relative path: (size, mtime_ns)}`` of every file under ``folder``."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}
