"""Elastic half-space fields and contact mechanics against closed forms and peers."""

import numpy as np
import pytest
from scipy.integrate import quad

from hybridforce.halfspace import layer_factor, point_load_displacement, traction_displacement
from hybridforce.sim.contact import (
    dimitriadis_factor,
    hertz_force,
    mindlin_tangential_force,
    sneddon_contact_radius,
    sneddon_force,
    sphere_contact,
)

E, NU = 100e3, 0.45


def _lateral_grid(n=128, fov=10.0):
    d = fov / n
    c = (np.arange(n) - n / 2 + 0.5) * d
    y, x = np.meshgrid(c, c, indexing="ij")
    return d, y, x


def _hertz_pressure(r, a, p0):
    return np.where(r < a, p0 * np.sqrt(np.clip(1 - (r / a) ** 2, 0, None)), 0.0)


def test_hertz_surface_displacement_matches_closed_form():
    d, y, x = _lateral_grid()
    a, p0 = 1.0, 20e3
    r = np.hypot(x, y)
    p = _hertz_pressure(r, a, p0)
    u = traction_displacement(p, 0 * p, 0 * p, (d, d), [0.0], E, NU, pad=2)
    closed = (1 - NU ** 2) / E * np.pi * p0 / (4 * a) * (2 * a ** 2 - r ** 2)
    inside = r < 0.8 * a
    assert np.abs(u[0, 0][inside] - closed[inside]).max() < 0.01 * closed.max()
    # centre: the Hertz indentation depth uz(0) = π a p0 / (2 E*)
    dn = np.pi * a * p0 * (1 - NU ** 2) / (2 * E)
    assert u[0, 0][inside].max() == pytest.approx(dn, rel=0.01)


@pytest.mark.parametrize("load", ["pressure", "shear_x", "shear_y"])
def test_fourier_field_equals_superposed_point_loads(load):
    d, y, x = _lateral_grid()
    trac = _hertz_pressure(np.hypot(x, y), 1.0, 10e3)
    zero = np.zeros_like(trac)
    p, qx, qy = {"pressure": (trac, zero, zero), "shear_x": (zero, trac, zero),
                 "shear_y": (zero, zero, trac)}[load]
    depths = [0.5, 1.2]
    u = traction_displacement(p, qx, qy, (d, d), depths, E, NU, pad=2)
    sel = np.nonzero(trac)
    w = d * d * 1e-6                                     # Pa·mm² → N
    scale = np.abs(u).max()
    for iy, ix in [(64, 64), (64, 84), (40, 90), (12, 20)]:
        for k, z in enumerate(depths):
            ux, uy, uz = point_load_displacement(x[iy, ix] - x[sel], y[iy, ix] - y[sel], z,
                                                 p[sel] * w, qx[sel] * w, qy[sel] * w, E, NU)
            expected = np.array([uz.sum(), uy.sum(), ux.sum()])
            assert np.abs(u[:, k, iy, ix] - expected).max() < 0.015 * scale


@pytest.mark.parametrize("forces", [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)])
def test_point_load_field_satisfies_navier_equilibrium(forces):
    # (1 − 2ν) ∇²u + ∇(∇·u) = 0 away from the load, by central differences
    h = 1e-2
    point = np.array([0.7, -0.4, 0.9])

    def u(p):
        return np.array(point_load_displacement(*p, *forces, E, NU))

    eye = np.eye(3) * h
    lap = sum(u(point + e) - 2 * u(point) + u(point - e) for e in eye) / h ** 2

    def div(p):
        return sum((u(p + eye[i])[i] - u(p - eye[i])[i]) / (2 * h) for i in range(3))

    grad_div = np.array([(div(point + e) - div(point - e)) / (2 * h) for e in eye])
    residual = (1 - 2 * NU) * lap + grad_div
    assert np.abs(residual).max() < 1e-3 * np.abs(lap).max()


def test_point_load_surface_values():
    # Boussinesq at the surface: uz = P (1 − ν) / (2π G r); Cerruti on the load line
    # (y = z = 0): ux = Q / (2π G r), the (1 − 2ν) terms cancel there
    G = E / (2 * (1 + NU)) * 1e-6
    r = 1.3
    _, _, uz = point_load_displacement(r, 0.0, 0.0, 0.2, 0.0, 0.0, E, NU)
    assert uz == pytest.approx(0.2 * (1 - NU) / (2 * np.pi * G * r))
    ux, _, _ = point_load_displacement(r, 0.0, 0.0, 0.0, 0.2, 0.0, E, NU)
    assert ux == pytest.approx(0.2 / (2 * np.pi * G * r))


def test_layer_factor_limits():
    assert layer_factor(50.0) == pytest.approx(1.0)
    x = 1e-2
    assert layer_factor(x) == pytest.approx(2 / 3 * x ** 3, rel=1e-3)


def test_sneddon_sphere_against_general_axisymmetric_solution():
    # Sneddon (1965) for an axisymmetric punch of profile f(r) = R − √(R² − r²):
    #   d = a ∫0^1 f'(a t) / √(1 − t²) dt,  F = 2E* a² ∫0^1 t² f'(a t) / √(1 − t²) dt
    R = 1.0
    for depth in (0.2, 0.8, 1.4):
        a = sneddon_contact_radius(depth, R)

        def fprime(r):
            return r / np.sqrt(R * R - r * r)

        d_num = a * quad(lambda t, a=a: fprime(a * t) / np.sqrt(1 - t * t), 0, 1)[0]
        f_num = 2 * E / (1 - NU ** 2) * a * a * quad(
            lambda t, a=a: t * t * fprime(a * t) / np.sqrt(1 - t * t), 0, 1)[0] * 1e-6
        assert d_num == pytest.approx(depth, rel=1e-6)
        assert sneddon_force(depth, R, E, NU) == pytest.approx(f_num, rel=1e-6)
    # shallow limit is Hertz; deep, Hertz over-predicts
    assert sneddon_force(0.01, R, E, NU) == pytest.approx(hertz_force(0.01, R, E, NU), rel=0.01)
    assert sneddon_force(1.0, R, E, NU) < hertz_force(1.0, R, E, NU)


def test_dimitriadis_and_coulomb_cap():
    assert dimitriadis_factor(1.0, 1.0, np.inf) == pytest.approx(1.0)
    chi = 0.25
    expected = 1 + 1.133 * chi + 1.283 * chi ** 2 + 0.769 * chi ** 3 + 0.0975 * chi ** 4
    assert dimitriadis_factor(1.0, 1.0, 4.0) == pytest.approx(expected)
    G = E / (2 * (1 + NU))
    force, shift, slipping = mindlin_tangential_force([0.01, 0.0], 0.8, 1.0, E, NU, 0.5)
    assert not slipping and force[0] == pytest.approx(8 * G / (2 - NU) * 0.8 * 0.01 * 1e-6)
    force, shift, slipping = mindlin_tangential_force([3.0, 4.0], 0.8, 0.1, E, NU, 0.5)
    assert slipping and np.hypot(*force) == pytest.approx(0.05)
    assert np.allclose(force / np.hypot(*force), [0.6, 0.8])
    c = sphere_contact(1.0, [0.1, 0.0], 1.0, E, NU, thickness_mm=4.0, friction=0.8)
    assert c.force[2] > 0 and np.hypot(*c.force[:2]) <= 0.8 * c.force[2] + 1e-12
