"""Named simulator configurations: ``phantom``, ``tissue`` and ``sequence``.

* ``phantom`` — the paper's silicone phantom (pairs protocol, ≈ 6,600 pairs, one
  material): Ecoflex/Dragon-Skin-like stiffness calibrated so that each force component
  has a standard deviation of roughly 50 mN, the spread implied by the paper's MAE and
  correlation (σ_err/σ_y = √(1 − r²) ≈ 0.18 and σ_err ≈ 1.25·MAE give ≈ 50 mN).
* ``tissue`` — porcine-like layered tissue of 17 subjects with their own stiffness,
  optics and layers (pairs protocol, ≈ 8,500 pairs), wet and less tacky (low friction),
  strongly viscoelastic.
* ``sequence`` — the phantom imaged continuously at the Telesto's ≈ 4.5 volumes/s during
  press–hold–release and sliding trajectories (streaming evaluation).
* ``sequence_fast`` — the same trajectories imaged by a fast swept-source system at 100
  volumes/s (128² A-scans per volume: a 1.64 MHz A-scan rate). Shot-noise-limited
  sensitivity scales with the exposure per A-scan, 18× shorter than the Telesto's 91 kHz,
  so the bulk sits 12.6 dB lower above the noise floor (38 → 25.4 dB).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from hybridforce.errors import look_up_option
from hybridforce.sim.geometry import WORKING_SHAPE
from hybridforce.sim.imaging import Optics
from hybridforce.sim.material import Layer, Material
from hybridforce.sim.sensor import ForceSensor
from hybridforce.sim.tool import Tool

__all__ = ["SequenceSettings", "Preset", "PRESETS", "get_preset"]


@dataclass(frozen=True)
class SequenceSettings:
    """Trajectories of the streaming protocol (mm, s)."""

    volume_rate_hz: float = 4.5
    window_substeps: int = 8
    speed_mm_per_s: tuple = (0.3, 2.0)
    hold_s: tuple = (1.0, 4.0)
    slide_probability: float = 0.5
    slide_speed_mm_per_s: tuple = (0.1, 0.6)
    approach_gap_mm: float = 0.2
    rest_s: float = 0.5


@dataclass(frozen=True)
class Preset:
    """Everything the simulator needs to know about a data set, except its size and seed.

    Attributes
    ----------
    name, description : str
    protocol : {"pairs", "sequence"}
    n_pairs : int
        Default number of samples.
    deformations_per_reference : int
        L of the pairs protocol.
    shape : tuple of 3 int
        Default working grid (Z, Y, X).
    materials : callable
        ``materials(rng) -> list[Material]``, one per subject.
    tool : Tool
    theta_x_deg, theta_y_deg, theta_z_deg, depth_mm : tuple of 2 float
        Uniform ranges of the pose.
    lateral_jitter_mm : float
        Standard deviation of the tip's sideways travel after touching (the positioning
        robot's approach is not exactly axial) [E].
    surface_depth_mm : tuple of 2 float
        Range of the undeformed surface's OPL depth in the window.
    touch_jitter_mm : float
        Half-width of the uniform spread of the touch point around the field's centre.
    settle_time_s : float
        Hold before a pair's volume and force are taken (relaxation).
    sensor : ForceSensor
    optics : Optics
    sequence : SequenceSettings
    """

    name: str
    description: str
    protocol: str
    n_pairs: int
    materials: Callable[[np.random.Generator], list]
    deformations_per_reference: int = 20
    shape: tuple = WORKING_SHAPE
    tool: Tool = Tool()
    theta_x_deg: tuple = (-30.0, 30.0)
    theta_y_deg: tuple = (0.0, 10.0)
    theta_z_deg: tuple = (-10.0, 10.0)
    depth_mm: tuple = (0.5, 1.5)
    lateral_jitter_mm: float = 0.35
    surface_depth_mm: tuple = (0.85, 1.1)
    touch_jitter_mm: float = 0.3
    fov_centre_yx_mm: tuple = (5.0, 5.0)
    settle_time_s: float = 2.0
    sensor: ForceSensor = ForceSensor()
    optics: Optics = Optics()
    sequence: SequenceSettings = field(default_factory=SequenceSettings)

    def make_materials(self, rng: np.random.Generator) -> list[Material]:
        """The subjects' materials (drawn from ``rng`` for presets with variability)."""
        return list(self.materials(rng))

    def with_changes(self, **changes) -> Preset:
        """A copy with some fields replaced."""
        return replace(self, **changes)


