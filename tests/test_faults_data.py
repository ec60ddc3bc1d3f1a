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
    ("subject_beyond_int64", HEADER + b",subject\nv1.npy,0,0,0.1,99999999999999999999999\n"
     b"v2.npy,0,0,0.2,1\n", r"f\.csv line 2: subject = '99999999999999999999999' is outside "
     r"the range of an id \(-9223372036854775808 \.\. 9223372036854775807\)$"),
    ("subject_not_whole", HEADER + b",subject\nv1.npy,0,0,0.1,1\nv2.npy,0,0,0.2,1.5\n",
     r"f\.csv line 3: subject = '1\.5' is not an integer; a subject is an integer id or a "
     r"label that is not a number \(pig03\)$"),
    ("subject_nan", HEADER + b",subject\nv1.npy,0,0,0.1,nan\nv2.npy,0,0,0.2,1\n",
     r"f\.csv line 2: subject = 'nan' is not a finite number$"),
    ("sequence_beyond_int64", HEADER + b",sequence\nv1.npy,0,0,0.1,1e30\nv2.npy,0,0,0.2,1\n",
     r"f\.csv line 2: sequence = '1e30' is outside the range of an id"),
    ("misspelt_subject", HEADER + b",subjcet\nv1.npy,0,0,0.1,1\nv2.npy,0,0,0.2,2\n",
     r"f\.csv line 1: unknown column 'subjcet'; did you mean 'subject'\? \(valid: 'file', "),
    ("misspelt_sequence", HEADER + b",Sequnce\nv1.npy,0,0,0.1,1\nv2.npy,0,0,0.2,2\n",
     r"f\.csv line 1: unknown column 'sequnce'; did you mean 'sequence'\?"),
    # rows never reach files outside the source folder
    ("a_row_leading_out_of_the_source", HEADER + b"\n../v1.npy,0,0,0.1\nv2.npy,0,0,0.2\n",
     r"f\.csv line 2: '\.\./v1\.npy' is not a volume of the source folder\(s\) \(.*vols\); "
     r"a forces CSV names the volumes of its sources, never files elsewhere$"),
    ("an_absolute_row", HEADER + b"\n/etc/v1.npy,0,0,0.1\nv2.npy,0,0,0.2\n",
     r"f\.csv line 2: '/etc/v1\.npy' is not a volume of the source folder"),
    ("a_reference_leading_out", HEADER + b",reference\nv1.npy,0,0,0.1,../../v0.npy\n"
     b"v2.npy,0,0,0.2,v0.npy\n", r"f\.csv line 2: '\.\./\.\./v0\.npy' is not a volume"),
    ("unknown_column", HEADER + b",operator\nv1.npy,0,0,0.1,ab\nv2.npy,0,0,0.2,cd\n",
     r"f\.csv line 1: unknown column 'operator' \(valid: 'file', 'fx', 'fy', 'fz', "
     r"'reference', 'sequence', 'subject', 't'\)$"),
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
    ("whole_subjects_written_as_floats", HEADER + b",subject\nv1.npy,0,0,0.1,1.0\n"
     b"v2.npy,0,0,0.2,2\n"),
    ("negative_subject_and_sequence", HEADER + b",subject,sequence\nv1.npy,0,0,0.1,-3,-1\n"
     b"v2.npy,0,0,0.2,-3,2\n"),
    ("a_path_to_the_source_volume", HEADER + b"\nvols/v1.npy,0,0,0.1\nv2.npy,0,0,0.2\n"),
    # data/README.md: "a reference with a row is also a sample (paired with itself)"
    ("a_reference_naming_its_own_row", HEADER + b",reference\nv1.npy,0,0,0.1,v1.npy\n"
     b"v2.npy,0,0,0.2,v0.npy\n"),
]


@pytest.mark.parametrize("content", [c[1] for c in SOUND], ids=[c[0] for c in SOUND])
def test_sound_forces_csvs_still_import(content, folder, tmp_path, capsys):
    (tmp_path / "f.csv").write_bytes(content)
    code, out, err = _import(capsys, "folder", folder, tmp_path / "d.h5", "--forces",
                             tmp_path / "f.csv")
    assert code == 0, err
    assert (tmp_path / "d.h5").is_file()


# -- 4. forged Thorlabs .oct archives ------------------------------------------------------
OCT_HEADER = """<?xml version="1.0" encoding="utf-8"?>
<Ocity>
  <Acquisition><RefractiveIndex>{n}</RefractiveIndex></Acquisition>
  <DataFiles>
    <DataFile Type="Real" SizeZ="{z}" SizeX="{x}" SizeY="{y}" BytesPerPixel="{bpp}"
              RangeZ="{rz}" RangeX="{rx}" RangeY="{ry}">data\\Intensity.data</DataFile>
  </DataFiles>
</Ocity>
"""
OCT_GOOD = {"n": 1.4, "z": 8, "x": 4, "y": 6, "bpp": 4, "rz": 0.56, "rx": 1.2, "ry": 0.8}


def _oct(path, data: bytes | None = None, **header):
    """A .oct ZIP with ``Header.xml`` (``OCT_GOOD`` with ``header`` changes) and an
    intensity member holding ``data`` (default: the bytes the good header needs)."""
    import zipfile

    fields = {**OCT_GOOD, **header}
    if data is None:
        data = np.random.default_rng(0).uniform(20, 90, 8 * 4 * 6).astype("<f4").tobytes()
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("Header.xml", OCT_HEADER.format(**fields))
        archive.writestr("data/Intensity.data", data)
    return path


def _forge_declared_size(path, member: str, size: int) -> None:
    """Rewrite the uncompressed size ``member`` declares (local header and central
    directory), as a zip bomb's few bytes claim gigabytes."""
    import struct

    raw = bytearray(path.read_bytes())
    name = member.encode()
    for signature, offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):
        start = 0
        while (start := raw.find(signature, start)) >= 0:
            name_at = start + (30 if signature == b"PK\x03\x04" else 46)
            if raw[name_at:name_at + len(name)] == name:
                raw[start + offset:start + offset + 4] = struct.pack("<I", size)
            start += 4
    path.write_bytes(bytes(raw))


