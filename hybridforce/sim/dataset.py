"""Simulating a whole data set into an HDF5 container: :func:`simulate_dataset`.

The plan (every reference, pose, force and seed) is computed first from the seed alone;
then each reference is rendered once with all its samples, in worker processes if asked.
Because each volume depends only on its own planned seeds, the output is identical for any
number of workers, and an interrupted run resumes where it stopped.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import shutil
from pathlib import Path

import numpy as np

from hybridforce.data.layout import COMPRESSIONS
from hybridforce.data.writer import DatasetWriter, check_output_path
from hybridforce.errors import InputError, look_up_option
from hybridforce.grid import check_grid_shape
from hybridforce.interrupts import raise_if_interrupted, worker_pool
from hybridforce.limits import GRID_VOXELS, format_bytes
from hybridforce.progress import progress
from hybridforce.sim.geometry import Grid
from hybridforce.sim.pair import check_seed, resolve_preset
from hybridforce.sim.protocols import plan_pairs, plan_sequences
from hybridforce.sim.render import render_reference_group

__all__ = ["simulate_dataset", "plan_dataset", "render_workers"]

logger = logging.getLogger(__name__)

_MAX_PAIRS = 10_000_000


def plan_dataset(preset, *, n_pairs=None, seed: int = 0):
    """The plan of a data set (references, samples, forces), without rendering."""
    preset = resolve_preset(preset)
    n = preset.n_pairs if n_pairs is None else n_pairs
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= _MAX_PAIRS:
        raise InputError(f"number of pairs must be an integer in [1, {_MAX_PAIRS}], got {n!r}")
    rng = np.random.default_rng(check_seed(seed))
    protocol = plan_sequences if preset.protocol == "sequence" else plan_pairs
    return protocol(preset, int(n), rng)


def _render_task(args):
    preset, reference, samples, shape, raw, with_displacement = args
    ref_volume, rendered = render_reference_group(preset, reference, samples, shape=shape,
                                                  raw=raw, with_displacement=with_displacement)
    return reference.index, ref_volume, rendered


def _worker_init():
    """One interpolation thread per worker: the workers themselves fill the cores."""
    import torch

    torch.set_num_threads(1)


def simulate_dataset(path, *, preset="phantom", n_pairs=None, shape=None, seed: int = 0,
                     store_displacement: bool = False, resume: bool = False,
                     workers: int | None = None, raw: bool = False,
                     volume_dtype: str = "float16", compression: str = "zstd",
                     overwrite: bool = False) -> Path:
    """Simulate a data set and write it to ``path`` (HDF5, see :mod:`hybridforce.data`).

    Parameters
    ----------
    path : str or Path
        Output file (``.h5``); written as ``path.partial`` and renamed when complete.
    preset : str or Preset
        ``"phantom"``, ``"tissue"`` or ``"sequence"``.
    n_pairs : int, optional
        Number of samples (default: the preset's).
    shape : tuple of 3 int, optional
        Working grid (Z, Y, X) (default: the preset's, 64³), at least
        :data:`~hybridforce.grid.MIN_GRID_EDGE` voxels along every axis and at most
        :data:`~hybridforce.limits.GRID_VOXELS` voxels in all.
    seed : int
        Same seed, same data (for any number of workers).
    store_displacement : bool
        Also store the ground-truth apparent displacement (float16, voxels).
    resume : bool
        Continue an interrupted ``path.partial`` of the same configuration.
    workers : int, optional
        Rendering processes (default: up to 2, the CPUs available).
    raw : bool
        Render on the raw scanner grid and block-average (slow).
    volume_dtype : {"float16", "uint8"}
        Storage of the volumes (float16 keeps the sub-1/255 detail that flow uses;
        the default phantom set of 6,600 pairs at 64³ takes about 3.6 GB before compression).
    compression : {"zstd", "gzip", "lzf", "none"}
        Lossless filter of the stored volumes
        (:data:`~hybridforce.data.container.COMPRESSIONS`); storage only, the data are the
        same.
    overwrite : bool
        Replace an existing ``path`` (otherwise an existing file is an InputError).

    Returns
    -------
    Path
        The completed file.

    Raises
    ------
    InputError
        Before anything is rendered or written: a bad preset, seed, grid or number of
        pairs; a grid above the voxel limit; an output that is a folder, not ``.h5``, or
        exists without ``overwrite``; volumes that cannot fit on the disk.
    """
    if shape is not None:
        shape = check_grid_shape(shape)
    check_output_path(path, overwrite=overwrite)   # before any work
    look_up_option(compression, COMPRESSIONS, what="compression")
    preset = resolve_preset(preset)
    seed = check_seed(seed)
    grid = Grid(tuple(preset.shape if shape is None else shape))
    GRID_VOXELS.check(math.prod(grid.shape), f"working grid {grid.shape}")
    if raw:
        Grid((512, 128, 128)).block_factors(grid.shape)
    n_planned = preset.n_pairs if n_pairs is None else n_pairs
    if isinstance(n_planned, (int, np.integer)) and not isinstance(n_planned, bool):
        _check_disk_space(Path(path), int(n_planned) * math.prod(grid.shape)
                          * np.dtype(volume_dtype).itemsize * (4 if store_displacement else 1),
                          resume)
    plan = plan_dataset(preset, n_pairs=n_pairs, seed=seed)
    n = len(plan.samples)
    config = {"generator": "hybridforce.sim", "preset": preset.name, "protocol":
              preset.protocol, "n_pairs": n, "shape": list(grid.shape), "seed": seed,
              "raw": bool(raw), "store_displacement": bool(store_displacement),
              "description": preset.description}
    writer = DatasetWriter(path, shape=grid.shape, spacing_mm=grid.spacing_mm,
                           n_references=len(plan.references), n_samples=n, config=config,
                           source=f"simulator:{preset.name}",
                           store_displacement=store_displacement, resume=resume,
                           volume_dtype=volume_dtype, compression=compression)
    with writer:
        _render_into(writer, plan, preset, grid, raw, store_displacement, workers)
        raise_if_interrupted()       # never finish the file after a Ctrl-C
    if not Path(path).exists():
        raise InputError(f"{path}: simulation did not complete")
    logger.info("wrote %s", path)
    return Path(path)


def _check_disk_space(path: Path, needed_bytes: int, resume: bool) -> None:
    """Refuse a data set whose volumes alone (a lower bound of the file) cannot fit on the
    disk that would hold ``path``."""
    folder = next((p for p in path.absolute().parents if p.is_dir()), None)
    if folder is None:
        return
    partial = path.with_name(path.name + ".partial")
    if resume and partial.is_file():
        needed_bytes -= partial.stat().st_size
    free = shutil.disk_usage(folder).free
    if needed_bytes > free:
        raise InputError(f"{path}: the data set needs at least {format_bytes(needed_bytes)} "
                         f"for its volumes, but {folder} has {format_bytes(free)} free; "
                         "simulate fewer pairs or a smaller --shape, or write elsewhere")


def _render_into(writer, plan, preset, grid, raw: bool, store_displacement: bool,
                 workers) -> None:
    """Render every reference (and its samples) not written yet, in worker processes."""
    by_reference: dict[int, list] = {}
    for s in plan.samples:
        by_reference.setdefault(s.reference, []).append(s)
    done, ref_done = writer.written, writer.references_written
    tasks = [(preset, ref, by_reference[ref.index], grid.shape, raw, store_displacement)
             for ref in plan.references
             if not (ref_done[ref.index] and all(done[s.index]
                                                 for s in by_reference[ref.index]))]
    if len(tasks) < len(plan.references):
        logger.info("resuming: %d of %d references left", len(tasks), len(plan.references))
    n_workers = render_workers(workers, len(tasks))
    logger.info("simulating %d %s samples (%d references) on %s with %d worker(s)",
                len(plan.samples), preset.name, len(plan.references),
                "x".join(map(str, grid.shape)), n_workers)
    if n_workers > 1:
        ctx = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
        # workers ignore Ctrl-C; the interrupt stops the pool here (see hybridforce.interrupts)
        with worker_pool(ctx, n_workers, initializer=_worker_init) as pool:
            results = pool.imap(_render_task, tasks, chunksize=1)
            _write_all(writer, plan, results, len(tasks))
    else:
        _write_all(writer, plan, map(_render_task, tasks), len(tasks))


def render_workers(workers, n_tasks: int) -> int:
    """Rendering processes used for ``n_tasks`` references: ``workers``, or up to 2 by
    default, never more than there are tasks or CPUs available."""
    from hybridforce.environment import available_cpus

    available = available_cpus()
    if workers is None:
        workers = min(2, available)
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) \
            or int(workers) < 1:
        raise InputError(f"workers must be a positive integer, got {workers!r}")
    if int(workers) > available:
        # each worker holds a reference group's volumes: more workers than CPUs only add memory
        logger.warning("%d rendering workers asked for, %d CPUs available: using %d",
                       int(workers), available, available)
    return max(1, min(int(workers), n_tasks, available))


def _write_all(writer, plan, results, total):
    for j, ref_volume, rendered in progress(results, total=total, desc="simulate"):
        raise_if_interrupted()        # a Ctrl-C that a finaliser swallowed stops here
        writer.write_reference(j, ref_volume)
        ref = plan.references[j]
        for r in rendered:
            s = plan.samples[r.index]
            writer.write_sample(r.index, reference_index=j, deformed=r.deformed,
                                force=s.force, force_clean=s.force_clean, pose=s.pose,
                                subject=ref.subject, roi=j, sequence=s.sequence,
                                time_s=s.time_s, displacement=r.displacement)
