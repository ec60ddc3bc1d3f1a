"""Acquisition protocols: which volumes are taken, with which tool motion and force.

* **pairs** (Gessert et al. 2018): M references — the support robot shifts the sample
  laterally, giving a new region of interest (ROI) of the same material — and L random
  tool poses per reference; N = L·M independent samples.
* **sequence** (streaming): continuous press–hold–release trajectories, some sliding
  while held, imaged at the scanner's volume rate. Each volume is labelled with the mean
  force over its acquisition window; the normal force relaxes as a standard linear solid
  (exact update for piecewise-linear ψ = dn^{3/2}); the tangential force sticks
  (Mindlin) until it reaches Coulomb's limit and slips.
* **subjects**: every subject has its own material (stiffness, optics, layers), drawn by
  the preset, so that a split by subject tests generalisation.

A protocol produces a :class:`Plan`: cheap to compute, fully determined by the seed, and
complete enough that each reference and its samples can be rendered independently.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hybridforce.sim.contact import (
    Contact,
    dimitriadis_factor,
    hertz_force,
    sneddon_force,
    sphere_contact,
)
from hybridforce.sim.material import Material
from hybridforce.sim.tool import tool_axis

__all__ = ["ReferencePlan", "SamplePlan", "Plan", "plan_pairs", "plan_sequences",
           "pose_state", "draw_pose", "pair_sample", "reference_plan"]


@dataclass
class ReferencePlan:
    """One reference volume: a region of interest of one subject."""

    index: int
    subject: int
    material: Material
    region_seed: int
    surface_mm: float
    touch_yx_mm: tuple[float, float]
    acquisition_seed: int


@dataclass
class SamplePlan:
    """One deformed volume and its force."""

    index: int
    reference: int
    pose: np.ndarray                 # θx, θy, θz (deg), d (mm)
    contact: Contact
    contact_centre_yx_mm: tuple[float, float]
    tip_centre_mm: np.ndarray        # (x, y, z) of the tip sphere, deformed state
    axis: np.ndarray                 # pushing direction (x, y, z)
    force_clean: np.ndarray          # (Fx, Fy, Fz) N
    acquisition_seed: int
    force: np.ndarray | None = None  # sensor label, N
    sequence: int = -1
    time_s: float = float("nan")


@dataclass
class Plan:
    """References and samples of a data set; ``samples[i].reference`` indexes ``references``."""

    references: list[ReferencePlan]
    samples: list[SamplePlan]


def pose_state(pose, lateral_mm, touch_yx_mm, surface_mm, radius_mm):
    """Tool displacement for a pose: normal depth, tangential shift, tip centre, axis.

    The tip first touches the surface at ``touch_yx_mm`` and then travels ``d`` along its
    axis plus ``lateral_mm`` (x, y) sideways.

    Returns
    -------
    depth_mm : float
        Normal indentation dn (the z part of the travel).
    shift_mm : ndarray of shape (2,)
        Tangential travel (x, y).
    tip_centre_mm : ndarray of shape (3,)
        Centre (x, y, z) of the tip sphere after the travel.
    axis : ndarray of shape (3,)
    """
    tx, ty, tz, d = (float(v) for v in pose)
    axis = tool_axis(tx, ty, tz)
    travel = d * axis + np.array([lateral_mm[0], lateral_mm[1], 0.0])
    start = np.array([touch_yx_mm[1], touch_yx_mm[0], surface_mm - radius_mm])
    return float(travel[2]), travel[:2].copy(), start + travel, axis


def _effective_modulus(material: Material, settle_s: float) -> float:
    """Modulus after ``settle_s`` of hold at constant depth (standard linear solid)."""
    f, tau = material.relaxation_fraction, material.relaxation_time_s
    return material.youngs_modulus_pa * (1.0 - f * (1.0 - math.exp(-settle_s / tau)))


def _subject_blocks(n_references: int, n_subjects: int) -> np.ndarray:
    return (np.arange(n_references) * n_subjects) // max(n_references, 1)


def _uniform(rng, bounds):
    lo, hi = bounds
    return float(rng.uniform(lo, hi)) if hi > lo else float(lo)


def reference_plan(preset, j, subject, materials, rng) -> ReferencePlan:
    """Reference ``j`` (a new region of subject ``subject``): seeds, surface, touch point."""
    centre = np.array(preset.fov_centre_yx_mm)
    jitter = rng.uniform(-preset.touch_jitter_mm, preset.touch_jitter_mm, size=2)
    return ReferencePlan(index=j, subject=int(subject), material=materials[subject],
                         region_seed=int(rng.integers(0, 2 ** 62)),
                         surface_mm=_uniform(rng, preset.surface_depth_mm),
                         touch_yx_mm=tuple(float(v) for v in centre + jitter),
                         acquisition_seed=int(rng.integers(0, 2 ** 62)))


def draw_pose(preset, rng: np.random.Generator) -> np.ndarray:
    """A random pose (θx, θy, θz in degrees, d in mm) from the preset's uniform ranges."""
    return np.array([_uniform(rng, preset.theta_x_deg), _uniform(rng, preset.theta_y_deg),
                     _uniform(rng, preset.theta_z_deg), _uniform(rng, preset.depth_mm)])


