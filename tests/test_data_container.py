"""The HDF5 dataset container: round trips, resumable and atomic writing, bad files, pairs."""

import multiprocessing
import os
import pickle
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from hybridforce.data import DatasetWriter, PairArray, load_dataset
from hybridforce.errors import InputError

SHAPE = (8, 6, 5)
SPACING = (0.04, 0.15, 0.15)


def _volumes(n, seed=0):
    return np.random.default_rng(seed).random((n, *SHAPE)).astype(np.float32)


def _write(path, *, n_refs=2, n_samples=5, volume_dtype="float16", displacement=False,
           finalize=True, only=None, seed=0, **kwargs):
    """Write a small dataset; returns the arrays that went in."""
    refs, deformed = _volumes(n_refs, seed), _volumes(n_samples, seed + 1)
    rng = np.random.default_rng(seed + 2)
    forces = rng.normal(0, 0.05, (n_samples, 3))
    disp = rng.normal(0, 1, (n_samples, 3, *SHAPE)).astype(np.float32)
    writer = DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=n_refs,
                           n_samples=n_samples, config={"seed": seed}, source="test",
                           store_displacement=displacement, volume_dtype=volume_dtype, **kwargs)
    writer.open()
    for j in range(n_refs):
        writer.write_reference(j, refs[j])
    for i in range(n_samples) if only is None else only:
        writer.write_sample(i, reference_index=i % n_refs, deformed=deformed[i], force=forces[i],
                            force_clean=forces[i] * 0.9, pose=[1.0, 2.0, 3.0, 0.5 + i],
                            subject=i // 2, sequence=7, time_s=0.1 * i,
                            displacement=disp[i] if displacement else None)
    result = writer.close(finalize=finalize)
    return {"refs": refs, "deformed": deformed, "forces": forces, "disp": disp,
            "result": result}


@pytest.mark.parametrize("volume_dtype, tol", [("float16", 2.5e-4), ("uint8", 0.5 / 255)])
def test_round_trip_keeps_volumes_forces_and_metadata(tmp_path, volume_dtype, tol):
    path = tmp_path / "set.h5"
    d = _write(path, volume_dtype=volume_dtype, displacement=True)
    assert d["result"] == path and path.exists()
    assert not (tmp_path / "set.h5.partial").exists()
    ds = load_dataset(path)
    assert len(ds) == 5 and ds.shape == SHAPE and ds.spacing_mm == SPACING
    assert ds.n_references == 2 and ds.volume_dtype == volume_dtype
    assert ds.config == {"seed": 0} and ds.source == "test"
    np.testing.assert_array_equal(ds.forces, d["forces"])
    np.testing.assert_array_equal(ds.forces_clean, d["forces"] * 0.9)
    np.testing.assert_array_equal(ds.reference_index, np.arange(5) % 2)
    np.testing.assert_array_equal(ds.subjects, [0, 0, 1, 1, 2])
    np.testing.assert_array_equal(ds.rois, np.arange(5) % 2)
    np.testing.assert_array_equal(ds.sequences, np.full(5, 7))
    np.testing.assert_allclose(ds.times_s, 0.1 * np.arange(5))
    np.testing.assert_array_equal(ds.poses[:, 3], 0.5 + np.arange(5))
    for i in range(5):
        pair = ds[i]
        assert pair.reference.dtype == np.float32 and pair.deformed.dtype == np.float32
        np.testing.assert_allclose(pair.reference, d["refs"][i % 2], atol=tol)
        np.testing.assert_allclose(pair.deformed, d["deformed"][i], atol=tol)
        np.testing.assert_array_equal(pair.force, d["forces"][i])
        # float16 keeps 11 significant bits
        np.testing.assert_allclose(pair.displacement, d["disp"][i], rtol=2**-11, atol=1e-7)
        assert pair.meta["index"] == i and pair.meta["subject"] == i // 2
        assert pair.meta["pose"] == [1.0, 2.0, 3.0, 0.5 + i]
    assert ds[-1].meta["index"] == 4
    with pytest.raises(IndexError):
        ds[5]


