"""``ForcePipeline``: feature stages + an estimator (+ a smoother), or a CNN, with one face.

A hybrid pipeline concatenates the outputs of its feature transformers (each maps pairs
``(n, 2, Z, Y, X)`` to ``(n, k_i)``) and regresses the force on them; a CNN pipeline hands
the pairs to :class:`~hybridforce.estimators.nets.CNNForceEstimator` directly. Either way::

    pipe.fit(X_train, y_train, X_val, y_val)
    mean, std = pipe.predict(X_test, return_std=True)      # (n, 3) N; std None if unknown
    pipe.save("models/flow_gp"); ForcePipeline.load("models/flow_gp")

Feature stages are per-sample: a pair's features do not depend on other pairs, which is
what lets a study compute them once, in chunks, and share them between pipelines.

Persistence writes ``pipeline.json`` (registry names and parameters of every stage, feature
names) and the estimator through :mod:`hybridforce.estimators.persistence`; no pickle.
"""

from __future__ import annotations

import inspect
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from hybridforce.errors import InputError
from hybridforce.study import registry

__all__ = ["ForcePipeline", "build_pipeline", "load_pipeline", "PIPELINE_FILE"]

logger = logging.getLogger(__name__)

PIPELINE_FILE = "pipeline.json"
_SCHEMA = "hybridforce.pipeline"
_SCHEMA_VERSION = 1


def _json_safe(value):
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"parameter value {value!r} is not JSON-serialisable")


def _registry_name(kind: str, obj) -> str:
    for name, cls in registry.registry(kind).items():
        if type(obj) is cls:
            return name
    raise InputError(f"{type(obj).__name__} is not a registered {kind}; only registered "
                     "components can be saved")


def _public_params(obj) -> dict[str, Any]:
    params = obj.get_params(deep=False) if hasattr(obj, "get_params") else {}
    return _json_safe(params)


def _ensure_fitted(transformer, X) -> None:
    """Fit a per-sample feature stage that is not fitted yet (it learns nothing from X)."""
    from sklearn.exceptions import NotFittedError
    from sklearn.utils.validation import check_is_fitted

    try:
        check_is_fitted(transformer)
    except NotFittedError:
        transformer.fit(X)
    except TypeError:  # not an sklearn estimator: nothing to check
        pass


def _takes(method, name: str) -> bool:
    try:
        params = inspect.signature(method).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


