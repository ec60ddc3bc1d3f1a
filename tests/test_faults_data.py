"""Fault family: bad data files — import outputs that cannot be written, forces CSVs that
are not UTF-8 or not sound, forged Thorlabs archives, damaged dataset files.

Each case is one line of a table: how the bad input is built in ``tmp_path``, the command
(or library call) and the one ``error:`` line (or :class:`~hybridforce.errors.InputError`)
expected; every CLI case also checks that no traceback is printed and that nothing was
written or replaced.
"""

from __future__ import annotations

import numpy as np
import pytest
from fault_checks import assert_one_line_error, run_main, snapshot

from hybridforce.data.importers import IMPORTERS

SHAPE = (8, 6, 4)


def _csv(path, text: str):
    path.write_text(text)
    return path


@pytest.fixture
def folder(tmp_path):
    """``vols/`` with three .npy volumes v0..v2 (v0 the reference) and ``f.csv`` labelling
    v1 and v2."""
    vols = tmp_path / "vols"
    vols.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        np.save(vols / f"v{k}.npy", rng.integers(0, 256, SHAPE, dtype=np.uint8))
    _csv(tmp_path / "f.csv", "file,fx,fy,fz\nv1.npy,0,0,0.1\nv2.npy,0,0,0.2\n")
    return vols


def _import(capsys, kind, source, output, *extra):
    return run_main(capsys, "import", kind, source, "-o", output, "--spacing", 0.01, 0.1, 0.2,
                    *extra)


# -- 1. an output that can never become the dataset file, refused before any file is read --
OUTPUTS = [
    ("folder_even_with_force", "d.h5", ["--force"], lambda t: (t / "d.h5").mkdir(),
     r"d\.h5: is a folder; give the dataset file to write \(\.h5\)$"),
    ("partial_is_a_folder", "d.h5", ["--force"], lambda t: (t / "d.h5.partial").mkdir(),
     r"d\.h5\.partial: is a folder, where the unfinished dataset is written"),
    ("parent_is_a_file", "f/d.h5", [], lambda t: (t / "f").write_text("keep"),
     r"f/d\.h5: cannot write the dataset here \(.*f is a file\)"),
    ("not_hdf5", "d.txt", [], lambda t: None, r"d\.txt: a dataset file is HDF5"),
]


@pytest.mark.parametrize("kind", sorted(IMPORTERS))
@pytest.mark.parametrize("output, extra, setup, pattern", [c[1:] for c in OUTPUTS],
                         ids=[c[0] for c in OUTPUTS])
def test_every_importer_refuses_an_output_that_cannot_be_the_dataset(
        kind, output, extra, setup, pattern, tmp_path, capsys):
    setup(tmp_path)
    before = snapshot(tmp_path)
    # the sources do not exist: the output is checked before any of them is looked at
    code, _, err = _import(capsys, kind, tmp_path / "missing", tmp_path / output, *extra)
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("name", ["import_folder", "import_thorlabs", "import_recording4d",
                                  "import_needle_poses"])
def test_an_importer_called_directly_refuses_a_folder_before_reading(name, tmp_path):
    import hybridforce.data.importers as importers
    from hybridforce.errors import InputError

    (tmp_path / "d.h5").mkdir()
    with pytest.raises(InputError, match=r"d\.h5: is a folder"):
        getattr(importers, name)(tmp_path / "missing", tmp_path / "d.h5")


def test_a_folder_import_over_a_folder_with_force_leaves_it_alone(folder, tmp_path, capsys):
    (tmp_path / "out.h5").mkdir()
    (tmp_path / "out.h5" / "keep.txt").write_text("keep")
    before = snapshot(tmp_path)
    code, _, err = _import(capsys, "folder", folder, tmp_path / "out.h5", "--force",
                           "--forces", tmp_path / "f.csv")
    assert_one_line_error(code, err, 2, r"out\.h5: is a folder")
    assert snapshot(tmp_path) == before
