"""The HDF5 dataset container, in one place for its users: the file's format
(:mod:`~hybridforce.data.layout`), the checks that refuse forged files
(:mod:`~hybridforce.data.forged`), the lazy reader (:mod:`~hybridforce.data.reader`) and
the resumable, atomic writer (:mod:`~hybridforce.data.writer`), in that order of imports.

One file per data set, read lazily; see :mod:`hybridforce.data.layout` for the layout.
"""

from hybridforce.data.layout import (
    COMPRESSIONS,
    FORCE_COLUMNS,
    FORCE_TARGET_NAMES,
    FORCE_TARGET_UNITS,
    FORMAT,
    FORMAT_VERSION,
    POSE_COLUMNS,
)
from hybridforce.data.reader import Dataset, Pair, PairArray, load_dataset
from hybridforce.data.writer import DamagedDatasetError, DatasetWriter, check_output_path

__all__ = ["Pair", "Dataset", "PairArray", "DatasetWriter", "DamagedDatasetError",
           "load_dataset", "check_output_path", "COMPRESSIONS", "FORMAT", "FORMAT_VERSION",
           "FORCE_TARGET_NAMES", "FORCE_TARGET_UNITS", "FORCE_COLUMNS", "POSE_COLUMNS"]
