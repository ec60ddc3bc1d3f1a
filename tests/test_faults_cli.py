"""Fault family: the command line itself — closed pipes, grids and outputs refused before any
work, machine limits as one line.

Each case is one line of a table: the command, what is set up first, the exit code and the
one ``error:`` line expected; every case also checks that no traceback is printed and that
nothing was written or replaced.
"""

from __future__ import annotations

import errno
import shutil

import pytest
from fault_checks import assert_one_line_error, run_main, run_subprocess, snapshot

import hybridforce.cli as cli
import hybridforce.sim.dataset as sim_dataset
from hybridforce.errors import InputError
from hybridforce.sim import simulate_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "d16.h5"
    return simulate_dataset(path, preset="phantom", n_pairs=2, shape=(16, 16, 16), workers=1)


@pytest.fixture(scope="module")
def study_file(tmp_path_factory, dataset):
    path = tmp_path_factory.mktemp("study") / "s.yaml"
    path.write_text(f"name: s\ndataset: {{path: {dataset}}}\n"
                    "pipelines: [{name: p, features: [flow], estimator: ridge}]\n")
    return path


# -- a reader that went away: quiet, exit 141 (128 + SIGPIPE); argparse's own help is quiet 0
BROKEN_PIPE = [
    ("info", ["info", "{data}"], 141),
    ("info_json", ["info", "{data}", "--json"], 141),
    ("study_validate", ["study", "validate", "{study}"], 141),
    ("study_init", ["study", "init", "{tmp}/t.yaml"], 141),
    ("help", ["--help"], 0),
]


@pytest.mark.parametrize("argv, code", [c[1:] for c in BROKEN_PIPE],
                         ids=[c[0] for c in BROKEN_PIPE])
def test_a_closed_output_pipe_ends_quietly(argv, code, dataset, study_file, tmp_path):
    argv = [a.format(data=dataset, study=study_file, tmp=tmp_path) for a in argv]
    got, _, err = run_subprocess(*argv, close_stdout=True)
    assert (got, err) == (code, "")


# -- working grids over the voxel limit, refused when parsed or before planning ------------
GRIDS = [
    ("simulate_huge", ["simulate", "--shape", "100000", "100000", "100000"], {},
     r"^error: hybridforce simulate: argument --shape: working grid \(100000, 100000, 100000\)"
     r": 1,000,000,000,000,000 voxels exceeds the limit of 16,777,216 voxels \(voxels of one "
     r"volume of the working grid\); raise it with HYBRIDFORCE_MAX_GRID_VOXELS=N"),
    ("import_huge", ["import", "folder", "{tmp}/nowhere", "--shape", "4096", "4096", "4096"],
     {}, r"argument --shape: working grid \(4096, 4096, 4096\): 68,719,476,736 voxels exceeds"),
    ("limit_lowered", ["simulate", "--shape", "16", "16", "16"],
     {"HYBRIDFORCE_MAX_GRID_VOXELS": "1000"}, r"4,096 voxels exceeds the limit of 1,000 voxels"),
    ("preset_grid_over_lowered_limit", ["simulate", "--preset", "phantom"],
     {"HYBRIDFORCE_MAX_GRID_VOXELS": "1000"},
     r"^error: working grid \(64, 64, 64\): 262,144 voxels exceeds the limit of 1,000"),
    ("limit_not_a_number", ["simulate", "--shape", "16", "16", "16"],
     {"HYBRIDFORCE_MAX_GRID_VOXELS": "lots"},
     r"environment variable HYBRIDFORCE_MAX_GRID_VOXELS='lots': expected a positive integer"),
]


@pytest.mark.parametrize("argv, env, pattern", [c[1:] for c in GRIDS],
                         ids=[c[0] for c in GRIDS])
def test_a_grid_over_the_voxel_limit_is_refused_before_any_work(argv, env, pattern, tmp_path,
                                                                 capsys, monkeypatch):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setattr(sim_dataset, "plan_dataset", _no_work)
    argv = [a.format(tmp=tmp_path) for a in argv] + ["-o", tmp_path / "x.h5"]
    code, _, err = run_main(capsys, *argv)
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == {}                      # no .partial, no dataset


@pytest.mark.parametrize("sizes, pattern", [
    (["100000"], r"argument --sizes: cubic working grid of edge 100000: 1,000,000,000,000,000 "
                 r"voxels exceeds the limit of 16,777,216 voxels"),
    (["32", "512"], r"cubic working grid of edge 512: 134,217,728 voxels exceeds the limit"),
], ids=["huge", "one_of_two"])
def test_a_benchmark_grid_over_the_voxel_limit_is_refused_when_parsed(sizes, pattern, capsys):
    code, _, err = run_main(capsys, "bench", "flow", "--sizes", *sizes)
    assert_one_line_error(code, err, 2, pattern)


def _no_work(*args, **kwargs):
    raise AssertionError("the simulation was planned before its output was checked")


def test_the_library_refuses_a_huge_grid_too(tmp_path):
    with pytest.raises(InputError, match=r"1,000,000,000,000,000 voxels exceeds the limit"):
        simulate_dataset(tmp_path / "x.h5", shape=(100000, 100000, 100000), n_pairs=2)
    assert snapshot(tmp_path) == {}


# -- outputs that cannot become the dataset file, refused before the simulation -------------
def _folder(tmp, name):
    (tmp / name).mkdir()


def _file(tmp, name):
    (tmp / name).write_text("keep")


