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