def test_uint8_stores_multiples_of_one_255th_exactly(tmp_path):
    levels = (np.arange(np.prod(SHAPE)) % 256).reshape(SHAPE) / 255.0
    with DatasetWriter(tmp_path / "u8.h5", shape=SHAPE, spacing_mm=SPACING, n_references=1,
                       n_samples=1, volume_dtype="uint8") as w:
        w.write_reference(0, levels)
        w.write_sample(0, reference_index=0, deformed=np.clip(levels + 2.0, 0, 1), force=[0, 0, 1])
    ds = load_dataset(tmp_path / "u8.h5")
    np.testing.assert_allclose(ds.reference(0), levels, atol=1e-6)
    np.testing.assert_array_equal(ds.deformed(0), np.ones(SHAPE, np.float32))  # clipped


def test_names_and_extra_fields_round_trip(tmp_path):
    with DatasetWriter(tmp_path / "n.h5", shape=SHAPE, spacing_mm=SPACING, n_references=1,
                       n_samples=2, store_names=True, extra_fields={"hexapod_pose": (6,)}) as w:
        w.write_reference(0, _volumes(1)[0], name="ref.npz")
        for i in range(2):
            w.write_sample(i, reference_index=0, deformed=_volumes(1, i)[0], force=[0, 0, 0],
                           name=f"s{i}.npz", extra={"hexapod_pose": np.arange(6) + i})
    ds = load_dataset(tmp_path / "n.h5")
    assert ds.names == ["s0.npz", "s1.npz"] and ds.reference_names == ["ref.npz"]
    np.testing.assert_array_equal(ds.extra["hexapod_pose"][1], np.arange(6) + 1)
    assert ds[1].meta["name"] == "s1.npz"
    assert ds[1].meta["extra"]["hexapod_pose"] == list(np.arange(6.0) + 1)


def test_unfinished_write_leaves_a_partial_that_never_reads_as_complete(tmp_path):
    path = tmp_path / "set.h5"
    d = _write(path, only=[0, 1], finalize=True)  # close() finds samples missing
    assert d["result"] is None and not path.exists()
    partial = tmp_path / "set.h5.partial"
    assert partial.exists()
    with pytest.raises(InputError, match=r"set\.h5.*--resume"):
        load_dataset(path)
    with pytest.raises(InputError, match=r"set\.h5\.partial.*incomplete"):
        load_dataset(partial)


def test_an_unwritable_output_is_an_input_error_naming_it(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(InputError, match=r"file/set\.h5: cannot create its folder"):
        _write(blocker / "set.h5")
    (tmp_path / "set.h5.partial").mkdir()        # a folder stands where the .partial goes
    with pytest.raises(InputError, match=r"set\.h5: cannot write the dataset here"):
        _write(tmp_path / "set.h5")


def test_resume_continues_a_partial_file(tmp_path):
    path = tmp_path / "set.h5"
    first = _write(path, only=[0, 3], finalize=False)
    writer = DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=2, n_samples=5,
                           config={"seed": 0}, source="test", resume=True).open()
    np.testing.assert_array_equal(writer.written, [True, False, False, True, False])
    assert writer.references_written.all()
    for i in (1, 2, 4):
        writer.write_sample(i, reference_index=i % 2, deformed=first["deformed"][i],
                            force=first["forces"][i])
    assert writer.close() == path
    ds = load_dataset(path)
    for i in range(5):  # samples from both sessions
        np.testing.assert_allclose(ds.deformed(i), first["deformed"][i], atol=2.5e-4)
        np.testing.assert_array_equal(ds.forces[i], first["forces"][i])


def test_resume_refuses_a_partial_of_another_configuration(tmp_path):
    path = tmp_path / "set.h5"
    _write(path, only=[0], finalize=False)
    with pytest.raises(InputError, match="another configuration"):
        DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=2, n_samples=5,
                      config={"seed": 1}, resume=True).open()


