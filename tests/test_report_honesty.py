"""What the report's pictures claim is what they draw.

- the example pair's flow arrows: readable (a sensible number, the longest a readable fraction
  of the panel), their scale stated in µm, the components those of the x–z plane (ux, uz),
  pressing (uz > 0) drawn downwards on the page;
- the surface depth change: > 0 where the surface is pressed in, as its colour bar says;
- GP length-scales at the kernel's upper bound: marked and explained (when the bounds are
  known from the saved estimator), not marked when they are unknown;
- a GP of the needle pose: a heat map of features × labelled target columns (tx ... rz), log
  colour scale, a readable number of rows and a note on the features left out.

Each page function is called on a small study folder written here, and the matplotlib
artists it draws (images, quiver, bars, texts) are inspected.
"""

import json

import numpy as np
import pytest
from matplotlib.colors import LogNorm
from matplotlib.quiver import Quiver

from hybridforce.data import Pair
from hybridforce.report import load_study_results
from hybridforce.report.example_page import ARROW_FRACTION
from hybridforce.report.length_scales import MAX_HEATMAP_FEATURES
from hybridforce.report.pages import example_pair_page, interpretability_pages
from hybridforce.report.pair_view import plot_pair

SHAPE = (16, 20, 24)                    # (Z, Y, X)
SPACING = (0.04, 0.15, 0.125)           # (dz, dy, dx) mm
SURFACE = 5.0                           # reference surface depth (voxels)
DENT_YX = (10, 12)


# --- study folders ----------------------------------------------------------------------------
def _write_results(folder, pipelines=(), target=None):
    results = {"schema": "hybridforce.results", "schema_version": 2 if target else 1,
               "study": {"name": "honesty"}, "pipelines": list(pipelines)}
    if target is not None:
        results["target"] = target
    (folder / "results.json").write_text(json.dumps(results))


def _volume(depth_map, *, shadow=None):
    """Dark above ``depth_map`` (Y, X), a bright surface on it and tissue below; ``shadow``
    (Y, X bool): no tissue signal below the surface there (the tool hides it)."""
    z = np.arange(SHAPE[0], dtype=np.float32)[:, None, None]
    below = z - depth_map[None]
    volume = np.where(below < 0, 0.02, 0.55 * np.exp(-np.maximum(below, 0) / 8.0))
    volume = volume + 0.4 * (np.abs(below) < 0.5)
    if shadow is not None:
        volume = np.where(shadow[None] & (below > 1.0), 0.02, volume)
    return np.clip(volume, 0, 1).astype(np.float32)


def _dent(depth_vox):
    y, x = np.mgrid[0:SHAPE[1], 0:SHAPE[2]]
    return depth_vox * np.exp(-((y - DENT_YX[0]) ** 2 + (x - DENT_YX[1]) ** 2) / 10.0)


def _write_pair(folder, *, flow=None, depth_reference=None, depth_deformed=None,
                reference=None, deformed=None):
    flat = np.full(SHAPE[1:], SURFACE, np.float32)
    dent = _dent(3.0).astype(np.float32)
    arrays = {
        "reference": _volume(flat) if reference is None else reference,
        "deformed": _volume(flat + dent) if deformed is None else deformed,
        "flow": np.zeros((3, *SHAPE), np.float32) if flow is None else flow,
        "spacing_mm": np.array(SPACING), "force_N": np.array([0.0, 0.0, 0.05]),
    }
    if depth_reference is not None:
        arrays["depth_reference"] = depth_reference
        arrays["depth_deformed"] = depth_deformed
    np.savez(folder / "example_pair.npz", **arrays)


def _example_page(folder):
    figures = example_pair_page(load_study_results(folder))
    assert len(figures) == 1
    return figures[0]


def _all_text(fig) -> str:
    texts = [t.get_text() for t in fig.texts]
    for ax in fig.axes:
        texts += [t.get_text() for t in ax.texts]
        texts += [ax.get_title(), ax.get_title("left"), ax.get_xlabel(), ax.get_ylabel()]
    return "\n".join(texts)


