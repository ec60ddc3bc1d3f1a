"""Shared pytest fixtures."""

import os

# Deterministic, low-thread runs on the 2-core CI machine.
os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("MPLBACKEND", "Agg")