def _bomb(t):
    path = _oct(t / "s0.oct")
    _forge_declared_size(path, "data/Intensity.data", 0xFFFF_FFF0)


def _header_bomb(t):
    path = _oct(t / "s0.oct")
    _forge_declared_size(path, "Header.xml", 0xFFFF_FFF0)


def _stored_bad_crc(t):
    import zipfile

    raw = np.zeros(8 * 4 * 6, "<f4").tobytes()
    with zipfile.ZipFile(t / "s0.oct", "w") as archive:
        archive.writestr("Header.xml", OCT_HEADER.format(**OCT_GOOD))
        archive.writestr("data/Intensity.data", raw)
    blob = bytearray((t / "s0.oct").read_bytes())
    blob[blob.find(raw) + 5] ^= 0xFF                   # one byte of the (stored) data flipped
    (t / "s0.oct").write_bytes(bytes(blob))


def _all_nan(t):
    _oct(t / "s0.oct", data=np.full(8 * 4 * 6, np.nan, "<f4").tobytes())


OCTS = [
    ("negative_size", lambda t: _oct(t / "s0.oct", z=-8, x=-4),
     r"s0\.oct: Header\.xml DataFile SizeZ='-8' must be a positive number of pixels$"),
    ("zero_size", lambda t: _oct(t / "s0.oct", data=b"", y=0),
     r"s0\.oct: Header\.xml DataFile SizeY='0' must be a positive number of pixels$"),
    ("absurd_sizes", lambda t: _oct(t / "s0.oct", z=100000, x=100000, y=100000),
     r"s0\.oct: Header\.xml DataFile 100000 x 100000 x 100000 x 4 B: 3\.6 PiB exceeds "
     r"the limit of 2\.0 GiB \(uncompressed size of one imported volume\); raise it with "
     r"HYBRIDFORCE_MAX_IMPORT_VOLUME_BYTES=N if you mean it$"),
    ("bytes_per_pixel_nan", lambda t: _oct(t / "s0.oct", bpp="nan"),
     r"s0\.oct: Header\.xml DataFile Type='Real' with BytesPerPixel=nan is not a supported"),
    ("zip_bomb", _bomb,
     r"s0\.oct: data/Intensity\.data \(uncompressed, as the archive declares it\): 4\.0 GiB "
     r"exceeds the limit of 2\.0 GiB \(uncompressed size of one imported volume\)"),
    ("header_bomb", _header_bomb,
     r"s0\.oct: Header\.xml \(uncompressed, as the archive declares it\): 4\.0 GiB exceeds "
     r"the limit of 16\.0 MiB"),
    ("damaged_member", _stored_bad_crc,
     r"s0\.oct: cannot read data/Intensity\.data from the archive \(Bad CRC-32 for file "
     r"'data/Intensity\.data'\); the file is damaged"),
    ("zero_range", lambda t: _oct(t / "s0.oct", rz=0),
     r"s0\.oct: Header\.xml gives no usable voxel spacing \(RangeZ=0; ranges and the "
     r"refractive index must be finite and positive\); pass --spacing DZ DY DX \(mm\)$"),
    ("nan_range", lambda t: _oct(t / "s0.oct", rx="NaN"),
     r"s0\.oct: Header\.xml gives no usable voxel spacing \(RangeX=nan;"),
    ("negative_range_and_index", lambda t: _oct(t / "s0.oct", ry=-0.8, n=-1),
     r"no usable voxel spacing \(RangeY=-0\.8, RefractiveIndex=-1;"),
    ("infinite_index", lambda t: _oct(t / "s0.oct", n="inf"),
     r"no usable voxel spacing \(RefractiveIndex=inf;"),
    ("spacing_underflows_to_zero", lambda t: _oct(t / "s0.oct", rz="5e-324"),
     r"no usable voxel spacing \(spacing 0 x 0\.133333 x 0\.3 mm;"),
    ("spacing_overflows", lambda t: _oct(t / "s0.oct", rz="1e308", n=10),
     r"no usable voxel spacing \(spacing inf x 0\.133333 x 0\.3 mm;"),
    ("all_nan_reference", _all_nan,
     r"s0\.oct: no finite dB value to set the display window from"),
]


@pytest.mark.parametrize("setup, pattern", [c[1:] for c in OCTS], ids=[c[0] for c in OCTS])
def test_a_forged_thorlabs_archive_is_one_line(setup, pattern, tmp_path, capsys):
    setup(tmp_path)
    _oct(tmp_path / "s1.oct")
    _csv(tmp_path / "f.csv", "file,fx,fy,fz\ns1.oct,0,0,0.1\n")
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "import", "thorlabs", tmp_path, "-o", tmp_path / "d.h5",
                            "--forces", tmp_path / "f.csv")
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


def test_a_bad_header_spacing_is_overridden_by_spacing_and_never_written(tmp_path, capsys):
    from hybridforce.data import load_dataset

    for k in range(2):
        _oct(tmp_path / f"s{k}.oct", rz=0, rx="nan")
    _csv(tmp_path / "f.csv", "file,fx,fy,fz\ns1.oct,0,0,0.1\n")
    code, _, err = run_main(capsys, "import", "thorlabs", tmp_path, "-o", tmp_path / "d.h5",
                            "--forces", tmp_path / "f.csv", "--spacing", 0.1, 0.2, 0.3)
    assert code == 0, err
    assert load_dataset(tmp_path / "d.h5").spacing_mm == (0.1, 0.2, 0.3)