def test_a_killed_writer_process_leaves_no_complete_file_and_resume_recovers(tmp_path):
    path = tmp_path / "killed.h5"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from hybridforce.data import DatasetWriter
        w = DatasetWriter({str(path)!r}, shape={SHAPE}, spacing_mm={SPACING}, n_references=1,
                          n_samples=8, config={{"k": 1}}, flush_every=2).open()
        w.write_reference(0, np.full({SHAPE}, 0.5))
        for i in range(5):
            w.write_sample(i, reference_index=0, deformed=np.full({SHAPE}, 0.1 * i),
                           force=[0, 0, i])
        os._exit(9)   # killed: no close
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == 9, proc.stderr
    assert not path.exists()
    partial = path.with_name(path.name + ".partial")
    assert partial.exists()
    with pytest.raises(InputError, match="incomplete"):
        load_dataset(partial)

    def resume():
        return DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=1,
                             n_samples=8, config={"k": 1}, resume=True).open()

    w = resume()
    kept = np.flatnonzero(w.written)
    assert set(kept) <= set(range(5)) and len(kept) >= 2    # flushed batches survive
    w.close(finalize=False)
    with h5py.File(partial, "r") as f:                     # a sample marked written has data
        for i in kept:
            np.testing.assert_allclose(f["deformed"][i], 0.1 * i, atol=1e-3)
    w = resume()
    if not w.references_written.all():
        w.write_reference(0, np.full(SHAPE, 0.5))
    for i in np.flatnonzero(~w.written):
        w.write_sample(i, reference_index=0, deformed=np.full(SHAPE, 0.1 * i), force=[0, 0, i])
    assert w.close() == path
    ds = load_dataset(path)
    np.testing.assert_array_equal(ds.forces[:, 2], np.arange(8))
    for i in range(8):
        np.testing.assert_allclose(ds.deformed(i), 0.1 * i, atol=1e-3)


def test_a_dataset_file_must_be_named_h5(tmp_path):
    with pytest.raises(InputError, match=r"set\.txt: a dataset file is HDF5; name it with \.h5"):
        _write(tmp_path / "set.txt")
    assert list(tmp_path.iterdir()) == []


def test_a_folder_is_an_input_error_in_one_line(tmp_path):
    with pytest.raises(InputError) as exc:
        load_dataset(tmp_path)
    assert str(exc.value) == f"{tmp_path}: is a folder, not a dataset file (.h5)"


def test_truncated_file_is_an_input_error_naming_it(tmp_path):
    path = tmp_path / "whole.h5"
    _write(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="whole.h5"):
        load_dataset(path)


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_bytes(np.random.default_rng(0).bytes(4096)), "not a readable HDF5"),
    (lambda p: h5py.File(p, "w").close(), "not a hybridforce dataset"),
])
def test_foreign_files_are_input_errors_naming_the_file(tmp_path, make, message):
    path = tmp_path / "foreign.h5"
    make(path)
    with pytest.raises(InputError, match=message) as exc:
        load_dataset(path)
    assert str(path) in str(exc.value)


def test_other_version_and_damaged_layout_are_input_errors(tmp_path):
    path = tmp_path / "v2.h5"
    _write(path)
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 2
    with pytest.raises(InputError, match="version 2"):
        load_dataset(path)
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = 1
        del f["samples/force"]
    with pytest.raises(InputError, match="damaged"):
        load_dataset(path)
    with pytest.raises(InputError, match="no such dataset"):
        load_dataset(tmp_path / "missing.h5")


def test_pairs_is_a_lazy_n_2_z_y_x_array(tmp_path):
    path = tmp_path / "set.h5"
    d = _write(path)
    ds = load_dataset(path)
    X = ds.pairs()
    assert isinstance(X, PairArray) and X.shape == (5, 2, *SHAPE) and len(X) == 5
    one = X[3]
    assert one.shape == (2, *SHAPE) and one.dtype == np.float32
    np.testing.assert_array_equal(one[0], ds.reference(1))
    np.testing.assert_array_equal(one[1], ds.deformed(3))
    np.testing.assert_allclose(one[1], d["deformed"][3], atol=2.5e-4)
    sub = ds.pairs([4, 1])
    np.testing.assert_array_equal(sub[np.array([1, 0])], X[[1, 4]])
    np.testing.assert_array_equal(X[1:3], np.stack([X[1], X[2]]))
    assert X[np.array([], dtype=int)].shape == (0, 2, *SHAPE)
    batch = X[[0, 2, 4, 3]]                              # three pairs share reference 0
    for row, i in enumerate([0, 2, 4, 3]):
        np.testing.assert_array_equal(batch[row, 0], ds.reference(i % 2))
        np.testing.assert_array_equal(batch[row, 1], ds.deformed(i))
    np.testing.assert_array_equal(np.asarray(sub), np.stack([X[4], X[1]]))
    assert X.subset([4, 1]).keys() == sub.keys()
    keys = X.keys()
    assert len(set(keys)) == 5 and keys == load_dataset(path).pairs().keys()
    assert all(k.startswith(ds.fingerprint) for k in keys)
    with pytest.raises(IndexError):
        ds.pairs([5])