class ForcePipeline:
    """Features + estimator (+ smoother), or a CNN, estimating forces from pairs.

    Parameters
    ----------
    features : list of transformers, optional
        Feature stages mapping X ``(n, 2, Z, Y, X)`` to ``(n, k_i)``; empty or None for a CNN.
    estimator : regressor
        Maps the concatenated features ``(n, sum k_i)`` (or, for a CNN, the pairs) to forces
        ``(n, 3)`` in newtons.
    smoother : KalmanForceSmoother, optional
        Temporal smoother used on sequences (see :meth:`smooth`).
    name : str, optional
        Name of the pipeline in a study.

    Attributes
    ----------
    feature_names_ : list of str
        Names of the concatenated features, after fitting.
    """

    def __init__(self, features=None, estimator=None, smoother=None, *, name: str | None = None):
        self.features = list(features or [])
        self.estimator = estimator
        self.smoother = smoother
        self.name = name

    # -- structure -------------------------------------------------------------------------
    @property
    def kind(self) -> str:
        """``"cnn"`` when the estimator takes pairs directly, else ``"hybrid"``."""
        return "hybrid" if self.features else "cnn"

    def __repr__(self) -> str:
        stages = [type(t).__name__ for t in self.features]
        return (f"ForcePipeline(name={self.name!r}, features={stages}, "
                f"estimator={type(self.estimator).__name__}, "
                f"smoother={type(self.smoother).__name__ if self.smoother else None})")

    # -- features ----------------------------------------------------------------------------
    def _stage_names(self, transformer, index: int, width: int) -> list[str]:
        try:
            names = [str(n) for n in transformer.get_feature_names_out()]
        except (AttributeError, ValueError, TypeError):
            names = [f"x{j}" for j in range(width)]
        if len(names) != width:
            names = [f"x{j}" for j in range(width)]
        return names

    def transform(self, X) -> np.ndarray:
        """Concatenated features of pairs X ``(n, 2, Z, Y, X)`` -> ``(n, k)`` float64."""
        if not self.features:
            raise InputError("a CNN pipeline has no feature stages to transform with")
        blocks = []
        for t in self.features:
            _ensure_fitted(t, X)
            blocks.append(np.asarray(t.transform(X), dtype=np.float64).reshape(len(X), -1))
        return np.concatenate(blocks, axis=1)

    def _set_feature_names(self, blocks_widths: list[int]) -> None:
        names = []
        for i, (t, width) in enumerate(zip(self.features, blocks_widths)):
            names.extend(self._stage_names(t, i, width))
        self.feature_names_ = names

    # -- fitting -----------------------------------------------------------------------------
    def fit(self, X, y, X_val=None, y_val=None) -> ForcePipeline:
        """Fit on pairs X ``(n, 2, Z, Y, X)`` and forces y ``(n, 3)`` N.

        ``X_val, y_val`` are passed to estimators that use them (early stopping of CNNs).
        """
        y = np.asarray(y, dtype=np.float64)
        if self.kind == "cnn":
            self._fit_estimator(X, y, X_val, y_val)
            self.feature_names_ = []
            return self
        widths, blocks = [], []
        for t in self.features:
            F = np.asarray(t.fit_transform(X, y) if hasattr(t, "fit_transform")
                           else t.fit(X, y).transform(X), dtype=np.float64).reshape(len(X), -1)
            widths.append(F.shape[1])
            blocks.append(F)
        F_val = self.transform(X_val) if X_val is not None and y_val is not None else None
        return self.fit_features(np.concatenate(blocks, axis=1), y, F_val, y_val,
                                 widths=widths)

    def fit_features(self, F, y, F_val=None, y_val=None, *, widths=None,
                     X_fit=None) -> ForcePipeline:
        """Fit the estimator on precomputed features F ``(n, k)`` (as from :meth:`transform`).

        Parameters
        ----------
        F, F_val : ndarray of shape (n, k)
            Features of the training (and validation) pairs.
        y, y_val : ndarray of shape (n, 3)
            Forces in newtons.
        widths : list of int, optional
            Width of each stage's block in F (default: from ``X_fit``).
        X_fit : pairs, optional
            A few training pairs to fit the (per-sample) feature stages on, so that
            :meth:`predict` works on new pairs.
        """
        F = np.asarray(F, dtype=np.float64)
        if X_fit is not None:
            for t in self.features:
                _ensure_fitted(t, X_fit)
        if widths is None:
            widths = ([np.asarray(t.transform(X_fit)).reshape(len(X_fit), -1).shape[1]
                       for t in self.features] if X_fit is not None else [F.shape[1]])
        if sum(widths) != F.shape[1]:
            raise ValueError(f"feature widths {widths} do not add up to {F.shape[1]} columns")
        if len(widths) == len(self.features):
            self._set_feature_names(widths)
        else:
            self.feature_names_ = [f"x{j}" for j in range(F.shape[1])]
        params = self.estimator.get_params(deep=False) if hasattr(self.estimator,
                                                                  "get_params") else {}
        if "feature_names" in params and params["feature_names"] is None:
            self.estimator.set_params(feature_names=list(self.feature_names_))
        self._fit_estimator(F, np.asarray(y, dtype=np.float64), F_val, y_val)
        return self

    def _fit_estimator(self, X, y, X_val, y_val) -> None:
        if X_val is not None and y_val is not None and _takes(self.estimator.fit, "X_val"):
            self.estimator.fit(X, y, X_val=X_val, y_val=np.asarray(y_val, dtype=np.float64))
        else:
            self.estimator.fit(X, y)

    # -- prediction --------------------------------------------------------------------------
    @property
    def has_std(self) -> bool:
        """Whether the estimator gives a predictive standard deviation."""
        return _takes(getattr(self.estimator, "predict", None), "return_std")

    def predict(self, X, return_std: bool = False):
        """Forces ``(n, 3)`` N of pairs X; with ``return_std``, ``(mean, std or None)``."""
        if self.kind == "cnn":
            return self._predict_estimator(X, return_std)
        return self.predict_features(self.transform(X), return_std=return_std)

    def predict_features(self, F, return_std: bool = False):
        """Forces from precomputed features F ``(n, k)``; see :meth:`predict`."""
        return self._predict_estimator(np.asarray(F, dtype=np.float64), return_std)

    def _predict_estimator(self, X, return_std: bool):
        if return_std:
            if self.has_std:
                mean, std = self.estimator.predict(X, return_std=True)
                return np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)
            return np.asarray(self.estimator.predict(X), dtype=np.float64), None
        return np.asarray(self.estimator.predict(X), dtype=np.float64)

    # -- smoothing ---------------------------------------------------------------------------
    def fit_smoother(self, y_pred, y_std, times_s, groups, y_true=None) -> ForcePipeline:
        """Fit the smoother on held-out estimates of whole sequences.

        With the true forces, the smoother is calibrated against them
        (:meth:`KalmanForceSmoother.calibrate
        <hybridforce.estimators.KalmanForceSmoother.calibrate>`: noise levels by the
        filtered error, and a model-error std so that the ±2σ band covers 95 % of the
        truth); without, its noise levels are fitted by the innovation likelihood
        (``fit``), which assumes white estimation errors.

        Parameters
        ----------
        y_pred, y_std : ndarray of shape (n, 3)
            Estimates (N) and their std (N, or None) on pairs the estimator was not fit on.
        times_s, groups : ndarray of shape (n,)
            Acquisition times (s) and sequence labels.
        y_true : ndarray of shape (n, 3), optional
            True forces (N) of the same pairs.
        """
        if self.smoother is None:
            raise InputError(f"pipeline {self.name!r} has no smoother")
        Rs = None if y_std is None else np.asarray(y_std, dtype=np.float64) ** 2
        zs, ts = np.asarray(y_pred, dtype=np.float64), np.asarray(times_s, dtype=np.float64)
        if y_true is None:
            self.smoother.fit(zs, Rs=Rs, ts=ts, groups=groups)
        else:
            self.smoother.calibrate(zs, np.asarray(y_true, dtype=np.float64), Rs=Rs, ts=ts,
                                    groups=groups)
        return self

    def smooth(self, y_pred, y_std, times_s, groups=None):
        """Filter sequences of estimates, each in time order, with the smoother.

        The estimator's variance ``y_std ** 2`` is the measurement noise when given; a
        smoother with ``causal=False`` runs the offline RTS smoother instead of the filter.

        Parameters
        ----------
        y_pred : ndarray of shape (n, 3)
            Raw estimates (N).
        y_std : ndarray of shape (n, 3) or None
            Their standard deviations (N).
        times_s : ndarray of shape (n,)
            Acquisition times (s).
        groups : ndarray of shape (n,), optional
            Sequence label of each row (default: one sequence).

        Returns
        -------
        mean, std : ndarray of shape (n, 3)
            Filtered forces and their standard deviations (N), in the rows' order.
        """
        if self.smoother is None:
            raise InputError(f"pipeline {self.name!r} has no smoother")
        Rs = None if y_std is None else np.asarray(y_std, dtype=np.float64) ** 2
        run = self.smoother.filter if getattr(self.smoother, "causal", True) \
            else self.smoother.smooth
        mean, std = run(np.asarray(y_pred, dtype=np.float64), Rs=Rs,
                        ts=np.asarray(times_s, dtype=np.float64), groups=groups)
        return np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)

    # -- persistence -------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``pipeline.json`` and ``estimator/`` into ``directory``; returns it."""
        from hybridforce.estimators.persistence import save_estimator

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_estimator(self.estimator, directory / "estimator")
        if self.smoother is not None:
            save_estimator(self.smoother, directory / "smoother")
        doc = {
            "schema": _SCHEMA,
            "schema_version": _SCHEMA_VERSION,
            "name": self.name,
            "kind": self.kind,
            "features": [{"name": _registry_name("feature", t), "params": _public_params(t)}
                         for t in self.features],
            "feature_names": list(getattr(self, "feature_names_", [])),
            "smoother": None if self.smoother is None else _registry_name("smoother",
                                                                          self.smoother),
        }
        tmp = directory / (PIPELINE_FILE + ".tmp")
        tmp.write_text(json.dumps(doc, indent=2))
        os.replace(tmp, directory / PIPELINE_FILE)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike) -> ForcePipeline:
        """Read a pipeline written by :meth:`save`."""
        from hybridforce.estimators.persistence import load_estimator

        directory = Path(directory)
        path = directory / PIPELINE_FILE
        if not path.is_file():
            raise InputError(f"{directory}: not a saved pipeline (no {PIPELINE_FILE})")
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{path}: not valid JSON ({exc})") from None
        if doc.get("schema") != _SCHEMA or doc.get("schema_version") != _SCHEMA_VERSION:
            raise InputError(f"{path}: expected schema {_SCHEMA!r} version {_SCHEMA_VERSION}, "
                             f"got {doc.get('schema')!r} version {doc.get('schema_version')}")
        features = [registry.build_component("feature", f["name"], f["params"])
                    for f in doc["features"]]
        smoother = load_estimator(directory / "smoother") if doc.get("smoother") else None
        pipe = cls(features, load_estimator(directory / "estimator"), smoother,
                   name=doc.get("name"))
        pipe.feature_names_ = list(doc.get("feature_names", []))
        return pipe

    # -- interpretability ------------------------------------------------------------------
    def interpretability(self) -> dict[str, Any]:
        """What the fitted estimator tells about the features (JSON-ready; may be empty)."""
        info: dict[str, Any] = {}
        names = list(getattr(self, "feature_names_", []))
        if names:
            info["feature_names"] = names
        est = self.estimator
        coef = getattr(est, "coef_", None)
        if coef is not None:
            coef = np.asarray(coef, dtype=np.float64)
            if coef.ndim == 2 and coef.shape[0] == 3:
                info["linear_coef"] = coef.tolist()
        for attr in ("length_scales_", "gp_length_scales_"):
            scales = getattr(est, attr, None)
            if scales is not None:
                info["gp_length_scales"] = np.atleast_2d(np.asarray(scales, float)).tolist()
                break
        for t in self.features:
            summary = getattr(t, "summary_", None)
            if isinstance(summary, dict):
                try:
                    info.setdefault(_registry_name("feature", t), _json_safe(summary))
                except (TypeError, InputError):
                    pass
        return info