def test_the_volume_limit_can_be_raised_and_lowered(tmp_path, monkeypatch):
    from hybridforce.data.thorlabs import read_thorlabs_oct
    from hybridforce.errors import InputError

    path = _oct(tmp_path / "s0.oct")                              # 768 bytes of data
    monkeypatch.setenv("HYBRIDFORCE_MAX_IMPORT_VOLUME_BYTES", "700")
    with pytest.raises(InputError, match=r"768 B exceeds the limit of 700 B"):
        read_thorlabs_oct(path)
    monkeypatch.setenv("HYBRIDFORCE_MAX_IMPORT_VOLUME_BYTES", "768")
    assert read_thorlabs_oct(path).data.shape == (8, 6, 4)


# -- 5. damaged dataset files, refused when opened ------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from hybridforce.sim import simulate_dataset

    path = tmp_path_factory.mktemp("data") / "d.h5"
    return simulate_dataset(path, preset="phantom", n_pairs=6, shape=(16, 16, 16), workers=1,
                            compression="none")


def _replace(f, key, data, **kwargs):
    attrs = dict(f[key].attrs)
    del f[key]
    f.create_dataset(key, data=data, **kwargs)
    f[key].attrs.update(attrs)


def _set(key, index, value):
    def damage(f):
        f[key][index] = value
    return damage


def _rows(key, n):
    def damage(f):
        _replace(f, key, f[key][()][:n])
    return damage


def _strings(key):
    def damage(f):
        import h5py

        shape = f[key].shape
        _replace(f, key, np.full(shape, "0.5", dtype=object), dtype=h5py.string_dtype())
    return damage


def _attr(name, value):
    def damage(f):
        f.attrs[name] = value
    return damage


def _as_group(key):
    def damage(f):
        del f[key]
        f.create_group(key)
    return damage


def _as_array(key):
    def damage(f):
        del f[key]
        f.create_dataset(key, data=np.zeros(3))
    return damage


def _infinite_target(sample, column):
    def damage(f):
        _targets_with_rows(6)(f)
        f["samples/targets"][sample, column] = -np.inf
    return damage


def _targets_with_rows(n):
    def damage(f):
        d = f["samples"].create_dataset("targets", data=np.zeros((n, 2)))
        d.attrs["names"] = '["a", "b"]'
        d.attrs["units"] = '["mm", "mm"]'
    return damage


DAMAGED = [
    ("reference_index_too_large", _set("samples/reference_index", 4, 99),
     r"d\.h5: damaged hybridforce dataset \(/samples/reference_index has 1 value\(s\) outside "
     r"\[0, \d+\), the references stored \(sample 4: 99\)\)$"),
    ("reference_index_negative", _set("samples/reference_index", 0, -1),
     r"/samples/reference_index has 1 value\(s\) outside \[0, \d+\), the references stored "
     r"\(sample 0: -1\)"),
    ("reference_index_not_whole", lambda f: _replace(
        f, "samples/reference_index", f["samples/reference_index"][()] + 0.5),
     r"/samples/reference_index holds values that are not whole numbers\)$"),
    ("force_rows_short", _rows("samples/force", 5),
     r"d\.h5: damaged hybridforce dataset \(/samples/force has 5 rows for the 6 samples of "
     r"/deformed\)$"),
    ("time_rows_long", lambda f: _replace(f, "samples/time_s", np.zeros(9)),
     r"/samples/time_s has 9 rows for the 6 samples of /deformed\)$"),
    ("force_of_two_columns", lambda f: _replace(f, "samples/force", np.zeros((6, 2))),
     r"/samples/force has shape \(6, 2\), expected \(6, 3\)\)$"),
    ("targets_rows_short", _targets_with_rows(4),
     r"/samples/targets has 4 rows for the 6 samples of /deformed\)$"),
    ("names_rows_short", lambda f: f.create_dataset("samples/name", data=["a.npy"] * 3),
     r"/samples/name has 3 rows for the 6 samples of /deformed\)$"),
    ("deformed_as_strings", _strings("deformed"),
     r"d\.h5: damaged hybridforce dataset \(/deformed holds string values, not numbers "
     r"\(volumes are float16 or uint8 intensities\)\)$"),
    ("references_as_fixed_strings", lambda f: _replace(
        f, "references", np.full(f["references"].shape, b"x", dtype="S1")),
     r"/references holds string values, not numbers"),
    ("forces_as_strings", _strings("samples/force"),
     r"/samples/force holds string values, not numbers\)$"),
    ("references_of_another_shape", lambda f: _replace(
        f, "references", np.zeros((f["references"].shape[0], 8, 16, 16), np.float16)),
     r"/references have volume shape \(8, 16, 16\), not \(16, 16, 16\)\)$"),
    ("spacing_nan", _attr("spacing_mm", np.array([np.nan, 0.1, 0.1])),
     r"\(spacing_mm \(nan, 0\.1, 0\.1\) is not three finite positive numbers\)$"),
    ("spacing_zero", _attr("spacing_mm", np.array([0.01, 0.0, 0.1])),
     r"\(spacing_mm \(0\.01, 0\.0, 0\.1\) is not three finite positive numbers\)$"),
    ("spacing_two_numbers", _attr("spacing_mm", np.array([0.01, 0.1])),
     r"\(spacing_mm \(0\.01, 0\.1\) is not three finite positive numbers\)$"),
    # nodes of the wrong kind and attributes of the wrong type, refused when opened
    ("deformed_as_a_group", _as_group("deformed"),
     r"d\.h5: damaged hybridforce dataset \(/deformed is an HDF5 group, expected an HDF5 "
     r"dataset\)$"),
    ("references_as_a_group", _as_group("references"),
     r"\(/references is an HDF5 group, expected an HDF5 dataset\)$"),
    ("force_as_a_group", _as_group("samples/force"),
     r"\(/samples/force is an HDF5 group, expected an HDF5 dataset\)$"),
    ("samples_as_an_array", _as_array("samples"),
     r"\(/samples is an HDF5 dataset, expected an HDF5 group\)$"),
    ("force_missing", lambda f: f.__delitem__("samples/force"),
     r"d\.h5: damaged hybridforce dataset \(dataset lacks /samples/force\)$"),
    ("format_version_text", _attr("format_version", "abc"),
     r"d\.h5: damaged hybridforce dataset \(attribute format_version = 'abc' is not an "
     r"integer\)$"),
    ("format_an_array", _attr("format", np.array([1, 2])),
     r"d\.h5: not a hybridforce dataset \(HDF5 attribute 'format' is \[1, 2\], not "
     r"'hybridforce-dataset'\); use 'hybridforce import' for foreign data$"),
    ("complete_an_array", _attr("complete", np.array([1, 2])),
     r"\(attribute complete = \[1, 2\] is not true or false\)$"),
    ("shape_of_fractions", _attr("shape", np.array([16.5, 16, 16])),
     r"\(attribute shape \[16\.5, 16\.0, 16\.0\] is not three integer sizes \(Z, Y, X\)\)$"),
    # NaN marks an unknown label; infinity is refused
    ("force_infinite", _set("samples/force", (1, 2), np.inf),
     r"d\.h5: damaged hybridforce dataset \(/samples/force is inf at sample 1, column fz \(1 "
     r"infinite value\(s\)\); an unknown value is NaN, never infinite\)$"),
    ("force_clean_minus_infinite", _set("samples/force_clean", (4, 0), -np.inf),
     r"\(/samples/force_clean is -inf at sample 4, column fx \(1 infinite value\(s\)\)"),
    ("time_infinite", _set("samples/time_s", 3, np.inf),
     r"\(/samples/time_s is inf at sample 3 \(1 infinite value\(s\)\)"),
    ("target_infinite", _infinite_target(2, 1),
     r"\(/samples/targets is -inf at sample 2, column b \(1 infinite value\(s\)\)"),
    # a spacing that is not numbers, or outside 1 nm .. 1 m
    ("spacing_booleans", _attr("spacing_mm", np.array([True, True, True])),
     r"\(spacing_mm \[True, True, True\] is not three finite positive numbers\)$"),
    ("spacing_text", _attr("spacing_mm", "0.1 0.1 0.1"),
     r"\(spacing_mm '0\.1 0\.1 0\.1' is not three finite positive numbers\)$"),
    ("spacing_huge", _attr("spacing_mm", np.array([1e300, 0.1, 0.1])),
     r"\(spacing_mm \(1e\+300, 0\.1, 0\.1\) mm: 1e\+300 mm is outside the physical range "
     r"1e-06 \.\. 1000 mm per voxel \(1 nm \.\. 1 m\); give the spacing in millimetres\)$"),
    ("spacing_tiny", _attr("spacing_mm", np.array([0.01, 1e-300, 0.1])),
     r"1e-300 mm is outside the physical range 1e-06 \.\. 1000 mm per voxel"),
    # root attributes that disagree with the arrays
    ("n_samples_disagrees", _attr("n_samples", 99),
     r"d\.h5: damaged hybridforce dataset \(attribute n_samples = 99 disagrees with the 6 "
     r"samples of /deformed\)$"),
    ("n_samples_text", _attr("n_samples", "six"),
     r"\(attribute n_samples = 'six' is not an integer\)$"),
    ("n_references_disagrees", _attr("n_references", 99),
     r"\(attribute n_references = 99 disagrees with the \d+ references of /references\)$"),
    ("volume_dtype_disagrees", _attr("volume_dtype", "uint8"),
     r"\(attribute volume_dtype = 'uint8' disagrees with /deformed, stored as float16\)$"),
    ("references_of_another_dtype", lambda f: _replace(
        f, "references", f["references"][()].astype(np.float32)),
     r"\(/references are stored as float32 and /deformed as float16; a dataset stores both "
     r"alike\)$"),
]


