"""Feeding pairs of volumes to a network: input checks and a torch Dataset.

``X`` is a :class:`hybridforce.data.PairArray` (read lazily from the HDF5 file; safe in
DataLoader worker processes, which reopen the file) or an ndarray ``(n, 2, Z, Y, X)``.

Training batches come from :func:`training_batches`: in the order of one shuffling sampler
whether they are read in worker processes (a DataLoader, for CUDA) or in the training
process, where a thread reads and prepares the next batch while the network trains on the
current one, so that the step never waits for the disk.

With an ``input_shape`` the pairs are area-averaged to that grid (:func:`area_average`) as
they are read, batch by batch: in the reading thread or the DataLoader workers, never in
the training step, and without ever holding the data set at its full resolution.
"""

from __future__ import annotations

import concurrent.futures

import numpy as np
import torch

from hybridforce.errors import InputError
from hybridforce.estimators.nets.architectures import prepare_input

__all__ = ["as_pairs", "area_average", "check_pairs", "check_targets", "PairDataset",
           "iter_batches", "read_batch", "training_batches"]


def as_pairs(X):
    """``X`` itself when it is an ndarray or a lazy pair array, else ``X`` as float32 ndarray.

    Lazy arrays (:class:`hybridforce.data.PairArray` and alike) need ``shape``,
    ``__len__`` and integer / index-array ``__getitem__``; they are read batch by batch.
    """
    if isinstance(X, np.ndarray) or all(hasattr(X, a) for a in ("shape", "__len__",
                                                                  "__getitem__")):
        return X
    return np.asarray(X, dtype=np.float32)


def check_pairs(X, *, volume_shape=None, what: str = "X") -> tuple[int, ...]:
    """Check that ``X`` holds pairs of volumes, optionally of the trained grid.

    Parameters
    ----------
    X : PairArray or array-like of shape (n, 2, Z, Y, X)
    volume_shape : tuple of int, optional
        The grid ``(Z, Y, X)`` the model was trained on.

    Returns
    -------
    tuple of int
        The shape of ``X``.

    Raises
    ------
    InputError
        ``X`` is not 5-dimensional with 2 channels, is empty, or has another grid.
    """
    shape = tuple(int(s) for s in (X.shape if hasattr(X, "shape") else np.shape(X)))
    expected = "(n, 2, Z, Y, X)" if volume_shape is None else \
        f"(n, 2, {', '.join(map(str, volume_shape))})"
    if len(shape) != 5 or shape[1] != 2 or shape[0] < 1 or min(shape) < 1:
        raise InputError(f"{what}: expected pairs of volumes of shape {expected} (channel 0 "
                         f"reference, 1 deformed), got shape {shape}")
    if volume_shape is not None and shape[2:] != tuple(volume_shape):
        raise InputError(f"{what}: volumes of shape {shape[2:]}, but the network was trained "
                         f"on {tuple(volume_shape)}: expected {expected}; resample the data "
                         "to the trained grid or train on this one")
    return shape