def build_pipeline(spec, *, spacing_mm, seed: int = 0) -> ForcePipeline:
    """A fresh, unfitted :class:`ForcePipeline` from a :class:`~.schema.PipelineSpec`.

    ``spacing_mm`` is given to every feature stage that takes it; ``seed`` to every
    component that takes ``random_state`` (or ``seed``) and does not set it itself.
    """
    defaults = {"random_state": seed, "seed": seed}
    if spec.cnn is not None:
        cls = registry.cnn_class()
        kwargs = {k: v for k, v in defaults.items() if registry.accepts(cls, k)}
        kwargs.update(spec.cnn.params)
        estimator = cls(architecture=spec.cnn.architecture, **kwargs)
        return ForcePipeline([], estimator, name=spec.name)
    features = [registry.build_component("feature", s.name, s.params,
                                         spacing_mm=tuple(spacing_mm))
                for s in spec.features]
    estimator = registry.build_component("estimator", spec.estimator.name,
                                         spec.estimator.params, **defaults)
    smoother = None
    if spec.smoother is not None:
        smoother = registry.build_component("smoother", spec.smoother.name,
                                            spec.smoother.params)
    return ForcePipeline(features, estimator, smoother, name=spec.name)


def load_pipeline(study_dir: str | os.PathLike, name: str | None = None) -> ForcePipeline:
    """A fitted pipeline of a finished study.

    Parameters
    ----------
    study_dir : str or Path
        The study output folder (holds ``results.json`` and ``models/``).
    name : str, optional
        Pipeline name (or run name ``<name>.r<k>`` of a repeat); default: the finished run
        with the lowest test MAE.
    """
    study_dir = Path(study_dir)
    results_path = study_dir / "results.json"
    if not results_path.is_file():
        raise InputError(f"{study_dir}: not a study folder (no results.json)")
    runs = [p for p in json.loads(results_path.read_text()).get("pipelines", [])
            if p.get("status") == "done" and p.get("model")]
    if not runs:
        raise InputError(f"{results_path}: no finished pipeline with a saved model")

    def test_mae(p):
        mae = ((p.get("metrics") or {}).get("test") or {}).get("mae_mN")
        return float("inf") if mae is None else mae

    if name is None:
        chosen = min(runs, key=test_mae)
    else:
        matches = [p for p in runs if p.get("run") == name] or \
                  [p for p in runs if p.get("name") == name]
        if not matches:
            from hybridforce.errors import look_up_option

            look_up_option(name, sorted({p["name"] for p in runs}), what="pipeline")
        chosen = min(matches, key=test_mae)
    logger.info("loading pipeline %s (test MAE %.2f mN)", chosen.get("run", chosen["name"]),
                test_mae(chosen))
    return ForcePipeline.load(study_dir / chosen["model"])
