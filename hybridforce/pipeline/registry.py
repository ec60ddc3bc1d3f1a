"""The one registry of pipeline components: features, estimators, smoothers, CNN architectures.

A study YAML names its components, never import paths; this module is the table from
``(kind, name)`` to a class, written out explicitly:

============  ====================================  ==================================
kind          names                                 class
============  ====================================  ==================================
feature       flow, surface, inversion, hybrid,     transformers of ``features``
              needle_pose
estimator     ridge, linear, gaussian_process       regressors of ``estimators``
smoother      kalman                                ``estimators.KalmanForceSmoother``
architecture  siamcnn, diffcnn_minus, diffcnn_plus, ``estimators.nets.CNNForceEstimator``
              surfcnn_mip, surfcnn_depth            with ``architecture=<name>``
============  ====================================  ==================================

Every entry says what the builder gives it besides the YAML's parameters, so that nothing
is injected because a constructor happens to accept it: feature stages receive the data
set's voxel spacing (``spacing_mm``, which a YAML may not set: features are in mm and must
match the data), seeded components receive the study seed as ``random_state`` unless the
YAML sets one. The CNN estimator is loaded on first use (it imports torch).

Beside the built-ins, the components of installed packages (:mod:`hybridforce.plugins`:
entry points of the groups ``hybridforce.features``, ``.estimators``, ``.smoothers``,
``.architectures``) are entries of the same table, looked up, checked and built the same
way; a plugin feature gets ``spacing_mm`` and a plugin with a ``random_state`` parameter the
seed, and a plugin architecture is trained by the CNN estimator with ``architecture=<name>``.
A plugin may not take a built-in's name (it is ignored, with a warning).
"""

from __future__ import annotations

import inspect
import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from hybridforce import plugins as _plugins
from hybridforce.errors import InputError, look_up_option, nearest_name
from hybridforce.estimators.persistence import register_lazy_model_class

__all__ = ["ComponentEntry", "KINDS", "entry", "names", "component_class", "build_component",
           "check_params", "registered_name", "describe_components", "plugin_of"]

logger = logging.getLogger(__name__)

#: The kinds of component, in the order a pipeline uses them.
KINDS = ("feature", "estimator", "smoother", "architecture")


@dataclass(frozen=True)
class ComponentEntry:
    """One registered component.

    Attributes
    ----------
    kind, name : str
        Its kind (:data:`KINDS`) and the name a YAML uses.
    load : callable
        Returns the class (imports it on first use).
    fixed : mapping
        Constructor arguments the name itself implies (a CNN's ``architecture``).
    spacing : bool
        The builder passes the data set's ``spacing_mm``.
    seeded : bool
        The builder passes the study seed as ``random_state`` (unless the YAML sets it).
    plugin : Plugin or None
        The package component this entry stands for (None for a built-in).
    """

    kind: str
    name: str
    load: Callable[[], type]
    fixed: Mapping[str, Any] = field(default_factory=dict)
    spacing: bool = False
    seeded: bool = False
    plugin: _plugins.Plugin | None = None

    @property
    def package(self) -> str:
        return "hybridforce" if self.plugin is None else self.plugin.package

    @property
    def version(self) -> str:
        if self.plugin is not None:
            return self.plugin.version
        from hybridforce import __version__

        return __version__


def _features():
    from hybridforce import features

    return features


def _estimators():
    from hybridforce import estimators

    return estimators


def _cnn_estimator() -> type:
    from hybridforce.estimators.nets import CNNForceEstimator

    return CNNForceEstimator


def _feature(name: str, attribute: str) -> ComponentEntry:
    return ComponentEntry("feature", name, lambda: getattr(_features(), attribute),
                          spacing=True)


def _architecture(name: str) -> ComponentEntry:
    return ComponentEntry("architecture", name, _cnn_estimator, fixed={"architecture": name},
                          seeded=True)


_ENTRIES: tuple[ComponentEntry, ...] = (
    _feature("flow", "FlowFeatures"),
    _feature("surface", "SurfaceFeatures"),
    _feature("inversion", "InversionFeatures"),
    _feature("hybrid", "HybridFeatures"),
    _feature("needle_pose", "NeedlePoseFeatures"),
    ComponentEntry("estimator", "ridge", lambda: _estimators().LinearForceEstimator),
    ComponentEntry("estimator", "linear", lambda: _estimators().LinearForceEstimator),
    ComponentEntry("estimator", "gaussian_process",
                   lambda: _estimators().GaussianProcessForceEstimator, seeded=True),
    ComponentEntry("smoother", "kalman", lambda: _estimators().KalmanForceSmoother),
    *(_architecture(name) for name in ("siamcnn", "diffcnn_minus", "diffcnn_plus",
                                       "surfcnn_mip", "surfcnn_depth")),
)

