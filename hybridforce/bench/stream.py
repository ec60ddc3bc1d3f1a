"""``hybridforce bench stream``: per-frame latency of live estimation, with its breakdown.

For each grid size the benchmark simulates a short ``sequence`` data set, fits the
streaming pipelines on some of its sequences and replays another one through
:class:`~hybridforce.stream.StreamEngine` as fast as possible (so latency is the engine's
own cost, no queueing):

``flow_gp_kalman``
    :class:`~hybridforce.features.FlowFeatures` (flow parameters :data:`STREAM_FLOW_PARAMS`)
    → :class:`~hybridforce.estimators.GaussianProcessForceEstimator` → the live
    :class:`~hybridforce.estimators.KalmanForceSmoother`, calibrated
    (:meth:`~hybridforce.estimators.KalmanForceSmoother.calibrate`) on two held-out
    sequences.
    Records ``latency_ms_p50``, ``latency_ms_p95``, the breakdown ``features_ms_p50`` (the
    whole feature stage in the engine), ``flow_ms_p50`` and ``descriptors_ms_p50`` (the
    flow alone and the rest of the stage, timed again back to back on the same frames),
    ``estimator_ms_p50``, ``filter_ms_p50``, ``cpu_ms_p50`` (CPU time of all threads per
    frame: a cost that load hardly changes, about the wall time with one idle thread),
    and the accuracy on the replayed
    sequence: ``mae_raw_mN``, ``mae_smoothed_mN``, ``smoothing_ratio``, ``coverage_2sigma``,
    and how white the raw errors are (:func:`~hybridforce.stream.summary.error_whiteness`):
    ``raw_error_lag1_autocorrelation``, ``raw_error_rms_mN``, ``raw_error_white_rms_mN``,
    ``smoothing_ratio_bound`` (the rms ratio of an ideal smoother that removes all of the
    frame-to-frame error); latency compensation, per motion phase (press, hold, release,
    rest, all): ``delivery_hold_last_mN_<phase>`` and ``delivery_predicted_mN_<phase>``, the
    error of holding the last raw estimate and of the Kalman prediction while each estimate
    is in use (:mod:`hybridforce.stream.evaluation`), and their ``delivery_ratio_<phase>``;
    and a smoothing check on estimates with added white noise
    (:func:`smoothing_with_added_noise`): ``noisy_smoothing_ratio_rms``,
    ``noisy_smoothing_ratio_bound`` and their ``noisy_bound_gap``.
``siamcnn``
    :class:`~hybridforce.estimators.nets.CNNForceEstimator` at the paper's layout, trained
    for one epoch only (its latency does not depend on its weights): ``latency_ms_p50``,
    ``latency_ms_p95``, ``estimator_ms_p50``, ``filter_ms_p50``, ``cpu_ms_p50``.

``yardstick_optical_flow_ilk``
    ``time_ms`` of scikit-image's ``optical_flow_ilk`` (radius 7) on one 64³ pair, timed in
    the same run: latencies are compared as ratios to it.

Every record carries ``load_avg`` (the machine's 1-minute load average at the end of the
run): latencies measured on a shared machine are only comparable at similar load.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path

import numpy as np

from hybridforce.bench.records import record
from hybridforce.environment import load_average
from hybridforce.stream.engine import StreamEngine
from hybridforce.stream.model import PipelineModel
from hybridforce.stream.sources import DatasetSource

__all__ = ["run", "STREAM_FLOW_PARAMS", "simulate_sequences", "split_sequences",
           "fit_flow_gp_kalman"]

logger = logging.getLogger(__name__)

#: Flow parameters of the streaming pipeline on top of the flow's defaults: none — the
#: pipeline streamed is the one a study fits (``features: [flow]``).
STREAM_FLOW_PARAMS: dict = {}
_N_PAIRS = {16: 200, 32: 240, 64: 160}


def simulate_sequences(path, size: int, n_pairs: int | None = None, seed: int = 0):
    """Simulate (or reuse) a ``sequence`` data set of cubic grid ``size``; returns it open."""
    from hybridforce.data import load_dataset
    from hybridforce.sim import simulate_dataset

    path = Path(path)
    if not path.exists():
        simulate_dataset(path, preset="sequence", n_pairs=n_pairs or _N_PAIRS.get(size, 160),
                         shape=(size, size, size), seed=seed)
    return load_dataset(path)


def split_sequences(ds):
    """Sample indices to fit on and the sequence to stream.

    The longest of the last three sequences is streamed; every other sequence fits the
    pipeline (estimator and smoother).
    """
    ids = sorted(int(s) for s in np.unique(ds.sequences[ds.sequences >= 0]))
    if len(ids) < 3:
        from hybridforce.errors import InputError

        raise InputError(f"{ds.path}: {len(ids)} sequences; streaming needs at least 3 "
                         "(two to fit on, one to stream)")
    lengths = {s: int((ds.sequences == s).sum()) for s in ids[-3:]}
    stream = max(lengths, key=lambda s: (lengths[s], -s))
    fit = np.flatnonzero((ds.sequences >= 0) & (ds.sequences != stream))
    return fit, stream


def fit_flow_gp_kalman(ds, fit, *, flow_params=None, random_state: int = 0):
    """Fit flow features + GP on samples ``fit`` and calibrate the smoother on them.

    The smoother is calibrated
    (:meth:`~hybridforce.estimators.KalmanForceSmoother.calibrate`) on out-of-fold
    estimates: each sequence is predicted by a GP fitted on the others (the features are
    computed once), so the calibration sees the errors of unseen sequences.

    Returns
    -------
    pipeline : ForcePipeline
        Fitted on all of ``fit``; ``smoother`` is the calibrated :class:`KalmanForceSmoother`
        (its ``calibration_`` summarises the calibration).
    out_of_fold : (mean, std) ndarrays of shape (len(fit), 3)
        The out-of-fold estimates (N) the calibration used.
    """
    from hybridforce.estimators import GaussianProcessForceEstimator, KalmanForceSmoother
    from hybridforce.features import FlowFeatures
    from hybridforce.pipeline import (
        ForcePipeline,
        InputContract,
        calibrate_smoother_out_of_fold,
    )

    fit = np.asarray(fit)
    flow = FlowFeatures(spacing_mm=ds.spacing_mm,
                        flow_params=dict(STREAM_FLOW_PARAMS if flow_params is None
                                         else flow_params))
    gp = GaussianProcessForceEstimator(random_state=random_state)
    pipeline = ForcePipeline([flow], gp, KalmanForceSmoother(), name="flow_gp_kalman",
                             contract=InputContract.of_dataset(ds))
    X = ds.pairs(fit)
    flow.fit(X)
    F = pipeline.transform(X)
    y, groups = ds.forces[fit], ds.sequences[fit]
    folds = calibrate_smoother_out_of_fold(pipeline, F, y, ds.times_s[fit], groups,
                                           n_folds=len(np.unique(groups)))  # a sequence each
    pipeline.fit_features(F, y, widths=[F.shape[1]])
    return pipeline, folds


def _stream(engine: StreamEngine, ds, sequence: int, repeats: int, estimates=None) -> dict:
    """Replay ``sequence`` ``repeats`` times; the last pass's estimates go to ``estimates``."""
    summary = None
    for r in range(repeats):
        last = estimates is not None and r == repeats - 1
        summary = engine.run(DatasetSource(ds.path, sequence),
                             on_estimate=estimates.append if last else None)
    return summary