def _damaged(dataset, folder, damage):
    import shutil

    import h5py

    path = folder / "d.h5"
    shutil.copy(dataset, path)
    with h5py.File(path, "r+") as f:
        damage(f)
    return path


@pytest.mark.parametrize("damage, pattern", [c[1:] for c in DAMAGED],
                         ids=[c[0] for c in DAMAGED])
def test_info_on_a_damaged_dataset_is_one_line(damage, pattern, dataset, tmp_path, capsys):
    path = _damaged(dataset, tmp_path, damage)
    for json_flag in ([], ["--json"]):
        code, out, err = run_main(capsys, "info", path, *json_flag)
        assert_one_line_error(code, err, 2, pattern)
        assert out == ""


@pytest.mark.parametrize("damage, pattern", [c[1:] for c in DAMAGED],
                         ids=[c[0] for c in DAMAGED])
def test_a_damaged_dataset_is_refused_by_load_dataset(damage, pattern, dataset, tmp_path):
    from hybridforce.data import load_dataset
    from hybridforce.errors import InputError

    path = _damaged(dataset, tmp_path, damage)
    with pytest.raises(InputError, match=pattern.replace("$", "")):
        load_dataset(path)


@pytest.mark.parametrize("damage, pattern", [c[1:] for c in DAMAGED[:2] + DAMAGED[3:4]
                                             + DAMAGED[8:9]],
                         ids=["reference_index", "reference_index_negative", "force_rows",
                              "deformed_as_strings"])
def test_a_study_on_a_damaged_dataset_is_one_line(damage, pattern, dataset, tmp_path, capsys,
                                                  monkeypatch):
    _damaged(dataset, tmp_path, damage)
    (tmp_path / "s.yaml").write_text(
        "name: s\ndataset: {path: d.h5}\n"
        "pipelines: [{name: p, features: [flow], estimator: ridge}]\n"
        "report: {enabled: false}\n")
    monkeypatch.chdir(tmp_path)
    code, _, err = run_main(capsys, "study", "run", "s.yaml", "--out", "out")
    assert_one_line_error(code, err, 2, pattern)
    assert not (tmp_path / "out" / "results.json").exists()


