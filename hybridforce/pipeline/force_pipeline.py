"""``ForcePipeline``: feature stages + an estimator (+ a smoother), or a CNN, with one face.

A hybrid pipeline concatenates the outputs of its feature transformers (each maps pairs
``(n, 2, Z, Y, X)`` to ``(n, k_i)``) and regresses the target on them; a CNN pipeline hands
the pairs to :class:`~hybridforce.estimators.nets.CNNForceEstimator` directly. Either way::

    pipe.fit(X_train, y_train, X_val, y_val)
    mean, std = pipe.predict(X_test, return_std=True)      # (n, 3) N; std None if unknown
    pipe.save("models/flow_gp"); ForcePipeline.load("models/flow_gp")

Feature stages are per-sample: a pair's features do not depend on other pairs, which is
what lets a study compute them once, in chunks, and share them between pipelines. A feature
may be missing (NaN: a part that a volume lacks, such as a needle's second surface); the
pipeline replaces it by that feature's mean over the training pairs (``feature_fill_``,
saved with the model) before the estimator sees it.

Every pipeline carries its :class:`~hybridforce.pipeline.contract.InputContract` (grid,
voxel spacing, target). Persistence writes ``pipeline.json`` (schema
``hybridforce.pipeline`` version 2: the contract, the registry names and parameters of every
stage, the feature names) and the estimator and smoother through
:mod:`hybridforce.estimators.persistence`; no pickle. Version 1 files (before the contract
was recorded) still load; their contract then comes from the caller (the study folder).
"""

from __future__ import annotations

import inspect
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from hybridforce.atomic import atomic_write_json
from hybridforce.errors import InputError, look_up_option
from hybridforce.jsonfile import read_json_file
from hybridforce.pipeline import registry
from hybridforce.pipeline.contract import InputContract
from hybridforce.serialization import json_safe

__all__ = ["ForcePipeline", "PIPELINE_FILE", "PIPELINE_SCHEMA", "PIPELINE_SCHEMA_VERSION"]

logger = logging.getLogger(__name__)

PIPELINE_FILE = "pipeline.json"
PIPELINE_SCHEMA = "hybridforce.pipeline"
PIPELINE_SCHEMA_VERSION = 2
#: How the predictive std may be recalibrated after fitting (see ForcePipeline).
STD_CALIBRATIONS = ("none", "validation")


def _ensure_fitted(transformer, X) -> None:
    """Fit a per-sample feature stage that is not fitted yet (it learns nothing from X)."""
    from sklearn.exceptions import NotFittedError
    from sklearn.utils.validation import check_is_fitted

    try:
        check_is_fitted(transformer)
    except NotFittedError:
        transformer.fit(X)


def _takes(method, name: str) -> bool:
    """Whether ``method`` accepts keyword ``name`` (scikit-learn's optional arguments)."""
    try:
        params = inspect.signature(method).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def _stage_names(transformer, width: int) -> list[str]:
    try:
        names = [str(n) for n in transformer.get_feature_names_out()]
    except (AttributeError, ValueError, TypeError):
        names = []
    return names if len(names) == width else [f"x{j}" for j in range(width)]


