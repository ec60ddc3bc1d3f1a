"""The command line's common behaviour: help, version, one-line errors."""

import subprocess
import sys

import pytest

from hybridforce.cli import build_parser, main


def test_every_command_has_help(capsys):
    parser = build_parser()
    commands = parser._subparsers._group_actions[0].choices
    for name in commands:
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert "usage" in capsys.readouterr().out


def test_unknown_command_is_a_one_line_error():
    proc = subprocess.run([sys.executable, "-m", "hybridforce", "simulat"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error:")
    assert "Traceback" not in proc.stderr


def test_unknown_benchmark_device_is_a_one_line_error(capsys):
    assert main(["bench", "flow", "--sizes", "16", "--device", "gpu"]) == 2
    assert capsys.readouterr().err == ("error: device 'gpu': expected 'auto', 'cpu', 'cuda' "
                                       "or 'cuda:N'\n")


def test_unknown_benchmark_suggests_nearest(capsys):
    assert main(["bench", "flwo"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'flow'" in err
