"""``hybridforce study init``: a commented study template that validates as written."""

from __future__ import annotations

import os
from pathlib import Path

from hybridforce.atomic import atomic_write_text, check_replaceable
from hybridforce.errors import InputError, write_failure

__all__ = ["TEMPLATE", "write_template"]

TEMPLATE = """\
# A hybridforce study: compare force-estimation pipelines on one data set.
# Run it with:   hybridforce study run study.yaml [--out DIR] [--resume]
# Check it with: hybridforce study validate study.yaml
name: my_study                      # output folder: reports/<name>
description: Optical-flow features with ridge and GP regression against a small SIAMCNN.

dataset:
  # Either simulate (cached under cache_dir by a hash of this block) ...
  simulate:
    preset: phantom                 # phantom | tissue (17 subjects) | sequence (time series)
    n_pairs: 120                    # samples (default: the preset's)
    shape: [32, 32, 32]             # working grid Z, Y, X (default 64^3)
    seed: 0
  cache_dir: data/cache
  # ... or read an existing file (relative to the working directory):
  # path: data/phantom.h5

split:
  kind: random                      # random | time | subject | sequence | reference | file
  ratios: [0.8, 0.1, 0.1]           # train, val, test; sums to 1
  seed: 0
  # test_subjects: [16]             # kind: subject only
  # A published split instead: kind: file, path: splits/paper.json (lists train, val, test
  # of sample indices or names: JSON, YAML or a CSV of sample,split; ratios are ignored).

pipelines:
  # A hybrid pipeline: feature stages (names or {name: {param: value}}) + an estimator.
  - name: flow_ridge
    description: 3D optical-flow descriptors, ridge regression
    features: [flow]
    estimator: {ridge: {alpha: 1.0}}
  - name: flow_gp
    features: [flow]
    estimator: gaussian_process     # predictive std; used by a smoother as measurement noise
    # smoother: kalman              # streaming data sets: filter each sequence in time order
  # An end-to-end CNN (other keys are CNNForceEstimator parameters):
  - name: siamcnn
    cnn: {architecture: siamcnn, width: 6, max_epochs: 5}

metrics:
  table: [mae_mN, mae_std_mN, acc, rmae, r2]
  latency_pairs: 5                  # test pairs timed one at a time (features included)

repeats: 1                          # or seeds: [0, 1, 2]

executor:
  kind: local                       # local | dask
  workers: 1                        # processes (local pool or local dask cluster)
  threads_per_worker: 1
  # scheduler: tcp://scheduler:8786 # dask: a running cluster sharing this file system

report:
  enabled: true                     # write report.pdf
"""


def write_template(path: str | os.PathLike = "study.yaml", *, overwrite: bool = False) -> Path:
    """Write the commented study template to ``path``; returns the path.

    Raises
    ------
    InputError
        ``path`` is a folder, or exists and ``overwrite`` is False.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give the study file to write (study.yaml)")
    check_replaceable(path)
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise InputError(f"{path}: file exists; pass --force to overwrite it")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, TEMPLATE)
    except OSError as exc:
        raise write_failure(exc, f"{path}: cannot write the template ({exc.strerror or exc})") \
            from None
    return path
