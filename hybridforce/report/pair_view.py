"""A picture of one sample: what the reference and deformed volumes show, and the force.

``hybridforce view PATH --index I -o FILE.png`` draws, for the reference (top row) and the
deformed volume (bottom row): the two B-scans through the contact point (X–Z and Y–Z), the
maximum-intensity projection and the argmax depth map; a last column shows the change of the
depth map (the indentation) and the force vector in mN. Axes are in millimetres, depth
growing downwards.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from scipy.ndimage import gaussian_filter

from hybridforce.atomic import atomic_path, check_replaceable
from hybridforce.data.reader import Pair, load_dataset
from hybridforce.errors import InputError, write_failure
from hybridforce.features.surfaces import max_intensity_projection, surface_depth_map

__all__ = ["contact_point", "plot_pair", "save_pair_view"]


def contact_point(pair: Pair) -> tuple[int, int, int]:
    """The voxel ``(z, y, x)`` where the tool deforms the tissue most.

    From the stored displacement when there is one (largest |u|), else from the largest
    (smoothed) change of the argmax depth map between reference and deformed, at the
    reference surface's depth. The volume centre when nothing changes.
    """
    ref = np.asarray(pair.reference, dtype=np.float32)
    nz, ny, nx = ref.shape
    if pair.displacement is not None:
        magnitude = np.linalg.norm(np.asarray(pair.displacement, dtype=np.float32), axis=0)
        if np.any(magnitude > 0):
            z, y, x = np.unravel_index(int(np.argmax(magnitude)), magnitude.shape)
            return int(z), int(y), int(x)
    depth_ref = surface_depth_map(ref, subvoxel=False)
    change = np.abs(surface_depth_map(pair.deformed, subvoxel=False) - depth_ref)
    change = gaussian_filter(change, sigma=max(1.0, min(ny, nx) / 32))
    if not np.any(change > 1e-6):
        return nz // 2, ny // 2, nx // 2
    y, x = np.unravel_index(int(np.argmax(change)), change.shape)
    return int(depth_ref[y, x]), int(y), int(x)


def _force_text(force) -> str:
    force = np.asarray(force, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(force)):
        return "force unknown"
    mn = force * 1e3
    return (f"F = ({mn[0]:.1f}, {mn[1]:.1f}, {mn[2]:.1f}) mN,  "
            f"|F| = {np.linalg.norm(mn):.1f} mN")


def _arrow(ax, start, direction, length, color="tab:red"):
    norm = float(np.hypot(*direction))
    if norm < 1e-12:
        ax.plot(*start, marker="o", color=color, ms=5)
        return
    dx, dy = (np.asarray(direction) / norm) * length
    ax.annotate("", xy=(start[0] + dx, start[1] + dy), xytext=start,
                arrowprops={"arrowstyle": "-|>", "color": color, "lw": 2})


def plot_pair(pair: Pair, spacing_mm, *, title: str | None = None) -> Figure:
    """Draw one sample.

    Parameters
    ----------
    pair : Pair
        Reference and deformed volumes (Z, Y, X), force (N), optional displacement.
    spacing_mm : sequence of 3 float
        ``(dz, dy, dx)`` in mm.
    title : str, optional
        First line of the figure title.

    Returns
    -------
    matplotlib.figure.Figure
        Not attached to pyplot (safe with the Agg backend and in worker processes).
    """
    dz, dy, dx = (float(s) for s in spacing_mm)
    ref = np.asarray(pair.reference, dtype=np.float32)
    dfm = np.asarray(pair.deformed, dtype=np.float32)
    if ref.ndim != 3 or ref.shape != dfm.shape:
        raise ValueError(f"reference {ref.shape} and deformed {dfm.shape} must be equal "
                         "(Z, Y, X) volumes")
    nz, ny, nx = ref.shape
    z0, y0, x0 = contact_point(pair)
    force = np.asarray(pair.force, dtype=np.float64).reshape(3)

    fig = Figure(figsize=(17, 7), layout="constrained")
    axes = fig.subplots(2, 5)
    view = _View(extent_yz=[0, ny * dy, nz * dz, 0], extent_xz=[0, nx * dx, nz * dz, 0],
                 en_face=[0, nx * dx, ny * dy, 0], y0=y0, x0=x0,
                 point=((x0 + 0.5) * dx, (y0 + 0.5) * dy, (z0 + 0.5) * dz))
    depths = [surface_depth_map(v) * dz for v in (ref, dfm)]
    limits = (float(min(d.min() for d in depths)), float(max(d.max() for d in depths)))
    for row, (name, vol, depth) in enumerate(zip(("reference", "deformed"), (ref, dfm),
                                                 depths)):
        _draw_volume_row(fig, axes[row], name, vol, depth, limits, view)
    if np.all(np.isfinite(force)):
        px, py, pz = view.point
        _arrow(axes[1, 0], (px, pz), (force[0], force[2]), 0.3 * nz * dz)
        _arrow(axes[1, 1], (py, pz), (force[1], force[2]), 0.3 * nz * dz)
    _draw_depth_change(fig, axes[0, 4], depths, dz, view.en_face, (ref, dfm))
    ax = axes[1, 4]
    ax.set_axis_off()
    ax.text(0.02, 1.0, "\n".join(_info_lines(pair, force, (z0, y0, x0), ref.shape,
                                              (dz, dy, dx))),
            va="top", ha="left", family="monospace", fontsize=9, transform=ax.transAxes)
    head = title or "OCT sample"
    fig.suptitle(f"{head}   —   {_force_text(force)}", fontsize=13)
    return fig


@dataclass(frozen=True)
class _View:
    """Extents (mm) of the panels and the contact point they mark."""

    extent_yz: list
    extent_xz: list
    en_face: list
    y0: int
    x0: int
    point: tuple[float, float, float]     # (x, y, z) in mm


def _draw_volume_row(fig, axes, name: str, vol, depth, depth_limits, view: _View) -> None:
    """Slices X–Z and Y–Z through the contact, the MIP and the argmax depth of one volume."""
    px, py, _ = view.point
    ax = axes[0]
    ax.imshow(vol[:, view.y0, :], cmap="gray", vmin=0, vmax=1, extent=view.extent_xz,
              aspect="auto", interpolation="nearest")
    ax.axvline(px, color="tab:orange", lw=0.6, ls=":")
    ax.set(xlabel="x (mm)", ylabel=f"{name.upper()}\nz (mm)")
    ax.set_title(f"X–Z slice at y = {py:.2f} mm", fontsize=10)
    ax = axes[1]
    ax.imshow(vol[:, :, view.x0], cmap="gray", vmin=0, vmax=1, extent=view.extent_yz,
              aspect="auto", interpolation="nearest")
    ax.axvline(py, color="tab:orange", lw=0.6, ls=":")
    ax.set(xlabel="y (mm)", ylabel="z (mm)")
    ax.set_title(f"Y–Z slice at x = {px:.2f} mm", fontsize=10)
    ax = axes[2]
    image = ax.imshow(max_intensity_projection(vol), cmap="gray", vmin=0, vmax=1,
                      extent=view.en_face, interpolation="nearest")
    fig.colorbar(image, ax=ax, label="intensity", shrink=0.8)
    ax.plot(px, py, "+", color="tab:orange", ms=10)
    ax.set(xlabel="x (mm)", ylabel="y (mm)")
    ax.set_title("max. intensity projection", fontsize=10)
    ax = axes[3]
    image = ax.imshow(depth, cmap="viridis", extent=view.en_face, interpolation="nearest",
                      vmin=depth_limits[0], vmax=depth_limits[1])
    fig.colorbar(image, ax=ax, label="depth (mm)", shrink=0.8)
    ax.set(xlabel="x (mm)", ylabel="y (mm)")
    ax.set_title("argmax depth", fontsize=10)


def _draw_depth_change(fig, ax, depths, dz: float, en_face, volumes) -> None:
    """Surface displacement into the tissue (µm, > 0 pressed in); the A-scans in the tool's
    shadow, where the argmax is the tool and not the surface, are grey."""
    from hybridforce.report.example_page import SURFACE_CHANGE_LABEL, surface_change_um

    change_um = surface_change_um(depths[0] / dz, depths[1] / dz, dz, *volumes)
    finite = np.abs(change_um[np.isfinite(change_um)])
    # the 98th percentile keeps the indentation visible next to argmax jumps at the shadow
    limit = max(float(np.percentile(finite, 98)) if finite.size else 0.0, dz * 1e3)
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.75")
    image = ax.imshow(change_um, cmap=cmap, vmin=-limit, vmax=limit, extent=en_face,
                      interpolation="nearest")
    fig.colorbar(image, ax=ax, label=SURFACE_CHANGE_LABEL, shrink=0.8)
    ax.set(xlabel="x (mm)", ylabel="y (mm)")
    title = "depth change, deformed − reference"
    ax.set_title(title + ("\n(grey: tool shadow)" if np.isnan(change_um).any() else ""),
                 fontsize=10)


def _info_lines(pair: Pair, force, contact, shape, spacing) -> list[str]:
    """The text panel: force, contact voxel, grid, spacing, tool pose and ids."""
    (z0, y0, x0), (nz, ny, nx), (dz, dy, dx) = contact, shape, spacing
    lines = ["force of the tool on the tissue", "(volume frame, z into the tissue;",
             "red arrows in the slices)"]
    if np.all(np.isfinite(force)):
        lines += [f"  Fx {force[0] * 1e3:8.1f} mN", f"  Fy {force[1] * 1e3:8.1f} mN",
                  f"  Fz {force[2] * 1e3:8.1f} mN", f"  |F| {np.linalg.norm(force) * 1e3:7.1f} mN"]
    else:
        lines.append("  unknown")
    lines += ["", f"contact voxel (z, y, x): {z0}, {y0}, {x0}", f"grid {nz} × {ny} × {nx}",
              f"spacing {dz:.4g} × {dy:.4g} × {dx:.4g} mm"]
    meta = pair.meta or {}
    pose = np.asarray(meta.get("pose", [np.nan] * 4), dtype=np.float64)
    if pose.size == 4 and np.all(np.isfinite(pose)):
        lines += [f"tool θx {pose[0]:.1f}°, θy {pose[1]:.1f}°, θz {pose[2]:.1f}°",
                  f"     depth d {pose[3]:.2f} mm"]
    for key in ("subject", "reference_index", "sequence", "name"):
        if key in meta and meta[key] not in (-1, None):
            lines.append(f"{key}: {meta[key]}")
    return lines


def _check_image_output(output: Path, overwrite: bool) -> None:
    """Refuse, before any drawing, an output that is a folder, or a file without ``overwrite``,
    or of a type matplotlib cannot write."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if output.is_dir():
        raise InputError(f"{output}: is a folder; give the image file to write")
    check_replaceable(output)
    if (output.exists() or output.is_symlink()) and not overwrite:
        raise InputError(f"{output}: exists; choose another name or replace it with --force")
    formats = FigureCanvasAgg(Figure()).get_supported_filetypes()
    if output.suffix.lower().lstrip(".") not in formats:
        raise InputError(f"{output}: unknown image type {output.suffix or '(no suffix)'!r} "
                         f"(writable: {', '.join('.' + f for f in sorted(formats))})")