def _sum_in_worker(X):
    return os.getpid(), float(np.asarray(X[np.arange(len(X))], np.float64).sum())


def test_dataset_and_pairs_pickle_to_a_worker_process(tmp_path):
    path = tmp_path / "set.h5"
    _write(path)
    ds = load_dataset(path)
    X = ds.pairs([0, 2, 4])
    expected = float(np.asarray(X, np.float64).sum())   # the parent's handle is open now
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(clone[2].deformed, ds[2].deformed)
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        pid, total = pool.apply(_sum_in_worker, (X,))
    assert pid != os.getpid()
    assert total == pytest.approx(expected, rel=1e-12)


# --- named targets ----------------------------------------------------------------------------
POSE_NAMES = ("tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg", "rz_deg")
POSE_UNITS = ("mm", "mm", "mm", "deg", "deg", "deg")


def test_without_named_targets_the_targets_are_the_forces(tmp_path):
    d = _write(tmp_path / "f.h5")
    ds = load_dataset(tmp_path / "f.h5")
    np.testing.assert_array_equal(ds.targets, d["forces"])
    assert ds.target_names == ("fx_N", "fy_N", "fz_N") and ds.target_units == ("N",) * 3
    assert "targets" not in ds[0].meta


def test_named_targets_round_trip_with_names_units_and_nan_where_unknown(tmp_path):
    path = tmp_path / "pose.h5"
    poses = np.random.default_rng(3).uniform(0, 1, (4, 6))
    with DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=1, n_samples=4,
                       target_names=POSE_NAMES, target_units=POSE_UNITS) as w:
        w.write_reference(0, _volumes(1)[0])
        for i in range(4):
            w.write_sample(i, reference_index=0, deformed=_volumes(1, i)[0],
                           force=np.full(3, np.nan), targets=None if i == 3 else poses[i])
    ds = load_dataset(path)
    assert ds.target_names == POSE_NAMES and ds.target_units == POSE_UNITS
    np.testing.assert_array_equal(ds.targets[:3], poses[:3])
    assert np.isnan(ds.targets[3]).all() and np.isnan(ds.forces).all()
    assert ds[1].meta["targets"] == dict(zip(POSE_NAMES, poses[1].tolist()))


@pytest.mark.parametrize("kwargs, message", [
    ({"target_names": POSE_NAMES}, "both"),
    ({"target_names": ("a", "a"), "target_units": ("mm", "mm")}, "distinct"),
    ({"target_names": ("a", "b"), "target_units": ("mm",)}, "one unit per name"),
    # named in newtons, stored in millinewtons: scored 1000x off without a word
    ({"target_names": ("fx_N", "fy_N", "fz_N"), "target_units": ("mN", "mN", "mN")},
     r"^target 'fx_N' is stored in 'mN': its name says 'N'; the values would be scored in "
     r"the wrong unit$"),
    ({"target_names": POSE_NAMES, "target_units": ("um",) * 3 + ("deg",) * 3},
     "target 'tx_mm' is stored in 'um'"),
])
def test_bad_target_labels_are_input_errors(tmp_path, kwargs, message):
    with pytest.raises(InputError, match=message):
        DatasetWriter(tmp_path / "x.h5", shape=SHAPE, spacing_mm=SPACING, n_references=1,
                      n_samples=1, **kwargs)


