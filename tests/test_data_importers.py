"""Importers of real data, each fed small synthetic inputs of its format."""

import zipfile

import h5py
import nrrd
import numpy as np
import pytest

from hybridforce.cli import main
from hybridforce.data import load_dataset
from hybridforce.data.importers import (
    NEEDLE_POSES_SPACING_MM,
    NEEDLE_POSES_TARGET_NAMES,
    NEEDLE_POSES_TARGET_UNITS,
    import_dataset,
    import_folder,
    read_forces_csv,
)
from hybridforce.data.preprocess import block_average
from hybridforce.data.thorlabs import db_window, read_thorlabs_oct
from hybridforce.errors import InputError

SHAPE = (8, 6, 4)
SPACING = (0.01, 0.1, 0.2)


def _u8_volumes(n, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, *SHAPE), dtype=np.uint8)


def _csv(path, header, rows):
    path.write_text("\n".join([header, *(",".join(map(str, r)) for r in rows)]) + "\n")
    return path


@pytest.fixture
def folder(tmp_path):
    """Four .npy volumes v0..v3 and a CSV labelling v1..v3 (v0, the reference, has no row)."""
    vols = _u8_volumes(4)
    d = tmp_path / "vols"
    d.mkdir()
    for k, v in enumerate(vols):
        np.save(d / f"v{k}.npy", v)
    forces = np.array([[0.01, -0.02, 0.1], [0.0, 0.0, 0.2], [-0.03, 0.01, 0.3]])
    csv = _csv(tmp_path / "forces.csv", "file,fx,fy,fz",
               [(f"v{k + 1}.npy", *forces[k]) for k in range(3)])
    return d, csv, vols, forces


def test_folder_import_pairs_each_row_with_the_reference(folder, tmp_path):
    d, csv, vols, forces = folder
    out = import_dataset("folder", [d], tmp_path / "f.h5", forces_csv=csv, spacing_mm=SPACING)
    ds = load_dataset(out)
    assert len(ds) == 3 and ds.n_references == 1 and ds.shape == SHAPE
    assert ds.spacing_mm == SPACING and ds.source == "import:folder"
    np.testing.assert_array_equal(ds.forces, forces)
    assert ds.names == ["v1.npy", "v2.npy", "v3.npy"] and ds.reference_names == ["v0.npy"]
    np.testing.assert_allclose(ds.reference(0), vols[0] / 255.0, atol=2.5e-4)
    for i in range(3):
        np.testing.assert_allclose(ds.deformed(i), vols[i + 1] / 255.0, atol=2.5e-4)
    assert np.all(ds.sequences == -1) and np.all(np.isnan(ds.times_s))


def test_folder_import_with_reference_time_and_subject_columns(folder, tmp_path):
    d, _, vols, _ = folder
    csv = _csv(tmp_path / "seq.csv", "file,fx,fy,fz,t,subject,reference", [
        ("v0.npy", 0, 0, 0, 0.0, "pigA", "v0.npy"),
        ("v1.npy", 0, 0, 0.1, 0.5, "pigA", "v0.npy"),
        ("v2.npy", 0, 0, 0.0, 0.0, "pigB", "v2.npy"),
        ("v3.npy", 0, 0, 0.2, 0.5, "pigB", "v2.npy"),
    ])
    ds = load_dataset(import_dataset("folder", d, tmp_path / "s.h5", forces_csv=csv,
                                     spacing_mm=SPACING))
    np.testing.assert_array_equal(ds.reference_index, [0, 0, 1, 1])
    np.testing.assert_array_equal(ds.subjects, [0, 0, 1, 1])
    np.testing.assert_array_equal(ds.sequences, [0, 0, 1, 1])
    np.testing.assert_array_equal(ds.times_s, [0.0, 0.5, 0.0, 0.5])
    np.testing.assert_allclose(ds[3].reference, vols[2] / 255.0, atol=2.5e-4)
    assert ds.config["subject_labels"] == {"pigA": 0, "pigB": 1}


