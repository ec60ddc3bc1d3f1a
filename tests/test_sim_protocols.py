"""Protocols, presets and the sensor: force statistics, contact laws, sequences, subjects."""

import numpy as np
import pytest

from hybridforce.errors import InputError
from hybridforce.sim import PRESETS, get_preset, plan_dataset
from hybridforce.sim.contact import dimitriadis_factor, sneddon_force
from hybridforce.sim.protocols import _effective_modulus, pose_state
from hybridforce.sim.sensor import ForceSensor


@pytest.fixture(scope="module")
def phantom_plan():
    return plan_dataset("phantom", n_pairs=1000, seed=0)


def test_phantom_forces_match_the_calibration_target(phantom_plan):
    clean = np.stack([s.force_clean for s in phantom_plan.samples])
    std_mN = clean.std(axis=0) * 1e3
    assert np.all((std_mN > 30) & (std_mN < 100)), std_mN
    assert np.all(clean[:, 2] > 0)                       # every pair is a contact
    labels = np.stack([s.force for s in phantom_plan.samples])
    assert np.all(labels[:, 2] > 0)


def test_normal_force_follows_sneddon_with_finite_thickness(phantom_plan):
    preset = get_preset("phantom")
    R = preset.tool.radius_mm
    ref = phantom_plan.references[0]
    E = _effective_modulus(ref.material, preset.settle_time_s)
    for s in phantom_plan.samples[:50]:
        dn = s.contact.depth_mm
        expected = sneddon_force(dn, R, E, ref.material.poisson_ratio) * dimitriadis_factor(
            dn, R, ref.material.thickness_mm)
        assert s.force_clean[2] == pytest.approx(expected, rel=1e-9)
        # the planned tip travel is the pose: d along the tilted axis
        assert dn <= s.pose[3] + 1e-9 and dn >= s.pose[3] * np.cos(np.deg2rad(35)) - 0.3


def test_tangential_force_respects_coulomb(phantom_plan):
    for s in phantom_plan.samples:
        mu = phantom_plan.references[s.reference].material.friction
        assert np.hypot(*s.force_clean[:2]) <= mu * s.force_clean[2] * (1 + 1e-9)


def test_pose_state_geometry():
    dn, shift, tip, axis = pose_state([0, 0, 0, 1.0], [0, 0], (5.0, 5.0), 1.0, 1.0)
    assert dn == pytest.approx(1.0) and np.allclose(shift, 0) and np.allclose(tip, [5, 5, 1])
    dn, shift, tip, axis = pose_state([30, 0, 0, 1.0], [0, 0], (5.0, 5.0), 1.0, 1.0)
    assert dn == pytest.approx(np.cos(np.deg2rad(30)))
    assert shift[1] == pytest.approx(-0.5) and np.linalg.norm(axis) == pytest.approx(1)


def test_sensor_noise_and_quantisation():
    sensor = ForceSensor(bias_N=0.0)
    rng = np.random.default_rng(0)
    clean = rng.uniform(-0.1, 0.3, size=(20000, 3))
    labels = sensor.measure(clean, rng)
    steps = labels / sensor.resolution_N
    assert np.allclose(steps, np.round(steps))
    expected = np.sqrt(sensor.noise_N ** 2 + sensor.resolution_N ** 2 / 12)
    assert (labels - clean).std(axis=0) == pytest.approx([expected] * 3, rel=0.05)
    c = sensor.calibration(rng)
    off = c[~np.eye(3, dtype=bool)]
    assert np.allclose(np.diag(c), 1) and np.abs(off).max() <= sensor.crosstalk


def test_tissue_preset_has_17_distinct_subjects():
    plan = plan_dataset("tissue", n_pairs=17 * 20, seed=1)
    subjects = np.array([plan.references[s.reference].subject for s in plan.samples])
    assert set(subjects) == set(range(17))
    moduli = {plan.references[j].subject: plan.references[j].material.youngs_modulus_pa
              for j in range(len(plan.references))}
    assert len(set(moduli.values())) == 17
    # subjects occupy contiguous blocks of references (a split by subject is clean)
    ref_subjects = [r.subject for r in plan.references]
    assert ref_subjects == sorted(ref_subjects)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["sequence", "sequence_fast"])
def test_sequences_share_a_reference_and_relax_while_held(name):
    preset = get_preset(name)
    plan = plan_dataset(preset, n_pairs=200 if name == "sequence" else 4000, seed=2)
    rate = preset.sequence.volume_rate_hz
    seq = np.array([s.sequence for s in plan.samples])
    for k in np.unique(seq):
        members = [s for s in plan.samples if s.sequence == k]
        assert len({s.reference for s in members}) == 1
        times = np.array([s.time_s for s in members])
        assert np.allclose(np.diff(times), 1.0 / rate)
    clean = np.stack([s.force_clean for s in plan.samples])
    depth = np.array([s.pose[3] for s in plan.samples])
    ends = np.nonzero(np.diff(seq))[0]                           # last volume of a sequence
    assert len(ends) >= 2 and np.all(clean[ends] == 0)           # tool lifted off, at rest
    assert clean[:, 2].max() > 0.05
    # hold phases (constant depth, same sequence): the normal force relaxes, by at most
    # the material's relaxation fraction
    fraction = plan.references[0].material.relaxation_fraction
    same = (np.diff(depth) == 0) & (np.diff(seq) == 0)
    held = np.nonzero(same[1:] & same[:-1] & (depth[1:-1] > 0))[0] + 1   # whole windows held
    assert len(held) > 10
    drop = clean[held, 2] - clean[held + 1, 2]
    assert np.all(drop >= 0) and np.all(drop <= fraction * clean[held, 2])


def test_bad_preset_and_values_are_input_errors():
    with pytest.raises(InputError, match="did you mean 'phantom'"):
        get_preset("phantm")
    with pytest.raises(InputError, match="number of pairs"):
        plan_dataset("phantom", n_pairs=0)
    with pytest.raises(InputError, match="seed"):
        plan_dataset("phantom", n_pairs=3, seed=-1)
    assert set(PRESETS) == {"phantom", "tissue", "sequence", "sequence_fast"}


def test_fast_sequence_preset_trades_sensitivity_for_volume_rate():
    slow, fast = get_preset("sequence"), get_preset("sequence_fast")
    assert fast.sequence.volume_rate_hz == 100.0
    # shot-noise-limited sensitivity ∝ exposure per A-scan: 91 kHz vs 100 × 128² A-scans/s
    loss_db = 10 * np.log10(100 * 128 * 128 / 91e3)
    assert slow.optics.bulk_snr_db - fast.optics.bulk_snr_db == pytest.approx(loss_db)
    assert fast.materials is slow.materials and fast.tool == slow.tool