def _delivery_records(ds, sequence, estimates, smoother, size, **extra) -> list[dict]:
    """Error of held raw vs predicted estimates while they are used, per motion phase
    (:func:`~hybridforce.stream.evaluation.delivery_errors`)."""
    from hybridforce.stream.evaluation import delivery_errors

    valid = [e for e in estimates if e["valid"]]
    if len(valid) < 3:
        return []
    idx = np.flatnonzero(ds.sequences == sequence)
    order = idx[np.argsort(ds.times_s[idx])]
    errors = delivery_errors(
        [e["t"] for e in valid], [e["latency_ms"] / 1e3 for e in valid],
        np.array([e["raw_force_N"] for e in valid]),
        np.array([e["raw_std_N"] for e in valid]) if valid[0]["raw_std_N"] else None,
        smoother, ds.times_s[order], ds.forces_clean[order], ds.poses[order, 3])
    records = []
    for phase, e in errors.items():
        if not e["n"]:
            continue
        for metric, unit in (("hold_last_mN", "mN"), ("predicted_mN", "mN"), ("ratio", "1")):
            records.append(record("flow_gp_kalman", size, f"delivery_{metric}_{phase}",
                                  e[metric], unit, grid_points=e["n"], **extra))
    return records


def _torch_threads() -> int:
    import torch

    return int(torch.get_num_threads())