def test_folder_import_reads_nrrd_spacing_and_resamples(tmp_path):
    vols = np.random.default_rng(4).integers(0, 256, (2, 8, 8, 8), dtype=np.uint8)
    for k, v in enumerate(vols):   # NRRD spacings are listed fastest axis (X) first
        nrrd.write(str(tmp_path / f"n{k}.nrrd"), v, {"spacings": SPACING[::-1]},
                   index_order="C")
    csv = _csv(tmp_path / "f.csv", "file,fx,fy,fz", [("n1.nrrd", 0, 0, 0.1)])
    ds = load_dataset(import_dataset("folder", [tmp_path / "n0.nrrd", tmp_path / "n1.nrrd"],
                                     tmp_path / "r.h5", forces_csv=csv, shape=(4, 4, 4)))
    assert ds.shape == (4, 4, 4)
    assert ds.spacing_mm == pytest.approx((0.02, 0.2, 0.4))
    np.testing.assert_allclose(ds.deformed(0), block_average(vols[1] / 255.0, (2, 2, 2)),
                               atol=5e-4)


def test_volume_count_and_csv_rows_must_agree(folder, tmp_path):
    d, _, _, _ = folder
    short = _csv(tmp_path / "short.csv", "file,fx,fy,fz", [("v1.npy", 0, 0, 0.1),
                                                            ("v2.npy", 0, 0, 0.2)])
    with pytest.raises(InputError, match=r"short\.csv: 4 volumes but 2 rows \(lines 2-3\); "
                       r"no row for 'v3\.npy'"):
        import_dataset("folder", d, tmp_path / "x.h5", forces_csv=short, spacing_mm=SPACING)
    extra = _csv(tmp_path / "extra.csv", "file,fx,fy,fz",
                 [(f"v{k}.npy", 0, 0, 0.1) for k in (1, 2, 3, 4)])
    with pytest.raises(InputError, match=r"extra\.csv line 5: no volume 'v4\.npy'"):
        import_dataset("folder", d, tmp_path / "x.h5", forces_csv=extra, spacing_mm=SPACING)
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("text, message", [
    ("file,fx,fy\nv1.npy,0,0\n", r"line 1: missing column\(s\) fz"),
    ("file,fx,fy,fz\nv1.npy,0,zero,0\n", r"line 2: fy = 'zero' is not a number"),
    ("file,fx,fy,fz\nv1.npy,0,0,0\n\nv1.npy,0,0,1\n", r"line 4: 'v1\.npy' is already listed "
     "on line 2"),
    ("file,fx,fy,fz\n", "no rows"),
])
def test_malformed_csv_names_file_and_line(tmp_path, text, message):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(InputError, match=message):
        read_forces_csv(tmp_path / "bad.csv")


def test_a_volume_of_another_shape_fails_and_leaves_no_file(folder, tmp_path):
    d, csv, _, _ = folder
    np.save(d / "v2.npy", np.zeros((3, 3, 3), np.uint8))
    with pytest.raises(InputError, match=r"v2\.npy: volume shape \(3, 3, 3\) differs"):
        import_dataset("folder", d, tmp_path / "x.h5", forces_csv=csv, spacing_mm=SPACING)
    assert list(tmp_path.glob("x.h5*")) == []


def test_an_unwritable_output_is_an_input_error(folder, tmp_path):
    d, csv, _, _ = folder
    with pytest.raises(InputError, match=r"forces\.csv/x\.h5: cannot write the dataset here "
                       r"\(.*forces\.csv is a file\)"):
        import_dataset("folder", d, csv / "x.h5", forces_csv=csv, spacing_mm=SPACING)


def test_folder_import_without_spacing_or_csv_says_what_to_pass(folder, tmp_path):
    d, csv, _, _ = folder
    with pytest.raises(InputError, match="--spacing"):
        import_dataset("folder", d, tmp_path / "x.h5", forces_csv=csv)
    with pytest.raises(InputError, match="--forces"):
        import_dataset("folder", d, tmp_path / "x.h5", spacing_mm=SPACING)
    with pytest.raises(InputError, match="did you mean 'folder'"):
        import_dataset("foldr", d, tmp_path / "x.h5")


# --- recording4d --------------------------------------------------------------------------
def _recording(path, vols, forces, indices_0, **extra):
    with h5py.File(path, "w") as f:
        f["vols"] = vols
        f["forces_t_mean"] = forces
        f["indices_0"] = indices_0
        for key, value in extra.items():
            f[key] = value
        f.attrs["spacing_mm"] = SPACING


