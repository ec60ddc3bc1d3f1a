"""Volume readers: suffix registry, axis order, intensity scaling, spacing, errors."""

import sys

import nrrd
import numpy as np
import pytest
import tifffile

from hybridforce.data import readers
from hybridforce.data.readers import MissingBackendError, read_volume, to_unit_intensity
from hybridforce.errors import InputError

RNG = np.random.default_rng(3)
VOLUME_U8 = RNG.integers(0, 256, (7, 5, 4), dtype=np.uint8)   # (Z, Y, X), all axes distinct


def test_every_suffix_of_the_brief_is_registered():
    assert {".npy", ".npz", ".nrrd", ".nhdr", ".tif", ".tiff"} <= set(readers.volume_suffixes())


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.int32])
def test_integer_types_are_scaled_by_their_maximum(dtype):
    top = np.iinfo(dtype).max
    values = np.array([0, 1, top // 2, top], dtype=dtype)
    np.testing.assert_allclose(to_unit_intensity(values), values / top, rtol=1e-6)
    if np.iinfo(dtype).min < 0:
        assert to_unit_intensity(np.array([-5], dtype))[0] == 0.0


def test_floats_are_kept_and_clipped_nan_rejected():
    out = to_unit_intensity(np.array([-0.5, 0.25, 1.5], np.float64))
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, [0.0, 0.25, 1.0])
    with pytest.raises(InputError, match="NaN"):
        to_unit_intensity(np.array([np.nan, 0.2]), what="v.npy")


def test_npy_keeps_axis_order_and_has_no_spacing(tmp_path):
    np.save(tmp_path / "v.npy", VOLUME_U8)
    volume, spacing = read_volume(tmp_path / "v.npy")
    assert volume.dtype == np.float32 and spacing is None
    np.testing.assert_allclose(volume, VOLUME_U8 / 255.0, rtol=1e-6)


def test_npz_data_key_spacing_and_channel_axis(tmp_path):
    np.savez(tmp_path / "v.npz", data=VOLUME_U8[None], pos=np.zeros(6),
             spacing_mm=[0.01, 0.1, 0.2])
    volume, spacing = read_volume(tmp_path / "v.npz")
    assert volume.shape == VOLUME_U8.shape and spacing == (0.01, 0.1, 0.2)
    np.savez(tmp_path / "w.npz", a=np.zeros((2, 2, 2)), b=np.ones((2, 2, 2)))
    with pytest.raises(InputError, match="no 'data' or 'volume'"):
        read_volume(tmp_path / "w.npz")


def test_nrrd_reads_z_slowest_with_spacing_in_mm(tmp_path):
    path = tmp_path / "v.nrrd"
    vol16 = VOLUME_U8.astype(np.uint16) * 257                        # full uint16 range
    # NRRD headers list axes fastest first: (dx, dy, dz)
    nrrd.write(str(path), vol16, {"spacings": [0.2, 0.1, 0.01]}, index_order="C")
    volume, spacing = read_volume(path)
    np.testing.assert_allclose(volume, VOLUME_U8 / 255.0, rtol=1e-6)
    assert spacing == pytest.approx((0.01, 0.1, 0.2))
    # space directions in micrometres: norms of the direction vectors, converted to mm
    header = {"space dimension": 3, "space units": ["um", "um", "um"],
              "space directions": np.diag([30.0, 20.0, 5.0])}    # fastest axis (X) first
    nrrd.write(str(path), VOLUME_U8, header, index_order="C")
    volume, spacing = read_volume(path)
    assert spacing == pytest.approx((0.005, 0.02, 0.03))


def test_tiff_pages_are_z(tmp_path):
    path = tmp_path / "v.tif"
    tifffile.imwrite(path, VOLUME_U8)
    volume, spacing = read_volume(path)
    assert volume.shape == VOLUME_U8.shape and spacing is None
    np.testing.assert_allclose(volume, VOLUME_U8 / 255.0, rtol=1e-6)


def test_unknown_suffix_wrong_shape_and_missing_file(tmp_path):
    with pytest.raises(InputError, match=r"v\.nrdd: unknown volume file type.*did you mean "
                       r"'\.nrrd'"):
        read_volume(tmp_path / "v.nrdd")
    np.save(tmp_path / "flat.npy", np.zeros((4, 4)))
    with pytest.raises(InputError, match=r"flat\.npy.*shape \(4, 4\)"):
        read_volume(tmp_path / "flat.npy")
    with pytest.raises(InputError, match="no such file"):
        read_volume(tmp_path / "absent.npy")
    (tmp_path / "bad.npy").write_bytes(b"not numpy")
    with pytest.raises(InputError, match=r"bad\.npy"):
        read_volume(tmp_path / "bad.npy")


def test_a_missing_backend_gives_the_install_hint(tmp_path, monkeypatch):
    tifffile.imwrite(tmp_path / "v.tif", VOLUME_U8)
    monkeypatch.setitem(sys.modules, "tifffile", None)     # import now fails
    with pytest.raises(MissingBackendError, match=r"pip install hybridforce\[io\]"):
        read_volume(tmp_path / "v.tif")
