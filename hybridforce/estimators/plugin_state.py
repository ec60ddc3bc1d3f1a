"""The fitted state of a plugin's estimator or smoother, saved without pickle.

A plugin regressor (:mod:`hybridforce.plugins`) is a scikit-learn estimator: its
constructor parameters are ``get_params()`` and what ``fit`` learned is in attributes whose
names end with ``_`` (``coef_``, ``n_features_in_``). :func:`plugin_state` turns both into
the two parts :mod:`hybridforce.estimators.persistence` writes: JSON (parameters, numbers,
strings, and lists and dicts of them) and safetensors (every array, also inside lists and
dicts, where the JSON keeps a ``{"__array__": key}`` in its place). Anything else in the
fitted state (an object, a function, a tree of sklearn nodes) is refused when the model is
saved, in one line naming the attribute: loading never runs code from a file.

:class:`PluginModel` is the name under which such models are recorded; loading checks that
the package that fitted the model is installed in the same version
(:func:`hybridforce.plugins.check_recorded`), builds the class from its parameters and
sets the fitted attributes back.
"""

from __future__ import annotations

from numbers import Integral, Real
from typing import Any

import numpy as np

from hybridforce.errors import InputError

__all__ = ["plugin_for", "plugin_state", "PluginModel"]

_ARRAY = "__array__"
_STRINGS = "__strings__"
_PREFIX = "fitted."


def plugin_for(estimator):
    """The plugin (estimator or smoother kind) whose class ``estimator`` is, or None."""
    from hybridforce.plugins import plugin_of

    return plugin_of(estimator, ("estimator", "smoother"))


def _encode(value, path: str, arrays: dict, where: str):
    """JSON-safe form of ``value``; arrays go to ``arrays`` under ``path``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, Integral):
        return int(value)
    if isinstance(value, Real):
        value = float(value)
        return value if np.isfinite(value) else {"__float__": repr(value)}
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "biuf":
            arrays[path] = np.ascontiguousarray(value)
            return {_ARRAY: path}
        if value.dtype.kind == "U":
            return {_STRINGS: value.ravel().tolist(), "shape": list(value.shape)}
        raise InputError(f"{where} is an array of dtype {value.dtype}; only numeric, boolean "
                         "and string arrays are saved (no pickle)")
    if isinstance(value, (list, tuple)):
        return [_encode(v, f"{path}.{i}", arrays, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for key, v in value.items():
            if not isinstance(key, str):
                raise InputError(f"{where} has the key {key!r}; only string keys are saved")
            out[key] = _encode(v, f"{path}.{key}", arrays, f"{where}[{key!r}]")
        return out
    raise InputError(f"{where} is a {type(value).__module__}.{type(value).__qualname__}; only "
                     "arrays, numbers, strings and lists or dicts of them are saved (no pickle)")


def _decode(value, arrays: dict):
    if isinstance(value, list):
        return [_decode(v, arrays) for v in value]
    if isinstance(value, dict):
        if set(value) == {_ARRAY}:
            return np.array(arrays[value[_ARRAY]])
        if set(value) == {_STRINGS, "shape"}:
            return np.asarray(value[_STRINGS], dtype=str).reshape(value["shape"])
        if set(value) == {"__float__"}:
            return float(value["__float__"])
        return {k: _decode(v, arrays) for k, v in value.items()}
    return value


def fitted_attributes(estimator) -> dict[str, Any]:
    """scikit-learn's fitted state: public attributes whose names end with ``_``."""
    return {k: v for k, v in vars(estimator).items()
            if k.endswith("_") and not k.startswith("_")}


def plugin_state(estimator, plugin) -> tuple[dict, dict[str, np.ndarray]]:
    """``(config, arrays)`` of a fitted plugin estimator (module docstring).

    Raises
    ------
    InputError
        A parameter or fitted attribute that is not arrays, numbers, strings or lists and
        dicts of them, named in one line.
    """
    who = f"{plugin.kind} {plugin.name!r} of package {plugin.package}"
    arrays: dict[str, np.ndarray] = {}
    params = {}
    for key, value in estimator.get_params(deep=False).items():
        params[key] = _encode(value, f"param.{key}", {}, f"cannot save {who}: its parameter "
                              f"{key!r}")
    fitted = {}
    for key, value in fitted_attributes(estimator).items():
        fitted[key] = _encode(value, _PREFIX + key, arrays,
                              f"cannot save {who}: its fitted attribute {key!r}")
    if not fitted:
        raise InputError(f"cannot save {who}: it has no fitted attributes (names ending in "
                         "'_'); is it fitted?")
    return {"plugin": plugin.record(), "params": params, "fitted": fitted}, arrays


class PluginModel:
    """The model class recorded for plugin estimators (see the module docstring)."""

    @classmethod
    def _from_state(cls, config: dict, arrays: dict[str, np.ndarray]):
        from hybridforce.plugins import check_recorded

        plugin = check_recorded(config["plugin"], "saved model")
        estimator_class = plugin.load()
        params = _decode(config.get("params") or {}, {})
        estimator = estimator_class(**params)
        for key, value in (config.get("fitted") or {}).items():
            setattr(estimator, key, _decode(value, arrays))
        return estimator

    def _get_state(self):  # pragma: no cover - instances are never made
        raise NotImplementedError