@pytest.mark.parametrize("damage, pattern", [c[1:] for c in DAMAGED if c[0] in (
    "force_infinite", "target_infinite", "deformed_as_a_group")],
    ids=["force_infinite", "target_infinite", "deformed_as_a_group"])
def test_a_study_on_an_infinite_label_or_a_forged_node_is_one_line(
        damage, pattern, dataset, tmp_path, capsys, monkeypatch):
    _damaged(dataset, tmp_path, damage)
    (tmp_path / "s.yaml").write_text(
        "name: s\ndataset: {path: d.h5}\n"
        "pipelines: [{name: p, features: [flow], estimator: ridge}]\n"
        "report: {enabled: false}\n")
    monkeypatch.chdir(tmp_path)
    code, _, err = run_main(capsys, "study", "run", "s.yaml", "--out", "out")
    assert_one_line_error(code, err, 2, pattern.replace("d\\.h5: ", ""))
    assert not (tmp_path / "out" / "results.json").exists()


@pytest.mark.parametrize("command", [["info"], ["info", "--json"], ["view", "--index", "0"]],
                         ids=["info", "info_json", "view"])
def test_a_named_pipe_is_refused_before_it_is_opened(command, tmp_path, capsys):
    import os

    pipe = tmp_path / "fifo.h5"
    os.mkfifo(pipe)                # opening it to read would wait for a writer for ever
    extra = ["-o", tmp_path / "v.png"] if command[0] == "view" else []
    code, out, err = run_main(capsys, command[0], pipe, *command[1:], *extra)
    assert_one_line_error(code, err, 2, r"fifo\.h5: is a named pipe, not a dataset file "
                          r"\(\.h5\); give a regular file$")
    assert not (tmp_path / "v.png").exists()


def test_the_undamaged_dataset_still_opens(dataset, capsys):
    code, out, err = run_main(capsys, "info", dataset)
    assert code == 0, err
    assert "6" in out


# -- a spacing that is not finite and positive is never written ----------------------------
def _recording(path, spacing):
    import h5py

    with h5py.File(path, "w") as f:
        f.create_dataset("vols", data=np.zeros((3, *SHAPE), np.uint8))
        f.create_dataset("forces_t_mean", data=np.zeros((3, 3)))
        f.create_dataset("indices_0", data=np.array([0]))
        f.attrs["spacing_mm"] = spacing
    return path


@pytest.mark.parametrize("spacing, pattern", [
    (np.array([np.nan, 0.1, 0.1]), r"r\.h5: attribute spacing_mm must be three finite "
     r"positive numbers \(dz, dy, dx\) in mm, got \(nan, 0\.1, 0\.1\)$"),
    (np.array([0.01, -0.1, 0.1]), r"r\.h5: attribute spacing_mm must be three finite positive"),
    (np.array([0.01, 0.1]), r"r\.h5: attribute spacing_mm must be three numbers \(dz, dy, dx\)"),
], ids=["nan", "negative", "two_numbers"])
def test_a_recording_with_a_bad_spacing_attribute_is_one_line(spacing, pattern, tmp_path,
                                                              capsys):
    _recording(tmp_path / "r.h5", spacing)
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "import", "recording4d", tmp_path / "r.h5", "-o",
                            tmp_path / "d.h5")
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


def test_the_dataset_writer_refuses_a_spacing_that_is_not_finite_and_positive(tmp_path):
    from hybridforce.data import DatasetWriter
    from hybridforce.errors import InputError

    with pytest.raises(InputError, match=r"spacing_mm must be three finite positive"):
        DatasetWriter(tmp_path / "d.h5", shape=SHAPE, spacing_mm=(0.0, 0.1, 0.1),
                      n_references=1, n_samples=1)


@pytest.mark.parametrize("damage, pattern", [c[1:] for c in DAMAGED if c[0] in (
    "deformed_as_a_group", "references_as_a_group", "format_version_text", "format_an_array")],
    ids=["deformed_as_a_group", "references_as_a_group", "format_version_text",
         "format_an_array"])
def test_view_on_a_forged_dataset_is_one_line(damage, pattern, dataset, tmp_path, capsys):
    path = _damaged(dataset, tmp_path, damage)
    code, _, err = run_main(capsys, "view", path, "-o", tmp_path / "v.png")
    assert_one_line_error(code, err, 2, pattern)
    assert not (tmp_path / "v.png").exists()


# -- volume files whose headers claim more than they hold, or than a volume may be ---------
def _npy_header(shape, descr="<f8") -> bytes:
    """A version 1.0 .npy header (no data) claiming ``shape`` of ``descr``: 128 bytes."""
    import struct

    text = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {tuple(shape)!r}, }}"
    text += " " * (128 - 10 - len(text) - 1) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text.encode()


def _forged_npy(shape):
    def setup(vols):
        (vols / "v1.npy").write_bytes(_npy_header(shape))
        return "v1.npy"
    return setup


def _forged_npz(shape=None, declared=None):
    """v1.npz whose ``data.npy`` member claims ``shape`` in its header, or whose archive
    declares ``declared`` bytes uncompressed for it."""
    def setup(vols):
        import zipfile

        path = vols / "v1.npz"
        if shape is not None:
            with zipfile.ZipFile(path, "w") as archive:
                archive.writestr("data.npy", _npy_header(shape))
        else:
            np.savez(path, data=np.zeros(SHAPE, np.uint8))
            _forge_declared_size(path, "data.npy", declared)
        return "v1.npz"
    return setup


LIMIT = (r"exceeds the limit of 2\.0 GiB \(uncompressed size of one imported volume\); "
         r"raise it with HYBRIDFORCE_MAX_IMPORT_VOLUME_BYTES=N if you mean it$")
