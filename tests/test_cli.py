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


def test_study_run_exits_1_when_a_run_failed(tmp_path, monkeypatch, capsys):
    """Results and report are kept, but a partly failed study is not a success."""
    import json

    import hybridforce.study as study

    out = tmp_path / "out"
    out.mkdir()
    entry = {"run": "flow_gp", "status": "failed", "error": "boom", "metrics": {}}
    ok = {"run": "flow_ridge", "status": "done", "train_time_s": 0.1,
          "latency_ms_median": 1.0,
          "metrics": {"test": {"mae_mN": 5.0, "mae_std_mN": 1.0, "acc": 0.9, "rmae": 0.2,
                               "r2": 0.8}}}
    (out / "results.json").write_text(json.dumps({"schema": "hybridforce.results",
                                                   "schema_version": 2,
                                                   "pipelines": [ok, entry]}))
    monkeypatch.setattr(study, "run_study", lambda *a, **k: out)
    assert main(["study", "run", str(tmp_path / "any.yaml")]) == 1
    err = capsys.readouterr().err
    assert "1 run(s) failed: flow_gp" in err
    entry["status"] = "done"
    entry.update(ok, run="flow_gp")
    (out / "results.json").write_text(json.dumps({"schema": "hybridforce.results",
                                                   "schema_version": 2,
                                                   "pipelines": [ok, entry]}))
    assert main(["study", "run", str(tmp_path / "any.yaml")]) == 0


@pytest.mark.parametrize("command", [
    ["simulate", "--preset", "phantom"],
    ["import", "folder", "no-such-folder"],
])
def test_a_working_grid_below_four_voxels_is_refused_when_parsed(command, tmp_path, capsys):
    """The same message as the library's, before any input is read or output written."""
    from hybridforce.errors import InputError
    from hybridforce.grid import check_grid_shape

    out = tmp_path / "small.h5"
    with pytest.raises(SystemExit) as exc:
        main([*command, "-o", str(out), "--shape", "16", "3", "16"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    with pytest.raises(InputError) as library:
        check_grid_shape((16, 3, 16))
    assert err == f"error: hybridforce {command[0]}: argument --shape: {library.value}\n"
    assert "at least 4 voxels" in err
    assert list(tmp_path.iterdir()) == []
    # four voxels per axis passes the parser
    args = build_parser().parse_args([*command, "-o", str(out), "--shape", "4", "4", "4"])
    assert args.shape == (4, 4, 4)
