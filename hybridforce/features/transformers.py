"""scikit-learn transformers from (reference, deformed) pairs to named feature vectors.

Every transformer takes ``X`` of shape ``(n_pairs, 2, Z, Y, X)`` — a
:class:`~hybridforce.data.container.PairArray` or an ndarray, channel 0 the reference and 1
the deformed volume — and returns ``(n_pairs, n_features)`` float64 with names from
``get_feature_names_out()``. ``fit`` is stateless (it only checks ``X``).

- :class:`FlowFeatures`: displacement, strain and moment statistics of the 3D flow;
- :class:`SurfaceFeatures`: indentation of the registered surface, tool footprint;
- :class:`InversionFeatures`: the Boussinesq–Cerruti load estimate;
- :class:`HybridFeatures`: any combination of the three families from **one** flow per
  pair. Use it rather than several transformers side by side when the flow is shared:
  the flow is the expensive part (tens of ms per pair), the descriptors are cheap.

``spacing_mm=None`` takes the spacing of a PairArray's dataset; a plain ndarray without
``spacing_mm`` is refused (features are in millimetres: a default field of view would
silently give wrong forces).
``cache_dir`` stores each pair's vector on disk (:class:`~hybridforce.features.FeatureCache`),
keyed by the pair (``PairArray.keys()`` or a content hash) and the transformer's parameters.
"""

from __future__ import annotations

import logging

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin

from hybridforce.errors import InputError, look_up_option
from hybridforce.features._validation import (
    check_cache_dir,
    check_number,
    check_pair,
    check_pairs_input,
    check_torch_device,
)
from hybridforce.features.cache import pair_feature_matrix
from hybridforce.features.descriptors import (
    FLOW_FEATURE_NAMES,
    INVERSION_FEATURE_NAMES,
    SURFACE_FEATURE_NAMES,
    analyse_surfaces,
    flow_descriptors,
    inversion_descriptors,
    surface_descriptors,
)
from hybridforce.features.flow import FLOW_METHODS, optical_flow_3d
from hybridforce.features.flow_parameters import FlowParameters
from hybridforce.features.flow_reference import FlowReference
from hybridforce.features.surfaces import ICP_KERNELS, surface_depth_map
from hybridforce.grid import check_spacing

__all__ = ["FlowFeatures", "SurfaceFeatures", "InversionFeatures", "HybridFeatures",
           "FAMILIES"]

logger = logging.getLogger(__name__)

#: Descriptor families and their feature names.
FAMILIES = {"flow": FLOW_FEATURE_NAMES, "surface": SURFACE_FEATURE_NAMES,
            "inversion": INVERSION_FEATURE_NAMES}

_LOADS = ("point", "hertz")
#: (name, low, high, low included) of the numeric parameters, as physics allows them:
#: lengths in voxels or mm, the modulus in Pa, Poisson's ratio of a solid below 1/2.
_NUMERIC_PARAMS = (
    ("moved_threshold_vox", 0.0, 1e6, True),
    ("exclusion_radius_mm", 0.0, 1e3, True),
    ("contact_radius_mm", 0.0, 1e3, False),
    ("modulus_pa", 0.0, 1e12, False),
    ("poisson", 0.0, 0.5, True),
)