def check_targets(y, n: int, *, what: str = "y", n_outputs: int | None = None) -> np.ndarray:
    """``y`` as float64 ``(n, m)`` finite targets (forces ``(n, 3)`` in newtons), else an
    :class:`InputError`; ``n_outputs`` fixes ``m`` (a validation set must match)."""
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[0] != n or (n_outputs is not None and y.shape[1] != n_outputs):
        expected = f"({n}, {n_outputs if n_outputs is not None else 'm'})"
        raise InputError(f"{what}: expected targets of shape {expected} (forces: Fx, Fy, Fz "
                         f"in N), got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise InputError(f"{what}: targets must be finite (found NaN or inf)")
    return y


def area_average(pairs: np.ndarray, input_shape=None) -> np.ndarray:
    """Pairs of volumes resampled to the grid ``input_shape`` by area averaging.

    Each output voxel is the mean of the input voxels its cell covers: along an axis of
    ``n`` voxels resampled to ``m``, output ``i`` averages inputs ``floor(i n / m)`` to
    ``ceil((i + 1) n / m) - 1`` (the bins of :func:`torch.nn.functional.adaptive_avg_pool3d`;
    blocks of ``n / m`` voxels when ``m`` divides ``n``). Intensities keep their units.

    Parameters
    ----------
    pairs : ndarray of shape (k, 2, Z, Y, X)
    input_shape : tuple of 3 int, optional
        The grid ``(Z', Y', X')``, each at most the grid of ``pairs`` along its axis. None
        (or the grid of ``pairs``): ``pairs`` unchanged.

    Returns
    -------
    ndarray of shape (k, 2, Z', Y', X'), float32

    Notes
    -----
    Axes whose size the target divides are block-averaged with numpy, the largest factor
    first (a batch of 8 pairs of 512 x 64 x 64 reaches 64³ in about 20 ms on one core); the
    other axes, if any, then with ``adaptive_avg_pool3d`` on the reduced array.
    """
    pairs = np.asarray(pairs, dtype=np.float32)
    if input_shape is None or tuple(pairs.shape[2:]) == tuple(input_shape):
        return pairs
    target = tuple(int(m) for m in input_shape)
    if any(not 1 <= m <= n for n, m in zip(pairs.shape[2:], target)):
        raise InputError(f"area_average: cannot resample volumes of shape {pairs.shape[2:]} "
                         f"to {target} (each axis must keep 1 to its size voxels)")
    axes = sorted(range(3), key=lambda a: -pairs.shape[2 + a] / target[a])
    for a in axes:
        n, m = pairs.shape[2 + a], target[a]
        if n != m and n % m == 0:
            blocks = pairs.shape[:2 + a] + (m, n // m) + pairs.shape[3 + a:]
            pairs = pairs.reshape(blocks).mean(axis=3 + a, dtype=np.float32)
    if tuple(pairs.shape[2:]) != target:
        pooled = torch.nn.functional.adaptive_avg_pool3d(torch.from_numpy(pairs), target)
        pairs = pooled.numpy()
    return np.ascontiguousarray(pairs)


def _network_input(architecture: str, pairs: np.ndarray, input_shape) -> torch.Tensor:
    """The network input of ``architecture`` for ``pairs`` on the grid ``input_shape``."""
    return torch.from_numpy(prepare_input(architecture, area_average(pairs, input_shape)))


class PairDataset(torch.utils.data.Dataset):
    """Network inputs (and scaled targets) read one sample at a time from ``X``.

    Parameters
    ----------
    X : PairArray or ndarray of shape (n, 2, Z, Y, X)
    architecture : str
        Decides the input transform (:func:`~.architectures.prepare_input`).
    y : ndarray of shape (n, 3), optional
        Targets, already scaled.
    input_shape : tuple of 3 int, optional
        Grid the pairs are area-averaged to (:func:`area_average`); None: as read.
    """

    def __init__(self, X, architecture: str, y: np.ndarray | None = None, *,
                 input_shape=None):
        self.X = X
        self.architecture = architecture
        self.y = None if y is None else torch.as_tensor(np.asarray(y, dtype=np.float32))
        self.input_shape = input_shape

    def __len__(self) -> int:
        return len(self.X)

    def __getitem__(self, i: int):
        pair = np.asarray(self.X[int(i)], dtype=np.float32)[None]
        x = _network_input(self.architecture, pair, self.input_shape)[0]
        return x if self.y is None else (x, self.y[int(i)])


def iter_batches(X, architecture: str, batch_size: int, *, input_shape=None):
    """Yield network inputs ``(k, C, ...)`` as float32 tensors, in order, batch by batch;
    with ``input_shape`` the pairs are area-averaged to that grid (:func:`area_average`)."""
    n = len(X)
    for start in range(0, n, batch_size):
        stop = min(start + batch_size, n)
        if isinstance(X, np.ndarray):
            chunk = X[start:stop]
        else:
            chunk = X[np.arange(start, stop)]
        yield _network_input(architecture, chunk, input_shape)


def read_batch(X, architecture: str, indices, y: torch.Tensor | None = None, *,
               input_shape=None):
    """Network inputs (and targets) of the samples ``indices``, in that order.

    Parameters
    ----------
    X : PairArray or ndarray of shape (n, 2, Z, Y, X)
    architecture : str
    indices : sequence of int
    y : Tensor of shape (n, 3), optional
        Scaled targets of all samples.
    input_shape : tuple of 3 int, optional
        Grid the pairs are area-averaged to (:func:`area_average`); None: as read.

    Returns
    -------
    Tensor of shape (k, C, ...), or a pair ``(inputs, targets (k, 3))`` when ``y`` is given
        The same values as stacking :class:`PairDataset` samples; the pairs are read in
        ascending index order (one read per shared reference) and put back in order.
    """
    indices = np.asarray(indices, dtype=np.int64)
    order = np.argsort(indices, kind="stable")
    pairs = area_average(X[indices[order]], input_shape)
    unsorted = np.empty_like(pairs)
    unsorted[order] = pairs
    x = torch.from_numpy(prepare_input(architecture, unsorted))
    return x if y is None else (x, y[torch.from_numpy(indices)])


def _read_ahead(X, architecture: str, y: torch.Tensor, batches, input_shape=None):
    """Yield the batches of ``batches`` (index lists), reading the next in a thread."""
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="read-ahead") as pool:
        pending = None
        for indices in batches:
            ahead = pool.submit(read_batch, X, architecture, indices, y,
                                input_shape=input_shape)
            if pending is not None:
                yield pending.result()
            pending = ahead
        if pending is not None:
            yield pending.result()


def training_batches(X, architecture: str, y: np.ndarray, *, batch_size: int,
                     generator: torch.Generator, num_workers: int = 0,
                     pin_memory: bool = False, worker_seed: int = 0, input_shape=None):
    """An iterable over shuffled training batches ``(inputs, targets)``, one epoch per pass.

    Parameters
    ----------
    X : PairArray or ndarray of shape (n, 2, Z, Y, X)
    architecture : str
    y : ndarray of shape (n, 3)
        Scaled targets.
    batch_size : int
    generator : torch.Generator
        Owns the shuffling, so the order of samples is the same with and without workers.
    num_workers : int
        DataLoader worker processes (0: read in this process, one batch ahead, in a thread).
    pin_memory : bool
        Page-locked batches (for CUDA).
    worker_seed : int
        Base seed of the DataLoader's workers.
    input_shape : tuple of 3 int, optional
        Grid the pairs are area-averaged to (:func:`area_average`) where they are read: in
        the workers, or in the read-ahead thread. None: as read.

    Notes
    -----
    A last batch of a single sample is dropped: batch norm cannot normalise it where space
    has shrunk to one voxel.
    """
    n = len(X)
    batch_size = min(int(batch_size), n)
    drop_last = n > batch_size and n % batch_size == 1
    sampler = torch.utils.data.RandomSampler(range(n), generator=generator)
    batches = torch.utils.data.BatchSampler(sampler, batch_size, drop_last)
    targets = torch.as_tensor(np.asarray(y, dtype=np.float32))
    if num_workers > 0:
        return torch.utils.data.DataLoader(
            PairDataset(X, architecture, targets, input_shape=input_shape),
            batch_sampler=batches,
            generator=torch.Generator().manual_seed(int(worker_seed)),
            num_workers=int(num_workers), pin_memory=pin_memory, persistent_workers=True)
    return _Epochs(X, architecture, targets, batches, input_shape)


class _Epochs:
    """Re-iterable: every ``iter`` is one epoch of read-ahead batches."""

    def __init__(self, X, architecture, y, batches, input_shape=None):
        self.X, self.architecture, self.y, self.batches = X, architecture, y, batches
        self.input_shape = input_shape

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self):
        return _read_ahead(self.X, self.architecture, self.y, self.batches, self.input_shape)