# --- 1. flow arrows ---------------------------------------------------------------------------
def _flow_axes(fig):
    found = [ax for ax in fig.axes if any(isinstance(c, Quiver) for c in ax.collections)]
    assert len(found) == 1
    ax = found[0]
    return ax, next(c for c in ax.collections if isinstance(c, Quiver))


def test_flow_arrows_are_readable_and_scaled_in_micrometres(tmp_path):
    # uniform displacement: 2 voxels into the tissue, 1 voxel towards -x, and a large uy that
    # the x-z section must not show
    flow = np.zeros((3, *SHAPE), np.float32)
    flow[0], flow[1], flow[2] = 2.0, 5.0, -1.0
    _write_results(tmp_path)
    _write_pair(tmp_path, flow=flow)
    fig = _example_page(tmp_path)
    ax, quiver = _flow_axes(fig)
    dz, _, dx = SPACING

    n_arrows = len(quiver.U)
    assert 20 <= n_arrows <= 300 < SHAPE[0] * SHAPE[2] + 1, n_arrows       # subsampled
    # the components of the x-z plane: (ux, uz) in mm times one gain
    assert quiver.angles == "xy" and quiver.scale_units == "xy" and quiver.scale == 1
    gain = quiver.U / (-1.0 * dx)
    np.testing.assert_allclose(quiver.V / (2.0 * dz), gain, rtol=1e-6)
    assert np.all(gain > 0)

    # the longest arrow is a readable fraction of the panel (on the page, not in data units)
    fig.canvas.draw()
    tail = ax.transData.transform(np.column_stack([quiver.X, quiver.Y]))
    tip = ax.transData.transform(np.column_stack([quiver.X + quiver.U, quiver.Y + quiver.V]))
    box = ax.get_window_extent()
    longest = np.hypot(*(tip - tail).T).max() / max(box.width, box.height)
    assert longest == pytest.approx(ARROW_FRACTION, rel=0.02)
    assert longest > 0.05
    # into the tissue is down the page (z grows downwards), -x is to the left
    assert ax.yaxis_inverted()
    assert np.all(tip[:, 1] < tail[:, 1]) and np.all(tip[:, 0] < tail[:, 0])

    # the scale is stated in physical units, and the axes say what they show
    text = " ".join(_all_text(fig).split())          # captions are wrapped
    longest_um = np.hypot(2.0 * dz, 1.0 * dx) * 1e3
    assert f"×{gain[0]:.3g}" in text
    assert f"largest |u| = {longest_um:.3g} µm" in text
    assert ax.get_xlabel() == "x (mm)"
    assert ax.get_ylabel().startswith("z") and "(mm)" in ax.get_ylabel()
    colorbar = ax.images[0].colorbar
    assert "µm" in colorbar.ax.get_ylabel()
    # the image is the in-plane magnitude in µm (uy left out)
    np.testing.assert_allclose(ax.images[0].get_array(), longest_um, rtol=1e-5)


def test_flow_section_goes_through_the_largest_displacement(tmp_path):
    flow = np.zeros((3, *SHAPE), np.float32)
    flow[0, 4:9, 3, 8:14] = 1.5
    flow[0, 4:9, 14, 8:14] = 3.0                    # the larger one, at y = 14
    _write_results(tmp_path)
    _write_pair(tmp_path, flow=flow)
    fig = _example_page(tmp_path)
    ax, quiver = _flow_axes(fig)
    shown = ax.images[0].get_array()
    np.testing.assert_allclose(shown, np.abs(flow[0, :, 14, :]) * SPACING[0] * 1e3, rtol=1e-6)
    assert f"y = {(14 + 0.5) * SPACING[1]:.2f} mm" in ax.get_title()
    # arrows only where something moves (the rest would be dots), all pointing down
    assert 0 < len(quiver.U) and np.all(quiver.V > 0) and np.allclose(quiver.U, 0)


# --- 2. surface depth change ------------------------------------------------------------------
def _change_image(fig):
    found = [image for ax in fig.axes for image in ax.images
             if image.colorbar is not None and "pressed in" in image.colorbar.ax.get_ylabel()]
    assert len(found) == 1
    return found[0]