class _PairFeatures(TransformerMixin, BaseEstimator):
    """Shared machinery: validation, spacing, per-pair loop, cache, names."""

    _families: tuple[str, ...] = ()

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.requires_fit = False
        tags.input_tags.two_d_array = False
        return tags

    # parameters a subclass may not declare fall back to these
    _param_defaults = {
        "flow_method": "hybridforce", "flow_params": None, "device": None, "kernel": "tukey",
        "moved_threshold_vox": 2.0, "exclusion_radius_mm": 1.5, "load": "point",
        "contact_radius_mm": 0.5, "modulus_pa": 1.0e5, "poisson": 0.45,
    }

    def _param(self, name):
        return getattr(self, name, self._param_defaults[name])

    def families_(self) -> tuple[str, ...]:
        return self._families

    def fit(self, X, y=None):
        """Check ``X`` (no state is learned); return self."""
        check_pairs_input(X)
        self._check_params()
        self.n_features_out_ = len(self.get_feature_names_out())
        return self

    def get_feature_names_out(self, input_features=None) -> np.ndarray:
        """Names of the output columns, units included."""
        self._check_params()
        return np.asarray([n for f in self.families_() for n in FAMILIES[f]], dtype=object)

    def _check_params(self):
        for family in self.families_():
            look_up_option(family, FAMILIES, what="feature family")
        look_up_option(self._param("load"), _LOADS, what="load model")
        flow_params = self._param("flow_params")
        if flow_params is not None and not isinstance(flow_params, (dict, FlowParameters)):
            raise InputError(f"flow_params must be a mapping of optical_flow_3d parameters, "
                             f"got {flow_params!r}")
        if self._param("flow_method") == "hybridforce":
            FlowParameters.from_mapping(flow_params)  # unknown keys name the nearest one
        if hasattr(self, "flow_method"):
            look_up_option(self.flow_method, FLOW_METHODS, what="flow method")
        if hasattr(self, "kernel"):
            look_up_option(self.kernel, ICP_KERNELS, what="ICP kernel")
        for name, low, high, closed_low in _NUMERIC_PARAMS:
            if hasattr(self, name):
                check_number(name, getattr(self, name), low, high, closed_low)

    def _check_machine(self):
        """What this machine must offer: the torch device, a cache folder it can create
        (checked once, when a study is validated, not on every transform)."""
        check_torch_device(self._param("device"))
        check_cache_dir(getattr(self, "cache_dir", None))

    def resolve_spacing(self, X) -> tuple[float, float, float]:
        """The spacing used for ``X``: ``spacing_mm``, else the data set's (InputError when
        neither is known: no default field of view)."""
        if self.spacing_mm is not None:
            return check_spacing(self.spacing_mm)
        dataset = getattr(X, "dataset", None)
        if dataset is not None and getattr(dataset, "spacing_mm", None) is not None:
            return check_spacing(dataset.spacing_mm)
        raise InputError(f"{type(self).__name__}: no voxel spacing: give spacing_mm (dz, dy, "
                         "dx) in mm, or pairs of a data set (which carries it); a default "
                         "field of view would silently give wrong forces")

    def transform(self, X) -> np.ndarray:
        """Feature vectors of every pair.

        Parameters
        ----------
        X : PairArray or ndarray of shape (n_pairs, 2, Z, Y, X)

        Returns
        -------
        ndarray of shape (n_pairs, n_features), float64
        """
        check_pairs_input(X)
        self._check_params()
        spacing = self.resolve_spacing(X)
        return pair_feature_matrix(self, X, len(self.get_feature_names_out()), spacing,
                                   lambda i: self.pair_features(X[i], spacing))

    def pair_features(self, pair, spacing_mm=None) -> np.ndarray:
        """Feature vector of one pair ``(2, Z, Y, X)`` (reference, deformed)."""
        pair = np.asarray(pair)
        if pair.ndim != 4 or pair.shape[0] != 2:
            raise InputError(f"a pair must have shape (2, Z, Y, X), got {pair.shape}")
        reference, deformed = check_pair(pair[0], pair[1])
        if spacing_mm is None:
            spacing_mm = self.resolve_spacing(pair[None])
        families = self.families_()
        parts = {}
        analysis = None
        if "surface" in families or "inversion" in families:
            analysis = analyse_surfaces(
                reference, deformed, spacing_mm, kernel=self._param("kernel"),
                moved_threshold_vox=self._param("moved_threshold_vox"),
                exclusion_radius_mm=self._param("exclusion_radius_mm"))
        if "surface" in families:
            parts["surface"] = surface_descriptors(analysis)
        if "flow" in families or "inversion" in families:
            flow, confidence = self._flow(reference, deformed, spacing_mm)
            surface = (surface_depth_map(reference) if analysis is None
                       else analysis.reference_depth)
            if "flow" in families:
                parts["flow"] = flow_descriptors(flow, spacing_mm, surface_depth=surface,
                                                 confidence=confidence)
            if "inversion" in families:
                radius = (self._param("contact_radius_mm") if self._param("load") == "hertz"
                          else 0.0)
                parts["inversion"] = inversion_descriptors(
                    flow, spacing_mm, surface_depth=surface, confidence=confidence,
                    tool_center=analysis.tool_center if analysis.shadow.any() else None,
                    modulus_pa=self._param("modulus_pa"), poisson=self._param("poisson"),
                    contact_radius_mm=radius)
        return np.concatenate([parts[f] for f in families])


    @property
    def computes_flow(self) -> bool:
        """Whether the stage's features come from its 3D optical flow."""
        return bool({"flow", "inversion"} & set(self.families_()))

    def displacement(self, reference, deformed) -> tuple[np.ndarray, np.ndarray]:
        """The stage's own optical flow of one pair: its voxel spacing, flow method and
        parameters (what its features are computed from).

        Returns
        -------
        flow : ndarray of shape (3, Z, Y, X), float32
            ``(uz, uy, ux)`` in voxels, Lagrangian on the reference grid.
        confidence : ndarray of shape (Z, Y, X)
        """
        self._check_params()
        reference, deformed = check_pair(np.asarray(reference), np.asarray(deformed))
        spacing = self.resolve_spacing(np.stack([reference, deformed])[None])
        flow, confidence = self._flow(reference, deformed, spacing)
        return np.asarray(flow, dtype=np.float32), np.asarray(confidence)

    def _flow(self, reference, deformed, spacing_mm):
        """Flow and confidence of one pair, in the pair's voxel spacing.

        The reference side is prepared once (:class:`FlowReference`) and reused while the
        same reference comes back (pairs that share a reference; the streaming engine's
        :meth:`prepare_reference`).
        """
        if self._param("flow_method") != "hybridforce":
            return optical_flow_3d(reference, deformed, spacing_mm=spacing_mm,
                                   params=self._param("flow_params"),
                                   method=self._param("flow_method"), return_confidence=True)
        prepared = getattr(self, "_prepared_reference", None)
        if prepared is None or not prepared.matches(reference, spacing_mm):
            prepared = _PreparedReference(reference, spacing_mm, self._param("flow_params"),
                                          self._param("device"))
            self._prepared_reference = prepared
        return prepared.flow.flow(deformed, return_confidence=True)

    def prepare_reference(self, reference) -> None:
        """Precompute the flow's reference side for :meth:`transform_deformed`."""
        reference = np.asarray(reference, dtype=np.float32)
        self._stream_reference = reference.copy()
        spacing = self.resolve_spacing(reference[None, None].repeat(2, axis=1))
        self._stream_spacing = spacing
        if self._param("flow_method") == "hybridforce" and \
                ("flow" in self.families_() or "inversion" in self.families_()):
            self._prepared_reference = _PreparedReference(
                self._stream_reference, spacing, self._param("flow_params"),
                self._param("device"))

    def transform_deformed(self, deformed) -> np.ndarray:
        """Feature vector (1, n_features) of ``deformed`` against the prepared reference."""
        if getattr(self, "_stream_reference", None) is None:
            raise InputError("transform_deformed needs prepare_reference(reference) first")
        pair = np.stack([self._stream_reference, np.asarray(deformed, dtype=np.float32)])
        return self.pair_features(pair, self._stream_spacing)[None]


