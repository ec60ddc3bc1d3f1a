"""Saving and loading fitted estimators without pickle.

A saved model is a directory with two files:

``model.json``
    ``{"format": "hybridforce.model", "format_version": 1, "class": NAME,
    "hybridforce_version", "saved", "feature_names", "label_scaling", "config": {...},
    "tensors": {"file": "model.safetensors", "sha256": HEX, "arrays": {name: {dtype, shape}}}}``
``model.safetensors``
    The numeric state (``safetensors.numpy``): plain tensors, no code.

Loading never executes code from the files: the class is looked up by name in an allow-list
(:func:`register_model_class`), the tensor file must match the SHA-256 recorded in
``model.json``, its tensors the names, dtypes and shapes recorded there, and the class
rebuilds itself from the JSON config and the arrays. Sizes are checked before reading
(:data:`~hybridforce.limits.JSON_FILE_BYTES`, :data:`~hybridforce.limits.MODEL_FILE_BYTES`,
:data:`~hybridforce.limits.TENSOR_HEADER_BYTES`), so a damaged or forged file is one
:class:`~hybridforce.errors.InputError` line, never a traceback or a huge allocation. A class is
persistable when it implements ``_get_state() -> (json_safe_dict, dict_of_ndarrays)`` and the
classmethod ``_from_state(config, arrays)``. A plugin's estimator or smoother
(:mod:`hybridforce.plugins`) is saved through :mod:`~hybridforce.estimators.plugin_state`
as class ``PluginModel``: its parameters and fitted attributes, arrays in the tensor file.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import safetensors.numpy

from hybridforce.atomic import atomic_write_bytes, atomic_write_json
from hybridforce.errors import InputError, nearest_name
from hybridforce.jsonfile import read_json_file
from hybridforce.limits import MODEL_FILE_BYTES, TENSOR_HEADER_BYTES

__all__ = ["save_estimator", "load_estimator", "register_model_class",
           "register_lazy_model_class", "MODEL_FORMAT"]

logger = logging.getLogger(__name__)

MODEL_FORMAT = "hybridforce.model"
FORMAT_VERSION = 1
MODEL_FILE = "model.json"
TENSOR_FILE = "model.safetensors"

_MODEL_CLASSES: dict[str, type] = {}
#: Class name -> loader, for classes whose module is heavy to import (torch) and registers
#: them on import; filled by :func:`register_lazy_model_class`.
_LAZY_CLASSES: dict[str, Callable[[], object]] = {}


def register_model_class(cls: type) -> type:
    """Allow ``cls`` to be saved and loaded; usable as a class decorator.

    Parameters
    ----------
    cls : type
        Implements ``_get_state()`` and the classmethod ``_from_state(config, arrays)``.
        Registered under ``cls.__name__``.
    """
    if not (callable(getattr(cls, "_get_state", None))
            and callable(getattr(cls, "_from_state", None))):
        raise TypeError(f"{cls.__name__} cannot be registered for persistence: it must "
                        "implement _get_state() and the classmethod _from_state(config, arrays)")
    _MODEL_CLASSES[cls.__name__] = cls
    return cls


def register_lazy_model_class(name: str, load: Callable[[], object]) -> None:
    """Allow class ``name`` to be loaded by calling ``load()`` first, which imports the
    module that registers it (:func:`register_model_class`)."""
    _LAZY_CLASSES[str(name)] = load


def _model_class(name, path: Path) -> type:
    if name == "PluginModel":
        from hybridforce.estimators.plugin_state import PluginModel

        return PluginModel
    if name not in _MODEL_CLASSES and name in _LAZY_CLASSES:
        _LAZY_CLASSES[name]()
    if name not in _MODEL_CLASSES:
        known = sorted(set(_MODEL_CLASSES) | set(_LAZY_CLASSES))
        hint = nearest_name(str(name), known)
        raise InputError(f"{path}: unknown model class {name!r}"
                         f"{f'; did you mean {hint!r}?' if hint else ''} "
                         f"(loadable: {', '.join(known)})")
    return _MODEL_CLASSES[name]


def save_estimator(estimator, directory) -> Path:
    """Write a fitted estimator to ``directory`` (created if needed).

    Parameters
    ----------
    estimator : object
        An instance of a registered class.
    directory : str or Path

    Returns
    -------
    Path
        The directory, holding ``model.json`` and ``model.safetensors``.
    """
    from hybridforce import __version__
    from hybridforce.estimators import plugin_state

    name = type(estimator).__name__
    if _MODEL_CLASSES.get(name) is type(estimator):
        config, arrays = estimator._get_state()
    else:
        plugin = plugin_state.plugin_for(estimator)
        if plugin is None:
            raise InputError(f"cannot save a {name}: neither a registered model class "
                             f"(registered: {', '.join(sorted(_MODEL_CLASSES))}) nor a "
                             "plugin's estimator or smoother")
        config, arrays = plugin_state.plugin_state(estimator, plugin)
        name = "PluginModel"
    arrays = {key: np.ascontiguousarray(value) for key, value in arrays.items()}
    payload = safetensors.numpy.save(arrays)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    document = {
        "format": MODEL_FORMAT,
        "format_version": FORMAT_VERSION,
        "class": name,
        "hybridforce_version": __version__,
        "saved": datetime.now(UTC).isoformat(timespec="seconds"),
        "feature_names": config.get("feature_names_in"),
        "label_scaling": config.get("label_scaling"),
        "config": config,
        "tensors": {"file": TENSOR_FILE, "sha256": hashlib.sha256(payload).hexdigest(),
                    "arrays": {key: {"dtype": str(value.dtype), "shape": list(value.shape)}
                               for key, value in arrays.items()}},
    }
    atomic_write_bytes(directory / TENSOR_FILE, payload)
    atomic_write_json(directory / MODEL_FILE, document, indent=1)
    logger.debug("saved %s to %s (%d arrays)", name, directory, len(arrays))
    return directory


def load_estimator(directory):
    """Load an estimator written by :func:`save_estimator`.

    Parameters
    ----------
    directory : str or Path
        A directory holding ``model.json`` and ``model.safetensors`` (or the path of its
        ``model.json``).

    Returns
    -------
    estimator
        Fitted, predicting exactly as when it was saved.

    Raises
    ------
    InputError
        Missing, foreign (no format marker), newer-format, unknown-class, oversized,
        truncated, tampered (checksum mismatch) or forged (header, tensors other than
        recorded) files, named in the message.
    """
    directory = Path(directory)
    if directory.name == MODEL_FILE:
        directory = directory.parent
    model_file = directory / MODEL_FILE
    if not model_file.is_file():
        raise InputError(f"{model_file}: no such file; expected a model directory written by "
                         "save_estimator (model.json + model.safetensors)")
    document = read_json_file(model_file, what="hybridforce model file")
    if not isinstance(document, dict) or document.get("format") != MODEL_FORMAT:
        raise InputError(f"{model_file}: not a hybridforce model file (no "
                         f"'format': {MODEL_FORMAT!r} marker); refusing to load it")
    version = document.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise InputError(f"{model_file}: format_version {version!r} is not supported "
                         f"(this hybridforce reads up to {FORMAT_VERSION}); upgrade hybridforce")
    cls = _model_class(document.get("class"), model_file)
    tensors = document.get("tensors")
    if not isinstance(tensors, dict) or tensors.get("file") != TENSOR_FILE:
        raise InputError(f"{model_file}: 'tensors' must name {TENSOR_FILE!r} and its sha256")
    tensor_file = directory / TENSOR_FILE
    payload = _read_tensor_file(tensor_file)
    digest = hashlib.sha256(payload).hexdigest()
    if digest != tensors.get("sha256"):
        raise InputError(f"{tensor_file}: sha256 {digest} does not match the "
                         f"{tensors.get('sha256')!r} recorded in {model_file}; the model files "
                         "were modified or mixed up, refusing to load them")
    try:
        arrays = safetensors.numpy.load(payload)
    except Exception as exc:  # noqa: BLE001 - SafetensorError and whatever a forged file causes
        raise InputError(f"{tensor_file}: not a readable safetensors file "
                         f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") \
            from None
    _check_recorded_arrays(arrays, tensors.get("arrays"), tensor_file, model_file)
    try:
        return cls._from_state(document["config"], arrays)
    except InputError as exc:
        raise InputError(f"{model_file}: {exc}") from None
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
        raise InputError(f"{model_file}: inconsistent {document['class']} state "
                         f"({type(exc).__name__}: {exc})") from None


def _read_tensor_file(path: Path) -> bytes:
    """The bytes of a safetensors file, after checking its size and its header's length.

    A safetensors file is an 8-byte little-endian header length ``n``, ``n`` bytes of JSON
    header, then the tensor data. The length is checked against the file's size and
    :data:`~hybridforce.limits.TENSOR_HEADER_BYTES` before anything else is read, so a
    forged length (2^62) is one line, never an allocation.
    """
    if not path.is_file():
        raise InputError(f"{path}: no such file; the model directory is incomplete")
    size = path.stat().st_size
    MODEL_FILE_BYTES.check(size, str(path))
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise InputError(f"{path}: {size} bytes, too short for a safetensors file "
                             "(truncated?)")
        header_bytes = int.from_bytes(head, "little")
        if header_bytes > size - 8:
            raise InputError(f"{path}: its header claims {header_bytes} bytes but the file "
                             f"has {size - 8} after the length field; truncated or not a "
                             "safetensors file")
        TENSOR_HEADER_BYTES.check(header_bytes, f"{path}: header")
        return head + f.read()


def _check_recorded_arrays(arrays: dict, recorded, tensor_file: Path, model_file: Path) -> None:
    """The tensors must be those ``model.json`` records: same names, dtypes and shapes."""
    if not isinstance(recorded, dict):
        return  # written before the record existed: nothing to compare
    found = {name: {"dtype": str(a.dtype), "shape": list(a.shape)} for name, a in arrays.items()}
    expected = {str(name): {"dtype": str((spec or {}).get("dtype")),
                            "shape": list((spec or {}).get("shape") or [])}
                for name, spec in recorded.items() if isinstance(spec, dict) or spec is None}
    if found == expected:
        return
    def text(spec):
        return "none" if spec is None else f"{spec['dtype']}{spec['shape']}"

    differ = [f"{name}: {text(expected.get(name))} recorded, {text(found.get(name))} stored"
              for name in sorted(set(found) | set(expected))
              if found.get(name) != expected.get(name)]
    raise InputError(f"{tensor_file}: the tensors differ from those recorded in {model_file} "
                     f"({'; '.join(differ[:4])}{'; ...' if len(differ) > 4 else ''}); refusing "
                     "to load them")
