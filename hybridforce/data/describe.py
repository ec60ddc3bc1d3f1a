"""What a dataset file holds: counts, grid, storage, target statistics (``hybridforce info``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from hybridforce.data.layout import FORMAT_VERSION
from hybridforce.data.reader import load_dataset

__all__ = ["describe_dataset", "format_description"]


def _stats(values: np.ndarray) -> dict[str, Any]:
    """Per-column mean, std, min, max over the finite rows of ``values`` (n, k)."""
    finite = np.all(np.isfinite(values), axis=1)
    known = values[finite]
    if not len(known):
        return {"n_known": 0, "mean": None, "std": None, "min": None, "max": None}
    return {"n_known": int(finite.sum()),
            "mean": known.mean(axis=0).tolist(), "std": known.std(axis=0).tolist(),
            "min": known.min(axis=0).tolist(), "max": known.max(axis=0).tolist()}


def _ids_and_counts(ids: np.ndarray) -> tuple[list[int], list[int]]:
    labels, counts = np.unique(ids, return_counts=True)
    return labels.tolist(), counts.tolist()


def describe_dataset(path: str | os.PathLike) -> dict[str, Any]:
    """Summarise a dataset file without reading its volumes.

    Parameters
    ----------
    path : str or Path
        A dataset file.

    Returns
    -------
    dict
        JSON-safe: ``path``, ``source``, ``created``, ``format_version``, ``file_size_mb``,
        ``n_samples``, ``n_references``, ``shape`` (Z, Y, X), ``spacing_mm`` (dz, dy, dx),
        ``fov_mm``, ``volume_dtype``, ``has_displacement``; ``n_subjects``, ``subject_ids``,
        ``samples_per_subject``; ``n_rois``; ``n_sequences``, ``sequence_ids`` (-1, the
        independent pairs, excluded); ``time_s_range``; ``force_N`` and ``force_clean_N``
        (``n_known``, per-component ``mean``/``std``/``min``/``max`` over (Fx, Fy, Fz), in
        newtons, None when no force is known); ``force_magnitude_N`` (``min``, ``max``,
        ``mean`` of |F|); ``targets`` (``names``, ``units``, and ``n_known`` and per-column
        ``mean``/``std``/``min``/``max`` in those units; the force columns unless the file
        stores named targets); ``storage`` (``compression``, ``stored_mb``, ``raw_mb`` of
        the volumes and ``ratio`` = raw / stored); ``extra_fields``; ``config``.

    Raises
    ------
    InputError
        The file is missing, foreign, truncated or incomplete.
    """
    with load_dataset(path) as ds:
        forces = np.asarray(ds.forces, dtype=np.float64)
        finite = np.all(np.isfinite(forces), axis=1)
        magnitude = np.linalg.norm(forces[finite], axis=1)
        subject_ids, per_subject = _ids_and_counts(ds.subjects)
        sequences = ds.sequences[ds.sequences >= 0]
        times = ds.times_s[np.isfinite(ds.times_s)]
        return {
            "path": str(Path(path)),
            "source": ds.source,
            "created": ds.created,
            "format_version": FORMAT_VERSION,
            "file_size_mb": round(Path(path).stat().st_size / 2**20, 3),
            "n_samples": len(ds),
            "n_references": ds.n_references,
            "shape": list(ds.shape),
            "spacing_mm": list(ds.spacing_mm),
            "fov_mm": [float(n * d) for n, d in zip(ds.shape, ds.spacing_mm)],
            "volume_dtype": ds.volume_dtype,
            "has_displacement": bool(ds.has_displacement),
            "n_subjects": len(subject_ids),
            "subject_ids": subject_ids,
            "samples_per_subject": per_subject,
            "n_rois": int(np.unique(ds.rois).size),
            "n_sequences": int(np.unique(sequences).size),
            "sequence_ids": np.unique(sequences).tolist(),
            "time_s_range": [float(times.min()), float(times.max())] if times.size else None,
            "force_N": _stats(forces),
            "force_clean_N": _stats(np.asarray(ds.forces_clean, dtype=np.float64)),
            "force_magnitude_N": ({"min": float(magnitude.min()), "max": float(magnitude.max()),
                                   "mean": float(magnitude.mean())} if magnitude.size else None),
            "targets": {"names": list(ds.target_names), "units": list(ds.target_units),
                        **_stats(np.asarray(ds.targets, dtype=np.float64))},
            "storage": _storage(ds),
            "extra_fields": sorted(ds.extra),
            "config": ds.config,
        }


def _storage(ds) -> dict[str, Any]:
    storage = ds.volume_storage()
    return {"compression": storage["compression"],
            "stored_mb": round(storage["stored_bytes"] / 2**20, 3),
            "raw_mb": round(storage["raw_bytes"] / 2**20, 3),
            "ratio": round(storage["ratio"], 2)}


def _row(label: str, values) -> str:
    return f"  {label:<5}" + "".join(f"{v:>11.4f}" for v in values)


def _target_lines(info: dict[str, Any]) -> list[str]:
    """Statistics of named targets other than the force (which has its own lines)."""
    targets = info["targets"]
    if targets["names"] == ["fx_N", "fy_N", "fz_N"]:
        return []
    if not targets["n_known"]:
        return [f"targets      {', '.join(targets['names'])}: no labels (NaN)"]
    lines = [f"targets      {targets['n_known']} of {info['n_samples']} samples labelled",
             "  " + " " * 5 + "".join(f"{name:>11}" for name in targets["names"])]
    for key in ("mean", "std", "min", "max"):
        lines.append(_row(key, targets[key]))
    return lines


def _list(ids: list[int], limit: int = 12) -> str:
    shown = ", ".join(map(str, ids[:limit]))
    return shown + (f", ... ({len(ids)} in all)" if len(ids) > limit else "")


def _storage_line(storage) -> str:
    if not storage:
        return "storage      unknown"
    if storage["compression"] == "none":
        return f"storage      uncompressed, {storage['raw_mb']:.1f} MB of volumes"
    return (f"storage      {storage['compression']}, ratio {storage['ratio']:.1f} "
            f"({storage['stored_mb']:.1f} MB for {storage['raw_mb']:.1f} MB of volumes)")


def format_description(info: dict[str, Any]) -> str:
    """Render :func:`describe_dataset`'s dict as a few aligned lines of text."""
    z, y, x = info["shape"]
    dz, dy, dx = info["spacing_mm"]
    fz, fy, fx = info["fov_mm"]
    lines = [
        f"{info['path']}  ({info['source'] or 'unknown source'}, {info['file_size_mb']:.1f} MB)",
        f"samples      {info['n_samples']} ({info['n_references']} reference volumes, "
        f"{info['n_rois']} ROIs)",
        f"grid         {z} x {y} x {x} (Z, Y, X), {info['volume_dtype']}",
        _storage_line(info.get("storage")),
        f"spacing      {dz:.4g} x {dy:.4g} x {dx:.4g} mm  (FOV {fz:.3g} x {fy:.3g} x {fx:.3g} mm)",
        f"subjects     {info['n_subjects']}: {_list(info['subject_ids'])}",
        f"sequences    {info['n_sequences']}"
        + (f": {_list(info['sequence_ids'])}" if info["n_sequences"] else " (independent pairs)"),
    ]
    if info["time_s_range"]:
        t0, t1 = info["time_s_range"]
        lines.append(f"time         {t0:.3f} .. {t1:.3f} s")
    lines.append(f"displacement {'stored' if info['has_displacement'] else 'not stored'}")
    force = info["force_N"]
    if force["n_known"]:
        lines.append(f"force (N)    {force['n_known']} of {info['n_samples']} samples labelled")
        lines.append("  " + " " * 5 + "".join(f"{c:>11}" for c in ("Fx", "Fy", "Fz")))
        for key in ("mean", "std", "min", "max"):
            lines.append(_row(key, force[key]))
        mag = info["force_magnitude_N"]
        lines.append(f"  |F|  {mag['min']:.4f} .. {mag['max']:.4f} N (mean {mag['mean']:.4f})")
    else:
        lines.append("force        no labels (NaN)")
    if "targets" in info:
        lines.extend(_target_lines(info))
    if info["extra_fields"]:
        lines.append(f"extra        {', '.join(info['extra_fields'])}")
    return "\n".join(lines)