class _PreparedReference:
    """A :class:`FlowReference` with the reference and spacing it was made for."""

    def __init__(self, reference, spacing_mm, params, device):
        self.reference = np.array(reference, dtype=np.float32, copy=True)
        self.spacing_mm = tuple(float(s) for s in spacing_mm)
        self.flow = FlowReference(self.reference, spacing_mm=self.spacing_mm, params=params,
                                  device=device)

    def matches(self, reference, spacing_mm) -> bool:
        return (tuple(float(s) for s in spacing_mm) == self.spacing_mm
                and reference.shape == self.reference.shape
                and np.array_equal(reference, self.reference))


class FlowFeatures(_PairFeatures):
    """Displacement, strain and moment statistics of the 3D optical flow (see
    :data:`~hybridforce.features.descriptors.FLOW_FEATURE_NAMES`).

    Parameters
    ----------
    spacing_mm : (dz, dy, dx), optional
        Voxel size in mm (default: see the module docstring).
    flow_method : {"hybridforce", "skimage_ilk", "skimage_tvl1"}
    flow_params : dict or FlowParameters, optional
        :class:`~hybridforce.features.FlowParameters` of the flow (a YAML mapping; unknown
        keys are refused with the nearest valid name). The flow runs in the resolved
        ``spacing_mm``.
    device : str, optional
        Torch device of the flow (``"cpu"``, ``"cuda"``).
    cache_dir : str, optional
        Folder of a :class:`~hybridforce.features.FeatureCache`.
    """

    _families = ("flow",)

    def __init__(self, *, spacing_mm=None, flow_method="hybridforce", flow_params=None,
                 device=None, cache_dir=None):
        self.spacing_mm = spacing_mm
        self.flow_method = flow_method
        self.flow_params = flow_params
        self.device = device
        self.cache_dir = cache_dir