def _phantom_materials(rng):
    return [Material(youngs_modulus_pa=80e3, poisson_ratio=0.49, thickness_mm=4.0,
                     friction=0.8, refractive_index=1.41, layers=(Layer(0.0, 0.0, 1.5),),
                     texture_db=4.0, texture_length_mm=(0.06, 0.2), inclusions_per_mm3=0.5,
                     inclusion_radius_mm=0.05, inclusion_db=6.0, relaxation_fraction=0.05,
                     relaxation_time_s=1.0)]


def _tissue_materials(rng, n_subjects=17):
    subjects = []
    for _ in range(n_subjects):
        epidermis = float(rng.uniform(0.08, 0.15))
        deep = float(rng.uniform(0.5, 0.9))
        layers = (Layer(0.0, float(rng.uniform(2.0, 5.0)), float(rng.uniform(5.0, 9.0))),
                  Layer(epidermis, 0.0, float(rng.uniform(3.0, 6.0))),
                  Layer(deep, float(rng.uniform(-5.0, -2.0)), float(rng.uniform(2.0, 4.0))))
        subjects.append(Material(
            youngs_modulus_pa=float(np.exp(rng.normal(np.log(120e3), 0.25))),
            poisson_ratio=float(rng.uniform(0.46, 0.49)),
            thickness_mm=float(rng.uniform(5.0, 10.0)),
            friction=float(rng.uniform(0.1, 0.3)),
            refractive_index=float(rng.uniform(1.38, 1.42)),
            layers=layers,
            texture_db=float(rng.uniform(4.0, 7.0)),
            texture_length_mm=(float(rng.uniform(0.04, 0.08)), float(rng.uniform(0.15, 0.3))),
            inclusions_per_mm3=float(rng.uniform(0.1, 0.4)),
            inclusion_radius_mm=0.04, inclusion_db=float(rng.uniform(4.0, 8.0)),
            relaxation_fraction=float(rng.uniform(0.3, 0.7)),
            relaxation_time_s=float(np.exp(rng.uniform(np.log(1.0), np.log(30.0))))))
    return subjects


PRESETS: dict[str, Preset] = {
    "phantom": Preset(
        name="phantom",
        description="silicone phantom, pairs protocol (Gessert et al. 2018): "
                    "330 references × 20 poses",
        protocol="pairs", n_pairs=6600, materials=_phantom_materials),
    "tissue": Preset(
        name="tissue",
        description="porcine-like layered tissue, 17 subjects, pairs protocol: "
                    "425 references × 20 poses",
        protocol="pairs", n_pairs=8500, materials=_tissue_materials,
        surface_depth_mm=(0.8, 1.1)),
    "sequence": Preset(
        name="sequence",
        description="silicone phantom imaged at 4.5 volumes/s during press–hold–release "
                    "and sliding trajectories (streaming)",
        protocol="sequence", n_pairs=1200, materials=_phantom_materials,
        lateral_jitter_mm=0.0),
}


#: A-scan rate of the Telesto (Hz) and of a 100 volumes/s swept source at 128² A-scans.
_TELESTO_ASCAN_HZ = 91e3
_FAST_ASCAN_HZ = 100.0 * 128 * 128
PRESETS["sequence_fast"] = PRESETS["sequence"].with_changes(
    name="sequence_fast",
    description="silicone phantom imaged at 100 volumes/s by a swept source (lower "
                "sensitivity per volume) during press–hold–release and sliding trajectories",
    n_pairs=6000,
    optics=Optics(bulk_snr_db=Optics().bulk_snr_db
                  - 10.0 * float(np.log10(_FAST_ASCAN_HZ / _TELESTO_ASCAN_HZ))),
    sequence=SequenceSettings(volume_rate_hz=100.0, window_substeps=4))


def get_preset(name: str) -> Preset:
    """The preset called ``name`` (an InputError with the nearest name otherwise)."""
    return PRESETS[look_up_option(name, PRESETS, what="simulator preset")]
