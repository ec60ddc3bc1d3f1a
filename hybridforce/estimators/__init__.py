"""Force estimators: scikit-learn regressors on descriptor matrices, Kalman smoothing, CNNs.

- :class:`LinearForceEstimator` — standardised ridge, readable coefficients.
- :class:`GaussianProcessForceEstimator` — ARD GP per force component with predictive std;
  subset-of-data hyperparameters and a DTC posterior for large training sets.
- :class:`KalmanForceSmoother` — Kalman filter / RTS smoother / ``live()`` filter on
  sequences of force estimates (one vectorised core,
  :mod:`~hybridforce.estimators.kalman_core`); ``calibrate`` tunes it and a model-error std
  against ground truth (:mod:`~hybridforce.estimators.kalman_calibration`), ``fit`` by
  innovation likelihood.
- :func:`~hybridforce.estimators.out_of_fold.out_of_fold_estimates` — every row estimated by
  a clone fitted without its group (sequence), with std: what a smoother calibrates on.
- :func:`save_estimator` / :func:`load_estimator` — pickle-free persistence
  (``model.json`` + ``model.safetensors``).

The torch CNNs live in :mod:`hybridforce.estimators.nets`, imported only on use
(``from hybridforce.estimators.nets import CNNForceEstimator``), so importing this package
does not import torch.
"""

from hybridforce.estimators.gaussian_process import GaussianProcessForceEstimator
from hybridforce.estimators.kalman import KalmanForceSmoother
from hybridforce.estimators.linear import LinearForceEstimator
from hybridforce.estimators.persistence import (
    load_estimator,
    register_model_class,
    save_estimator,
)

__all__ = [
    "LinearForceEstimator",
    "GaussianProcessForceEstimator",
    "KalmanForceSmoother",
    "save_estimator",
    "load_estimator",
    "register_model_class",
]

for _cls in (LinearForceEstimator, GaussianProcessForceEstimator, KalmanForceSmoother):
    register_model_class(_cls)


def __getattr__(name):
    # Lazy access to the CNN estimator without importing torch with this package.
    if name == "CNNForceEstimator":
        from hybridforce.estimators.nets import CNNForceEstimator

        return CNNForceEstimator
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