def test_recording4d_pairs_frames_with_the_latest_reference(tmp_path):
    vols = _u8_volumes(6, seed=1)
    forces = np.random.default_rng(2).normal(0, 0.05, (6, 3))
    _recording(tmp_path / "rec.h5", vols[:, None], forces, [0, 3], t=np.arange(6) * 0.1)
    ds = load_dataset(import_dataset("recording4d", [tmp_path / "rec.h5"], tmp_path / "o.h5"))
    assert len(ds) == 6 and ds.n_references == 2 and ds.spacing_mm == SPACING
    np.testing.assert_array_equal(ds.forces, forces)
    np.testing.assert_allclose(ds.times_s, np.arange(6) * 0.1)
    np.testing.assert_array_equal(ds.sequences, np.zeros(6))
    for i, ref_frame in enumerate([0, 0, 0, 3, 3, 3]):
        np.testing.assert_allclose(ds[i].reference, vols[ref_frame] / 255.0, atol=2.5e-4)
        np.testing.assert_allclose(ds[i].deformed, vols[i] / 255.0, atol=2.5e-4)


def test_recording4d_per_sample_indices_and_errors(tmp_path):
    vols = _u8_volumes(3, seed=1)
    _recording(tmp_path / "a.h5", vols, np.zeros((3, 3)), [1, 1, 1])
    _recording(tmp_path / "b.h5", vols, np.zeros((3, 3)), [0, 0, 2])
    ds = load_dataset(import_dataset("recording4d", [tmp_path / "a.h5", tmp_path / "b.h5"],
                                     tmp_path / "o.h5"))
    assert ds.reference_names == ["a.h5:1", "b.h5:0", "b.h5:2"]
    np.testing.assert_array_equal(ds.reference_index, [0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(ds.sequences, [0, 0, 0, 1, 1, 1])
    _recording(tmp_path / "bad.h5", vols, np.zeros((2, 3)), [0])
    with pytest.raises(InputError, match=r"bad\.h5: 'forces_t_mean' has shape \(2, 3\)"):
        import_dataset("recording4d", tmp_path / "bad.h5", tmp_path / "o2.h5")
    with h5py.File(tmp_path / "nokey.h5", "w") as f:
        f["vols"] = vols
    with pytest.raises(InputError, match="lacks key.*forces_t_mean, indices_0"):
        import_dataset("recording4d", tmp_path / "nokey.h5", tmp_path / "o2.h5")


# --- thorlabs .oct ---------------------------------------------------------------------------
HEADER = """<?xml version="1.0" encoding="utf-8"?>
<Ocity>
  <Acquisition><RefractiveIndex>1.4</RefractiveIndex></Acquisition>
  <DataFiles>
    <DataFile Type="Colored" SizeX="4" SizeY="4" BytesPerPixel="4">data\\VideoImage.data</DataFile>
    <DataFile Type="Real" SizeZ="{z}" SizeX="{x}" SizeY="{y}" BytesPerPixel="4"
              RangeZ="{rz}" RangeX="{rx}" RangeY="{ry}">data\\Intensity.data</DataFile>
  </DataFiles>
</Ocity>
"""


def _oct(path, volume_db, ranges=(0.56, 0.8, 1.2), header=True, nbytes=None):
    """Write a .oct ZIP: B-scans along Y, A-scans along X, Z samples contiguous."""
    z, y, x = volume_db.shape
    raw = np.ascontiguousarray(volume_db.transpose(1, 2, 0), dtype="<f4").tobytes()
    with zipfile.ZipFile(path, "w") as archive:
        if header:
            archive.writestr("Header.xml", HEADER.format(z=z, y=y, x=x, rz=ranges[0],
                                                         rx=ranges[2], ry=ranges[1]))
        archive.writestr("data/Intensity.data", raw[:nbytes])
    return path


def test_thorlabs_reader_transposes_to_z_y_x_and_reads_spacing(tmp_path):
    volume_db = np.random.default_rng(0).uniform(10, 90, SHAPE).astype(np.float32)
    vol = read_thorlabs_oct(_oct(tmp_path / "a.oct", volume_db))
    assert vol.is_db
    np.testing.assert_array_equal(vol.data, volume_db)
    # RangeZ 0.56 mm shown at n = 1.4 -> 0.784 mm optical path over 8 voxels
    assert vol.spacing_mm == pytest.approx((0.56 * 1.4 / 8, 0.8 / 6, 1.2 / 4))


def test_thorlabs_import_maps_db_through_one_window(tmp_path):
    rng = np.random.default_rng(1)
    vols_db = rng.uniform(20, 100, (3, *SHAPE)).astype(np.float32)
    for k in range(3):
        _oct(tmp_path / f"s{k}.oct", vols_db[k])
    csv = _csv(tmp_path / "f.csv", "file,fx,fy,fz", [("s1.oct", 0, 0, 0.1),
                                                      ("s2.oct", 0, 0, 0.2)])
    ds = load_dataset(import_dataset("thorlabs", [tmp_path], tmp_path / "t.h5", forces_csv=csv))
    low, high = db_window(vols_db[0])
    assert high - low == 60 and ds.config["db_window"] == [low, high]
    expected = np.clip((vols_db[2] - low) / (high - low), 0, 1)
    np.testing.assert_allclose(ds.deformed(1), expected, atol=5e-4)
    np.testing.assert_allclose(ds.reference(0), np.clip((vols_db[0] - low) / 60, 0, 1),
                               atol=5e-4)


def test_thorlabs_archives_without_header_or_with_short_data_are_input_errors(tmp_path):
    volume_db = np.zeros(SHAPE, np.float32)
    with pytest.raises(InputError, match=r"nohead\.oct: a \.oct archive without Header\.xml"):
        read_thorlabs_oct(_oct(tmp_path / "nohead.oct", volume_db, header=False))
    with pytest.raises(InputError, match=r"short\.oct: data/Intensity\.data holds 100 bytes"):
        read_thorlabs_oct(_oct(tmp_path / "short.oct", volume_db, nbytes=100))
    (tmp_path / "plain.oct").write_bytes(b"0" * 64)
    with pytest.raises(InputError, match="not a ZIP"):
        read_thorlabs_oct(tmp_path / "plain.oct")


# --- the 3DOCT 6-DoF needle-pose files ------------------------------------------------------
def _needle_files(folder, n=3, shape=(64, 8, 8), seed=5):
    """Needle-pose archives named by time stamps (s), written out of order."""
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, (n, *shape), dtype=np.uint8)   # (512, 64, 64) in the real set
    pos = rng.uniform(0, 1, (n, 6))
    stamps = 1565077565.25 + 80.0 * np.arange(n)
    names = [f"{t:.4f}.npz" for t in stamps]
    for k in reversed(range(n)):
        np.savez_compressed(folder / names[k], data=data[k], pos=pos[k])
    return data, pos, names, stamps


def test_needle_pose_files_import_as_named_pose_targets_bit_for_bit(tmp_path):
    data, pos, names, stamps = _needle_files(tmp_path)
    ds = load_dataset(import_dataset("needle-poses", [tmp_path], tmp_path / "needle.h5"))
    assert len(ds) == 3 and ds.shape == (64, 8, 8) and ds.volume_dtype == "uint8"
    assert ds.spacing_mm == NEEDLE_POSES_SPACING_MM and ds.compression == "zstd"
    assert ds.names == names and ds.reference_names == [names[0]]
    assert ds.target_names == NEEDLE_POSES_TARGET_NAMES == (
        "tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg")
    assert ds.target_units == NEEDLE_POSES_TARGET_UNITS == ("mm",) * 3 + ("deg",) * 3
    np.testing.assert_array_equal(ds.targets, pos)
    assert np.isnan(ds.forces).all() and np.isnan(ds.poses).all()
    np.testing.assert_allclose(ds.times_s, stamps - stamps[0])
    assert ds.config["time_origin_unix_s"] == stamps[0]
    assert ds.config["artefact_rows"] == "keep"
    for k in range(3):     # the artefact rows too: the volumes are the files' bytes
        np.testing.assert_array_equal(np.round(ds.deformed(k) * 255).astype(np.uint8), data[k])
    np.testing.assert_array_equal(ds[2].reference, ds.deformed(0))
    with pytest.raises(InputError, match="carry no forces"):
        import_dataset("needle_poses", tmp_path, tmp_path / "x.h5", forces_csv="f.csv")


def test_needle_pose_artefact_bands_are_zeroed_on_request_at_their_rows(tmp_path):
    data, _, _, _ = _needle_files(tmp_path, shape=(512, 4, 4))
    ds = load_dataset(import_dataset("needle_poses", tmp_path, tmp_path / "z.h5",
                                     artefact_rows="zero"))
    stored = np.round(ds.deformed(1) * 255).astype(np.uint8)
    zeroed = np.zeros(512, bool)
    zeroed[0:8] = zeroed[20:24] = True
    assert not stored[zeroed].any()
    np.testing.assert_array_equal(stored[~zeroed], data[1][~zeroed])
    assert ds.config["artefact_bands"] == [[0, 8], [20, 24]]


def test_needle_pose_import_rejects_unknown_options_and_bad_archives(tmp_path):
    _needle_files(tmp_path)
    with pytest.raises(InputError, match="no option 'artefacts'"):
        import_dataset("needle_poses", tmp_path, tmp_path / "x.h5", artefacts="zero")
    with pytest.raises(InputError, match="artefact_rows"):
        import_dataset("needle_poses", tmp_path, tmp_path / "x.h5", artefact_rows="drop")
    np.savez(tmp_path / "9999999999.0.npz", data=np.zeros((64, 8, 8), np.uint8),
             pos=np.zeros(5))
    with pytest.raises(InputError, match="expected 6"):
        import_dataset("needle_poses", tmp_path, tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()


def test_a_working_grid_below_four_voxels_is_refused_before_any_file_is_read(folder, tmp_path):
    d, csv, _, _ = folder
    out = tmp_path / "small.h5"
    message = (r"working grid \(8, 3, 4\) is too small: need at least 4 voxels along every "
               r"axis \(Z, Y, X\)")
    with pytest.raises(InputError, match=message):
        import_dataset("folder", d, out, forces_csv=csv, spacing_mm=SPACING, shape=(8, 3, 4))
    with pytest.raises(InputError, match=message):     # not even the sources are looked at
        import_dataset("thorlabs", tmp_path / "missing", out, shape=(8, 3, 4))
    with pytest.raises(InputError, match=message):     # nor by an importer called directly
        import_folder(d, out, forces_csv=csv, spacing_mm=SPACING, shape=(8, 3, 4))
    assert not out.exists() and not (tmp_path / "small.h5.partial").exists()
    # four voxels is the smallest grid the flow takes, and it imports
    ds = load_dataset(import_dataset("folder", d, out, forces_csv=csv, spacing_mm=SPACING,
                                     shape=(4, 4, 4)))
    assert ds.shape == (4, 4, 4)


# --- the CLI ------------------------------------------------------------------------------
def test_cli_import_succeeds_and_reports_bad_input_in_one_line(folder, tmp_path, capsys):
    d, csv, _, _ = folder
    out = tmp_path / "cli.h5"
    assert main(["import", "folder", str(d), "-o", str(out), "--forces", str(csv),
                 "--spacing", "0.01", "0.1", "0.2"]) == 0
    assert out.exists() and "wrote" in capsys.readouterr().out
    assert main(["import", "folder", str(d), "-o", str(out), "--forces", str(csv),
                 "--spacing", "0.01", "0.1", "0.2"]) == 2          # never replaced silently
    assert "exists" in capsys.readouterr().err
    assert main(["import", "folder", str(d), "-o", str(out), "--forces", str(csv),
                 "--spacing", "0.01", "0.1", "0.2", "--force"]) == 0
    capsys.readouterr()
    out = tmp_path / "bad.h5"
    short = _csv(tmp_path / "short.csv", "file,fx,fy,fz", [("v1.npy", 0, 0, 0.1)])
    assert main(["import", "folder", str(d), "-o", str(out), "--forces", str(short),
                 "--spacing", "0.01", "0.1", "0.2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "short.csv" in err and "line 2" in err
    assert len(err.strip().splitlines()) == 1
    _oct(tmp_path / "nohead.oct", np.zeros(SHAPE, np.float32), header=False)
    oct_csv = _csv(tmp_path / "oct.csv", "file,fx,fy,fz", [("nohead.oct", 0, 0, 0)])
    assert main(["import", "thorlabs", str(tmp_path / "nohead.oct"), "-o", str(out),
                 "--forces", str(oct_csv)]) == 2
    assert "without Header.xml" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:                  # impossible values: argparse
        main(["import", "folder", str(d), "-o", str(out), "--shape", "0", "1", "1"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.startswith("error: hybridforce import: argument --shape")
