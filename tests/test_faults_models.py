"""Fault family: damaged and forged saved models — safetensors headers, tensors other than
recorded, model.json that is not JSON, files over the size limits.

Each case is one line: how the saved model is damaged (with the sha256 in ``model.json``
updated to match the new bytes where the case says so, as a forger would) and the one-line
:class:`~hybridforce.errors.InputError` expected from ``load_estimator`` — never a
``MemoryError``, a ``SafetensorError`` or a traceback.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct

import numpy as np
import pytest
import safetensors.numpy

from hybridforce.errors import InputError
from hybridforce.estimators import (
    GaussianProcessForceEstimator,
    LinearForceEstimator,
    load_estimator,
    save_estimator,
)


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(40, 4))
    y = X[:, :3] * 0.01 + rng.normal(scale=1e-3, size=(40, 3))
    return {"linear": LinearForceEstimator(alpha=0.5).fit(X, y),
            "gp": GaussianProcessForceEstimator(random_state=0).fit(X, y)}


def _tensors(directory):
    return (directory / "model.safetensors").read_bytes()


def _write_tensors(directory, payload: bytes, *, sign: bool = True, record=None) -> None:
    """Replace the tensor file; ``sign`` records its sha256 in model.json as a forger would;
    ``record`` edits the recorded arrays too."""
    (directory / "model.safetensors").write_bytes(payload)
    doc = json.loads((directory / "model.json").read_text())
    if sign:
        doc["tensors"]["sha256"] = hashlib.sha256(payload).hexdigest()
    if record is not None:
        record(doc["tensors"]["arrays"])
    (directory / "model.json").write_text(json.dumps(doc))


def _header_length(payload: bytes) -> int:
    return struct.unpack("<Q", payload[:8])[0]


def _arrays(directory) -> dict:
    return dict(safetensors.numpy.load(_tensors(directory)))


def broken_header(d):
    p = _tensors(d)
    n = _header_length(p)
    _write_tensors(d, p[:8] + b"{" * n + p[8 + n:])


def header_length_2_62(d):
    _write_tensors(d, struct.pack("<Q", 2 ** 62) + _tensors(d)[8:])


def header_length_past_the_end(d):
    p = _tensors(d)
    _write_tensors(d, struct.pack("<Q", len(p) - 7) + p[8:])


def header_over_the_limit(d):
    p = _tensors(d)
    n = _header_length(p)
    padded = p[8:8 + n] + b" " * (20 << 20)          # valid JSON padded to 20 MiB
    _write_tensors(d, struct.pack("<Q", len(padded)) + padded + p[8 + n:])


def truncated(d):
    _write_tensors(d, _tensors(d)[:-5])


def four_bytes(d):
    _write_tensors(d, _tensors(d)[:4])


def empty(d):
    _write_tensors(d, b"")


def _replace_array(name, new):
    def damage(d):
        arrays = _arrays(d)
        arrays[name] = new(arrays[name])
        _write_tensors(d, safetensors.numpy.save(arrays))
    return damage


def missing_tensor(d):
    arrays = _arrays(d)
    del arrays["coef"]
    _write_tensors(d, safetensors.numpy.save(arrays))


def extra_tensor(d):
    arrays = _arrays(d)
    arrays["payload"] = np.zeros(3)
    _write_tensors(d, safetensors.numpy.save(arrays))


def unsigned_change(d):
    arrays = _arrays(d)
    arrays["coef"] = arrays["coef"] * 2
    _write_tensors(d, safetensors.numpy.save(arrays), sign=False)


def _forged(name, new):
    """A forger rewrites the record in model.json too: the class must refuse what it
    cannot use."""
    def damage(d):
        arrays = _arrays(d)
        arrays[name] = np.ascontiguousarray(new(arrays[name]))
        _write_tensors(d, safetensors.numpy.save(arrays),
                       record=lambda rec: rec[name].update(shape=list(arrays[name].shape)))
    return damage


def _model_json(text: bytes):
    def damage(d):
        (d / "model.json").write_bytes(text)
    return damage


def model_json_is_a_folder(d):
    (d / "model.json").unlink()
    (d / "model.json").mkdir()


# (id, estimator, damage, environment, expected one-line message)
CASES = [
    ("broken_header", "linear", broken_header, {},
     r"model\.safetensors: not a readable safetensors file \(Error while deserializing: "
     r"invalid JSON in header"),
    ("header_length_2_62", "linear", header_length_2_62, {},
     r"model\.safetensors: its header claims 4611686018427387904 bytes but the file has \d+ "
     r"after the length field; truncated or not a safetensors file"),
    ("header_length_past_the_end", "gp", header_length_past_the_end, {},
     r"its header claims \d+ bytes but the file has \d+ after the length field"),
    ("header_over_the_limit", "linear", header_over_the_limit, {},
     r"model\.safetensors: header: 20\.0 MiB exceeds the limit of 16\.0 MiB \(JSON header of "
     r"a model\.safetensors file\); raise it with HYBRIDFORCE_MAX_TENSOR_HEADER_BYTES=N"),
    ("truncated_data", "linear", truncated, {},
     r"model\.safetensors: not a readable safetensors file"),
    ("four_bytes", "linear", four_bytes, {},
     r"model\.safetensors: 4 bytes, too short for a safetensors file"),
    ("empty", "gp", empty, {}, r"model\.safetensors: 0 bytes, too short"),
    ("wrong_shape", "linear", _replace_array("coef", lambda a: np.ascontiguousarray(a[:, :2])),
     {}, r"model\.safetensors: the tensors differ from those recorded in .*model\.json "
     r"\(coef: float64\[3, 4\] recorded, float64\[3, 2\] stored\); refusing to load them"),
    ("wrong_shape_gp", "gp",
     _replace_array("posterior_weights", lambda a: np.ascontiguousarray(a.reshape(-1))),
     {}, r"posterior_weights: float64\[40, 3\] recorded, float64\[120\] stored"),
    ("wrong_dtype", "linear", _replace_array("intercept", lambda a: a.astype(np.float32)), {},
     r"intercept: float64\[3\] recorded, float32\[3\] stored"),
    ("missing_tensor", "linear", missing_tensor, {},
     r"coef: float64\[3, 4\] recorded, none stored"),
    ("extra_tensor", "linear", extra_tensor, {}, r"payload: none recorded, float64\[3\] stored"),
    ("unsigned_change", "linear", unsigned_change, {},
     r"model\.safetensors: sha256 [0-9a-f]{64} does not match the '[0-9a-f]{64}' recorded"),
    ("shapes_forged_in_both_files", "gp", _forged("theta", lambda a: a.reshape(-1)), {},
     r"model\.json: inconsistent GaussianProcessForceEstimator state \(ValueError: .*"
     r"'theta' has shape \(18,\), expected 2 dimensions"),
    ("model_json_truncated", "linear", _model_json(b'{"format": "hybridforce.model", "cl'), {},
     r"model\.json is not valid JSON: Unterminated string starting at \(line 1, column 33\); "
     r"the file ends early \(truncated\?\)"),
    ("model_json_nested_too_deeply", "linear", _model_json(b"[" * 100_000 + b"]" * 100_000),
     {}, r"model\.json: is not a hybridforce model file \(its JSON is nested too deeply"),
    ("model_json_not_utf8", "linear", _model_json(b"\x80\x04\x95pickle"), {},
     r"model\.json: is not a hybridforce model file \(not UTF-8 text\)"),
    ("model_json_is_a_folder", "linear", model_json_is_a_folder, {},
     r"model\.json: no such file; expected a model directory"),
    ("model_json_over_the_limit", "linear", lambda d: None,
     {"HYBRIDFORCE_MAX_JSON_BYTES": "100"},
     r"model\.json: \d\.\d KiB exceeds the limit of 100 B \(size of a results\.json, "
     r"model\.json or cell marker\); raise it with HYBRIDFORCE_MAX_JSON_BYTES=N"),
    ("tensors_over_the_limit", "linear", lambda d: None,
     {"HYBRIDFORCE_MAX_MODEL_BYTES": "100"},
     r"model\.safetensors: \d+ B exceeds the limit of 100 B \(size of a model\.safetensors "
     r"file\); raise it with HYBRIDFORCE_MAX_MODEL_BYTES=N"),
]


@pytest.mark.parametrize("kind, damage, env, pattern", [c[1:] for c in CASES],
                         ids=[c[0] for c in CASES])
def test_a_damaged_or_forged_model_is_one_line(kind, damage, env, pattern, fitted, tmp_path,
                                              monkeypatch):
    directory = save_estimator(fitted[kind], tmp_path / "model")
    damage(directory)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    with pytest.raises(InputError) as info:
        load_estimator(directory)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(directory))
    assert re.search(pattern, message), message


def test_a_model_forged_consistently_in_both_files_is_refused_when_loaded(fitted, tmp_path):
    directory = save_estimator(fitted["linear"], tmp_path / "model")
    _forged("coef", lambda a: a[:, :2])(directory)
    with pytest.raises(InputError, match="inconsistent LinearForceEstimator state"):
        load_estimator(directory)


def test_the_limits_raised_load_the_same_model(fitted, tmp_path, monkeypatch):
    directory = save_estimator(fitted["linear"], tmp_path / "model")
    monkeypatch.setenv("HYBRIDFORCE_MAX_JSON_BYTES", str(1 << 30))
    monkeypatch.setenv("HYBRIDFORCE_MAX_MODEL_BYTES", str(1 << 30))
    X = np.eye(4)
    np.testing.assert_array_equal(load_estimator(directory).predict(X),
                                  fitted["linear"].predict(X))