FORGED_VOLUMES = [
    ("npy_claims_40_gib", _forged_npy((4096, 1024, 1280)),
     r"vols/v1\.npy: header 4096 x 1024 x 1280 x 8 B: 40\.0 GiB " + LIMIT),
    ("npy_claims_3_gib", _forged_npy((1024, 1024, 384)),
     r"vols/v1\.npy: header 1024 x 1024 x 384 x 8 B: 3\.0 GiB " + LIMIT),
    ("npy_claims_more_than_it_holds", _forged_npy(SHAPE),
     r"vols/v1\.npy: header 8 x 6 x 4 x 8 B declares 1\.5 KiB of data, the file holds 0 B; "
     r"it is truncated or damaged$"),
    ("npz_member_claims_40_gib", _forged_npz(shape=(4096, 1024, 1280)),
     r"vols/v1\.npz: data\.npy: header 4096 x 1024 x 1280 x 8 B: 40\.0 GiB " + LIMIT),
    ("npz_member_claims_more_than_it_holds", _forged_npz(shape=SHAPE),
     r"vols/v1\.npz: data\.npy: header 8 x 6 x 4 x 8 B declares 1\.5 KiB of data, the file "
     r"holds 0 B"),
    ("npz_member_declares_4_gib", _forged_npz(declared=0xFFFF_FFF0),
     r"vols/v1\.npz: data\.npy \(uncompressed, as the archive declares it\): 4\.0 GiB " + LIMIT),
]


@pytest.mark.parametrize("setup, pattern", [c[1:] for c in FORGED_VOLUMES],
                         ids=[c[0] for c in FORGED_VOLUMES])
def test_a_volume_header_claiming_too_much_is_one_line(setup, pattern, folder, tmp_path,
                                                       capsys):
    (folder / "v1.npy").unlink()
    name = setup(folder)
    _csv(tmp_path / "f.csv", f"file,fx,fy,fz\n{name},0,0,0.1\nv2.npy,0,0,0.2\n")
    before = snapshot(tmp_path)
    code, _, err = _import(capsys, "folder", folder, tmp_path / "d.h5", "--forces",
                           tmp_path / "f.csv")
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


def test_the_volume_limit_applies_to_npy_headers(folder, tmp_path, monkeypatch):
    from hybridforce.data.readers import read_volume
    from hybridforce.errors import InputError

    monkeypatch.setenv("HYBRIDFORCE_MAX_IMPORT_VOLUME_BYTES", "191")     # v0 holds 192 B
    with pytest.raises(InputError, match=r"v0\.npy: header 8 x 6 x 4 x 1 B: 192 B exceeds "
                                         r"the limit of 191 B"):
        read_volume(folder / "v0.npy")
    monkeypatch.setenv("HYBRIDFORCE_MAX_IMPORT_VOLUME_BYTES", "192")
    assert read_volume(folder / "v0.npy")[0].shape == SHAPE


# -- voxel spacings outside 1 nm .. 1 m, not numbers, or mixed ------------------------------
@pytest.mark.parametrize("spacing, pattern", [
    ((1e300, 0.1, 0.1), r"spacing \(1e\+300, 0\.1, 0\.1\) mm: 1e\+300 mm is outside the "
     r"physical range 1e-06 \.\. 1000 mm per voxel \(1 nm \.\. 1 m\); give the spacing in "
     r"millimetres$"),
    ((0.01, 1e-300, 0.1), r"spacing \(0\.01, 1e-300, 0\.1\) mm: 1e-300 mm is outside"),
    ((0.01, 0.1, 2e3), r"2000 mm is outside the physical range"),
], ids=["huge", "tiny", "two_metres"])
def test_an_absurd_spacing_option_is_one_line(spacing, pattern, folder, tmp_path, capsys):
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "import", "folder", folder, "-o", tmp_path / "d.h5",
                            "--forces", tmp_path / "f.csv", "--spacing", *spacing)
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("spacing, ok", [
    ((1e-6, 0.1, 1e3), True), ((0.5e-6, 0.1, 0.1), False), ((0.1, 1001.0, 0.1), False),
    (np.array([True, True, True]), False), ([True, 1.0, 1.0], False),
], ids=["bounds", "below", "above", "boolean_array", "a_boolean"])
def test_check_spacing_bounds_and_booleans(spacing, ok):
    from hybridforce.errors import InputError
    from hybridforce.grid import check_spacing

    if ok:
        assert check_spacing(spacing) == tuple(float(v) for v in spacing)
    else:
        with pytest.raises(InputError, match=r"spacing_mm"):
            check_spacing(spacing)


def _npz_volumes(vols, spacings):
    rng = np.random.default_rng(0)
    for k, spacing in enumerate(spacings):
        entries = {} if spacing is None else {"spacing_mm": np.asarray(spacing)}
        np.savez(vols / f"v{k}.npz", data=rng.integers(0, 256, SHAPE, dtype=np.uint8),
                 **entries)


NPZ_SPACINGS = [
    ("mixed", [(0.01, 0.1, 0.2), (0.01, 0.1, 0.2), (0.02, 0.1, 0.2)],
     r"vols/v2\.npz: spacing_mm \(0\.02, 0\.1, 0\.2\) mm differs from \(0\.01, 0\.1, 0\.2\) mm "
     r"of .*vols/v0\.npz; import volumes of one spacing together \(or pass --spacing DZ DY DX "
     r"to override what the files carry\)$"),
    ("booleans", [np.array([True, True, True])] * 3,
     r"vols/v0\.npz: 'spacing_mm' must be three numbers, got array\(\[ True,  True,  True\]\)$"),
    ("huge", [(1e300, 0.1, 0.1)] * 3, r"vols/v0\.npz: 'spacing_mm' \(1e\+300, 0\.1, 0\.1\) mm: "
     r"1e\+300 mm is outside the physical range"),
]


@pytest.mark.parametrize("spacings, pattern", [c[1:] for c in NPZ_SPACINGS],
                         ids=[c[0] for c in NPZ_SPACINGS])
