"""The physics-based OCT indentation simulator: a silicone phantom or tissue, a tool, an OCT.

Public API::

    from hybridforce.sim import simulate_pair, simulate_dataset, PRESETS
    pair = simulate_pair("phantom", shape=(64, 64, 64), seed=0)   # in memory, with GT
    simulate_dataset("data/phantom.h5", preset="phantom", n_pairs=200, seed=0)

Modules, one idea each: ``geometry`` (grids), ``material`` (the Lagrangian tissue
model), ``tool``, ``contact`` (Sneddon / Dimitriadis / Mindlin–Coulomb), ``deformation``
(apparent displacement from the Boussinesq–Cerruti fields of :mod:`hybridforce.halfspace`),
``interpolate`` (trilinear sampling), ``imaging`` (image formation), ``sensor``,
``protocols``, ``presets``, ``render`` (a reference and its samples), ``pair``,
``dataset``; its throughput is measured by ``hybridforce bench simulate``.
"""

#: Bumped whenever a change makes the simulator produce different data for the same
#: configuration; studies key their cached data sets by it.
SIMULATOR_VERSION = "1"

from hybridforce.sim.dataset import plan_dataset, simulate_dataset  # noqa: E402
from hybridforce.sim.pair import simulate_pair  # noqa: E402
from hybridforce.sim.presets import PRESETS, Preset, get_preset  # noqa: E402

__all__ = ["SIMULATOR_VERSION", "simulate_pair", "simulate_dataset", "plan_dataset",
           "PRESETS", "Preset", "get_preset"]