@pytest.mark.parametrize("stored_maps", [True, False])
def test_surface_change_is_positive_where_pressed_in(tmp_path, stored_maps):
    reference = np.full(SHAPE[1:], SURFACE, np.float32)
    deformed = reference + _dent(3.0).astype(np.float32)             # deeper: pressed in
    _write_results(tmp_path)
    _write_pair(tmp_path, depth_reference=reference if stored_maps else None,
                depth_deformed=deformed if stored_maps else None)
    image = _change_image(_example_page(tmp_path))
    label = image.colorbar.ax.get_ylabel()
    assert "µm" in label and "> 0 = pressed in" in label
    values = np.ma.filled(image.get_array(), np.nan)
    assert np.isfinite(values).all()                                  # nothing shadowed
    dz = SPACING[0]
    assert values[DENT_YX] == pytest.approx(3.0 * dz * 1e3, rel=0.05)   # µm, positive
    assert np.unravel_index(np.nanargmax(values), values.shape) == DENT_YX
    if stored_maps:   # exactly the stored maps' difference
        np.testing.assert_allclose(values, (deformed - reference) * dz * 1e3, rtol=1e-5)
    # the colour scale is centred on zero, so red (positive) is pressed in
    low, high = image.get_clim()
    assert low == pytest.approx(-high) and high > 0


def test_surface_change_leaves_out_the_tool_shadow(tmp_path):
    flat = np.full(SHAPE[1:], SURFACE, np.float32)
    shadow = _dent(1.0) > 0.5
    tool = flat - 3.0 * shadow                 # the tool above the surface is the brightest
    _write_results(tmp_path)
    _write_pair(tmp_path, reference=_volume(flat), deformed=_volume(tool, shadow=shadow),
                depth_reference=flat, depth_deformed=tool)
    fig = _example_page(tmp_path)
    values = np.ma.filled(_change_image(fig).get_array(), np.nan)
    assert np.isnan(values[shadow]).all() and np.isfinite(values[~shadow]).all()
    assert "shadow" in _all_text(fig)


def test_pair_view_depth_change_agrees_with_its_label():
    reference = np.full(SHAPE[1:], SURFACE, np.float32)
    pair = Pair(reference=_volume(reference), deformed=_volume(reference + _dent(3.0)),
                force=np.array([0.0, 0.0, 0.05]))
    fig = plot_pair(pair, SPACING)
    image = _change_image(fig)
    values = np.ma.filled(image.get_array(), np.nan)
    assert values[DENT_YX] > 0.5 * 3.0 * SPACING[0] * 1e3
    assert np.nanargmax(values) == np.ravel_multi_index(DENT_YX, values.shape)


# --- 3. and 4. GP length-scales ---------------------------------------------------------------
def _gp_entry(names, scales, *, model="models/gp"):
    return {"name": "gp", "run": "gp", "kind": "hybrid", "repeat": 0, "status": "done",
            "metrics": {"test": {}}, "model": model,
            "interpretability": {"feature_names": names, "gp_length_scales": scales}}


def _write_model(folder, bounds, run="gp"):
    estimator = folder / "models" / run / "estimator"
    estimator.mkdir(parents=True)
    (estimator / "model.json").write_text(json.dumps({
        "format": "hybridforce.model", "class": "GaussianProcessForceEstimator",
        "config": {"params": {"length_scale_bounds": list(bounds)}}}))


def _interpretability_page(folder):
    figures = interpretability_pages(load_study_results(folder))
    assert len(figures) == 1
    return figures[0]


def _bars(fig):
    return [patch for ax in fig.axes for patch in ax.patches
            if patch.get_width() > 0 and type(patch).__name__ == "Rectangle"
            and ax.get_xscale() == "log"]


NAMES = ["flow_uz_mean", "flow_ux_mean", "flow_uy_mean", "flow_div", "flow_shear"]
ONE_KERNEL = [[0.8, 1000.0, 995.0, 30.0, 989.0]]          # 995 within 1 %, 989 is not


