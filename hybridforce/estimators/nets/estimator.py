"""``CNNForceEstimator``: the paper's CNNs behind a scikit-learn regressor face.

Training follows Gessert et al. (IJCARS 2018): mean squared error on targets scaled to
[0, 1] per component (the scaler is part of the model), Adam at a learning rate of 1e-4,
the learning rate halved when the monitored loss stops improving, early stopping, and the
best checkpoint kept. The monitored loss is the validation loss when ``X_val, y_val`` are
given, else the training loss.

Arithmetic (``precision``): on a CPU with native bfloat16 instructions (AMX, AVX512-BF16)
the 3D networks train under bfloat16 autocast, about twice as fast; on CUDA under bfloat16
(or float16 with gradient scaling) autocast. The parameters, the gradients, the optimizer
state, the pooled features, the head and the loss stay float32; prediction is float32 on a
CPU. See :mod:`~hybridforce.estimators.nets.runtime` for the measurements behind the choice.

Convergence is recorded: ``history_`` holds the per-epoch losses and learning rate and
``stopped_by_`` says what ended training (``"early_stopping"``, ``"budget"`` or
``"max_epochs"``); both are saved with the model.

On CPU, runs are deterministic: one ``random_state`` gives identical weights, in either
precision. On CUDA, training uses cuDNN autotuning (close, not bitwise, reproducibility).

Input grid (``input_shape``): the network may read the pairs on a coarser grid than the
data set's, e.g. 64³ from 512 x 64 x 64 OCT volumes, so that a CPU can train it. Pairs are
area-averaged (:func:`~hybridforce.estimators.nets.data.area_average`) where batches are
read, in the read-ahead thread or the DataLoader workers, for training, validation and
prediction alike; ``predict`` takes pairs on the data set's grid.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import time
from numbers import Integral, Real

import numpy as np
import torch
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils._param_validation import Interval, InvalidParameterError, StrOptions
from sklearn.utils.validation import check_is_fitted

from hybridforce.errors import InputError, look_up_option
from hybridforce.estimators.nets import runtime
from hybridforce.estimators.nets.architectures import architecture, network_input_shape
from hybridforce.estimators.nets.data import (
    as_pairs,
    check_pairs,
    check_targets,
    iter_batches,
    training_batches,
)
from hybridforce.estimators.nets.network import ForceResNet, block_plan, count_parameters
from hybridforce.estimators.nets.plugin_network import check_network_params, plugin_network
from hybridforce.estimators.persistence import register_model_class
from hybridforce.limits import GRID_VOXELS
from hybridforce.progress import progress

__all__ = ["CNNForceEstimator"]

logger = logging.getLogger(__name__)

_STATE_PREFIX = "network."

#: Values of ``stopped_by_``.
STOP_REASONS = ("early_stopping", "budget", "max_epochs")
#: Most weights a CNN may have (about 0.4 GB in float32); the paper's have about 1e6.
MAX_NETWORK_WEIGHTS = 100_000_000


def train_step(network, optimizer, grad_scaler, x, y, device, precision: str,
                 memory_format=torch.contiguous_format) -> float:
    """One optimisation step on a batch; returns the batch's MSE (scaled units).

    The forward pass runs under ``precision`` autocast (:func:`~.runtime.autocast`); the
    loss is computed in float32 from the network's float32 output.
    """
    x = x.to(device, non_blocking=True).contiguous(memory_format=memory_format)
    y = y.to(device, non_blocking=True)
    optimizer.zero_grad(set_to_none=True)
    with runtime.autocast(device, precision):
        loss = torch.nn.functional.mse_loss(network(x).float(), y)
    if grad_scaler is not None:
        grad_scaler.scale(loss).backward()
        grad_scaler.step(optimizer)
        grad_scaler.update()
    else:
        loss.backward()
        optimizer.step()
    return float(loss.detach())


class _BestCheckpoint:
    """The best monitored loss so far, its epoch and weights, and epochs since it improved.

    A loss counts as an improvement when it is below ``best * (1 - tol)``.
    """

    def __init__(self, tol: float):
        self.tol = tol
        self.loss, self.epoch, self.state, self.stale = np.inf, 0, None, 0

    def update(self, loss: float, epoch: int, network: torch.nn.Module) -> None:
        if loss < self.loss * (1.0 - self.tol):
            self.loss, self.epoch, self.stale = loss, epoch, 0
            self.state = copy.deepcopy(network.state_dict())
        else:
            self.stale += 1


@register_model_class
class CNNForceEstimator(RegressorMixin, BaseEstimator):
    """Force regression with the Siamese / difference / surface CNNs of Gessert et al.

    Parameters
    ----------
    architecture : {"siamcnn", "diffcnn_minus", "diffcnn_plus", "surfcnn_mip", \
"surfcnn_depth"} or str
        Network variant; see :data:`hybridforce.estimators.nets.ARCHITECTURES`, or the name
        of a plugin architecture (entry-point group ``hybridforce.architectures``, see
        :mod:`hybridforce.plugins`): a ``torch.nn.Module`` class built as
        ``cls(pair_shape=(2, Z, Y, X), n_outputs=m, **network_params)`` on the network's
        grid, whose forward maps float32 pairs ``(B, 2, Z, Y, X)`` to ``(B, m)``.
    network_params : dict or None
        Constructor parameters of a plugin architecture's module (None for the built-in
        ones, which ``width``, ``n_blocks`` and ``concat_after`` describe).
    width : int
        Channels of the initial convolution (16: the paper's layout, 1.67 M parameters
        for SIAMCNN); built-in architectures only, like ``n_blocks`` and
        ``concat_after``.
    n_blocks : int
        Bottleneck residual blocks in all.
    concat_after : int
        Residual blocks in each Siamese path before channel concatenation.
    learning_rate : float
        Initial Adam learning rate.
    batch_size : int
        Training (and prediction) batch size.
    max_epochs : int
        Upper bound on training epochs.
    patience : int
        Stop after this many epochs without improvement of the monitored loss.
    lr_patience : int
        Halve (``lr_factor``) the learning rate after this many epochs without improvement.
    lr_factor : float
        Factor applied to the learning rate on a plateau.
    tol : float
        Relative improvement of the monitored loss that counts as progress (for both the
        learning-rate schedule and early stopping).
    weight_decay : float
        Adam L2 penalty.
    max_train_time_s : float or None
        Wall-clock budget for training; stops after the batch that exceeds it.
    device : str
        ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
    precision : {"auto", "float32", "bfloat16"}
        Arithmetic of training. ``"auto"``: bfloat16 autocast on a CPU with native bfloat16
        instructions for the architectures measured faster with it (SIAMCNN, DIFFCNN−/+;
        the 2D SURFCNNs stay float32), float32 on other CPUs; on CUDA bfloat16 autocast, or
        float16 with gradient scaling on GPUs without bfloat16. ``"bfloat16"`` forces it
        (emulated, hence slow, on CPUs without it). Prediction on a CPU is float32.
    mixed_precision : bool
        False forces float32 training (as ``precision="float32"``).
    memory_format : {"auto", "contiguous", "channels_last"}
        Memory layout of training and CPU inference. ``"auto"``: the layout measured
        fastest for the architecture, channels-last only where it passes this CPU's
        self-check (:mod:`~hybridforce.estimators.nets.layout_check`; on an AMD EPYC with
        AVX2 the 2D networks stay in the default layout). ``"channels_last"`` is refused
        where the self-check fails.
    num_workers : int or None
        DataLoader worker processes reading training pairs (None: none on CPU, where the
        network is the bottleneck and a thread of this process reads the next batch during
        each step; up to 8 on CUDA, where reading pairs is).
    n_threads : int or None
        torch CPU threads during ``fit`` and ``predict`` (None: leave torch's setting).
    input_shape : tuple of 3 int or None
        Grid ``(Z, Y, X)`` in voxels the network reads. Every pair of volumes
        ``(2, Z_data, Y_data, X_data)`` is area-averaged to it (each output voxel the mean
        of the input voxels it covers; intensities keep their units) before it enters the
        network, in ``fit`` and ``predict`` alike; each size must lie in ``[1, size of the
        data along that axis]`` (no upsampling). ``fit`` and ``predict`` still take pairs
        on the data set's grid ``volume_shape_``. None: the data set's grid.
    random_state : int
        Seed of weight initialisation and data shuffling.

    Attributes
    ----------
    network_ : torch.nn.Module
        The trained network (best checkpoint), in eval mode.
    volume_shape_ : tuple of int
        Grid ``(Z, Y, X)`` of the training pairs; ``predict`` requires it.
    grid_shape_ : tuple of int
        Grid ``(Z, Y, X)`` the network reads: ``input_shape``, or ``volume_shape_`` when
        that is None.
    input_shape_ : tuple of int
        Shape ``(C, *spatial)`` of one network input (channels, then ``grid_shape_`` for
        the 3D variants or its ``(Y, X)`` for the 2D ones).
    y_min_, y_scale_ : ndarray of shape (m,)
        Target scaler: ``y_scaled = (y - y_min_) / y_scale_`` (newtons).
    history_ : list of dict
        One dict per epoch run, in order, with keys ``epoch`` (1-based), ``train_loss``
        (mean MSE over the epoch's batches, scaled units), ``val_loss`` (MSE on the
        validation pairs after the epoch, scaled units; None without validation data),
        ``lr`` (the learning rate the epoch trained with) and ``time_s`` (seconds since
        the start of training, at the end of the epoch). JSON-safe.
    stopped_by_ : {"early_stopping", "budget", "max_epochs"}
        What ended training: ``patience`` epochs without improvement of the monitored
        loss, the ``max_train_time_s`` budget, or ``max_epochs``. Only
        ``"early_stopping"`` means the model converged by the training criterion.
    precision_ : {"float32", "bfloat16", "float16"}
        Arithmetic of training, as resolved from ``precision``.
    memory_format_ : {"contiguous", "channels_last"}
        Memory layout of training.
    train_time_s_ : float
        Training wall-clock time until stopping (convergence, ``max_epochs`` or budget).
    best_epoch_ : int
        Epoch (1-based) of the kept checkpoint.
    n_epochs_ : int
        Epochs run.
    n_parameters_ : int
        Trainable parameters.
    device_ : str
        Device the network lives on.
    """

    def __init__(self, architecture: str = "siamcnn", *, network_params: dict | None = None,
                 width: int = 16, n_blocks: int = 9,
                 concat_after: int = 5, learning_rate: float = 1e-4, batch_size: int = 16,
                 max_epochs: int = 30, patience: int = 10, lr_patience: int = 4,
                 lr_factor: float = 0.5, tol: float = 1e-4, weight_decay: float = 0.0,
                 max_train_time_s: float | None = None, device: str = "auto",
                 precision: str = "auto", mixed_precision: bool = True,
                 memory_format: str = "auto", num_workers: int | None = None,
                 n_threads: int | None = None,
                 input_shape: tuple[int, int, int] | None = None, random_state: int = 0):
        self.architecture = architecture
        self.network_params = network_params
        self.width = width
        self.n_blocks = n_blocks
        self.concat_after = concat_after
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.patience = patience
        self.lr_patience = lr_patience
        self.lr_factor = lr_factor
        self.tol = tol
        self.weight_decay = weight_decay
        self.max_train_time_s = max_train_time_s
        self.device = device
        self.precision = precision
        self.mixed_precision = mixed_precision
        self.memory_format = memory_format
        self.num_workers = num_workers
        self.n_threads = n_threads
        self.input_shape = input_shape
        self.random_state = random_state

    _parameter_constraints: dict = {
        "architecture": [str],
        "network_params": [dict, None],
        "width": [Interval(Integral, 1, None, closed="left")],
        "n_blocks": [Interval(Integral, 1, None, closed="left")],
        "concat_after": [Interval(Integral, 0, None, closed="left")],
        "learning_rate": [Interval(Real, 0, None, closed="neither")],
        "batch_size": [Interval(Integral, 1, None, closed="left")],
        "max_epochs": [Interval(Integral, 1, None, closed="left")],
        "patience": [Interval(Integral, 1, None, closed="left")],
        "lr_patience": [Interval(Integral, 1, None, closed="left")],
        "lr_factor": [Interval(Real, 0, 1, closed="neither")],
        "tol": [Interval(Real, 0, 1, closed="left")],
        "weight_decay": [Interval(Real, 0, None, closed="left")],
        "max_train_time_s": [Interval(Real, 0, None, closed="neither"), None],
        "device": [str],
        "precision": [StrOptions(set(runtime.PRECISIONS))],
        "mixed_precision": ["boolean"],
        "memory_format": [StrOptions(set(runtime.MEMORY_FORMATS))],
        "num_workers": [Interval(Integral, 0, None, closed="left"), None],
        "n_threads": [Interval(Integral, 1, None, closed="left"), None],
        "input_shape": [tuple, list, None],
        "random_state": [Interval(Integral, 0, None, closed="left")],
    }

    # -- parameters -------------------------------------------------------------------------
    def _validate_params(self) -> None:
        """scikit-learn's declarative checks, and that ``input_shape`` holds 3 positive ints
        (here, so that a study's validation catches it before any training)."""
        super()._validate_params()
        shape = self.input_shape
        if shape is not None and (len(shape) != 3 or not all(
                isinstance(s, Integral) and not isinstance(s, bool) and s >= 1
                for s in shape)):
            raise InvalidParameterError("The 'input_shape' parameter of CNNForceEstimator "
                                        "must be 3 positive ints (Z, Y, X) or None. Got "
                                        f"{shape!r} instead.")

    def _check_params(self) -> None:
        """Validate the constructor parameters; raise :class:`InputError` naming the bad one."""
        if isinstance(self.architecture, str):
            self._check_network_params(architecture(self.architecture))
        if isinstance(self.precision, str):
            look_up_option(self.precision, runtime.PRECISIONS, what="CNN precision")
        if isinstance(self.memory_format, str):
            look_up_option(self.memory_format, runtime.MEMORY_FORMATS,
                           what="CNN memory_format")
        try:
            self._validate_params()
        except InvalidParameterError as exc:
            raise InputError(str(exc)) from None
        if self.concat_after > self.n_blocks:
            raise InputError(f"The 'concat_after' parameter of CNNForceEstimator must lie in "
                             f"[0, n_blocks={self.n_blocks}]. Got {self.concat_after!r} "
                             "instead.")
        plan = block_plan(int(self.width), int(self.n_blocks), int(self.concat_after),
                          siamese=True)
        weights = sum(c_in * c_out + 27 * (c_out // 4) ** 2 for c_in, c_out, _ in plan)
        if weights > MAX_NETWORK_WEIGHTS:
            raise InputError(f"a CNN of width {self.width} and {self.n_blocks} blocks has "
                             f"about {weights:.2g} weights (at most {MAX_NETWORK_WEIGHTS:.0e}: "
                             "the paper's networks have ~1e6); choose a smaller width or fewer "
                             "blocks")
        if self.input_shape is not None:
            GRID_VOXELS.check(math.prod(int(v) for v in self.input_shape),
                              f"CNN input_shape {tuple(self.input_shape)}")
        if self.device != "auto":
            runtime.resolve_device(self.device)       # InputError for a device not here

    def _check_network_params(self, arch) -> None:
        """``network_params`` only for a plugin architecture, and then keywords of its
        module's constructor (:func:`~.plugin_network.check_network_params`)."""
        check_network_params(arch, self.network_params)

    def _check_machine(self) -> None:
        """What this machine must offer: the device, and a forced channels-last layout that
        passes its self-check (checked when a study is validated and before training)."""
        device = runtime.resolve_device(self.device)
        runtime.check_memory_format(self.memory_format,
                                    architecture(self.architecture).spatial_dims, device)

    def _grid(self, volume_shape) -> tuple[int, int, int]:
        """The grid the network reads for pairs on ``volume_shape``: ``input_shape`` when
        given (at most ``volume_shape`` along every axis, else :class:`InputError`)."""
        volume_shape = tuple(int(s) for s in volume_shape)
        if self.input_shape is None:
            return volume_shape
        grid = tuple(int(s) for s in self.input_shape)
        if any(m > n for n, m in zip(volume_shape, grid)):
            raise InputError(f"The 'input_shape' parameter of CNNForceEstimator must not "
                             f"exceed the data's grid {volume_shape} along any axis (area "
                             f"averaging does not upsample). Got {grid} instead.")
        return grid

    # -- construction -----------------------------------------------------------------------
    def build(self, volume_shape, device: torch.device | None = None,
              n_outputs: int = 3) -> torch.nn.Module:
        """Create an untrained ``network_`` for volumes of ``volume_shape`` (Z, Y, X),
        read on the grid ``input_shape`` when given, with ``n_outputs`` outputs (3 for
        forces) and an identity target scaler; ``fit`` calls it, and a benchmark can time a
        network without training it."""
        arch = architecture(self.architecture)
        grid = self._grid(volume_shape)
        device = runtime.resolve_device(self.device) if device is None else device
        if arch.plugin is None:
            network = ForceResNet(spatial_dims=arch.spatial_dims, siamese=arch.siamese,
                                  width=int(self.width), n_blocks=int(self.n_blocks),
                                  concat_after=int(self.concat_after),
                                  n_outputs=int(n_outputs))
        else:
            network = plugin_network(arch, grid, int(n_outputs), self.network_params or {})
        self.network_ = network.to(device)
        self._memory_format = torch.contiguous_format
        self.device_ = str(device)
        self.precision_ = runtime.resolve_precision(self.precision, device, self.architecture,
                                                    self.mixed_precision)
        self.memory_format_ = "contiguous"
        self.volume_shape_ = tuple(int(s) for s in volume_shape)
        self.grid_shape_ = grid
        self.input_shape_ = network_input_shape(self.architecture, grid)
        self.n_parameters_ = count_parameters(network)
        self.y_min_ = np.zeros(int(n_outputs))
        self.y_scale_ = np.ones(int(n_outputs))
        return network

    # -- fit --------------------------------------------------------------------------------
    def fit(self, X, y, X_val=None, y_val=None) -> CNNForceEstimator:
        """Train on pairs ``X`` with forces ``y``; monitor ``X_val, y_val`` when given.

        Parameters
        ----------
        X : PairArray or ndarray of shape (n, 2, Z, Y, X)
            Reference (channel 0) and deformed (channel 1) volumes.
        y : ndarray of shape (n, m)
            Forces (Fx, Fy, Fz) in newtons.
        X_val : PairArray or ndarray of shape (m, 2, Z, Y, X), optional
        y_val : ndarray of shape (m, 3), optional

        Returns
        -------
        self
        """
        self._check_params()
        self._check_machine()
        X = as_pairs(X)
        shape = check_pairs(X)
        y = check_targets(y, shape[0])
        self._grid(shape[2:])
        if (X_val is None) != (y_val is None):
            raise InputError("fit: give both X_val and y_val, or neither")
        if X_val is not None:
            X_val = as_pairs(X_val)
            val_shape = check_pairs(X_val, volume_shape=shape[2:], what="X_val")
            y_val = check_targets(y_val, val_shape[0], what="y_val", n_outputs=y.shape[1])
        device = runtime.resolve_device(self.device)
        if device.type == "cpu":
            runtime.tune_cpu_allocator()
        with runtime.num_threads(self.n_threads), runtime.deterministic(device):
            generator = runtime.seed_everything(self.random_state)
            self.build(shape[2:], device, n_outputs=y.shape[1])
            y_min = y.min(axis=0)
            y_range = y.max(axis=0) - y_min
            self.y_min_ = y_min
            self.y_scale_ = np.where(y_range > 0, y_range, 1.0)
            self._train(X, self._scale(y), X_val,
                        None if y_val is None else self._scale(y_val), generator, device)
        return self

    def _resampling(self) -> tuple[int, int, int] | None:
        """The grid batches are area-averaged to, or None where the network reads the
        data's grid."""
        return None if self.grid_shape_ == self.volume_shape_ else self.grid_shape_

    def _scale(self, y: np.ndarray) -> np.ndarray:
        return ((y - self.y_min_) / self.y_scale_).astype(np.float32)

    def _train(self, X, y_scaled, X_val, y_val_scaled, generator, device) -> None:
        """Train ``network_`` in place: epochs until early stopping, budget or max_epochs."""
        network = self.network_
        precision = runtime.resolve_precision(self.precision, device, self.architecture,
                                              self.mixed_precision)
        fmt = runtime.training_memory_format(
            self.architecture, architecture(self.architecture).spatial_dims, device,
            precision, self.memory_format)
        network.to(memory_format=fmt)
        self._memory_format = fmt
        self.precision_ = precision
        self.memory_format_ = runtime.memory_format_name(fmt)
        workers = self.num_workers
        if workers is None:
            workers = 0 if device.type == "cpu" else min(8, max((os.cpu_count() or 1) - 1, 0))
        batches = training_batches(X, self.architecture, y_scaled,
                                   batch_size=int(self.batch_size), generator=generator,
                                   num_workers=int(workers),
                                   pin_memory=device.type == "cuda",
                                   worker_seed=int(self.random_state),
                                   input_shape=self._resampling())
        optimizer = torch.optim.Adam(network.parameters(), lr=float(self.learning_rate),
                                     weight_decay=float(self.weight_decay))
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, mode="min", factor=float(self.lr_factor), patience=int(self.lr_patience),
            threshold=float(self.tol), threshold_mode="rel", eps=0.0)
        grad_scaler = runtime.make_grad_scaler(device, precision)
        best = _BestCheckpoint(float(self.tol))
        history, stopped_by = [], "max_epochs"
        start = time.perf_counter()
        deadline = None if self.max_train_time_s is None else start + self.max_train_time_s
        epochs = progress(range(1, int(self.max_epochs) + 1), total=int(self.max_epochs),
                          desc=f"training {self.architecture}")
        for epoch in epochs:
            lr = optimizer.param_groups[0]["lr"]
            train_loss, out_of_time = self._train_epoch(batches, optimizer, grad_scaler,
                                                        device, precision, deadline)
            val_loss = None
            if X_val is not None:
                val_loss = float(np.mean((self._predict_scaled(X_val, device)
                                          - y_val_scaled) ** 2))
            monitored = train_loss if val_loss is None else val_loss
            scheduler.step(monitored)
            history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss,
                            "lr": lr, "time_s": time.perf_counter() - start})
            logger.debug("%s epoch %d: train %.4g, val %s", self.architecture, epoch,
                         train_loss, "-" if val_loss is None else f"{val_loss:.4g}")
            best.update(monitored, epoch, network)
            if best.stale >= self.patience:
                stopped_by = "early_stopping"
                break
            if out_of_time:
                stopped_by = "budget"
                break
        self.train_time_s_ = time.perf_counter() - start
        self._finish_training(best, history, stopped_by)

    def _train_epoch(self, batches, optimizer, grad_scaler, device, precision: str,
                     deadline: float | None) -> tuple[float, bool]:
        """One pass over ``batches``; returns (mean training loss, whether out of time)."""
        self.network_.train()
        total, count = 0.0, 0
        for xb, yb in batches:
            total += train_step(self.network_, optimizer, grad_scaler, xb, yb, device,
                                  precision, self._memory_format) * len(xb)
            count += len(xb)
            if deadline is not None and time.perf_counter() > deadline:
                return total / max(count, 1), True
        return total / max(count, 1), False

    def _finish_training(self, best: _BestCheckpoint, history: list, stopped_by: str) -> None:
        """Keep the best checkpoint and record how training went."""
        if best.state is not None:
            self.network_.load_state_dict(best.state)
        self.network_.eval()
        self.history_ = history
        self.stopped_by_ = stopped_by
        self.n_epochs_ = len(history)
        self.best_epoch_ = best.epoch
        self.best_loss_ = float(best.loss)
        logger.info("%s: %d epochs in %.1f s (%s, %s), stopped by %s, best loss %.4g "
                    "(epoch %d)", self.architecture, self.n_epochs_, self.train_time_s_,
                    self.precision_, self.memory_format_, stopped_by.replace("_", " "),
                    best.loss, best.epoch)

    # -- predict ----------------------------------------------------------------------------
    def _predict_scaled(self, X, device, batch_size: int | None = None, *,
                        fast_layout: bool = False) -> np.ndarray:
        """Network outputs (scaled units) for pairs ``X``, in eval mode without gradients.

        ``fast_layout`` moves the network to the faster inference memory layout
        (:func:`~.runtime.inference_memory_format`); validation during training keeps the
        training layout. Always float32 on a CPU; under autocast on CUDA.
        """
        network = self.network_
        if network.training:
            network.eval()
        fmt = getattr(self, "_memory_format", torch.contiguous_format)
        if fast_layout:
            arch = architecture(self.architecture)
            fmt = runtime.inference_memory_format(arch.spatial_dims, device, arch.siamese,
                                                  getattr(self, "memory_format", "auto"))
        if getattr(self, "_memory_format", torch.contiguous_format) != fmt:
            network.to(memory_format=fmt)  # weights re-laid out once, not on every call
            self._memory_format = fmt
        out = []
        precision = "float32" if device.type == "cpu" else getattr(self, "precision_",
                                                                    "float32")
        with torch.inference_mode(), runtime.autocast(device, precision):
            for xb in iter_batches(X, self.architecture, batch_size or int(self.batch_size),
                                   input_shape=self._resampling()):
                xb = xb.to(device, non_blocking=True).contiguous(memory_format=fmt)
                out.append(network(xb).float().cpu().numpy())
        return np.concatenate(out).astype(np.float64)

    def predict(self, X, *, batch_size: int | None = None) -> np.ndarray:
        """Forces for pairs ``X`` (batched, no gradients, eval mode).

        Parameters
        ----------
        X : PairArray or ndarray of shape (n, 2, Z, Y, X)
            Volumes on the trained grid ``volume_shape_`` (area-averaged to
            ``grid_shape_`` on the way into the network).
        batch_size : int, optional
            Pairs per forward pass (default: ``self.batch_size``).

        Returns
        -------
        ndarray of shape (n, m)
            (Fx, Fy, Fz) in newtons.
        """
        check_is_fitted(self, "network_")
        X = as_pairs(X)
        check_pairs(X, volume_shape=self.volume_shape_)
        device = torch.device(self.device_)
        if device.type == "cpu":
            runtime.tune_cpu_allocator()
        with runtime.num_threads(self.n_threads):
            scaled = self._predict_scaled(X, device, batch_size, fast_layout=True)
        return scaled * self.y_scale_ + self.y_min_

    # -- persistence (hybridforce.estimators.persistence) -----------------------------------
    def _get_state(self) -> tuple[dict, dict[str, np.ndarray]]:
        """JSON-safe configuration and the arrays (weights, scaler) of a fitted model.

        Arrays: ``y_min``, ``y_scale`` and ``network.<name>`` for every entry of the
        network's ``state_dict`` (weights, batch-norm statistics), as numpy arrays.
        """
        check_is_fitted(self, "network_")
        config = {
            "params": self.get_params(),
            "volume_shape": list(self.volume_shape_),
            "history": self.history_,
            "stopped_by": self.stopped_by_,
            "precision": self.precision_,
            "memory_format": self.memory_format_,
            "plugin": None if architecture(self.architecture).plugin is None else
            architecture(self.architecture).plugin.record(),
            "train_time_s": self.train_time_s_,
            "n_epochs": self.n_epochs_,
            "best_epoch": self.best_epoch_,
            "best_loss": self.best_loss_,
            "n_parameters": self.n_parameters_,
            "label_scaling": {"kind": "minmax", "unit": "N",
                              "y_scaled": "(y - y_min) / y_scale",
                              "y_min": [float(v) for v in self.y_min_],
                              "y_scale": [float(v) for v in self.y_scale_]},
        }
        arrays = {"y_min": np.asarray(self.y_min_, np.float64),
                  "y_scale": np.asarray(self.y_scale_, np.float64)}
        for key, tensor in self.network_.state_dict().items():
            arrays[_STATE_PREFIX + key] = tensor.detach().cpu().contiguous().numpy().copy()
        return config, arrays

    @classmethod
    def _from_state(cls, config: dict, arrays: dict[str, np.ndarray]) -> CNNForceEstimator:
        """Rebuild a fitted estimator from :meth:`_get_state` output."""
        try:
            params = dict(config["params"])
            if isinstance(params.get("input_shape"), list):  # JSON has no tuples
                params["input_shape"] = tuple(params["input_shape"])
            if config.get("plugin") is not None:
                from hybridforce.plugins import check_recorded

                check_recorded(config["plugin"], "CNN model")
            est = cls(**params)  # saved before input_shape: None, the data's grid
            try:
                device = runtime.resolve_device(est.device)
            except InputError:
                logger.warning("model trained for device %r, which this machine lacks; "
                               "loading it on the CPU", est.device)
                device = torch.device("cpu")
                est.device = "cpu"
            est._check_params()
            if est.memory_format == "channels_last":
                try:
                    est._check_machine()
                except InputError as exc:
                    logger.warning("%s: the model runs in the default layout here", exc)
                    est.memory_format = "auto"
            est.build(config["volume_shape"], device, n_outputs=len(arrays["y_min"]))
            state = {key[len(_STATE_PREFIX):]: torch.from_numpy(np.asarray(value))
                     for key, value in arrays.items() if key.startswith(_STATE_PREFIX)}
            est.network_.load_state_dict(state, strict=True)
            est.y_min_ = np.asarray(arrays["y_min"], np.float64)
            est.y_scale_ = np.asarray(arrays["y_scale"], np.float64)
        except (KeyError, TypeError, RuntimeError) as exc:
            raise InputError(f"CNN model state is incomplete or does not match its "
                             f"configuration: {exc}") from None
        est.network_.eval()
        est.history_ = list(config.get("history", []))
        # Models saved before these were recorded: unknown (None), trained in float32.
        est.stopped_by_ = config.get("stopped_by")
        est.precision_ = config.get("precision", "float32")
        est.memory_format_ = config.get("memory_format", "contiguous")
        est.train_time_s_ = float(config.get("train_time_s", float("nan")))
        est.n_epochs_ = int(config.get("n_epochs", len(est.history_)))
        est.best_epoch_ = int(config.get("best_epoch", 0))
        est.best_loss_ = float(config.get("best_loss", float("nan")))
        return est
