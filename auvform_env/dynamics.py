"""Eq. 1 (kinematics) and Eq. 2 (dynamics) of the horizontal-plane AUV, and RK4.

Every function is pure and written on scalar components, so it broadcasts over numpy arrays
of any batch shape and is also compiled into the integration kernels (see ``_jit``).
State of one vehicle: pose eta = (x, y, phi) in the earth frame (m, m, rad) and body
velocities nu = (u, v, r) (surge m/s, sway m/s, yaw rate rad/s); input tau = (F_u, F_v, tau_r)
(N, N, N m). ``c`` is the 9-vector of ``VehicleParams.coefficients()``.
"""

from __future__ import annotations

import numpy as np

from ._jit import inlined, jitable

BLOWUP = 1e6  # |state| beyond this (m, rad, m/s) counts as numerical blow-up


@inlined
def kinematics(phi, u, v, r):
    """Eq. 1: earth-frame pose rates (x_dot, y_dot, phi_dot) from body velocities."""
    c = np.cos(phi)
    s = np.sin(phi)
    return u * c - v * s, u * s + v * c, r


@inlined
def body_accel(u, v, r, fu, fv, tr, m11, m22, m33, xu, yv, nr, xuu, yvv, nrr):
    """Eq. 2: nu_dot = A nu + B (vr, ur, uv) + D (u|u|, v|v|, r|r|) + H tau.

    With Table I read as magnitudes (ERRATA row 2): A = -diag(X_u, Y_v, N_r)/M,
    B = diag(m22/m11, -m11/m22, (m11-m22)/m33), D = -diag(X_u|u|, Y_v|v|, N_r|r|)/M,
    H = M^-1. B conserves the kinetic energy (m11 u^2 + m22 v^2 + m33 r^2)/2; A, D dissipate it.
    """
    # times the reciprocal rather than a division: compiled, 1/m is then computed once per vehicle and
    # stage set instead of in every evaluation (divisions bound the env's throughput otherwise)
    du = (-xu * u + m22 * v * r - xuu * u * np.abs(u) + fu) * (1.0 / m11)
    dv = (-yv * v - m11 * u * r - yvv * v * np.abs(v) + fv) * (1.0 / m22)
    dr = (-nr * r + (m11 - m22) * u * v - nrr * r * np.abs(r) + tr) * (1.0 / m33)
    return du, dv, dr


@jitable
def twist_arc(u, v, r, tau):
    """Displacement (dx, dy) and rotation dth of a body moving with the constant body twist (u, v, r) for tau.

    (dx, dy) is in the body frame at the start: the integral of R(r s) (u, v) over s in [0, tau],
    dx = u A - v B, dy = u B + v A, A = tau sinc(r tau), B = tau sin(r tau / 2) sinc(r tau / 2) (sinc x =
    sin x / x: exact, with no branch at r = 0). dth = r tau.
    Used by the leader estimator (:mod:`baselines.estimators`) and by the CBF filter's dead-reckoned leader
    (:mod:`auvform_env.safety`); element-wise on arrays from Python, scalar in compiled kernels.
    """
    th = r * tau
    A = tau * np.sinc(th / np.pi)  # numpy's sinc is sin(pi x) / (pi x)
    B = tau * np.sin(0.5 * th) * np.sinc(th / (2.0 * np.pi))
    return u * A - v * B, u * B + v * A, th


def wrap_angle(a):
    """Wrap to (-pi, pi]: a + 2 pi floor((pi - a) / (2 pi)) = pi - mod(pi - a, 2 pi) (floor is cheaper)."""
    return a + 2.0 * np.pi * np.floor((np.pi - a) / (2.0 * np.pi))


jit_wrap_angle = inlined(wrap_angle)


def plant_rhs(state, tau, c, current=(0.0, 0.0)):
    """Eq. 1-2 on batched arrays: state (..., 6) = (x, y, phi, u, v, r), tau (..., 3), c (..., 9).

    ``current`` is a steady, irrotational earth-frame water velocity (m/s); the body velocities
    are relative to the water, so the current only adds to Eq. 1 (Fossen 2011, Sec. 10.3).
    """
    x, y, phi, u, v, r = np.moveaxis(np.asarray(state, float), -1, 0)
    c = np.moveaxis(np.broadcast_to(c, np.shape(state)[:-1] + (9,)), -1, 0)
    tau = np.moveaxis(np.asarray(tau, float), -1, 0)
    xd, yd, pd = kinematics(phi, u, v, r)
    du, dv, dr = body_accel(u, v, r, tau[0], tau[1], tau[2], *c)
    return np.stack([xd + current[0], yd + current[1], pd, du, dv, dr], axis=-1)


@jitable
def rk4_point(out, y, w, k):
    """out = y + w k: the state at which an RK4 stage is evaluated (compiled drivers)."""
    for i in range(y.shape[0]):
        out[i] = y[i] + w * k[i]


@jitable
def rk4_update(y, k1, k2, k3, k4, h, bound):
    """y += h/6 (k1 + 2 k2 + 2 k3 + k4) in place; False if a component leaves |y| < bound (or is NaN)."""
    ok = True
    for i in range(y.shape[0]):
        y[i] += (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        if not (abs(y[i]) < bound):
            ok = False
    return ok


@inlined
def rk4_stage(s, k, w):
    """s + w k for 6-tuples (the point at which an RK4 stage is evaluated; compiled per-vehicle drivers)."""
    return (s[0] + w * k[0], s[1] + w * k[1], s[2] + w * k[2], s[3] + w * k[3], s[4] + w * k[4], s[5] + w * k[5])


@inlined
def rk4_combine(s, k1, k2, k3, k4, h):
    """s + h/6 (k1 + 2 k2 + 2 k3 + k4) for 6-tuples (the classic RK4 update)."""
    w = h / 6.0
    return (
        s[0] + w * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]), s[1] + w * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
        s[2] + w * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]), s[3] + w * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
        s[4] + w * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]), s[5] + w * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5]),
    )  # fmt: skip


@inlined
def bounded(s, bound):
    """Every component of the 6-tuple finite and below ``bound`` in magnitude."""
    # & rather than "and": no short-circuit branches (numba's inliner mishandles their names)
    return (abs(s[0]) < bound) & (abs(s[1]) < bound) & (abs(s[2]) < bound) & (abs(s[3]) < bound) & (
        abs(s[4]) < bound) & (abs(s[5]) < bound)  # fmt: skip


def rk4_step(f, t, y, dt):
    """Classic fixed-step RK4 for y' = f(t, y); y may have any shape."""
    k1 = f(t, y)
    k2 = f(t + 0.5 * dt, y + 0.5 * dt * k1)
    k3 = f(t + 0.5 * dt, y + 0.5 * dt * k2)
    k4 = f(t + dt, y + dt * k3)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def kinetic_energy(state, c):
    """(m11 u^2 + m22 v^2 + m33 r^2)/2 (J) for state (..., 6)."""
    state = np.asarray(state)
    c = np.asarray(c)
    return 0.5 * np.sum(c[..., :3] * state[..., 3:6] ** 2, axis=-1)