def test_a_bad_or_mixed_npz_spacing_is_one_line(spacings, pattern, tmp_path, capsys):
    vols = tmp_path / "vols"
    vols.mkdir()
    _npz_volumes(vols, spacings)
    _csv(tmp_path / "f.csv", "file,fx,fy,fz\nv1.npz,0,0,0.1\nv2.npz,0,0,0.2\n")
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "import", "folder", vols, "-o", tmp_path / "d.h5",
                            "--forces", tmp_path / "f.csv")
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("spacings, extra", [
    ([(0.01, 0.1, 0.2), (0.01, 0.1, 0.2), None], []),
    ([(0.01, 0.1, 0.2), (0.01, 0.1, 0.2), (0.01 * (1 + 1e-4), 0.1, 0.2)], []),
    ([(0.01, 0.1, 0.2), (0.02, 0.1, 0.2), (0.03, 0.1, 0.2)], ["--spacing", 0.01, 0.1, 0.2]),
], ids=["a_file_without_spacing", "within_the_tolerance", "overridden_by_spacing"])
def test_npz_spacings_that_agree_or_are_overridden_import(spacings, extra, tmp_path, capsys):
    from hybridforce.data import load_dataset

    vols = tmp_path / "vols"
    vols.mkdir()
    _npz_volumes(vols, spacings)
    _csv(tmp_path / "f.csv", "file,fx,fy,fz\nv1.npz,0,0,0.1\nv2.npz,0,0,0.2\n")
    code, _, err = run_main(capsys, "import", "folder", vols, "-o", tmp_path / "d.h5",
                            "--forces", tmp_path / "f.csv", *extra)
    assert code == 0, err
    assert load_dataset(tmp_path / "d.h5").spacing_mm == pytest.approx((0.01, 0.1, 0.2))


def test_a_recording_with_a_boolean_spacing_attribute_is_one_line(tmp_path, capsys):
    _recording(tmp_path / "r.h5", np.array([True, True, True]))
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "import", "recording4d", tmp_path / "r.h5", "-o",
                            tmp_path / "d.h5")
    assert_one_line_error(code, err, 2, r"r\.h5: attribute spacing_mm must be three numbers "
                          r"\(dz, dy, dx\) in mm, got array\(\[ True,  True,  True\]\)$")
    assert snapshot(tmp_path) == before


# -- recordings whose values would be silently wrong, or make a file its reader rejects ----
def _recording4d(path, change):
    """A sound 4D recording (5 frames of 16³, reference frame 0, spacing attribute) with
    ``change`` (a dict: dataset keys, or ``attr:NAME`` for root attributes) applied."""
    import h5py

    entries = {"vols": np.random.default_rng(0).random((5, 16, 16, 16), dtype=np.float32),
               "forces_t_mean": np.zeros((5, 3)), "indices_0": np.array([0]),
               "attr:spacing_mm": np.array([0.01, 0.1, 0.1]), **change}
    with h5py.File(path, "w") as f:
        for key, value in entries.items():
            if key.startswith("attr:"):
                f.attrs[key[5:]] = value
            else:
                f[key] = value
    return path


RATE = (r"r\.h5: attribute volume_rate_hz must be one finite number of volumes per second "
        r"in 0\.001 \.\. 1e\+06 Hz, got ")
RECORDINGS = [
    ("forces_infinite", {"forces_t_mean": np.full((5, 3), np.inf)},
     r"r\.h5 frame 0: the imported values would make a damaged hybridforce dataset "
     r"\(/samples/force is inf at sample 0, column fx \(15 infinite value\(s\)\); an unknown "
     r"value is NaN, never infinite\); .*d\.h5 was not written$"),
    ("time_infinite", {"time_s": np.array([0, np.inf, 2, 3, 4])},
     r"r\.h5: time_s\[1\] = inf s is not a finite number; an unknown time is NaN$"),
    ("time_goes_back", {"time_s": np.array([0, 1, 3, 2, 4.0])},
     r"r\.h5: time_s\[3\] = 2 s goes back from time_s\[2\] = 3 s; the times of a recording "
     r"must not decrease$"),
    ("forces_as_bytes", {"forces_t_mean": np.array([[b"a"] * 3] * 5)},
     r"r\.h5: 'forces_t_mean' holds string values, not numbers$"),
    ("time_as_bytes", {"time_s": np.array([b"a"] * 5)},
     r"r\.h5: 'time_s' holds string values, not numbers$"),
    ("rate_text", {"attr:volume_rate_hz": "fast"}, RATE + r"'fast'$"),
    ("rate_two_numbers", {"attr:volume_rate_hz": np.array([1.0, 2.0])}, RATE + r"\[1\.0, 2\.0\]$"),
    ("rate_zero", {"attr:volume_rate_hz": 0.0}, RATE + r"0\.0$"),
    ("rate_negative", {"attr:volume_rate_hz": -10.0}, RATE + r"-10\.0$"),
    ("rate_infinite", {"attr:volume_rate_hz": np.inf}, RATE + r"inf$"),
    ("rate_absurdly_slow", {"attr:volume_rate_hz": 1e-300}, RATE + r"1e-300$"),
    ("frames_before_the_first_reference", {"indices_0": np.array([2])},
     r"r\.h5: 'indices_0' = \[2\]: frame\(s\) 0\.\.1 come before the first reference frame 2, "
     r"and a frame pairs with the latest reference at or before it"),
    ("grid_too_small", {"vols": np.zeros((5, 2, 2, 2), np.float32)},
     r"r\.h5 frame 0: volume shape \(2, 2, 2\) is too small: need at least 4 voxels along "
     r"every axis"),
]


@pytest.mark.parametrize("change, pattern", [c[1:] for c in RECORDINGS],
                         ids=[c[0] for c in RECORDINGS])
def test_a_bad_recording4d_is_one_line(change, pattern, tmp_path, capsys):
    _recording4d(tmp_path / "r.h5", change)
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "import", "recording4d", tmp_path / "r.h5", "-o",
                            tmp_path / "d.h5")
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("change", [{"attr:volume_rate_hz": 20.0}, {"indices_0": [0, 3]},
                                    {"time_s": np.array([0, 1, 1, np.nan, 2])}],
                         ids=["rate", "two_references", "equal_and_unknown_times"])