def pair_sample(preset, ref: ReferencePlan, pose, rng: np.random.Generator, *,
                index: int = 0) -> SamplePlan:
    """One quasi-static sample of the pairs protocol at ``pose`` (label not yet set).

    The tip also travels sideways by a normal draw of ``preset.lateral_jitter_mm``; the
    material has relaxed for ``preset.settle_time_s``.
    """
    mat = ref.material
    radius = preset.tool.radius_mm
    E = _effective_modulus(mat, preset.settle_time_s)
    pose = np.asarray(pose, dtype=np.float64).reshape(4)
    lateral = rng.normal(0.0, preset.lateral_jitter_mm, size=2)
    dn, shift, tip, axis = pose_state(pose, lateral, ref.touch_yx_mm, ref.surface_mm, radius)
    contact = sphere_contact(dn, shift, radius, E, mat.poisson_ratio,
                             thickness_mm=mat.thickness_mm, friction=mat.friction)
    slip = shift - contact.elastic_shift_mm
    centre = (ref.touch_yx_mm[0] + slip[1], ref.touch_yx_mm[1] + slip[0])
    return SamplePlan(index=index, reference=ref.index, pose=pose, contact=contact,
                      contact_centre_yx_mm=centre, tip_centre_mm=tip, axis=axis,
                      force_clean=contact.force,
                      acquisition_seed=int(rng.integers(0, 2 ** 62)))


def plan_pairs(preset, n_pairs: int, rng: np.random.Generator) -> Plan:
    """The paper's protocol: ceil(N / L) references × L random poses (last one partial).

    Parameters
    ----------
    preset : Preset
        Supplies materials, pose ranges, tool, sensor and ``deformations_per_reference``.
    n_pairs : int
    rng : numpy Generator
    """
    materials = preset.make_materials(rng)
    per_ref = max(1, int(preset.deformations_per_reference))
    n_refs = int(math.ceil(n_pairs / per_ref))
    subjects = _subject_blocks(n_refs, len(materials))
    calibration = preset.sensor.calibration(rng)
    references, samples = [], []
    for j in range(n_refs):
        ref = reference_plan(preset, j, subjects[j], materials, rng)
        references.append(ref)
        batch = []
        for _ in range(min(per_ref, n_pairs - len(samples))):
            pose = draw_pose(preset, rng)
            batch.append(pair_sample(preset, ref, pose, rng, index=len(samples) + len(batch)))
        labels = preset.sensor.measure(np.stack([s.force_clean for s in batch]), rng,
                                       calibration=calibration)
        for s, label in zip(batch, labels):
            s.force = label
        samples.extend(batch)
    return Plan(references, samples)


def _trajectory(preset, rng):
    """A random press(–slide)–hold–release: returns (duration_s, fn(t) → (d, slide_xy))."""
    seq = preset.sequence
    depth = _uniform(rng, preset.depth_mm)
    speed = _uniform(rng, seq.speed_mm_per_s)
    hold = _uniform(rng, seq.hold_s)
    start = -seq.approach_gap_mm
    t_press = (depth - start) / speed
    slides = rng.random() < seq.slide_probability
    slide_speed = _uniform(rng, seq.slide_speed_mm_per_s) if slides else 0.0
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    t_release = t_press + hold
    duration = t_release + (depth - start) / speed + seq.rest_s

    def state(t):
        if t < t_press:
            d = start + speed * t
        elif t < t_release:
            d = depth
        else:
            d = max(start, depth - speed * (t - t_release))
        t_slide = min(max(t - t_press, 0.0), hold)
        return d, direction * slide_speed * t_slide

    return duration, state


