"""The one parameter object of the 3D optical flow, and the voxel spacing it is given.

:class:`FlowParameters` is frozen and validated on construction; a pipeline YAML's
``flow_params`` mapping becomes one through :meth:`FlowParameters.from_mapping`, which
names the nearest valid key for a misspelled one. Lengths (windows, smoothing, step limits)
are in units of the **coarsest voxel edge of the pyramid level** they act on, and the flow
turns them into voxels per axis from the physical spacing (:func:`check_flow_spacing`), so
one set of parameters serves isotropic and anisotropic grids alike.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from hybridforce.errors import InputError, look_up_option

__all__ = ["FlowParameters", "check_flow_spacing"]


@dataclass(frozen=True)
class FlowParameters:
    """Parameters of :func:`~hybridforce.features.optical_flow_3d` (``method="hybridforce"``).

    Lengths marked *[level voxels]* are in units of the coarsest voxel edge of the pyramid
    level (``max(spacing)`` of that level); along a finer axis they span proportionally more
    voxels, so windows are isotropic in millimetres.

    Parameters
    ----------
    levels : int or None
        Pyramid levels; None = as many as keep every halved axis at ≥ ``min_coarse`` voxels
        (at most ``max_levels``). Each step halves the axes whose voxels are finer than the
        coarsest by more than √2, or every axis when the voxels are (nearly) cubic.
    iterations : int or tuple of int
        Gauss–Newton steps per level, coarse to fine; a tuple shorter or longer than the
        number of levels keeps its last (finest) entries and repeats its first one.
    window_sigma : float
        Lucas–Kanade window (Gaussian standard deviation) *[level voxels]*.
    smoothing_sigma : float
        Regularisation of the field after every step: normalised convolution with the
        confidence, Gaussian *[level voxels]*; 0 = none.
    window_anisotropy : float
        How the lengths above follow the voxel anisotropy: along an axis whose voxels are
        ``r`` times finer than the coarsest, a length spans ``r**window_anisotropy`` times
        as many voxels (1 = isotropic in mm, 0 = isotropic in voxels).
    fill_sigma : float
        Reach of the fill of unconfident voxels (air, shadow) at the end of a level
        *[level voxels]*.
    max_step : float
        Largest update of one step *[level voxels]*.
    regularization : float
        Tikhonov weight of the structure tensor, relative to its mean trace.
    robust_scale : float
        Residual scale of the Lorentzian data weight (intensity units); 0 = least squares.
    signal_floor : float
        Intensity, as a fraction of the 99th percentile of the reference averaged over the
        ``smoothing_sigma`` window, under which a voxel (so averaged)
        carries no signal (ramps to full weight at twice it).
    texture_floor : float
        Smallest tensor eigenvalue, relative to its mean, at which a voxel is half-confident.
    gradient : {"auto", "symmetric", "symmetric_axial", "warped", "reference"}
        Image gradient of the Gauss–Newton step; ``"auto"`` is ``"symmetric"`` on (nearly)
        cubic voxels and ``"symmetric_axial"`` where the axial voxels are finer than the
        lateral ones by more than √2 (OCT: A-scans farther apart than the lateral speckle,
        so the deformed volume's lateral texture is not the material's). The others: the
        mean of the reference's and the warped deformed volume's gradients (best
        convergence on texture that moves with the material), that mean along Z only with
        the reference's
        lateral gradient (for lateral texture that the deformation decorrelates, such as
        speckle between A-scans farther apart than the speckle), the warped volume's, or
        the reference's alone (its windowed tensor is then computed once per reference,
        the fastest, but it converges only from close to the solution).
    level_texture : float
        A coarse level whose mean tensor trace is below this fraction of the finest level's
        (its texture averaged away, e.g. fine speckle) takes no steps, only passes the field.
    global_shift : bool
        Start from the volumes' global translation (phase correlation) where it fits better
        than zero motion.
    fine_reference_levels : int
        The finest levels that use the reference's gradient whatever ``gradient`` says (the
        field is close to the solution there; their tensors are computed once).
    half_resolution_levels : int
        On this many of the finest levels the field lives on the next coarser level's grid
        while the data term uses the level's own volumes (window sums decimate onto that
        grid; the field is interpolated back): most of those levels' cost saved at the
        same accuracy (measured on the generalisation suite).
    trust_region : bool or None
        Undo, node by node, a step that raises the windowed residual energy (and halve
        that node's later steps); None = on for (nearly) cubic voxels, off on the
        anisotropic grids of ``gradient="auto"`` (there it refuses good lateral steps:
        measured on simulated sequences) ...
    tensor_weight : {"signal", "confidence"}
        Weight of the structure tensor's products: the reference's signal, or the full
        confidence of the step (which also leaves out where the warped volume has none).
    trust_free_levels : int
        ... except on this many of the finest levels, where the field is already close
        and the residual of texture that the deformation decorrelates (speckle between
        distant A-scans) would refuse good lateral steps.
    pyramid_sigma : float
        Anti-aliasing blur before each halving, in voxels of the finer level along the halved
        axes; 0 = plain block averages.
    min_coarse : int
        Fewest voxels of a halved axis on the coarsest level.
    max_levels : int
        Cap of the automatic level count.
    fast_sums : bool
        Window and regularisation sums in bfloat16 where bfloat16 products are faster (CPUs
        with AMX); off by default: the conversions cost more than they save at 64³.
    threads : int or None
        Torch intra-op threads on a CPU during the call; None = torch's current setting.
    """

    levels: int | None = None
    iterations: int | tuple[int, ...] = (4, 4, 3, 2)
    window_sigma: float = 2.5
    smoothing_sigma: float = 2.0
    window_anisotropy: float = 0.5
    fill_sigma: float = 4.0
    max_step: float = 2.0
    regularization: float = 0.02
    robust_scale: float = 0.0
    signal_floor: float = 0.13
    texture_floor: float = 0.1
    gradient: str = "auto"
    level_texture: float = 0.1
    global_shift: bool = True
    fine_reference_levels: int = 0
    half_resolution_levels: int = 6
    trust_region: bool | None = None
    trust_free_levels: int = 0
    tensor_weight: str = "signal"
    pyramid_sigma: float = 0.0
    min_coarse: int = 8
    max_levels: int = 6
    fast_sums: bool = False
    threads: int | None = None

    def __post_init__(self):
        if self.levels is not None:
            _check_int("levels", self.levels, 1)
        iterations = self.iterations
        if np.ndim(iterations) == 0:
            _check_int("iterations", iterations, 0)
            iterations = (int(iterations),)
        else:
            iterations = tuple(iterations)
            if not iterations:
                raise InputError("flow parameter iterations must not be empty")
            for i in iterations:
                _check_int("iterations", i, 0)
        object.__setattr__(self, "iterations", tuple(int(i) for i in iterations))
        for name in ("window_sigma", "max_step"):
            _check_float(name, getattr(self, name), positive=True)
        for name in ("smoothing_sigma", "fill_sigma", "pyramid_sigma", "regularization",
                     "window_anisotropy",
                     "level_texture",
                     "robust_scale",
                     "signal_floor", "texture_floor"):
            _check_float(name, getattr(self, name), positive=False)
        look_up_option(self.gradient, ("auto", "symmetric", "symmetric_axial", "warped",
                                        "reference"),
                       what="flow parameter gradient")
        _check_int("fine_reference_levels", self.fine_reference_levels, 0)
        _check_int("trust_free_levels", self.trust_free_levels, 0)
        look_up_option(self.tensor_weight, ("signal", "confidence"),
                       what="flow parameter tensor_weight")
        _check_int("min_coarse", self.min_coarse, 2)
        _check_int("max_levels", self.max_levels, 1)
        if self.threads is not None:
            _check_int("threads", self.threads, 1)
        object.__setattr__(self, "fast_sums", bool(self.fast_sums))
        if self.trust_region is not None:
            object.__setattr__(self, "trust_region", bool(self.trust_region))
        _check_int("half_resolution_levels", self.half_resolution_levels, 0)
        object.__setattr__(self, "global_shift", bool(self.global_shift))

    @classmethod
    def from_mapping(cls, mapping: Mapping | FlowParameters | None) -> FlowParameters:
        """Parameters from a mapping such as a YAML ``flow_params`` (None = defaults).

        Raises
        ------
        InputError
            An unknown key (naming the nearest valid one) or an invalid value.
        """
        if mapping is None:
            return cls()
        if isinstance(mapping, cls):
            return mapping
        if not isinstance(mapping, Mapping):
            raise InputError(f"flow parameters must be a mapping of names to values, got "
                             f"{mapping!r}")
        names = [f.name for f in fields(cls)]
        for key in mapping:
            look_up_option(key, names, what="flow parameter")
        values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in mapping.items()}
        return cls(**values)

    def to_dict(self) -> dict:
        """Plain values (tuples as lists), e.g. for a YAML file or a cache key."""
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}

    def resolved_for(self, spacing) -> FlowParameters:
        """``gradient`` and ``trust_region`` with ``"auto"`` / None resolved for a spacing."""
        anisotropic = max(spacing) > np.sqrt(2.0) * min(spacing)
        gradient = self.gradient
        if gradient == "auto":
            gradient = "symmetric_axial" if anisotropic else "symmetric"
        trust = self.trust_region
        if trust is None:
            trust = not (anisotropic and self.gradient == "auto")
        return dataclasses.replace(self, gradient=gradient, trust_region=trust)

    def iterations_for(self, levels: int) -> tuple[int, ...]:
        """Steps per level (coarse to fine) for ``levels`` levels."""
        it = self.iterations
        if len(it) >= levels:
            return it[len(it) - levels:]
        return (it[0],) * (levels - len(it)) + it


def _check_int(name, value, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise InputError(f"flow parameter {name} must be an integer ≥ {minimum}, got "
                         f"{value!r}")


def _check_float(name, value, positive):
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"flow parameter {name} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (positive and v == 0):
        kind = "positive" if positive else "non-negative"
        raise InputError(f"flow parameter {name} must be a finite {kind} number, got "
                         f"{value!r}")


def check_flow_spacing(spacing_mm, ndim: int = 3) -> tuple[float, ...]:
    """The voxel spacing of a flow as positive floats; ``None`` = isotropic (all ones).

    Raises
    ------
    InputError (a ValueError)
        ``spacing_mm`` does not have one entry per volume axis, or an entry is not a finite
        positive number.
    """
    if spacing_mm is None:
        return (1.0,) * ndim
    try:
        values = tuple(float(s) for s in np.asarray(spacing_mm, dtype=np.float64).ravel())
    except (TypeError, ValueError):
        raise InputError(f"spacing_mm must be {ndim} numbers (dz, dy, dx) in mm, got "
                         f"{spacing_mm!r}") from None
    if len(values) != ndim or np.ndim(spacing_mm) != 1:
        raise InputError(f"spacing_mm must have one entry per volume axis ({ndim}: dz, dy, "
                         f"dx in mm), got {spacing_mm!r}")
    if not all(np.isfinite(v) and v > 0 for v in values):
        raise InputError(f"spacing_mm must be finite positive numbers (dz, dy, dx) in mm, "
                         f"got {spacing_mm!r}")
    return values