def test_sound_recordings_still_import(change, tmp_path, capsys):
    from hybridforce.data import load_dataset

    _recording4d(tmp_path / "r.h5", change)
    code, _, err = run_main(capsys, "import", "recording4d", tmp_path / "r.h5", "-o",
                            tmp_path / "d.h5")
    assert code == 0, err
    assert len(load_dataset(tmp_path / "d.h5")) == 5


# -- needle-pose folders: names that are no time stamps, poses that are no real numbers -----
def _needle_folder(folder, names, pos=None, data=None):
    """``folder`` with one needle-pose archive per name (16³ uint8 ``data``, random ``pos``
    unless given)."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in names:
        np.savez(folder / name, pos=rng.random(6) if pos is None else pos,
                 data=rng.integers(0, 256, (16, 16, 16), np.uint8) if data is None else data)
    return folder


NOT_A_STAMP = (r"is not a time stamp; needle-pose files are named by their acquisition time, "
               r"a finite number of seconds")
NEEDLES = [
    ("pos_infinite", dict(names=["100.0.npz"], pos=np.full(6, np.inf)),
     r"n/100\.0\.npz: 'pos'\[0\] = inf is not a finite number$"),
    ("pos_complex", dict(names=["100.0.npz"], pos=np.ones(6) + 1j),
     r"n/100\.0\.npz: 'pos' holds complex128 values, expected 6 real numbers"),
    ("name_inf", dict(names=["100.0.npz", "inf.npz"]), r"n/inf\.npz: file name 'inf' "
     + NOT_A_STAMP),
    ("name_beyond_float", dict(names=["100.0.npz", "1e400.npz"]),
     r"n/1e400\.npz: file name '1e400' " + NOT_A_STAMP),
    ("name_not_a_number", dict(names=["100.0.npz", "scan.npz"]),
     r"n/scan\.npz: file name 'scan' " + NOT_A_STAMP),
    ("grid_too_small", dict(names=["100.0.npz"], data=np.zeros((1, 1, 1), np.uint8)),
     r"n/100\.0\.npz: volume shape \(1, 1, 1\) is too small: need at least 4 voxels"),
]


@pytest.mark.parametrize("files, pattern", [c[1:] for c in NEEDLES], ids=[c[0] for c in NEEDLES])
def test_a_bad_needle_pose_folder_is_one_line(files, pattern, tmp_path, capsys):
    _needle_folder(tmp_path / "n", **files)
    before = snapshot(tmp_path)
    code, _, err = run_main(capsys, "import", "needle_poses", tmp_path / "n", "-o",
                            tmp_path / "d.h5")
    assert_one_line_error(code, err, 2, pattern)
    assert snapshot(tmp_path) == before


def test_needle_pose_files_are_taken_in_time_order_and_hidden_ones_skipped(tmp_path, capsys):
    from hybridforce.data import load_dataset

    _needle_folder(tmp_path / "n", ["10.npz", "9.npz", ".8.npz"])
    code, _, err = run_main(capsys, "import", "needle_poses", tmp_path / "n", "-o",
                            tmp_path / "d.h5")
    assert code == 0, err
    ds = load_dataset(tmp_path / "d.h5")
    assert ds.names == ["9.npz", "10.npz"] and ds.reference_names == ["9.npz"]
    np.testing.assert_array_equal(ds.times_s, [0.0, 1.0])


# -- grids below the working minimum are refused at import, as a study would ---------------
def test_a_folder_of_volumes_below_four_voxels_is_one_line(tmp_path, capsys):
    vols = tmp_path / "vols"
    vols.mkdir()
    for k in range(3):
        np.save(vols / f"v{k}.npy", np.zeros((2, 2, 2), np.uint8))
    _csv(tmp_path / "f.csv", "file,fx,fy,fz\nv1.npy,0,0,0.1\nv2.npy,0,0,0.2\n")
    before = snapshot(tmp_path)
    code, _, err = _import(capsys, "folder", vols, tmp_path / "d.h5", "--forces",
                           tmp_path / "f.csv")
    assert_one_line_error(code, err, 2, r"vols/v0\.npy: volume shape \(2, 2, 2\) is too "
                          r"small: need at least 4 voxels along every axis \(Z, Y, X\)")
    assert snapshot(tmp_path) == before


def test_a_thorlabs_archive_of_size_one_is_one_line(tmp_path, capsys):
    octs = tmp_path / "octs"
    octs.mkdir()
    for k in range(2):
        _oct(octs / f"s{k}.oct", data=np.full(1, 50, "<f4").tobytes(), z=1, x=1, y=1)
    _csv(tmp_path / "f.csv", "file,fx,fy,fz\ns1.oct,0,0,0.1\n")
    before = snapshot(tmp_path)
    code, _, err = _import(capsys, "thorlabs", octs, tmp_path / "d.h5", "--forces",
                           tmp_path / "f.csv")
    assert_one_line_error(code, err, 2, r"octs/s0\.oct: volume shape \(1, 1, 1\) is too "
                          r"small: need at least 4 voxels")
    assert snapshot(tmp_path) == before


def test_the_writer_removes_a_file_its_reader_would_reject(tmp_path):
    from hybridforce.data import DatasetWriter
    from hybridforce.data.container import DamagedDatasetError

    writer = DatasetWriter(tmp_path / "d.h5", shape=SHAPE, spacing_mm=(0.01, 0.1, 0.1),
                           n_references=1, n_samples=1)
    with pytest.raises(DamagedDatasetError, match=r"d\.h5: not written, its reader would "
                       r"reject it: damaged hybridforce dataset \(/samples/force is inf"):
        with writer:
            writer.write_reference(0, np.zeros(SHAPE, np.float32))
            writer.write_sample(0, reference_index=0, deformed=np.zeros(SHAPE, np.float32),
                                force=[np.inf, 0, 0])
    assert list(tmp_path.iterdir()) == []