def save_pair_view(dataset_path: str | os.PathLike, index: int,
                   output_png: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Draw sample ``index`` of a dataset file into a PNG (see :func:`plot_pair`).

    Parameters
    ----------
    dataset_path : str or Path
        A dataset file.
    index : int
        Sample index (negative counts from the end).
    output_png : str or Path
        The image to write (its suffix picks the type: .png, .pdf, .svg, ...), atomically.
    overwrite : bool
        Replace an existing image (otherwise it is an InputError, raised before any work).

    Raises
    ------
    InputError
        The output exists (without ``overwrite``), is a folder or of an unknown type; the
        dataset cannot be read, or ``index`` is out of range.
    """
    output = Path(output_png)
    _check_image_output(output, overwrite)
    with load_dataset(dataset_path) as ds:
        n = len(ds)
        if not -n <= int(index) < n:
            raise InputError(f"{dataset_path}: sample index {index} out of range; the dataset "
                             f"has {n} samples (0..{n - 1})")
        pair = ds[int(index)]
        fig = plot_pair(pair, ds.spacing_mm,
                        title=f"{Path(dataset_path).name} sample {int(index) % n}")
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(output, suffix=output.suffix) as partial:
            fig.savefig(partial, dpi=110)
    except OSError as exc:
        raise write_failure(exc, f"{output}: cannot write the image ({exc.strerror or exc})") \
            from None
    return output
