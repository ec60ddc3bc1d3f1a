"""The report's example-pair page: the first test pair, its optical flow and its surfaces.

Top row: the reference and the deformed B-scan (x–z section) through the largest estimated
displacement, and the estimated displacement in that section: its in-plane magnitude in µm
with arrows of ``(ux, uz)``. Bottom row: the surface depth maps of both volumes and the
surface displacement into the tissue.

Conventions (:mod:`hybridforce`): volumes ``(Z, Y, X)``, z growing into the tissue, drawn
downwards (images with origin upper, the z axis inverted); the flow ``(uz, uy, ux)`` in
voxels, Lagrangian on the reference grid, reference(p) ≈ deformed(p + u(p)), so an arrow
from p towards p + k·u shows where the tissue at p moved, magnified k times. Voxels are
converted with the pair's ``spacing_mm`` ``(dz, dy, dx)``.
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from hybridforce.errors import InputError
from hybridforce.features.surfaces import surface_depth_map, tool_shadow_mask
from hybridforce.report.layout import format_vector, new_page, to_mN
from hybridforce.results.reader import StudyResults

__all__ = ["example_pair_page", "section_y", "draw_flow_section", "surface_change_um",
           "draw_surface_change", "ARROWS_ACROSS", "ARROW_FRACTION", "SMALL_ARROW"]

#: Arrows across the width of the flow panel (fewer when the volume has fewer voxels).
ARROWS_ACROSS = 14
#: Length of the longest arrow, as a fraction of the panel (its larger side).
ARROW_FRACTION = 0.11
#: Arrows shorter than this fraction of the longest are left out (they would be dots).
SMALL_ARROW = 0.1
#: Label of the surface-displacement colour bar: it names the sign.
SURFACE_CHANGE_LABEL = "surface displacement into the tissue (µm),\n> 0 = pressed in"
SHADOW_NOTE = "grey: in the tool's shadow (the brightest voxel is the tool, not the tissue)"


def section_y(flow, spacing_mm) -> int:
    """The y index of the x–z section to draw: where the estimated displacement (mm) is
    largest on average over the section, the middle when nothing moves."""
    flow = np.nan_to_num(np.asarray(flow, dtype=np.float64))
    dz, dy, dx = (float(s) for s in spacing_mm)
    magnitude = np.sqrt((flow[0] * dz) ** 2 + (flow[1] * dy) ** 2 + (flow[2] * dx) ** 2)
    profile = magnitude.mean(axis=(0, 2))
    if not np.any(profile > 0):
        return flow.shape[2] // 2
    return int(np.argmax(profile))


def _cell_edges(n: int, cells: int) -> np.ndarray:
    return np.unique(np.linspace(0, n, cells + 1).round().astype(int))


def _cell_means(field: np.ndarray, z_edges, x_edges) -> np.ndarray:
    sums = np.add.reduceat(np.add.reduceat(field, z_edges[:-1], axis=0), x_edges[:-1], axis=1)
    return sums / np.outer(np.diff(z_edges), np.diff(x_edges))


def draw_flow_section(fig: Figure, ax, flow, spacing_mm, y: int) -> str:
    """The in-plane displacement of the x–z section at ``y``: |u| (µm) as an image, and one
    arrow per cell of a readable grid, the mean ``(ux, uz)`` of the cell, magnified so that
    the longest arrow is :data:`ARROW_FRACTION` of the panel.

    The arrows are in the axes' data units (mm on both axes): an arrow goes from p to
    p + k·u. Call after the axes are placed (the grid follows their shape on the page).

    Returns
    -------
    str
        The caption: the magnification k, the largest displacement |u| of the arrows (µm),
        what was averaged and left out, and how much the z axis is stretched against x.
    """
    dz, _, dx = (float(s) for s in spacing_mm)
    flow = np.nan_to_num(np.asarray(flow, dtype=np.float64))
    uz_mm = flow[0, :, y, :] * dz                       # (Z, X), into the tissue > 0
    ux_mm = flow[2, :, y, :] * dx
    nz, nx = uz_mm.shape
    width_mm, depth_mm = nx * dx, nz * dz
    magnitude_um = np.hypot(uz_mm, ux_mm) * 1e3
    image = ax.imshow(magnitude_um, cmap="viridis", extent=(0, width_mm, depth_mm, 0),
                      aspect="auto", interpolation="nearest")
    fig.colorbar(image, ax=ax, label="in-plane |u| = √(ux² + uz²) (µm)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z, depth into the tissue (mm)")
    ax.set_title(f"estimated displacement (ux, uz), y = {(y + 0.5) * float(spacing_mm[1]):.2f}"
                 " mm", fontsize=10)

    box = ax.get_position()
    width_in, height_in = box.width * fig.get_figwidth(), box.height * fig.get_figheight()
    columns = min(nx, ARROWS_ACROSS)
    rows = int(np.clip(round(columns * height_in / width_in), 2, max(nz, 2)))
    z_edges, x_edges = _cell_edges(nz, min(rows, nz)), _cell_edges(nx, columns)
    uz_cell, ux_cell = _cell_means(uz_mm, z_edges, x_edges), _cell_means(ux_mm, z_edges, x_edges)
    z_mid = (z_edges[:-1] + z_edges[1:]) / 2 * dz
    x_mid = (x_edges[:-1] + x_edges[1:]) / 2 * dx
    x_grid, z_grid = np.meshgrid(x_mid, z_mid)
    length_um = np.hypot(uz_cell, ux_cell) * 1e3
    largest = float(length_um.max()) if length_um.size else 0.0
    # stretch of the z axis against x on the page (1: to scale)
    stretch = (height_in / depth_mm) / (width_in / width_mm)
    if largest <= 0:
        return "no displacement estimated in this section"
    # length of each arrow on the page, in fractions of the panel's larger side, for k = 1
    longer_in = max(width_in, height_in)
    page_in = np.hypot(ux_cell / width_mm * width_in, uz_cell / depth_mm * height_in)
    gain = ARROW_FRACTION * longer_in / float(page_in.max())
    shown = length_um >= SMALL_ARROW * largest
    ax.quiver(x_grid[shown], z_grid[shown], ux_cell[shown] * gain, uz_cell[shown] * gain,
              angles="xy", scale_units="xy", scale=1, pivot="tail", color="white",
              edgecolor="black", linewidth=0.5, width=0.007, headwidth=3.5, headlength=4,
              headaxislength=3.5, minlength=0)
    caption = (f"arrows ×{gain:.3g} (p → p + {gain:.3g}·u), largest |u| = {largest:.3g}\u00a0µm; "
               f"mean u of each cell of a {len(x_mid)} × {len(z_mid)} grid, arrows under "
               f"{SMALL_ARROW:.0%} of the longest left out")
    if not 0.8 <= stretch <= 1.25:
        caption += f"; z axis stretched ×{stretch:.2g} against x"
    return caption


def surface_change_um(depth_reference, depth_deformed, dz: float, reference=None,
                      deformed=None) -> np.ndarray:
    """Surface displacement into the tissue, ``(depth_deformed - depth_reference) · dz`` in
    µm (depth maps in voxels along z, larger = deeper; > 0 = pressed in), NaN where the tool
    shadows the tissue (when the volumes are given): there the deformed depth map finds the
    tool above the tissue, not the tissue's surface."""
    change = (np.asarray(depth_deformed, dtype=np.float64)
              - np.asarray(depth_reference, dtype=np.float64)) * float(dz) * 1e3
    if reference is not None and deformed is not None:
        try:
            shadow = tool_shadow_mask(reference, deformed)
        except InputError:
            shadow = None
        if shadow is not None and shadow.shape == change.shape and not shadow.all():
            change = np.where(shadow, np.nan, change)
    return change