def _flow_breakdown(ds, sequence, transformer, n: int = 20) -> tuple[float, float]:
    """Median ms of the flow alone and of the rest of the flow stage, frame by frame.

    The two are timed back to back on each frame, so that a change of machine load
    affects both alike; descriptors = whole stage − flow.
    """
    from hybridforce.features import optical_flow_3d

    idx = np.flatnonzero(ds.sequences == sequence)[:n]
    pair = np.empty((2, *ds.shape), dtype=np.float32)
    pair[0] = ds.reference(ds.reference_index[idx[0]])
    params = transformer.flow_params
    flow_ms, rest_ms = [], []
    for i in idx:
        pair[1] = ds.deformed(i)
        t0 = time.perf_counter()
        optical_flow_3d(pair[0], pair[1], spacing_mm=ds.spacing_mm, params=params,
                        return_confidence=True)
        t1 = time.perf_counter()
        transformer.pair_features(pair, ds.spacing_mm)
        t2 = time.perf_counter()
        flow_ms.append((t1 - t0) * 1e3)
        rest_ms.append(max((t2 - t1) - (t1 - t0), 0.0) * 1e3)
    return float(np.median(flow_ms)), float(np.median(rest_ms))


def _latency_records(name, size, summary, **extra) -> list[dict]:
    out = [record(name, size, "latency_ms_p50", summary["latency_ms_p50"], "ms", **extra),
           record(name, size, "latency_ms_p95", summary["latency_ms_p95"], "ms", **extra)]
    for stage, ms in summary["timings_ms_p50"].items():
        if ms is not None and stage != "pipeline":
            out.append(record(name, size, f"{stage}_ms_p50", ms, "ms", **extra))
    return out


def _flow_gp_kalman(ds, size, repeats) -> list[dict]:
    fit, sequence = split_sequences(ds)
    pipeline, folds = fit_flow_gp_kalman(ds, fit)
    engine = StreamEngine(PipelineModel(pipeline), pipeline.smoother)
    estimates: list[dict] = []
    summary = _stream(engine, ds, sequence, repeats, estimates)
    extra = {"frames": summary["estimates"], "n_train": int(len(fit)),
             "flow_params": {k: list(v) if isinstance(v, tuple) else v
                             for k, v in STREAM_FLOW_PARAMS.items()},
             "torch_threads": _torch_threads()}
    stage = summary["timings_ms_p50"].pop("flow", None)
    if stage is not None:
        summary["timings_ms_p50"]["features"] = stage
    records = _latency_records("flow_gp_kalman", size, summary, **extra)
    flow_ms, descriptors_ms = _flow_breakdown(ds, sequence, pipeline.features[0])
    records.append(record("flow_gp_kalman", size, "flow_ms_p50", flow_ms, "ms", **extra))
    records.append(record("flow_gp_kalman", size, "descriptors_ms_p50", descriptors_ms, "ms",
                          **extra))
    for metric, unit in (("mae_raw_mN", "mN"), ("mae_smoothed_mN", "mN"),
                         ("smoothing_ratio", "1"), ("coverage_2sigma", "1"),
                         ("raw_error_lag1_autocorrelation", "1"),
                         ("raw_error_rms_mN", "mN"), ("raw_error_white_rms_mN", "mN"),
                         ("smoothing_ratio_bound", "1")):
        if summary.get(metric) is not None:
            records.append(record("flow_gp_kalman", size, metric, summary[metric], unit,
                                  **extra))
    records += _delivery_records(ds, sequence, estimates, pipeline.smoother, size, **extra)
    records += _noise_records(ds, fit, folds, pipeline, estimates, size, **extra)
    return records


#: Std (N) of the white noise added to every estimate for the smoothing check.
ADDED_NOISE_N = 0.010