_TABLE: dict[str, dict[str, ComponentEntry]] = {kind: {} for kind in KINDS}
for _entry in _ENTRIES:
    _TABLE[_entry.kind][_entry.name] = _entry
# saved CNN models load without importing torch before one is needed
register_lazy_model_class("CNNForceEstimator", _cnn_estimator)


_IGNORED_WARNED: set[tuple[str, str]] = set()


def _plugin_table(kind: str) -> dict[str, _plugins.Plugin]:
    """The plugins of ``kind`` that do not shadow a built-in (those are warned about once)."""
    table = {}
    for name, plugin in _plugins.plugins(kind).items():
        if name in _TABLE[kind]:
            if (kind, name) not in _IGNORED_WARNED:
                _IGNORED_WARNED.add((kind, name))
                logger.warning("%s %r of package %s is ignored: a built-in %s has that name",
                               kind, name, plugin.package, kind)
            continue
        table[name] = plugin
    return table


def _plugin_entry(kind: str, plugin: _plugins.Plugin) -> ComponentEntry:
    """The registry entry of a plugin (its class is imported here)."""
    if kind == "architecture":
        return ComponentEntry(kind, plugin.name, _cnn_estimator,
                              fixed={"architecture": plugin.name}, seeded=True, plugin=plugin)
    cls = plugin.load()
    accepted = _parameter_names(cls)
    return ComponentEntry(kind, plugin.name, plugin.load,
                          spacing=kind == "feature",
                          seeded=accepted is None or "random_state" in accepted, plugin=plugin)


def names(kind: str) -> list[str]:
    """The registered names of ``kind``, built-in and plugin, sorted."""
    kind = look_up_option(kind, KINDS, what="component kind")
    return sorted(set(_TABLE[kind]) | set(_plugin_table(kind)))


def entry(kind: str, name: str) -> ComponentEntry:
    """The entry of ``name``; InputError with the nearest valid name (built-in or plugin)
    if there is none."""
    table = _TABLE[look_up_option(kind, KINDS, what="component kind")]
    if name in table:
        return table[name]
    extra = _plugin_table(kind)
    if name in extra:
        return _plugin_entry(kind, extra[name])
    look_up_option(str(name), sorted(set(table) | set(extra)), what=kind)
    raise AssertionError("unreachable")


def component_class(kind: str, name: str) -> type:
    """The class registered as ``name`` of ``kind``."""
    return entry(kind, name).load()


def plugin_of(kind: str, component) -> _plugins.Plugin | None:
    """The plugin whose class ``component`` is an instance of (None for a built-in)."""
    return _plugins.plugin_of(component, [kind], exclude=set(_TABLE[kind]))


def registered_name(kind: str, component) -> str:
    """The name under which the class of ``component`` is registered (first match).

    Raises
    ------
    InputError
        Its class is not registered for ``kind`` (only registered components can be saved).
    """
    for item in _TABLE[kind].values():
        if not item.fixed and type(component) is item.load():
            return item.name
    plugin = plugin_of(kind, component)
    if plugin is not None:
        return plugin.name
    raise InputError(f"{type(component).__name__} is not a registered {kind}; only registered "
                     "components can be saved")


def _describe_parameters(cls, reserved: set[str]) -> dict[str, Any]:
    from hybridforce.serialization import json_safe

    out = {}
    for p in list(inspect.signature(cls.__init__).parameters.values())[1:]:
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) or p.name in reserved:
            continue
        out[p.name] = None if p.default is inspect.Parameter.empty else json_safe(p.default)
    return out


def describe_components() -> list[dict[str, Any]]:
    """Every component: kind, name, class, parameters (with defaults), package and version.

    A plugin that cannot be imported is listed with its ``error`` instead of parameters.
    """
    rows = []
    for kind in KINDS:
        for name in names(kind):
            item = entry(kind, name)
            row = {"kind": kind, "name": name, "package": item.package,
                   "version": item.version,
                   "class": item.plugin.value if item.plugin else None}
            try:
                if kind == "architecture" and item.plugin is not None:
                    cls = item.plugin.load()
                    params = _describe_parameters(cls, {"pair_shape", "n_outputs"})
                else:
                    cls = item.load()
                    params = _describe_parameters(
                        cls, set(item.fixed) | ({"spacing_mm"} if item.spacing else set()))
                row["class"] = row["class"] or f"{cls.__module__}:{cls.__qualname__}"
                row["parameters"] = params
            except InputError as exc:
                row["parameters"], row["error"] = None, str(exc)
            rows.append(row)
    return rows


