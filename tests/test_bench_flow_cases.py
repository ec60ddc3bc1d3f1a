"""Generalisation cases of the flow: exact truth and the convention on every family, our flow's
known answers on them (translation, rotation, anisotropic spacing), and the suite's records."""

import numpy as np
import pytest
from scipy import ndimage as ndi

from hybridforce.bench.flow_cases import FAMILIES, make_case
from hybridforce.bench.flow_fields import Affine, HalfSpaceLoad, inverse_map
from hybridforce.features import optical_flow_3d


def epe(flow, case, mask="tissue"):
    m = getattr(case, mask)
    return float(np.linalg.norm(flow - case.displacement, axis=0)[m].mean())


@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_obeys_the_convention(family):
    """Among scaled fields s·u, deformed(p + s·u(p)) matches reference(p) best at s = 1."""
    case = make_case(family, "speckle_coarse", (32, 32, 32), anisotropy=1, seed=1)
    grid = np.indices(case.shape).astype(np.float64)

    def mismatch(s):
        back = ndi.map_coordinates(case.deformed, grid + s * case.displacement, order=3,
                                   mode="nearest")
        return np.abs(back - case.reference)[case.tissue].mean()

    scales = (-1.0, 0.0, 0.8, 1.0, 1.2)
    errors = [mismatch(s) for s in scales]
    assert scales[int(np.argmin(errors))] == 1.0
    assert case.contact.any() and (case.contact <= case.tissue).all()


def test_inverse_map_inverts_the_load_field():
    field = HalfSpaceLoad(0.05, 0.05, 30.0, (1.0, 1.0), 0.5)
    q = np.meshgrid(*[np.linspace(0, 2, 9)] * 3, indexing="ij")
    x = inverse_map(field, *q)
    u = field(*x)
    np.testing.assert_allclose(np.stack(x) + np.stack(u), np.stack(q), atol=1e-6)


def test_rotation_field_is_a_rigid_rotation():
    a = Affine(10.0, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))
    m = a.matrix() + np.eye(3)
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(m), 1.0)


def test_tilted_load_moves_laterally_as_much_as_axially():
    case = make_case("tilted_load", "speckle", (32, 32, 32), seed=0)
    u = case.displacement[:, case.tissue]
    ratio = np.hypot(u[1], u[2]).max() / np.abs(u[0]).max()
    assert 0.8 < ratio < 1.25


@pytest.mark.parametrize("family, texture, anisotropy", [
    ("translation", "speckle_coarse", 1),
    ("affine", "speckle", 1),
    ("translation", "speckle", 4),
    ("tilted_load", "speckle_coarse", 1),
])
def test_our_flow_finds_the_known_field(family, texture, anisotropy):
    case = make_case(family, texture, (32, 32, 32), anisotropy=anisotropy, seed=2)
    flow = optical_flow_3d(case.reference, case.deformed, spacing_mm=case.spacing_mm)
    zero = epe(np.zeros_like(flow), case)
    assert epe(flow, case) < 0.2 * zero
    assert epe(flow, case, "contact") < 0.25 * epe(np.zeros_like(flow), case, "contact")


def test_translation_is_recovered_to_a_tenth_of_a_voxel():
    case = make_case("translation", "speckle_coarse", (32, 32, 32), seed=3)
    flow = optical_flow_3d(case.reference, case.deformed, spacing_mm=case.spacing_mm)
    np.testing.assert_allclose(np.median(flow[:, case.tissue], axis=1),
                               case.displacement[:, 0, 0, 0], atol=0.1)


def test_suite_records_name_every_method_and_metric():
    from hybridforce.bench.flow_generalisation import case_records

    case = make_case("translation", "speckle_coarse", (16, 16, 16), seed=0)
    records = case_records(case, ["hybridforce", "opencv_farneback"], repeats=1)
    names = {(r["name"], r["metric"]) for r in records}
    for method in ("hybridforce", "opencv_farneback"):
        assert {(method, "epe_tissue_vox"), (method, "epe_contact_vox"),
                (method, "time_ms")} <= names
    ours = next(r for r in records if r["name"] == "hybridforce"
                and r["metric"] == "epe_tissue_vox")
    zero = next(r for r in records if r["name"] == "zero" and r["metric"] == "epe_tissue_vox")
    assert ours["value"] < zero["value"] and ours["family"] == "translation"
