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


# -- 2 and 3. forces CSVs that are not UTF-8, or whose values would be silently wrong --------
HEADER = b"file,fx,fy,fz"
CSVS = [
    ("latin1", HEADER + b"\nv1.npy,0,0,0.1\nv2\xe9.npy,0,0,0.2\n",
     r"f\.csv line 3: not UTF-8 text \(byte 0xe9 at offset 31\); save the CSV as UTF-8$"),
    ("binary", bytes(range(128, 256)) * 8,
     r"f\.csv line 1: not UTF-8 text \(byte 0x80 at offset 0\); save the CSV as UTF-8$"),
    ("utf16", "file,fx,fy,fz\nv1.npy,0,0,0.1\n".encode("utf-16"),
     r"f\.csv line 1: not UTF-8 text \(byte 0xff at offset 0\)"),
    ("nan_force", HEADER + b"\nv1.npy,0,0,nan\nv2.npy,0,0,0.2\n",
     r"f\.csv line 2: fz = 'nan' is not a finite number$"),
    ("inf_force", HEADER + b"\nv1.npy,0,0,0.1\nv2.npy,-inf,0,0.2\n",
     r"f\.csv line 3: fx = '-inf' is not a finite number$"),
    ("inf_time", HEADER + b",t\nv1.npy,0,0,0.1,0\nv2.npy,0,0,0.2,inf\n",
     r"f\.csv line 3: t = 'inf' is not a finite number; leave it empty when unknown$"),
    ("nan_sequence", HEADER + b",sequence\nv1.npy,0,0,0.1,nan\nv2.npy,0,0,0.2,1\n",
     r"f\.csv line 2: sequence = 'nan' is not a finite number$"),
    ("time_goes_back", HEADER + b",t\nv1.npy,0,0,0.1,2.5\nv2.npy,0,0,0.2,1.5\n",
     r"f\.csv line 3: t = 1\.5 s goes back from t = 2\.5 s on line 2 in the same sequence; "
     r"time stamps of a sequence must not decrease"),
    ("time_goes_back_in_a_sequence", HEADER + b",t,sequence\nv1.npy,0,0,0.1,2,0\n"
     b"v2.npy,0,0,0.2,1,0\n", r"f\.csv line 3: t = 1 s goes back from t = 2 s on line 2"),
    ("duplicate_column", b"file,fx,fy,fz,fz\nv1.npy,0,0,0.1,9\nv2.npy,0,0,0.2,9\n",
     r"f\.csv line 1: column 'fz' appears twice \(columns 4 and 5\); keep one$"),
    ("duplicate_column_other_case", b"file,fx,fy,FZ, fz \nv1.npy,0,0,0.1,9\n",
     r"f\.csv line 1: column 'fz' appears twice \(columns 4 and 5\)"),
    ("a_field_too_many", HEADER + b"\nv1.npy,0,0,0.1\nv2.npy,0,0.5,0,0.2\n",
     r"f\.csv line 3: 5 fields, the header has 4 \(a comma too many\?\)$"),
    ("unterminated_quote", HEADER + b'\nv1.npy,0,0,0.1\n"v2.npy,0,0,0.2\n',
     r"f\.csv line 3: fx = '' is not a number$"),
    ("a_field_over_128_kib", HEADER + b"\nv1.npy,0,0,0." + b"1" * 200_000 + b"\n",
     r"f\.csv: not a readable CSV file \(field larger than field limit \(131072\)\)$"),
]


@pytest.mark.parametrize("content, pattern", [c[1:] for c in CSVS], ids=[c[0] for c in CSVS])
def test_a_bad_forces_csv_is_one_line_naming_it(content, pattern, folder, tmp_path, capsys):
    (tmp_path / "f.csv").write_bytes(content)
    before = snapshot(tmp_path)
    code, _, err = _import(capsys, "folder", folder, tmp_path / "d.h5", "--forces",
                           tmp_path / "f.csv")
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


SOUND = [
    ("bom_and_crlf", b"\xef\xbb\xbffile,fx,fy,fz\r\nv1.npy,0,0,0.1\r\nv2.npy,0,0,0.2\r\n"),
    ("utf8_labels_and_a_trailing_comma", "file,fx,fy,fz,subject,\nv1.npy,0,0,0.1,Schwein-ä,\n"
     "v2.npy,0,0,0.2,Schwein-ö,\n".encode()),
    ("equal_time_stamps", HEADER + b",t\nv1.npy,0,0,0.1,1\nv2.npy,0,0,0.2,1\n"),
    ("time_restarts_in_another_sequence", HEADER + b",t,sequence\nv1.npy,0,0,0.1,5,0\n"
     b"v2.npy,0,0,0.2,1,1\n"),
    ("empty_time", HEADER + b",t\nv1.npy,0,0,0.1,\nv2.npy,0,0,0.2,\n"),
]


@pytest.mark.parametrize("content", [c[1] for c in SOUND], ids=[c[0] for c in SOUND])
def test_sound_forces_csvs_still_import(content, folder, tmp_path, capsys):
    (tmp_path / "f.csv").write_bytes(content)
    code, out, err = _import(capsys, "folder", folder, tmp_path / "d.h5", "--forces",
                             tmp_path / "f.csv")
    assert code == 0, err
    assert (tmp_path / "d.h5").is_file()