def plan_sequences(preset, n_pairs: int, rng: np.random.Generator) -> Plan:
    """Streaming protocol: sequences of volumes at ``preset.sequence.volume_rate_hz``.

    Each sequence is one reference (the undeformed region before the tool arrives) and a
    run of volumes while the tool presses, holds (possibly sliding) and releases.
    """
    materials = preset.make_materials(rng)
    seq = preset.sequence
    calibration = preset.sensor.calibration(rng)
    radius = preset.tool.radius_mm
    window = 1.0 / seq.volume_rate_hz
    substeps = max(2, int(seq.window_substeps))
    references, samples = [], []
    k = 0
    while len(samples) < n_pairs:
        subject = k % len(materials)
        ref = reference_plan(preset, k, subject, materials, rng)
        references.append(ref)
        mat = ref.material
        E0, nu = mat.youngs_modulus_pa, mat.poisson_ratio
        e_inf = E0 * (1.0 - mat.relaxation_fraction)
        tau = mat.relaxation_time_s
        angles = [_uniform(rng, preset.theta_x_deg), _uniform(rng, preset.theta_y_deg),
                  _uniform(rng, preset.theta_z_deg)]
        duration, trajectory = _trajectory(preset, rng)
        n_vol = min(int(math.ceil(duration / window)), n_pairs - len(samples))
        h = 0.0                       # SLS hereditary integral, Pa
        psi_prev = 0.0
        stuck = np.zeros(2)           # elastic tangential shift of the stuck contact
        touch = np.array(ref.touch_yx_mm[::-1], dtype=np.float64)   # (x, y)
        travel_prev = None
        dt = window / substeps
        batch, times = [], []
        for v in range(n_vol):
            forces, mid_state = [], None
            for s in range(substeps):
                t = (v + (s + 0.5) / substeps) * window
                d, slide = trajectory(t)
                dn, shift, tip, axis = pose_state((*angles, d), slide, touch[::-1],
                                                  ref.surface_mm, radius)
                psi = max(dn, 0.0) ** 1.5
                decay = math.exp(-dt / tau)
                h = decay * h + (E0 - e_inf) * (psi - psi_prev) / dt * tau * (1.0 - decay)
                psi_prev = psi
                shape = (sneddon_force(dn, radius, E0, nu) / hertz_force(dn, radius, E0, nu)
                         if dn > 0 else 1.0)
                fn = (4.0 * math.sqrt(radius) / (3.0 * (1.0 - nu * nu)) * (e_inf * psi + h)
                      * 1e-6 * shape * float(dimitriadis_factor(dn, radius, mat.thickness_mm)))
                if travel_prev is not None:
                    stuck = stuck + (shift - travel_prev)
                travel_prev = shift
                if dn <= 0 or fn <= 0:
                    contact = sphere_contact(0.0, np.zeros(2), radius, E0, nu)
                    stuck = np.zeros(2)
                    h = 0.0 if dn <= 0 else h
                else:
                    contact = sphere_contact(dn, stuck, radius, E0, nu,
                                             thickness_mm=mat.thickness_mm,
                                             friction=mat.friction, normal_force_N=fn)
                    stuck = contact.elastic_shift_mm
                forces.append(contact.force)
                if s == substeps // 2:
                    slip = shift - stuck
                    centre = (touch[1] + slip[1], touch[0] + slip[0])
                    mid_state = (np.array([*angles, d]), contact, centre, tip, axis)
            pose, contact, centre, tip, axis = mid_state
            batch.append(SamplePlan(index=len(samples) + len(batch), reference=k, pose=pose,
                                    contact=contact, contact_centre_yx_mm=centre,
                                    tip_centre_mm=tip, axis=axis,
                                    force_clean=np.mean(forces, axis=0),
                                    acquisition_seed=int(rng.integers(0, 2 ** 62)),
                                    sequence=k, time_s=(v + 0.5) * window))
            times.append((v + 0.5) * window)
        labels = preset.sensor.measure(np.stack([s.force_clean for s in batch]), rng,
                                       calibration=calibration, elapsed_s=np.array(times))
        for s, label in zip(batch, labels):
            s.force = label
        samples.extend(batch)
        k += 1
    return Plan(references, samples)
