"""Component registries of a study, looked up lazily by name.

A study YAML names its components; this module maps the names to classes. Each kind of
component lives in the registry of its own area and is imported only when a study uses it,
so an area that is missing or broken fails with a clear :class:`~hybridforce.errors.InputError`
rather than at import time:

========== ============================================== ================
kind       registry                                       example names
========== ============================================== ================
feature    ``hybridforce.features.FEATURES``              flow, surface
estimator  ``hybridforce.estimators.ESTIMATORS``          ridge, gaussian_process
smoother   ``kalman`` → ``KalmanForceSmoother``           kalman
cnn        ``hybridforce.estimators.nets.ARCHITECTURES``  siamcnn, diffcnn_minus
========== ============================================== ================
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from hybridforce.errors import InputError, look_up_option, nearest_name

__all__ = ["KINDS", "registry", "component_class", "check_params", "build_component",
           "cnn_class", "cnn_architectures", "accepts"]

#: kind -> (module, attribute of the name -> class mapping)
KINDS = {
    "feature": ("hybridforce.features", "FEATURES"),
    "estimator": ("hybridforce.estimators", "ESTIMATORS"),
    "cnn": ("hybridforce.estimators.nets", "ARCHITECTURES"),
}


def _import(module: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise InputError(f"{what} are unavailable: importing {module} failed ({exc})") from None


def registry(kind: str) -> dict[str, Any]:
    """The name -> component mapping of ``kind`` ('feature', 'estimator', 'smoother', 'cnn')."""
    if kind == "smoother":
        module = _import("hybridforce.estimators", "smoothers")
        cls = getattr(module, "KalmanForceSmoother", None)
        if cls is None:
            raise InputError("smoothers are unavailable: hybridforce.estimators has no "
                             "KalmanForceSmoother")
        return {"kalman": cls}
    module_name, attribute = KINDS[kind]
    module = _import(module_name, f"{kind}s")
    table = getattr(module, attribute, None)
    if not isinstance(table, dict):
        raise InputError(f"{kind}s are unavailable: {module_name} defines no {attribute} "
                         "registry")
    return table


def component_class(kind: str, name: str):
    """The class registered as ``name`` for ``kind``; InputError with "did you mean" if none."""
    table = registry(kind)
    look_up_option(name, table, what=kind)
    return table[name]


def cnn_architectures() -> list[str]:
    """Names of the CNN architectures."""
    return sorted(registry("cnn"))


def cnn_class():
    """:class:`hybridforce.estimators.nets.CNNForceEstimator`."""
    module = _import("hybridforce.estimators.nets", "CNNs")
    cls = getattr(module, "CNNForceEstimator", None)
    if cls is None:
        raise InputError("CNNs are unavailable: hybridforce.estimators.nets has no "
                         "CNNForceEstimator")
    return cls


def _parameter_names(cls) -> set[str] | None:
    """Constructor keyword names of ``cls`` (None when it accepts ``**kwargs``)."""
    sig = inspect.signature(cls.__init__)
    names = set()
    for p in list(sig.parameters.values())[1:]:
        if p.kind is p.VAR_KEYWORD:
            return None
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
            names.add(p.name)
    return names


def check_params(cls, params: dict[str, Any], what: str) -> list[str]:
    """Problems with ``params`` as keyword arguments of ``cls`` (empty list when fine)."""
    names = _parameter_names(cls)
    if names is None:
        return []
    problems = []
    for key in params:
        if key not in names:
            hint = nearest_name(key, names)
            did = f"; did you mean {hint!r}?" if hint else ""
            problems.append(f"unknown parameter {key!r} of {what}{did} "
                            f"(valid: {', '.join(sorted(names))})")
    if not problems and params and hasattr(cls, "_parameter_constraints"):
        # scikit-learn's own checks (types, ranges), which would otherwise fail only in fit
        try:
            cls(**_restore_tuples(cls, params))._validate_params()
        except (TypeError, ValueError) as exc:
            problems.append(f"{what}: {exc}")
    return problems


def accepts(cls, name: str) -> bool:
    """Whether the constructor of ``cls`` takes a keyword ``name``."""
    names = _parameter_names(cls)
    return names is None or name in names


def build_component(kind: str, name: str, params: dict[str, Any] | None = None, **defaults):
    """Instantiate component ``name`` of ``kind`` with ``params``.

    ``defaults`` (such as ``spacing_mm`` or ``random_state``) are passed only when the
    constructor accepts them and ``params`` does not set them.
    """
    cls = component_class(kind, name)
    kwargs = {k: v for k, v in defaults.items() if accepts(cls, k)}
    kwargs.update(params or {})
    return cls(**_restore_tuples(cls, kwargs))


def _restore_tuples(cls, kwargs: dict[str, Any]) -> dict[str, Any]:
    """YAML and JSON have no tuples: give back a tuple where the default is one."""
    sig = inspect.signature(cls.__init__).parameters
    out = {}
    for key, value in kwargs.items():
        default = sig[key].default if key in sig else None
        out[key] = tuple(value) if isinstance(value, list) and isinstance(default, tuple) \
            else value
    return out