def draw_surface_change(fig: Figure, ax, change_um, extent, *, colorbar_kw=None):
    """Draw :func:`surface_change_um` on a diverging scale symmetric about 0 (red pressed
    in); returns the image."""
    from matplotlib import colormaps

    finite = np.abs(change_um[np.isfinite(change_um)])
    bound = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    cmap = colormaps["RdBu_r"].with_extremes(bad="0.75")
    image = ax.imshow(change_um, cmap=cmap, vmin=-bound, vmax=bound, extent=extent,
                      aspect="auto", interpolation="nearest")
    fig.colorbar(image, ax=ax, label=SURFACE_CHANGE_LABEL, **(colorbar_kw or {}))
    return image


def example_pair_page(study: StudyResults) -> list[Figure]:
    """Reference and deformed slices, flow arrows over a slice, surface depth maps."""
    pair = study.example_pair
    if pair is None:
        return []
    dz, dy, dx = (float(s) for s in pair.spacing_mm)
    depth_z, size_y, size_x = pair.reference.shape
    y0 = section_y(pair.flow, pair.spacing_mm)
    extent_xz = (0, size_x * dx, depth_z * dz, 0)
    fig = new_page(study, "Example pair")
    lines = []
    if pair.pipeline:
        lines.append(f"estimate: {pair.pipeline} (the best pipeline)")
    if pair.flow_pipeline:
        lines.append(f"displacement: the 3D optical flow of {pair.flow_pipeline}'s feature "
                     "stage (its voxel spacing and flow parameters)")
    if lines:
        fig.text(0.97, 0.935, "; ".join(lines), fontsize=8, color="0.3", ha="right",
                 va="top")
    axes = fig.subplots(2, 3)
    fig.subplots_adjust(left=0.06, right=0.94, top=0.83, bottom=0.12, wspace=0.4,
                        hspace=0.6)
    for ax, volume, label in ((axes[0, 0], pair.reference, "reference"),
                              (axes[0, 1], pair.deformed, "deformed")):
        image = ax.imshow(volume[:, y0, :], cmap="gray", vmin=0, vmax=1, extent=extent_xz,
                          aspect="auto", interpolation="nearest")
        fig.colorbar(image, ax=ax, label="intensity (log, 0–1)")
        ax.set_title(f"{label}, slice y = {(y0 + 0.5) * dy:.2f} mm", fontsize=10)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z, depth into the tissue (mm)")
    caption = draw_flow_section(fig, axes[0, 2], pair.flow, pair.spacing_mm, y0)
    _caption(axes[0, 2], caption)

    extent_xy = (0, size_x * dx, size_y * dy, 0)
    depth_maps = [pair.depth_reference, pair.depth_deformed]
    for i, volume in enumerate((pair.reference, pair.deformed)):
        if depth_maps[i] is None:  # an image summary of the stored volumes, for display
            depth_maps[i] = surface_depth_map(volume)
    maps_mm = [np.asarray(depth, dtype=float) * dz for depth in depth_maps]
    low, high = min(m.min() for m in maps_mm), max(m.max() for m in maps_mm)
    for ax, image_data, label in zip(axes[1, :2], maps_mm, ("reference", "deformed"),
                                     strict=True):
        image = ax.imshow(image_data, cmap="magma", vmin=low, vmax=high, extent=extent_xy,
                          aspect="auto", interpolation="nearest")
        fig.colorbar(image, ax=ax, label="surface depth (mm, larger = deeper)")
        ax.set_title(f"surface depth map, {label}", fontsize=10)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
    ax = axes[1, 2]
    change = surface_change_um(depth_maps[0], depth_maps[1], dz, pair.reference, pair.deformed)
    draw_surface_change(fig, ax, change, extent_xy)
    ax.axhline((y0 + 0.5) * dy, color="0.3", linestyle=":", linewidth=0.8)
    ax.set_title("surface depth change, deformed − reference", fontsize=10)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    notes = ["dotted: the section drawn above"]
    if np.isnan(change).any():
        notes.append(SHADOW_NOTE)
    _caption(ax, "; ".join(notes))
    caption = f"true force (Fx, Fy, Fz) = {format_vector(to_mN(pair.force_N))} mN"
    if pair.force_pred_N is not None:
        caption += f";   estimated = {format_vector(to_mN(pair.force_pred_N))} mN"
    fig.text(0.06, 0.895, caption, fontsize=10)
    return [fig]


def _caption(ax, text: str) -> None:
    """``text`` in small print under the axes (below the x label), wrapped to its width."""
    import textwrap

    # as wide as the panel and its colour bar
    width_in = (ax.get_position().width + 0.04) * ax.figure.get_figwidth()
    chars = max(30, int(width_in * 72 / (7.5 * 0.52)))
    ax.text(0.0, -0.17, "\n".join(textwrap.wrap(text, chars)), transform=ax.transAxes,
            fontsize=7.5, va="top", ha="left", color="0.25")
