"""The data of a study: build or reuse the data set, then split it.

Simulated data sets are cached by configuration: the file name carries a hash of the
``dataset.simulate`` block, so a second study with the same block (or a rerun) reads the
file instead of simulating again.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from hybridforce.errors import InputError
from hybridforce.serialization import config_hash
from hybridforce.study.schema import DatasetSpec, SimulateSpec, SplitSpec

__all__ = ["dataset_cache_path", "prepare_dataset", "split_indices"]

logger = logging.getLogger(__name__)

def dataset_cache_path(sim: SimulateSpec, cache_dir: str | Path) -> Path:
    """Where the data set simulated from ``sim`` is cached: ``<cache_dir>/<preset>-<hash>.h5``.

    The hash covers the ``simulate`` block and the simulator's version (the package version,
    and ``hybridforce.sim.SIMULATOR_VERSION`` when the simulator defines one).
    """
    import hybridforce
    import hybridforce.sim

    key = {"simulate": sim.model_dump(mode="json"), "hybridforce": hybridforce.__version__,
           "simulator": getattr(hybridforce.sim, "SIMULATOR_VERSION", None)}
    return Path(cache_dir) / f"{sim.preset}-{config_hash(key)}.h5"


def prepare_dataset(spec: DatasetSpec) -> Path:
    """The data set file of a study, simulating (resumably) when it is not cached yet.

    Raises
    ------
    InputError
        ``dataset.path`` does not exist.
    """
    if spec.path is not None:
        path = Path(spec.path)
        if not path.is_file():
            raise InputError(f"dataset.path: no such dataset file {spec.path!r}")
        return path
    sim = spec.simulate
    path = dataset_cache_path(sim, spec.cache_dir)
    if path.is_file():
        logger.info("reusing cached data set %s", path)
        return path
    from hybridforce.sim import simulate_dataset

    logger.info("simulating %s (%s pairs of preset %r) ...", path, sim.n_pairs or "default",
                sim.preset)
    shape = list(sim.shape) if sim.shape is not None else None
    return Path(simulate_dataset(path, preset=sim.preset, n_pairs=sim.n_pairs, shape=shape,
                                 seed=sim.seed, store_displacement=sim.store_displacement,
                                 resume=True))


def split_indices(ds, spec: SplitSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(train, val, test)`` sample indices of data set ``ds`` under ``spec``.

    ``random`` draws samples; ``time`` trains on the earliest acquisitions and tests on the
    latest (``ds.times_s``); ``subject``, ``sequence`` and ``reference`` deal out whole
    groups (``ds.subjects``, ``ds.sequences``, ``ds.reference_index``); ``file`` reads the
    lists of ``spec.path`` (:func:`~hybridforce.data.splits.read_split_file`: indices or
    ``ds.names``, in the file's order; a sample in no list is not used).
    """
    from hybridforce.data.splits import group_split, random_split, read_split_file, time_split

    if spec.kind == "file":
        path = Path(spec.path)
        if not path.exists():
            raise InputError(f"split.path: no such split file {spec.path!r} (relative to "
                             f"{Path.cwd()})")
        return read_split_file(path, len(ds), ds.names)
    if spec.kind == "random":
        return random_split(len(ds), spec.ratios, seed=spec.seed)
    if spec.kind == "time":
        return time_split(ds.times_s, spec.ratios)
    groups = {"subject": ds.subjects, "sequence": ds.sequences,
              "reference": ds.reference_index}[spec.kind]
    if spec.kind == "sequence" and np.any(groups < 0):
        raise InputError("split.kind: 'sequence' needs a data set of sequences (this one has "
                         "independent pairs; use kind: random or reference)")
    if spec.kind == "subject" and len(np.unique(groups)) < 2:
        raise InputError("split.kind: 'subject' needs at least two subjects (this data set has "
                         "one; use kind: random or reference)")
    return group_split(groups, spec.ratios, seed=spec.seed,
                       test_groups=spec.test_subjects if spec.kind == "subject" else None)