class ForcePipeline:
    """Features + estimator (+ smoother), or a CNN, estimating a target from pairs.

    Parameters
    ----------
    features : list of transformers, optional
        Feature stages mapping X ``(n, 2, Z, Y, X)`` to ``(n, k_i)``; empty or None for a CNN.
    estimator : regressor
        Maps the concatenated features ``(n, sum k_i)`` (or, for a CNN, the pairs) to the
        target ``(n, m)`` (forces ``(n, 3)`` in newtons).
    smoother : KalmanForceSmoother, optional
        Temporal smoother used on sequences (see :meth:`smooth`).
    name : str, optional
        Name of the pipeline in a study.
    contract : InputContract, optional
        Grid, voxel spacing and target of the data it is fitted on (default: unknown grid
        and spacing, force).

    Attributes
    ----------
    feature_names_ : list of str
        Names of the concatenated features, after fitting.
    std_calibration : {"none", "validation"}
        ``"validation"``: after fitting, the estimator's predictive std of each target column
        is multiplied by ``std_scale_``, the rms z-score ``sqrt(mean(((y - mean) / std)**2))``
        of the validation pairs (variance recalibration, fitted on pairs the estimator did
        not see); a pipeline fitted without validation pairs keeps a scale of 1.
    std_scale_ : ndarray of shape (n_targets,) or None
        The fitted scale (None: not calibrated).
    feature_fill_ : ndarray of shape (n_features,)
        The value that replaces a missing (NaN) feature: its mean over the training pairs
        (0 where no training pair has it).
    """

    def __init__(self, features=None, estimator=None, smoother=None, *, name: str | None = None,
                 contract: InputContract | None = None, std_calibration: str = "none"):
        self.std_calibration = look_up_option(std_calibration, STD_CALIBRATIONS,
                                              what="std_calibration")
        self.std_scale_ = None
        self.features = list(features or [])
        self.estimator = estimator
        self.smoother = smoother
        self.name = name
        self.contract = contract if contract is not None else InputContract()

    # -- structure -------------------------------------------------------------------------
    @property
    def kind(self) -> str:
        """``"cnn"`` when the estimator takes pairs directly, else ``"hybrid"``."""
        return "hybrid" if self.features else "cnn"

    @property
    def target(self):
        """The :class:`~hybridforce.targets.Target` the pipeline estimates."""
        return self.contract.target

    def __repr__(self) -> str:
        stages = [type(t).__name__ for t in self.features]
        return (f"ForcePipeline(name={self.name!r}, features={stages}, "
                f"estimator={type(self.estimator).__name__}, "
                f"smoother={type(self.smoother).__name__ if self.smoother else None})")

    # -- features ----------------------------------------------------------------------------
    def transform(self, X) -> np.ndarray:
        """Concatenated features of pairs X ``(n, 2, Z, Y, X)`` -> ``(n, k)`` float64."""
        if not self.features:
            raise InputError("a CNN pipeline has no feature stages to transform with")
        blocks = []
        for t in self.features:
            _ensure_fitted(t, X)
            blocks.append(np.asarray(t.transform(X), dtype=np.float64).reshape(len(X), -1))
        return np.concatenate(blocks, axis=1)

    # -- fitting -----------------------------------------------------------------------------
    def fit(self, X, y, X_val=None, y_val=None) -> ForcePipeline:
        """Fit on pairs X ``(n, 2, Z, Y, X)`` and targets y ``(n, m)``.

        ``X_val, y_val`` are passed to estimators that use them (early stopping of CNNs).
        """
        y = np.asarray(y, dtype=np.float64)
        if self.kind == "cnn":
            self._fit_estimator(X, y, X_val, y_val)
            self.feature_names_ = []
            if X_val is not None and y_val is not None:
                self._calibrate_std(lambda: self._predict_estimator(X_val, True), y_val)
            return self
        blocks = [np.asarray(t.fit(X, y).transform(X), dtype=np.float64).reshape(len(X), -1)
                  for t in self.features]
        F_val = self.transform(X_val) if X_val is not None and y_val is not None else None
        return self.fit_features(np.concatenate(blocks, axis=1), y, F_val, y_val,
                                 widths=[b.shape[1] for b in blocks])

    def fit_features(self, F, y, F_val=None, y_val=None, *, widths=None,
                     X_fit=None) -> ForcePipeline:
        """Fit the estimator on precomputed features F ``(n, k)`` (as from :meth:`transform`).

        Parameters
        ----------
        F, F_val : ndarray of shape (n, k)
            Features of the training (and validation) pairs.
        y, y_val : ndarray of shape (n, m)
            Targets (forces in newtons).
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
            self.feature_names_ = [name for t, width in zip(self.features, widths)
                                   for name in _stage_names(t, width)]
        else:
            self.feature_names_ = [f"x{j}" for j in range(F.shape[1])]
        params = self.estimator.get_params(deep=False)
        if "feature_names" in params and params["feature_names"] is None:
            self.estimator.set_params(feature_names=list(self.feature_names_))
        self.feature_fill_ = training_means(F)
        F_val = None if F_val is None else self._fill_missing(F_val)
        self._fit_estimator(self._fill_missing(F), np.asarray(y, dtype=np.float64), F_val,
                            y_val)
        if F_val is not None and y_val is not None:
            self._calibrate_std(lambda: self._predict_estimator(F_val, True), y_val)
        return self

    def _calibrate_std(self, predict_val, y_val) -> None:
        """Fit ``std_scale_`` on the validation pairs (``std_calibration="validation"``)."""
        self.std_scale_ = None
        if self.std_calibration != "validation" or not self.has_std:
            return
        mean, std = predict_val()
        y_val = np.asarray(y_val, dtype=np.float64).reshape(mean.shape)
        self.std_scale_ = rms_z_scores(y_val, mean, std)
        logger.info("pipeline %s: predictive std rescaled by %s on %d validation pairs",
                    self.name, np.array2string(self.std_scale_, precision=3), len(y_val))

    def _fill_missing(self, F) -> np.ndarray:
        """F with NaN features replaced by ``feature_fill_`` (F itself when none is NaN)."""
        F = np.asarray(F, dtype=np.float64)
        fill = getattr(self, "feature_fill_", None)
        missing = np.isnan(F)
        if fill is None or not missing.any():
            return F
        if F.ndim != 2 or F.shape[1] != fill.shape[0]:
            raise InputError(f"features of shape {F.shape}: the pipeline was fitted on "
                             f"{fill.shape[0]} features")
        return np.where(missing, fill[None, :], F)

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
        """Targets ``(n, m)`` of pairs X; with ``return_std``, ``(mean, std or None)``."""
        if self.kind == "cnn":
            return self._predict_estimator(X, return_std)
        return self.predict_features(self.transform(X), return_std=return_std)

    def predict_features(self, F, return_std: bool = False):
        """Targets from precomputed features F ``(n, k)``; see :meth:`predict`."""
        return self._predict_estimator(self._fill_missing(F), return_std)

    def _predict_estimator(self, X, return_std: bool):
        if return_std:
            if self.has_std:
                mean, std = self.estimator.predict(X, return_std=True)
                std = np.asarray(std, dtype=np.float64)
                if self.std_scale_ is not None:
                    std = std * self.std_scale_.reshape((1,) * (std.ndim - 1) + (-1,))
                return np.asarray(mean, dtype=np.float64), std
            return np.asarray(self.estimator.predict(X), dtype=np.float64), None
        return np.asarray(self.estimator.predict(X), dtype=np.float64)

    # -- smoothing ---------------------------------------------------------------------------
    def _require_smoother(self):
        if self.smoother is None:
            raise InputError(f"pipeline {self.name!r} has no smoother")
        return self.smoother

    def fit_smoother(self, y_pred, y_std, times_s, groups, y_true=None) -> ForcePipeline:
        """Fit the smoother on held-out estimates of whole sequences.

        With the true values, the smoother is calibrated against them
        (:meth:`KalmanForceSmoother.calibrate
        <hybridforce.estimators.KalmanForceSmoother.calibrate>`: noise levels by the
        filtered error, and a model-error std so that the ±2σ band covers 95 % of the
        truth); without, its noise levels are fitted by the innovation likelihood
        (``fit``), which assumes white estimation errors.

        Parameters
        ----------
        y_pred, y_std : ndarray of shape (n, m)
            Estimates and their std (or None) on pairs the estimator was not fit on.
        times_s, groups : ndarray of shape (n,)
            Acquisition times (s) and sequence labels.
        y_true : ndarray of shape (n, m), optional
            True values of the same pairs.
        """
        smoother = self._require_smoother()
        Rs = None if y_std is None else np.asarray(y_std, dtype=np.float64) ** 2
        zs, ts = np.asarray(y_pred, dtype=np.float64), np.asarray(times_s, dtype=np.float64)
        if y_true is None:
            smoother.fit(zs, Rs=Rs, ts=ts, groups=groups)
        else:
            smoother.calibrate(zs, np.asarray(y_true, dtype=np.float64), Rs=Rs, ts=ts,
                               groups=groups)
        return self

    def smooth(self, y_pred, y_std, times_s, groups=None):
        """Filter sequences of estimates, each in time order, with the smoother.

        The estimator's variance ``y_std ** 2`` is the measurement noise when given; a
        smoother with ``causal=False`` runs the offline RTS smoother instead of the filter.

        Parameters
        ----------
        y_pred : ndarray of shape (n, m)
            Raw estimates.
        y_std : ndarray of shape (n, m) or None
            Their standard deviations.
        times_s : ndarray of shape (n,)
            Acquisition times (s).
        groups : ndarray of shape (n,), optional
            Sequence label of each row (default: one sequence).

        Returns
        -------
        mean, std : ndarray of shape (n, m)
            Filtered values and their standard deviations, in the rows' order.
        """
        smoother = self._require_smoother()
        Rs = None if y_std is None else np.asarray(y_std, dtype=np.float64) ** 2
        run = smoother.filter if smoother.causal else smoother.smooth
        mean, std = run(np.asarray(y_pred, dtype=np.float64), Rs=Rs,
                        ts=np.asarray(times_s, dtype=np.float64), groups=groups)
        return np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)

    # -- persistence -------------------------------------------------------------------------
    def _stage_document(self, transformer) -> dict:
        params = transformer.get_params(deep=False)
        params.pop("spacing_mm", None)          # the contract carries the spacing
        plugin = registry.plugin_of("feature", transformer)
        document = {"name": registry.registered_name("feature", transformer),
                    "params": json_safe(params)}
        if plugin is not None:
            document["plugin"] = plugin.record()
        return document

    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``pipeline.json``, ``estimator/`` (and ``smoother/``) into ``directory``."""
        from hybridforce.estimators.persistence import save_estimator

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_estimator(self.estimator, directory / "estimator")
        if self.smoother is not None:
            save_estimator(self.smoother, directory / "smoother")
        atomic_write_json(directory / PIPELINE_FILE, {
            "schema": PIPELINE_SCHEMA,
            "schema_version": PIPELINE_SCHEMA_VERSION,
            "name": self.name,
            "kind": self.kind,
            "contract": self.contract.to_dict(),
            "features": [self._stage_document(t) for t in self.features],
            "feature_names": list(getattr(self, "feature_names_", [])),
            "feature_fill": (None if getattr(self, "feature_fill_", None) is None
                             else [float(v) for v in self.feature_fill_]),
            "std_calibration": self.std_calibration,
            "std_scale": (None if self.std_scale_ is None
                          else [float(v) for v in self.std_scale_]),
            "smoother": None if self.smoother is None else
            registry.registered_name("smoother", self.smoother),
        })
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike, *,
             contract: InputContract | None = None) -> ForcePipeline:
        """Read a pipeline written by :meth:`save`.

        ``contract`` is used for a version-1 file, which did not record one (the study
        folder knows it); a version-2 file's own contract wins.
        """
        from hybridforce.estimators.persistence import load_estimator

        directory = Path(directory)
        doc = _read_document(directory)
        if doc["schema_version"] >= 2:
            contract = InputContract.from_dict(doc.get("contract"),
                                               where=f"{directory / PIPELINE_FILE}: contract")
        contract = contract if contract is not None else InputContract()
        features = [_load_feature(stage, contract, directory)
                    for stage in doc.get("features", [])]
        smoother = load_estimator(directory / "smoother") if doc.get("smoother") else None
        pipe = cls(features, load_estimator(directory / "estimator"), smoother,
                   name=doc.get("name"), contract=contract,
                   std_calibration=doc.get("std_calibration") or "none")
        if doc.get("std_scale") is not None:
            pipe.std_scale_ = _positive_scales(doc["std_scale"], contract.target.n_columns,
                                               directory)
        pipe.feature_names_ = list(doc.get("feature_names", []))
        expected = getattr(pipe.estimator, "n_features_in_", None)
        if features and expected is not None and pipe.feature_names_ and \
                int(expected) != len(pipe.feature_names_):
            raise InputError(f"{directory}: its estimator was fitted on {int(expected)} "
                             f"features but {PIPELINE_FILE} describes "
                             f"{len(pipe.feature_names_)}; the folder mixes two pipelines")
        fill = doc.get("feature_fill")
        if fill is not None:
            pipe.feature_fill_ = _feature_fill(fill, len(pipe.feature_names_), directory)
        return pipe


