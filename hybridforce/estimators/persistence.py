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
``model.json``, and the class rebuilds itself from the JSON config and the arrays. A class is
persistable when it implements ``_get_state() -> (json_safe_dict, dict_of_ndarrays)`` and the
classmethod ``_from_state(config, arrays)``.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import safetensors.numpy

from hybridforce.atomic import atomic_write_bytes, atomic_write_json
from hybridforce.errors import InputError, nearest_name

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

    name = type(estimator).__name__
    if _MODEL_CLASSES.get(name) is not type(estimator):
        raise InputError(f"cannot save a {name}: not a registered model class "
                         f"(registered: {', '.join(sorted(_MODEL_CLASSES))})")
    config, arrays = estimator._get_state()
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
        Missing, foreign (no format marker), newer-format, unknown-class or tampered
        (checksum mismatch) files, named in the message.
    """
    directory = Path(directory)
    if directory.name == MODEL_FILE:
        directory = directory.parent
    model_file = directory / MODEL_FILE
    if not model_file.is_file():
        raise InputError(f"{model_file}: no such file; expected a model directory written by "
                         "save_estimator (model.json + model.safetensors)")
    try:
        document = json.loads(model_file.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{model_file}: not a hybridforce model file (invalid JSON: {exc})") \
            from None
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
    if not tensor_file.is_file():
        raise InputError(f"{tensor_file}: no such file; the model directory is incomplete")
    payload = tensor_file.read_bytes()
    digest = hashlib.sha256(payload).hexdigest()
    if digest != tensors.get("sha256"):
        raise InputError(f"{tensor_file}: sha256 {digest} does not match the "
                         f"{tensors.get('sha256')!r} recorded in {model_file}; the model files "
                         "were modified or mixed up, refusing to load them")
    arrays = safetensors.numpy.load(payload)
    try:
        return cls._from_state(document["config"], arrays)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{model_file}: inconsistent {document['class']} state "
                         f"({type(exc).__name__}: {exc})") from None
