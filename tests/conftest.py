"""Shared pytest fixtures."""

import os

# Deterministic, low-thread runs on the 2-core CI machine.
os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("MPLBACKEND", "Agg")


import pytest  # noqa: E402


@pytest.fixture
def one_torch_thread():
    """One torch thread: tiny networks gain nothing from two, and lose much on a busy CPU."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def build_stream_study(root):
    """A small study folder as ``hybridforce study run`` leaves it, with one flow + GP +
    Kalman pipeline fitted on simulated 16³ sequences; returns (study dir, dataset path,
    the held-out sequence id)."""
    import json

    import numpy as np

    from hybridforce.bench.stream import (
        fit_flow_gp_kalman,
        simulate_sequences,
        split_sequences,
    )

    ds = simulate_sequences(root / "sequence.h5", 16, n_pairs=120, seed=1)
    fit, sequence = split_sequences(ds)
    pipeline, (mean, std) = fit_flow_gp_kalman(ds, fit,
                                               flow_params={"levels": 2, "iterations": 2})
    pipeline.save(root / "study" / "models" / "flow_gp_kalman")
    (root / "study" / "predictions").mkdir()
    # out-of-fold estimates stand for the study's validation split
    np.savez(root / "study" / "predictions" / "flow_gp_kalman.npz", index=fit,
             split=np.ones(len(fit), int), y_true=ds.forces[fit], y_pred=mean, y_std=std,
             time_s=ds.times_s[fit], sequence=ds.sequences[fit])
    results = {
        "schema": "hybridforce.results", "schema_version": 1,
        "dataset": {"shape": list(ds.shape), "spacing_mm": list(ds.spacing_mm)},
        "pipelines": [{"name": "flow_gp_kalman", "kind": "hybrid", "status": "done",
                       "model": "models/flow_gp_kalman",
                       "predictions": "predictions/flow_gp_kalman.npz",
                       "metrics": {"test": {"mae_mN": 10.0}}}],
    }
    (root / "study" / "results.json").write_text(json.dumps(results))
    return root / "study", ds.path, sequence


@pytest.fixture(scope="session")
def stream_study(tmp_path_factory):
    """One small fitted streaming study shared by the test modules that need a model:
    (study dir, dataset path, held-out sequence id)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny volumes: one thread is faster and kinder to a busy CI
    try:
        built = build_stream_study(tmp_path_factory.mktemp("stream_study"))
    finally:
        torch.set_num_threads(threads)
    return built
