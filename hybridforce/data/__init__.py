"""Datasets: the HDF5 container, volume readers, importers of real data, splits.

Public API::

    from hybridforce.data import load_dataset
    ds = load_dataset("data/phantom.h5")   # lazy; len(ds), ds.shape, ds.spacing_mm, ds.forces
    pair = ds[0]                           # .reference, .deformed, .force, .meta, .displacement
    X = ds.pairs(indices)                  # lazy (n, 2, Z, Y, X) input of every pipeline

    from hybridforce.data import group_split, import_dataset, read_volume
    train, val, test = group_split(ds.subjects, (0.8, 0.1, 0.1), seed=0)
    volume, spacing_mm = read_volume("scan.nrrd")
    import_dataset("folder", ["scans/"], "data/scans.h5", forces_csv="scans/forces.csv")
"""

from hybridforce.data.container import (
    Dataset,
    DatasetWriter,
    Pair,
    PairArray,
    load_dataset,
)
from hybridforce.data.describe import describe_dataset, format_description
from hybridforce.data.importers import IMPORTERS, import_dataset
from hybridforce.data.readers import READERS, read_volume, register_reader
from hybridforce.data.splits import group_split, random_split

__all__ = ["Dataset", "DatasetWriter", "Pair", "PairArray", "load_dataset", "describe_dataset",
           "format_description", "IMPORTERS", "import_dataset", "READERS", "read_volume",
           "register_reader", "group_split", "random_split"]
