"""Eq. 1 (kinematics), Eq. 2 (dynamics), batching, RK4 and angle wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from auvform_env.dynamics import body_accel, kinematics, kinetic_energy, plant_rhs, rk4_step, wrap_angle
from auvform_env.params import VehicleParams

C = VehicleParams().coefficients()
finite = st.floats(-3.0, 3.0, allow_nan=False)


def random_states(rng, n):
    s = rng.uniform(-1.0, 1.0, (n, 6))
    s[:, :2] *= 20.0
    s[:, 2] *= math.pi
    s[:, 3:] *= [2.0, 1.0, 1.0]
    return s


def test_kinematics_is_eq1_rotation():
    rng = np.random.default_rng(0)
    phi, u, v, r = rng.uniform(-3, 3, (4, 100))
    xd, yd, pd = kinematics(phi, u, v, r)
    R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    np.testing.assert_allclose(np.stack([xd, yd]), np.einsum("ijn,jn->in", R, np.stack([u, v])), rtol=1e-14)
    np.testing.assert_array_equal(pd, r)
    # speed is frame-independent
    np.testing.assert_allclose(np.hypot(xd, yd), np.hypot(u, v), rtol=1e-14)


def test_body_accel_is_eq2_matrix_form():
    p = VehicleParams()
    rng = np.random.default_rng(1)
    for _ in range(20):
        nu = rng.uniform(-2, 2, 3)
        tau = rng.uniform(-500, 500, 3)
        u, v, r = nu
        expected = p.A @ nu + p.B @ [v * r, u * r, u * v] + p.D @ (nu * np.abs(nu)) + p.H @ tau
        got = np.array(body_accel(u, v, r, *tau, *p.coefficients()))
        np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(finite, finite, finite, st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3))
def test_power_balance(u, v, r, fu, fv, tr):
    """dE/dt = F . nu - drag power: inertial (Coriolis) terms do no work (Eq. 2 with Table I magnitudes)."""
    du, dv, dr = body_accel(u, v, r, fu, fv, tr, *C)
    m11, m22, m33, xu, yv, nr, xuu, yvv, nrr = C
    dE = m11 * u * du + m22 * v * dv + m33 * r * dr
    drag = xu * u * u + yv * v * v + nr * r * r + xuu * u * u * abs(u) + yvv * v * v * abs(v) + nrr * r * r * abs(r)
    expected = fu * u + fv * v + tr * r - drag
    assert math.isclose(dE, expected, rel_tol=1e-11, abs_tol=1e-9)


def test_plant_rhs_batch_equals_row_by_row():
    # equal up to the last-ulp differences numpy's SIMD sin/cos may show between array lengths
    rng = np.random.default_rng(2)
    B = 64
    states = random_states(rng, B)
    tau = rng.uniform(-300, 300, (B, 3))
    c = np.tile(C, (B, 1)) * rng.uniform(0.5, 2.0, (B, 9))  # a different vehicle per row
    batched = plant_rhs(states, tau, c, current=(0.2, -0.1))
    assert batched.shape == (B, 6)
    for b in range(B):
        single = plant_rhs(states[b], tau[b], c[b], current=(0.2, -0.1))
        assert single.shape == (6,)
        np.testing.assert_allclose(batched[b], single, rtol=1e-14, atol=1e-14)
    # shared coefficients broadcast over any batch shape
    s3 = states.reshape(4, 16, 6)
    out = plant_rhs(s3, tau.reshape(4, 16, 3), C)
    assert out.shape == (4, 16, 6)
    np.testing.assert_allclose(out.reshape(B, 6), plant_rhs(states, tau, C), rtol=1e-14, atol=1e-14)


def test_batched_rk4_step_equals_single_steps():
    rng = np.random.default_rng(3)
    B = 32
    states = random_states(rng, B)
    tau = rng.uniform(-300, 300, (B, 3))

    def f_batch(t, y):
        return plant_rhs(y, tau, C)

    stepped = rk4_step(f_batch, 0.0, states, 0.01)
    for b in range(B):
        one = rk4_step(lambda t, y, b=b: plant_rhs(y, tau[b], C), 0.0, states[b], 0.01)
        np.testing.assert_allclose(stepped[b], one, rtol=1e-14, atol=1e-15)


def test_current_only_enters_kinematics():
    s = np.array([1.0, 2.0, 0.3, 1.0, 0.2, 0.1])
    tau = np.array([10.0, 0.0, 1.0])
    d0 = plant_rhs(s, tau, C)
    d1 = plant_rhs(s, tau, C, current=(0.3, -0.4))
    np.testing.assert_allclose(d1 - d0, [0.3, -0.4, 0, 0, 0, 0], atol=1e-15)


def test_rk4_is_fourth_order_on_a_constant_velocity_turn():
    """Constant body velocity (u, 0, r): the exact Eq. 1 solution is a circle of radius u / r."""
    u, r = 1.2, 0.5

    def f(t, y):
        xd, yd, pd = kinematics(y[2], u, 0.0, r)
        return np.array([xd, yd, pd])

    def final_error(h):
        y = np.zeros(3)
        n = int(round(4.0 / h))
        for k in range(n):
            y = rk4_step(f, k * h, y, h)
        T = n * h
        exact = np.array([u / r * math.sin(r * T), u / r * (1 - math.cos(r * T)), r * T])
        return np.abs(y - exact).max()

    e1, e2 = final_error(0.2), final_error(0.1)
    assert e1 < 1e-5
    assert 12.0 < e1 / e2 < 20.0  # 2^4 = 16


def test_unforced_vehicle_loses_energy_monotonically():
    s = np.array([0.0, 0.0, 0.0, 1.5, -0.8, 0.6])
    energies = [kinetic_energy(s, C)]
    for k in range(2000):
        s = rk4_step(lambda t, y: plant_rhs(y, np.zeros(3), C), k * 0.01, s, 0.01)
        energies.append(kinetic_energy(s, C))
    energies = np.array(energies)
    assert np.all(np.diff(energies) < 0)
    assert energies[-1] < 1e-3 * energies[0]


def test_constant_surge_force_reaches_drag_balance_speed():
    """F_u = X_u u + X_uu u^2 at the terminal speed."""
    F = 300.0
    xu, xuu = 70.0, 100.0
    u_star = (-xu + math.sqrt(xu * xu + 4 * xuu * F)) / (2 * xuu)
    s = np.zeros(6)
    for k in range(3000):
        s = rk4_step(lambda t, y: plant_rhs(y, np.array([F, 0.0, 0.0]), C), k * 0.01, s, 0.01)
    assert s[3] == pytest.approx(u_star, rel=1e-9)
    assert abs(s[4]) < 1e-15 and abs(s[5]) < 1e-15 and abs(s[1]) < 1e-12


def test_kinetic_energy_formula():
    s = np.array([[0, 0, 0, 1.0, 2.0, 3.0], [5, 5, 5, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(kinetic_energy(s, C), [0.5 * (215 + 265 * 4 + 80 * 9), 0.0])


@settings(max_examples=300, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_range_and_congruence(a):
    w = float(wrap_angle(a))
    assert -math.pi < w <= math.pi
    k = (a - w) / (2 * math.pi)
    assert abs(k - round(k)) < 1e-9
    assert float(wrap_angle(w)) == pytest.approx(w, abs=1e-12)


def test_wrap_angle_edges():
    np.testing.assert_allclose(wrap_angle(np.array([math.pi, -math.pi, 3 * math.pi, 0.0])), [math.pi] * 3 + [0.0])
    np.testing.assert_allclose(wrap_angle(-math.pi / 2 - 4 * math.pi), -math.pi / 2)
