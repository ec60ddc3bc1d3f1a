"""Calibrating a pipeline's smoother on the errors it makes on sequences it has not seen.

A smoother calibrated against the truth (:meth:`KalmanForceSmoother.calibrate
<hybridforce.estimators.KalmanForceSmoother.calibrate>`) needs estimates whose errors are
those of new data; the estimates of the estimator's own training rows are overfit. For a
hybrid pipeline with precomputed features, every training sequence is therefore estimated
by a clone of the estimator fitted without it (:func:`~hybridforce.estimators.out_of_fold.
out_of_fold_estimates`, whole sequences per fold), and the smoother is calibrated on those
estimates. The study and the streaming benchmark both calibrate this way.
"""

from __future__ import annotations

import logging

import numpy as np

from hybridforce.estimators.out_of_fold import out_of_fold_estimates

__all__ = ["calibrate_smoother_out_of_fold"]

logger = logging.getLogger(__name__)


def calibrate_smoother_out_of_fold(pipeline, F, y, times_s, groups, *, n_folds: int = 5):
    """Calibrate ``pipeline.smoother`` on out-of-fold estimates of whole sequences.

    Parameters
    ----------
    pipeline : ForcePipeline
        A hybrid pipeline with a smoother; its estimator is cloned, never changed.
    F : ndarray of shape (n, k)
        Features of the calibration rows (every row of every sequence used).
    y : ndarray of shape (n, m)
        Their true values.
    times_s, groups : ndarray of shape (n,)
        Acquisition times (s) and sequence labels.
    n_folds : int
        At most this many folds of whole sequences.

    Returns
    -------
    (mean, std) : ndarrays of shape (n, m), or None
        The out-of-fold estimates the smoother was calibrated on (``std`` None for an
        estimator without one); None, and nothing calibrated, with fewer than two
        sequences.
    """
    folds = out_of_fold_estimates(pipeline.estimator, F, y, groups, n_folds=n_folds,
                                  return_std=pipeline.has_std)
    if folds is None:
        return None
    pipeline.fit_smoother(folds[0], folds[1], times_s, groups, y_true=y)
    logger.info("pipeline %s: smoother calibrated on out-of-fold estimates of %d sequences",
                pipeline.name, len(np.unique(groups)))
    return folds
