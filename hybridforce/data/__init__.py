"""Datasets: the HDF5 container, volume readers, importers of real data, splits.

Public API::

    from hybridforce.data import load_dataset
    ds = load_dataset("data/phantom.h5")   # lazy; len(ds), ds.shape, ds.spacing_mm, ds.forces
    pair = ds[0]                           # .reference, .deformed, .force, .meta, .displacement
    X = ds.pairs(indices)                  # lazy (n, 2, Z, Y, X) input of every pipeline
"""

from hybridforce.data.container import (
    Dataset,
    DatasetWriter,
    Pair,
    PairArray,
    load_dataset,
)

__all__ = ["Dataset", "DatasetWriter", "Pair", "PairArray", "load_dataset"]