def smoothing_with_added_noise(smoother_template, folds, fit_y, fit_t, fit_groups,
                               raw, raw_std, truth, t, *, noise_N: float = ADDED_NOISE_N,
                               seed: int = 0) -> dict:
    """How close a calibrated smoother comes to the ideal on estimates with white noise.

    White noise of ``noise_N`` is added to the out-of-fold estimates the smoother is
    calibrated on and to the streamed sequence's raw estimates (fresh draws), whose
    variances grow by ``noise_N²``; the sequence is then filtered causally. Returns the
    rms ratio smoothed / raw against the truth and the bound of an ideal smoother that
    removes every frame-to-frame error (:func:`~hybridforce.stream.summary.error_whiteness`),
    which no causal filter reaches (it must trade lag for noise), and the ratio of the best
    causal filter in hindsight (noise levels chosen on the streamed sequence itself).
    """
    from sklearn.base import clone

    from hybridforce.stream.summary import error_whiteness

    rng = np.random.default_rng(seed)
    mean, std = folds
    smoother = clone(smoother_template)
    noisy_fit = mean + rng.normal(0.0, noise_N, mean.shape)
    smoother.calibrate(noisy_fit, fit_y, Rs=(std if std is not None else 0.0) ** 2 + noise_N**2,
                       ts=fit_t, groups=fit_groups)
    noisy = raw + rng.normal(0.0, noise_N, raw.shape)
    variance = (raw_std if raw_std is not None else 0.0) ** 2 + noise_N**2
    smoothed, _ = smoother.filter(noisy, np.broadcast_to(variance, noisy.shape), t)

    def rms(x):
        return float(np.sqrt(np.mean(x ** 2)))

    raw_rms = rms(noisy - truth)
    ratio = rms(smoothed - truth) / raw_rms
    bound = error_whiteness(noisy - truth).get("smoothing_ratio_bound")
    # the best causal filter in hindsight: its noise levels chosen on this very sequence
    oracle = min(rms(clone(smoother_template).set_params(
        process_noise=q, measurement_noise_scale=1.0, fit_measurement_scale=False).filter(
        noisy, np.broadcast_to(variance, noisy.shape), t)[0] - truth) / raw_rms
        for q in np.logspace(-8, 2, 41))
    return {"noisy_smoothing_ratio_rms": ratio, "noisy_smoothing_ratio_bound": bound,
            "noisy_bound_gap": None if bound is None else ratio - bound,
            "noisy_smoothing_ratio_oracle": oracle, "noisy_oracle_gap": ratio - oracle}


def _noise_records(ds, fit, folds, pipeline, estimates, size, **extra) -> list[dict]:
    valid = [e for e in estimates if e["valid"] and e.get("true_force_N") is not None]
    if folds is None or len(valid) < 4:
        return []
    raw = np.array([e["raw_force_N"] for e in valid])
    raw_std = np.array([e["raw_std_N"] for e in valid]) if valid[0]["raw_std_N"] else None
    out = smoothing_with_added_noise(
        pipeline.smoother, folds, ds.forces[fit], ds.times_s[fit], ds.sequences[fit], raw,
        raw_std, np.array([e["true_force_N"] for e in valid]), np.array([e["t"] for e in valid]))
    return [record("flow_gp_kalman", size, metric, value, "1",
                   added_noise_mN=1e3 * ADDED_NOISE_N, **extra)
            for metric, value in out.items() if value is not None]


def yardstick_records(size: int = 64) -> list[dict]:
    """scikit-image's ``optical_flow_ilk`` (radius 7) on one simulated pair of ``size``³,
    timed in the same run as the stream: the machine's speed, for ratios."""
    from skimage.registration import optical_flow_ilk

    from hybridforce.sim import simulate_pair
    from hybridforce.timing import time_calls

    pair = simulate_pair("phantom", shape=(size,) * 3, seed=0)
    ms = time_calls(lambda: optical_flow_ilk(pair.reference, pair.deformed, radius=7), 1,
                    warmup=0)
    return [record("yardstick_optical_flow_ilk", size, "time_ms", float(ms[0]), "ms")]


def _siamcnn(ds, size, repeats, device) -> list[dict]:
    from hybridforce.estimators.nets import CNNForceEstimator
    from hybridforce.pipeline import ForcePipeline, InputContract

    train, sequence = split_sequences(ds)
    cnn = CNNForceEstimator("siamcnn", max_epochs=1, batch_size=2,
                            device=device or "cpu", random_state=0)
    cnn.fit(ds.pairs(train[:4]), ds.forces[train[:4]])
    engine = StreamEngine(PipelineModel(ForcePipeline([], cnn, name="siamcnn",
                                                      contract=InputContract.of_dataset(ds))),
                          None)
    summary = _stream(engine, ds, sequence, repeats)
    return _latency_records("siamcnn", size, summary, frames=summary["estimates"],
                            device=str(device or "cpu"), width=cnn.width)


def run(sizes=(32, 64), repeats=None, device=None) -> list[dict]:
    """Benchmark records for each grid edge in ``sizes`` (see the module docstring).

    ``repeats`` is the number of passes over the replayed sequence (default 1).
    """
    repeats = int(repeats or 1)
    records = yardstick_records(64)           # the machine's speed, once per run
    with tempfile.TemporaryDirectory(prefix="hybridforce-stream-bench-") as tmp:
        for size in sizes:
            ds = simulate_sequences(Path(tmp) / f"sequence_{size}.h5", int(size))
            size_records = _flow_gp_kalman(ds, size, repeats)
            size_records += _siamcnn(ds, size, repeats, device)
            load = load_average()
            for r in size_records:
                r["load_avg"] = load
            records += size_records
            ds.close()
    return records