def test_a_target_row_of_the_wrong_length_is_refused(tmp_path):
    w = DatasetWriter(tmp_path / "x.h5", shape=SHAPE, spacing_mm=SPACING, n_references=1,
                      n_samples=1, target_names=("a", "b"), target_units=("mm", "mm")).open()
    with pytest.raises(InputError, match="3 target values for 2"):
        w.write_sample(0, reference_index=0, deformed=_volumes(1)[0], force=np.zeros(3),
                       targets=[1.0, 2.0, 3.0])
    w.close(finalize=False)


# --- compression ------------------------------------------------------------------------------
@pytest.mark.parametrize("compression", ["zstd", "gzip", "lzf", "none"])
@pytest.mark.parametrize("volume_dtype", ["float16", "uint8"])
def test_every_filter_is_lossless_and_named_in_the_file(tmp_path, compression, volume_dtype):
    path = tmp_path / "c.h5"
    _write(path, volume_dtype=volume_dtype, displacement=True, compression=compression)
    plain = tmp_path / "plain.h5"
    _write(plain, volume_dtype=volume_dtype, displacement=True, compression="none")
    ds, reference = load_dataset(path), load_dataset(plain)
    assert ds.compression == compression
    for i in range(len(ds)):
        np.testing.assert_array_equal(ds.deformed(i), reference.deformed(i))
        np.testing.assert_array_equal(ds.displacement(i), reference.displacement(i))
    np.testing.assert_array_equal(ds.reference(1), reference.reference(1))
    with h5py.File(path) as f:
        assert f["deformed"].chunks == (1, *SHAPE)
        assert f.attrs["compression"] == compression


def test_mostly_empty_volumes_compress_and_the_ratio_is_raw_over_stored(tmp_path):
    path = tmp_path / "sparse.h5"
    volume = np.zeros((64, 32, 32), np.float32)
    volume[30:34, 8:20, 8:20] = 1.0
    with DatasetWriter(path, shape=volume.shape, spacing_mm=SPACING, n_references=1,
                       n_samples=3, volume_dtype="uint8") as w:
        w.write_reference(0, volume)
        for i in range(3):
            w.write_sample(i, reference_index=0, deformed=np.roll(volume, i, 0), force=[0, 0, 0])
    storage = load_dataset(path).volume_storage()
    assert storage["raw_bytes"] == 4 * volume.size
    with h5py.File(path) as f:
        stored = f["references"].id.get_storage_size() + f["deformed"].id.get_storage_size()
    assert storage["stored_bytes"] == stored
    assert storage["ratio"] == pytest.approx(storage["raw_bytes"] / stored)
    assert storage["ratio"] > 20


def test_a_file_of_the_layout_before_compression_and_targets_still_reads(tmp_path):
    path = tmp_path / "old.h5"
    d = _write(path, compression="none")
    with h5py.File(path, "r+") as f:            # what earlier versions wrote
        del f.attrs["compression"]
    ds = load_dataset(path)
    # uncompressed: stored = raw, but for the 4-byte checksum of every chunk
    assert ds.compression == "none"
    assert ds.volume_storage()["ratio"] == pytest.approx(1.0, abs=0.02)
    np.testing.assert_allclose(ds.deformed(2), d["deformed"][2], atol=2.5e-4)
    assert ds.target_names == ("fx_N", "fy_N", "fz_N")


def test_an_unknown_compression_is_an_input_error():
    with pytest.raises(InputError, match="compression must be one of"):
        DatasetWriter("x.h5", shape=SHAPE, spacing_mm=SPACING, n_references=1, n_samples=1,
                      compression="bzip2")


def test_a_file_whose_target_names_and_units_disagree_is_refused(tmp_path):
    import json

    import h5py

    path = tmp_path / "t.h5"
    with DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=1, n_samples=1,
                       target_names=("fx_N", "fy_N", "fz_N"),
                       target_units=("N", "N", "N")) as w:
        w.write_reference(0, _volumes(1)[0])
        w.write_sample(0, reference_index=0, deformed=_volumes(1)[0], force=np.zeros(3),
                       targets=[0.0, 0.0, 0.1])
    with h5py.File(path, "r+") as f:        # forged afterwards: the values are now mN
        f["samples/targets"].attrs["units"] = json.dumps(["mN", "mN", "mN"])
    with pytest.raises(InputError, match="target 'fx_N' is stored in 'mN'"):
        load_dataset(path)