def _load_feature(stage: dict, contract: InputContract, directory: Path):
    """A saved feature stage, rebuilt for inference on this machine and checked.

    Its feature cache is left behind (it belongs to the fit, and its folder may not exist
    where the model is used); a torch device this machine lacks becomes the default one
    (with a warning), as for the CNNs; parameters that could not run are refused here, not
    on the first volume.
    """
    from hybridforce.estimators.nets.runtime import resolve_device

    where = f"{directory / PIPELINE_FILE}: feature {stage.get('name')!r}"
    if isinstance(stage.get("plugin"), dict):
        from hybridforce.plugins import check_recorded

        check_recorded(stage["plugin"], str(directory / PIPELINE_FILE))
    params = dict(stage.get("params") or {})
    if "cache_dir" in params:
        params["cache_dir"] = None
    if params.get("device") is not None:
        try:
            resolve_device(params["device"])
        except InputError as exc:
            logger.warning("%s: %s; computing on the default device instead", where, exc)
            params["device"] = None
    spacing = contract.spacing_mm or params.get("spacing_mm")
    try:
        feature = registry.build_component("feature", stage["name"], params,
                                           spacing_mm=spacing)
        check = getattr(feature, "_check_params", None)
        if check is not None:
            check()
    except (InputError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: {exc}") from None
    return feature


def training_means(F: np.ndarray) -> np.ndarray:
    """Mean of each column of F ``(n, k)`` over its finite rows (0 for a column with none)."""
    F = np.asarray(F, dtype=np.float64)
    finite = np.isfinite(F)
    counts = finite.sum(axis=0)
    sums = np.where(finite, F, 0.0).sum(axis=0)
    return np.divide(sums, counts, out=np.zeros(F.shape[1]), where=counts > 0)


def rms_z_scores(y_true, mean, std) -> np.ndarray:
    """Per column, ``sqrt(mean(((y_true - mean) / std) ** 2))`` over the finite rows (1 for a
    column without any): the factor that makes the std match the errors' rms."""
    y_true, mean, std = (np.asarray(a, dtype=np.float64) for a in (y_true, mean, std))
    z = (y_true - mean) / np.where(std > 0, std, np.nan)
    z = z.reshape(len(z), -1)
    finite = np.isfinite(z)
    counts = finite.sum(axis=0)
    squares = np.where(finite, z, 0.0) ** 2
    scale = np.sqrt(np.divide(squares.sum(axis=0), counts, out=np.ones(z.shape[1]),
                              where=counts > 0))
    return np.where(scale > 0, scale, 1.0)


def _positive_scales(values, n_targets: int, directory: Path) -> np.ndarray:
    """The saved ``std_scale`` list, checked: one finite positive value per target."""
    try:
        scale = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        scale = None
    if scale is None or scale.shape != (n_targets,) or not np.all(np.isfinite(scale)) or \
            np.any(scale <= 0):
        raise InputError(f"{directory / PIPELINE_FILE}: std_scale must be {n_targets} finite "
                         "positive numbers (one per target column)")
    return scale


def _feature_fill(values, n_features: int, directory: Path) -> np.ndarray:
    """The saved ``feature_fill`` list, checked: finite, one value per feature."""
    try:
        fill = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        fill = None
    if fill is None or fill.ndim != 1 or not np.all(np.isfinite(fill)) or \
            (n_features and len(fill) != n_features):
        raise InputError(f"{directory / PIPELINE_FILE}: feature_fill must be {n_features} "
                         "finite numbers (one per feature)")
    return fill


def _read_document(directory: Path) -> dict[str, Any]:
    path = directory / PIPELINE_FILE
    if not path.is_file():
        raise InputError(f"{directory}: not a saved pipeline (no {PIPELINE_FILE})")
    doc = read_json_file(path, what="saved pipeline")
    version = doc.get("schema_version") if isinstance(doc, dict) else None
    if (not isinstance(doc, dict) or doc.get("schema") != PIPELINE_SCHEMA
            or version not in (1, PIPELINE_SCHEMA_VERSION)):
        found = (doc.get("schema"), version) if isinstance(doc, dict) else (None, None)
        raise InputError(f"{path}: expected schema {PIPELINE_SCHEMA!r} version 1 or "
                         f"{PIPELINE_SCHEMA_VERSION}, got {found[0]!r} version {found[1]!r}")
    return doc