def _parameter_names(cls) -> set[str] | None:
    """Constructor keyword names of ``cls`` (None when it accepts ``**kwargs``)."""
    parameters = list(inspect.signature(cls.__init__).parameters.values())[1:]
    if any(p.kind is p.VAR_KEYWORD for p in parameters):
        return None
    return {p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def _restore_tuples(cls, kwargs: dict[str, Any]) -> dict[str, Any]:
    """YAML and JSON have no tuples: give back a tuple where the default is one."""
    signature = inspect.signature(cls.__init__).parameters
    out = {}
    for key, value in kwargs.items():
        default = signature[key].default if key in signature else None
        out[key] = tuple(value) if isinstance(value, list) and isinstance(default, tuple) \
            else value
    return out


#: Estimator parameters that a pipeline sets from its features (not from the YAML).
_SET_BY_THE_PIPELINE = frozenset({"feature_names"})


def check_params(kind: str, name: str, params: Mapping[str, Any], what: str) -> list[str]:
    """Problems with ``params`` for component ``name`` (empty list when fine).

    Unknown keys (with the nearest valid one), keys the builder sets itself, and the
    component's own checks (its ``_check_params``, else scikit-learn's
    ``_parameter_constraints``) that would otherwise fail only in ``fit``.
    """
    item = entry(kind, name)
    cls = item.load()
    valid = _parameter_names(cls)
    reserved = set(item.fixed) | ({"spacing_mm"} if item.spacing else set())
    if kind == "estimator":
        reserved |= _SET_BY_THE_PIPELINE & (valid or set())
    problems = []
    for key in params:
        if key in reserved:
            problems.append(f"{what}: parameter {key!r} is set by the study (from the data set "
                            "or the component's name), remove it")
        elif valid is not None and key not in valid:
            hint = nearest_name(key, valid - reserved)
            did = f"; did you mean {hint!r}?" if hint else ""
            problems.append(f"unknown parameter {key!r} of {what}{did} "
                            f"(valid: {', '.join(sorted(valid - reserved))})")
    signature = inspect.signature(cls.__init__).parameters
    for key, value in params.items():
        default = signature[key].default if key in signature else None
        if isinstance(value, bool) and isinstance(default, (int, float)) \
                and not isinstance(default, bool):
            problems.append(f"{what}: parameter {key!r} is a number (default {default!r}), "
                            f"got {str(value).lower()}")
    if not problems and params:
        try:
            component = cls(**_restore_tuples(cls, {**item.fixed, **params}))
            # the component's own checks (InputError is a ValueError), else scikit-learn's
            check = getattr(component, "_check_params", None)
            if check is None and hasattr(cls, "_parameter_constraints"):
                check = component._validate_params
            for run in (check, getattr(component, "_check_machine", None)):
                if run is not None:
                    run()
        except (TypeError, ValueError) as exc:
            problems.append(f"{what}: {exc}")
    return problems


def build_component(kind: str, name: str, params: Mapping[str, Any] | None = None, *,
                    spacing_mm=None, seed: int | None = None):
    """A new, unfitted component ``name`` of ``kind``.

    Parameters
    ----------
    kind, name : str
        Registry kind and name.
    params : mapping, optional
        Constructor parameters from the YAML (or a saved ``pipeline.json``).
    spacing_mm : tuple of 3 float, optional
        The data set's voxel spacing (dz, dy, dx) in mm; required by feature stages.
    seed : int, optional
        Passed as ``random_state`` to seeded components that ``params`` does not seed.

    Raises
    ------
    InputError
        Unknown name, or a feature stage built without a spacing.
    """
    item = entry(kind, name)
    cls = item.load()
    reserved = set(item.fixed) | ({"spacing_mm"} if item.spacing else set())
    kwargs = {k: v for k, v in (params or {}).items() if k not in reserved}
    kwargs.update(item.fixed)
    if item.spacing:
        if spacing_mm is None:
            raise InputError(f"{kind} {name!r} needs the voxel spacing of the data "
                             "(spacing_mm)")
        kwargs["spacing_mm"] = tuple(float(v) for v in spacing_mm)
    if item.seeded and seed is not None:
        kwargs.setdefault("random_state", int(seed))
    return cls(**_restore_tuples(cls, kwargs))
