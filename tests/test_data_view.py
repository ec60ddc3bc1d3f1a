"""``plot_pair`` / ``hybridforce view``: the contact point and a readable PNG."""

import numpy as np
import pytest
from matplotlib.figure import Figure

from hybridforce.cli import main
from hybridforce.data import DatasetWriter, Pair
from hybridforce.errors import InputError
from hybridforce.report.pair_view import contact_point, plot_pair, save_pair_view
from hybridforce.sim import simulate_pair

SHAPE = (24, 20, 16)
SPACING = (2.66 / 24, 10 / 20, 10 / 16)
DENT_YX = (12, 5)


def _volume(dent_depth):
    """A bright surface at z = 6 with a Gaussian dent of ``dent_depth`` voxels at DENT_YX."""
    z, y, x = np.indices(SHAPE)
    surface = 6 + dent_depth * np.exp(-((y - DENT_YX[0]) ** 2 + (x - DENT_YX[1]) ** 2) / 8.0)
    volume = np.where(z < surface, 0.05, 0.6 * np.exp(-(z - surface) / 10.0))
    volume += 0.35 * (np.abs(z - surface) < 0.5)
    return np.clip(volume, 0, 1).astype(np.float32)


def _pair(displacement=None):
    return Pair(reference=_volume(0), deformed=_volume(4), force=np.array([0.01, -0.02, 0.12]),
                meta={"pose": [5.0, 1.0, -2.0, 0.8], "subject": 0}, displacement=displacement)


def test_contact_point_is_where_the_surface_moves():
    z, y, x = contact_point(_pair())
    assert (y, x) == DENT_YX and z == 6
    u = np.zeros((3, *SHAPE), np.float32)
    u[0, 9, 3, 4] = 2.0
    assert contact_point(_pair(displacement=u)) == (9, 3, 4)
    same = Pair(reference=_volume(0), deformed=_volume(0), force=np.zeros(3))
    assert contact_point(same) == (12, 10, 8)                    # nothing moves: the centre


def test_contact_point_from_the_images_agrees_with_the_simulated_displacement():
    for seed in range(3):
        pair = simulate_pair("phantom", shape=(24, 24, 24), seed=seed)
        truth = np.array(contact_point(pair))                     # largest |u|
        pair.displacement = None
        from_images = np.array(contact_point(pair))               # largest depth change
        assert np.all(np.abs(from_images[1:] - truth[1:]) <= 3), (seed, truth, from_images)


def test_plot_pair_draws_slices_projections_and_depth_maps():
    fig = plot_pair(_pair(), SPACING, title="unit")
    assert isinstance(fig, Figure)
    assert "F = (10.0, -20.0, 120.0) mN" in fig.get_suptitle()
    images = [ax for ax in fig.axes if ax.images]
    assert len(images) >= 9      # 2 x (2 slices + MIP + depth) + depth change
    xz = fig.axes[0].images[0]
    assert xz.get_extent() == pytest.approx([0, 10, 2.66, 0])     # axes in mm, depth down
    np.testing.assert_allclose(xz.get_array(), _volume(0)[:, DENT_YX[0], :])


def test_save_pair_view_writes_a_png_and_rejects_bad_indices(tmp_path, capsys):
    path = tmp_path / "v.h5"
    with DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=1,
                       n_samples=1) as w:
        w.write_reference(0, _volume(0))
        w.write_sample(0, reference_index=0, deformed=_volume(4), force=[0.0, 0.0, 0.1])
    out = tmp_path / "figs" / "v.png"
    assert main(["view", str(path), "--index", "0", "-o", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    head = out.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    assert width > 1200 and height > 500
    with pytest.raises(InputError, match="index 3 out of range.*1 samples"):
        save_pair_view(path, 3, tmp_path / "x.png")
    assert main(["view", str(path), "--index", "-5", "-o", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err.startswith("error:")
    assert not (tmp_path / "x.png").exists()


def test_save_pair_view_rejects_an_unknown_image_type_and_an_unwritable_place(tmp_path):
    path = tmp_path / "v.h5"
    with DatasetWriter(path, shape=SHAPE, spacing_mm=SPACING, n_references=1,
                       n_samples=1) as w:
        w.write_reference(0, _volume(0))
        w.write_sample(0, reference_index=0, deformed=_volume(4), force=[0.0, 0.0, 0.1])
    with pytest.raises(InputError, match=r"v\.txt: unknown image type '\.txt'.*\.png"):
        save_pair_view(path, 0, tmp_path / "v.txt")
    with pytest.raises(InputError, match=r"v\.h5/x\.png: cannot write the image"):
        save_pair_view(path, 0, path / "x.png")       # a file stands where the folder goes