class SurfaceFeatures(_PairFeatures):
    """Indentation and tool-footprint descriptors of the registered surfaces (see
    :data:`~hybridforce.features.descriptors.SURFACE_FEATURE_NAMES`).

    Parameters
    ----------
    spacing_mm : (dz, dy, dx), optional
    kernel : {"tukey", "huber", "cauchy", "none"}
        Robust loss of the point-to-plane ICP.
    moved_threshold_vox : float
        Surface pixels that move more than this (voxels, beyond the median motion) are left
        out of the registration, with the tool's shadow ...
    exclusion_radius_mm : float
        ... and a margin of this radius around both.
    cache_dir : str, optional
    """

    _families = ("surface",)

    def __init__(self, *, spacing_mm=None, kernel="tukey", moved_threshold_vox=2.0,
                 exclusion_radius_mm=1.5, cache_dir=None):
        self.spacing_mm = spacing_mm
        self.kernel = kernel
        self.moved_threshold_vox = moved_threshold_vox
        self.exclusion_radius_mm = exclusion_radius_mm
        self.cache_dir = cache_dir


class InversionFeatures(_PairFeatures):
    """The Boussinesq–Cerruti load (Fx, Fy, Fz at a nominal modulus) explaining the flow
    (see :data:`~hybridforce.features.descriptors.INVERSION_FEATURE_NAMES`).

    Parameters
    ----------
    spacing_mm : (dz, dy, dx), optional
    flow_method, flow_params, device
        As in :class:`FlowFeatures`.
    load : {"point", "hertz"}
        A point load at the tool, or a Hertz pressure disk of ``contact_radius_mm``.
    contact_radius_mm : float
    modulus_pa, poisson : float
        Nominal Young's modulus (Pa) and Poisson's ratio; the estimate scales with
        ``modulus_pa / E_true``.
    cache_dir : str, optional
    """

    _families = ("inversion",)

    def __init__(self, *, spacing_mm=None, flow_method="hybridforce", flow_params=None,
                 load="point", contact_radius_mm=0.5, modulus_pa=1.0e5, poisson=0.45,
                 device=None, cache_dir=None):
        self.spacing_mm = spacing_mm
        self.flow_method = flow_method
        self.flow_params = flow_params
        self.load = load
        self.contact_radius_mm = contact_radius_mm
        self.modulus_pa = modulus_pa
        self.poisson = poisson
        self.device = device
        self.cache_dir = cache_dir


class HybridFeatures(_PairFeatures):
    """Several descriptor families from one flow per pair.

    Parameters
    ----------
    families : sequence of {"flow", "surface", "inversion"}
        Families to output, in this order.
    Other parameters
        As in :class:`FlowFeatures`, :class:`SurfaceFeatures` and :class:`InversionFeatures`.
    """

    def __init__(self, *, families=("flow", "surface", "inversion"), spacing_mm=None,
                 flow_method="hybridforce", flow_params=None, kernel="tukey",
                 moved_threshold_vox=2.0, exclusion_radius_mm=1.5, load="point",
                 contact_radius_mm=0.5, modulus_pa=1.0e5, poisson=0.45, device=None,
                 cache_dir=None):
        self.families = families
        self.spacing_mm = spacing_mm
        self.flow_method = flow_method
        self.flow_params = flow_params
        self.kernel = kernel
        self.moved_threshold_vox = moved_threshold_vox
        self.exclusion_radius_mm = exclusion_radius_mm
        self.load = load
        self.contact_radius_mm = contact_radius_mm
        self.modulus_pa = modulus_pa
        self.poisson = poisson
        self.device = device
        self.cache_dir = cache_dir

    def families_(self) -> tuple[str, ...]:
        families = (self.families,) if isinstance(self.families, str) else self.families
        families = tuple(families)
        if not families:
            raise InputError("families must name at least one of 'flow', 'surface', "
                             "'inversion'")
        return families