OUTPUTS = [
    ("folder_even_with_force", "d.h5", ["--force"], lambda t: _folder(t, "d.h5"),
     r"d\.h5: is a folder; give the dataset file to write"),
    ("partial_is_a_folder", "x.h5", [], lambda t: _folder(t, "x.h5.partial"),
     r"x\.h5\.partial: is a folder, where the unfinished dataset is written"),
    ("parent_is_a_file", "f/x.h5", [], lambda t: _file(t, "f"),
     r"f/x\.h5: cannot write the dataset here \(.*f is a file\)"),
    ("not_hdf5", "x.txt", [], lambda t: None, r"x\.txt: a dataset file is HDF5"),
    ("exists_without_force", "x.h5", [], lambda t: _file(t, "x.h5"),
     r"x\.h5: exists; choose another output name or replace it with --force"),
]


@pytest.mark.parametrize("output, extra, setup, pattern", [c[1:] for c in OUTPUTS],
                         ids=[c[0] for c in OUTPUTS])
def test_an_impossible_output_is_refused_before_simulating(output, extra, setup, pattern,
                                                            tmp_path, capsys, monkeypatch):
    setup(tmp_path)
    before = snapshot(tmp_path)
    monkeypatch.setattr(sim_dataset, "plan_dataset", _no_work)
    code, _, err = run_main(capsys, "simulate", "--shape", 16, 16, 16, "--pairs", 2, *extra,
                            "-o", tmp_path / output)
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


def test_volumes_that_cannot_fit_the_disk_are_refused_before_simulating(tmp_path, capsys,
                                                                        monkeypatch):
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(sim_dataset.shutil, "disk_usage",
                        lambda folder: usage._replace(free=100_000))
    monkeypatch.setattr(sim_dataset, "plan_dataset", _no_work)
    # 30 pairs x 16^3 voxels x 2 bytes = 245,760 bytes of deformed volumes alone
    code, _, err = run_main(capsys, "simulate", "--shape", 16, 16, 16, "--pairs", 30, "-o",
                            tmp_path / "x.h5")
    assert_one_line_error(code, err, 2, r"x\.h5: the data set needs at least 240\.0 KiB for "
                          r"its volumes, but .* has 97\.7 KiB free")
    assert snapshot(tmp_path) == {}


# -- view: an image is never replaced without --force -----------------------------------------
VIEW = [
    ("exists", "v.png", lambda t: _file(t, "v.png"),
     r"v\.png: exists; choose another name or replace it with --force"),
    ("folder", "v.png", lambda t: _folder(t, "v.png"), r"v\.png: is a folder"),
    ("unknown_type", "v.txt", lambda t: None, r"v\.txt: unknown image type '\.txt'"),
]


@pytest.mark.parametrize("output, setup, pattern", [c[1:] for c in VIEW],
                         ids=[c[0] for c in VIEW])
def test_view_refuses_an_output_it_would_replace_or_cannot_write(output, setup, pattern,
                                                                 dataset, tmp_path, capsys):
    setup(tmp_path)
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "view", dataset, "-o", tmp_path / output)
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


def test_view_replaces_an_image_with_force(dataset, tmp_path, capsys):
    out = tmp_path / "v.png"
    out.write_text("keep")
    code, _, _ = run_main(capsys, "view", dataset, "-o", out, "--force")
    assert code == 0 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["v.png"]   # no temporary left


# -- the machine's limits: memory or disk ran out is one line and exit 1 ----------------------
RESOURCES = [
    ("memory", MemoryError("Unable to allocate 3.55 PiB for an array with shape (100000, "
                           "100000, 100000) and data type float32"),
     r"^error: out of memory \(Unable to allocate 3\.55 PiB .*\); the work was not finished"),
    ("disk_full", OSError(errno.ENOSPC, "No space left on device", "/data/x.h5"),
     r"^error: no space left on the device: /data/x\.h5 \(No space left on device\)"),
    ("quota", OSError(errno.EDQUOT, "Disk quota exceeded"),
     r"^error: no space left on the device \(Disk quota exceeded\)"),
]


@pytest.mark.parametrize("exc, pattern", [c[1:] for c in RESOURCES],
                         ids=[c[0] for c in RESOURCES])
def test_running_out_of_memory_or_disk_is_one_line(exc, pattern, dataset, capsys, monkeypatch):
    monkeypatch.setattr(cli, "_cmd_info", _raiser(exc))
    code, _, err = run_main(capsys, "info", dataset)
    assert_one_line_error(code, err, 1, pattern)


@pytest.mark.parametrize("argv, exc", [
    (["info", "{data}"], PermissionError(errno.EACCES, "Permission denied")),   # not a limit
    (["-v", "info", "{data}"], MemoryError("boom")),                         # -v shows where
])
def test_other_errors_and_verbose_keep_their_traceback(argv, exc, dataset, capsys,
                                                       monkeypatch):
    monkeypatch.setattr(cli, "_cmd_info", _raiser(exc))
    with pytest.raises(type(exc)):
        cli.main([a.format(data=dataset) for a in argv])


def _raiser(exc):
    def command(args):
        raise exc
    return command


# -- study init: a template never replaces a file without --force, nor a folder ever ---------
@pytest.mark.parametrize("setup, extra, pattern", [
    (lambda t: _file(t, "s.yaml"), [], r"s\.yaml: file exists; pass --force to overwrite it"),
    (lambda t: _folder(t, "s.yaml"), ["--force"],
     r"s\.yaml: is a folder; give the study file to write"),
], ids=["exists", "folder_even_with_force"])
def test_study_init_refuses_to_replace(setup, extra, pattern, tmp_path, capsys):
    setup(tmp_path)
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "study", "init", tmp_path / "s.yaml", *extra)
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before