def test_length_scales_at_the_upper_bound_are_marked_and_explained(tmp_path):
    _write_results(tmp_path, [_gp_entry(NAMES, ONE_KERNEL)])
    _write_model(tmp_path, (1e-2, 1e3))
    fig = _interpretability_page(tmp_path)
    bars = _bars(fig)
    assert len(bars) == len(NAMES)
    marked = {round(bar.get_width(), 3) for bar in bars if bar.get_hatch()}
    assert marked == {1000.0, 995.0}
    text = _all_text(fig)
    assert "upper bound" in text and "irrelevant (flat)" in text and "dropped" in text


def test_length_scales_are_not_marked_when_the_bounds_are_unknown(tmp_path):
    _write_results(tmp_path, [_gp_entry(NAMES, ONE_KERNEL)])       # no saved model
    fig = _interpretability_page(tmp_path)
    assert len(_bars(fig)) == len(NAMES)
    assert not any(bar.get_hatch() for bar in _bars(fig))
    assert "upper bound" not in _all_text(fig)


POSE_TARGET = {"name": "pose", "columns": ["tx_mm", "ty_mm", "tz_mm", "rx_deg", "ry_deg",
                                           "rz_deg"],
               "units": ["mm", "mm", "mm", "deg", "deg", "deg"]}


def _heatmap(fig):
    found = [ax for ax in fig.axes if ax.images and isinstance(ax.images[0].norm, LogNorm)]
    assert len(found) == 1
    return found[0]


def test_a_pose_gp_is_a_heat_map_of_features_and_labelled_target_columns(tmp_path):
    n_features = 146
    rng = np.random.default_rng(0)
    names = [f"feature_{i:03d}_" + "with_a_long_descriptive_name" * (i % 2)
             for i in range(n_features)]
    scales = np.full((6, n_features), 1000.0)
    relevant = rng.choice(n_features, 30, replace=False)
    scales[rng.integers(0, 6, 30), relevant] = rng.uniform(2.0, 300.0, 30)
    _write_results(tmp_path, [_gp_entry(names, scales.tolist())], target=POSE_TARGET)
    _write_model(tmp_path, (1e-2, 1e3))
    fig = _interpretability_page(tmp_path)
    ax = _heatmap(fig)
    assert [t.get_text() for t in ax.get_xticklabels()] == ["tx", "ty", "tz", "rx", "ry", "rz"]
    rows = [t.get_text() for t in ax.get_yticklabels()]
    assert len(rows) == MAX_HEATMAP_FEATURES
    assert all(len(row) <= 30 for row in rows)                      # long names cut short
    assert min(t.get_fontsize() for t in ax.get_yticklabels()) >= 5
    # the most relevant features first: every relevant feature is shown
    shown = ax.images[0].get_array()
    assert shown.shape == (MAX_HEATMAP_FEATURES, 6)
    assert np.ma.filled(shown, np.inf).min(axis=1)[:30] == pytest.approx(
        np.sort(scales[:, relevant].min(axis=0)))
    # at-bound cells are marked "flat", and the page says why and what is left out
    flat_cells = sum(t.get_text() == "flat" for t in ax.texts)
    assert flat_cells == int((shown.mask if np.ma.is_masked(shown) else 0).sum()) > 0
    text = _all_text(fig)
    assert f"{MAX_HEATMAP_FEATURES} of {n_features} features" in text
    assert "irrelevant (flat)" in text
    assert "log" in ax.images[0].colorbar.ax.get_ylabel()


def test_a_force_gp_with_one_kernel_per_component_labels_its_columns(tmp_path):
    scales = [[0.8, 1000.0, 3.0, 30.0, 1000.0], [1000.0, 2.0, 1000.0, 1000.0, 5.0],
              [4.0, 1000.0, 1000.0, 1000.0, 1000.0]]
    _write_results(tmp_path, [_gp_entry(NAMES, scales)])
    fig = _interpretability_page(tmp_path)                  # no bounds known: nothing flat
    ax = _heatmap(fig)
    assert [t.get_text() for t in ax.get_xticklabels()] == ["Fx", "Fy", "Fz"]
    assert len(ax.get_yticklabels()) == len(NAMES)
    assert not any(t.get_text() == "flat" for t in ax.texts)
    assert "upper bound" not in _all_text(fig)
