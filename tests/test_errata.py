"""One test (or a small group) per row of ../shared/paper/ERRATA.md.

Where the printed form is wrong, the test evaluates the printed form too and shows it fails the
same check the corrected form passes. Derivatives "along the motion" are central finite
differences: every vehicle is moved for +-DT with its body velocities through Eq. 1 (one RK4 step,
error O(DT^5)) and the reference path advances with time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from auvform_env.control import (
    RMAPS,
    leader_kinematic_law,
    leader_lyapunov,
    tracking_error,
    tracking_error_rate,
    velocity_loop,
)
from auvform_env.dynamics import body_accel, kinematics, rk4_step, wrap_angle
from auvform_env.formation import (
    desired_pose,
    formation_error,
    formation_error_rate,
    formation_lyapunov,
    leader_feedforward,
    leader_feedforward_rate,
    measured_slot,
    slot,
)
from auvform_env.params import Gains, VehicleParams
from auvform_env.references import get_path, three_corner
from auvform_env.scenarios import SCENARIOS, get_scenario
from baselines.lyapunov import LAW_PAPER, LAW_THREE_INPUT, follower_law, follower_law_rate

DT = 1e-5  # s; vehicles turn at up to ~1000 rad/s under the laws at random states
N = 400
P = VehicleParams()
COEF = P.coefficients()
G = Gains()
K1, K2, K3 = G.k
G1, G2, G3 = G.gamma
A_ = G.a


# ----------------------------------------------------------------------------- helpers


def moved(pose, vel, s, acc=None):
    """Pose (3, ...) after time s at body velocity vel + acc*tau (Eq. 1), one RK4 step."""
    vel = np.asarray(vel, float)
    acc = np.zeros_like(vel) if acc is None else np.asarray(acc, float)

    def f(tau, q):
        v = vel + acc * tau
        return np.array(kinematics(q[2], v[0], v[1], v[2]))

    return rk4_step(f, 0.0, np.asarray(pose, float), s)


def central(g):
    """Derivative of g(s) at s = 0: central differences at DT and DT/2, Richardson-extrapolated (O(DT^4))."""

    def d(h):
        return (np.asarray(g(h)) - np.asarray(g(-h))) / (2 * h)

    return (4 * d(DT / 2) - d(DT)) / 3


def wrapped_central(g):
    """As :func:`central` for an angle: differences are wrapped to (-pi, pi]."""

    def d(h):
        return np.angle(np.exp(1j * (np.asarray(g(h)) - np.asarray(g(-h))))) / (2 * h)

    return (4 * d(DT / 2) - d(DT)) / 3


def random_pair(rng, n=N):
    """Random leader / follower poses and body velocities, follower 0.5-5 m from the leader."""
    leader = np.stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(-math.pi, math.pi, n)])
    rho = rng.uniform(0.5, 5.0, n)
    bearing = rng.uniform(-math.pi, math.pi, n)
    phii = rng.uniform(-math.pi, math.pi, n)
    cx = leader[0] + rho * np.cos(bearing + leader[2])
    cy = leader[1] + rho * np.sin(bearing + leader[2])
    foll = np.stack([cx - A_ * np.cos(phii), cy - A_ * np.sin(phii), phii])
    vl = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])
    vf = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])
    return leader, foll, vl, vf, rho, bearing


def kinetic_power(nu, nudot, mass):
    return np.sum(mass[:, None] * nu * nudot, axis=0)


# ----------------------------------------------------------------------------- Eq. 2 + Table I


def test_eq2_coriolis_term_conserves_kinetic_energy():
    rng = np.random.default_rng(0)
    nu = rng.uniform(-3, 3, (3, 1000))
    no_drag = np.r_[COEF[:3], np.zeros(6)]
    acc = np.array(body_accel(*nu, 0.0, 0.0, 0.0, *no_drag))
    power = kinetic_power(nu, acc, P.mass)
    scale = np.sum(P.mass[:, None] * np.abs(nu) * np.abs(acc), axis=0)
    assert np.all(np.abs(power) <= 1e-13 * scale)
    assert np.all(scale > 0)  # the B term is active, it just does no work


def test_eq2_table_I_magnitudes_dissipate():
    rng = np.random.default_rng(1)
    nu = rng.uniform(-3, 3, (3, 1000))
    acc = np.array(body_accel(*nu, 0.0, 0.0, 0.0, *COEF))
    assert np.all(kinetic_power(nu, acc, P.mass) < 0)


def test_eq2_fossen_signed_values_in_printed_formulas_inject_energy():
    """Printed A, D with X_u = -70 etc. (Fossen's sign convention for damping) make drag a power source."""
    m, Iz = P.m, P.I_z
    Xud, Yvd, Nrd = P.X_udot, P.Y_vdot, P.N_rdot

    def printed(Xu, Yv, Nr, Xuu, Yvv, Nrr):
        A = np.array([Xu / (Xud - m), Yv / (Yvd - m), Nr / (Nrd - Iz)])
        B = np.array([(m - Yvd) / (m - Xud), (Xud - m) / (m - Yvd), (Yvd - Xud) / (Iz - Nrd)])
        D = np.array([Xuu / (Xud - m), Yvv / (Yvd - m), Nrr / (Nrd - Iz)])
        return A, B, D

    rng = np.random.default_rng(2)
    nu = rng.uniform(-3, 3, (3, 1000))
    u, v, r = nu
    for sign, expect_positive in ((+1, False), (-1, True)):
        A, B, D = printed(*(sign * np.array([70.0, 100.0, 50.0, 100.0, 200.0, 100.0])))
        acc = A[:, None] * nu + B[:, None] * np.stack([v * r, u * r, u * v]) + D[:, None] * nu * np.abs(nu)
        power = kinetic_power(nu, acc, P.mass)
        assert np.all(power > 0) if expect_positive else np.all(power < 0)
        if sign == +1:  # the magnitude reading is exactly the implemented plant
            np.testing.assert_allclose(acc, np.array(body_accel(*nu, 0.0, 0.0, 0.0, *COEF)), rtol=1e-12, atol=1e-14)


# ----------------------------------------------------------------------------- Eq. 7


def leader_motion(rng, n=N, path=None):
    path = path or three_corner()
    t0 = rng.uniform(0, 60, n)
    ref = path.reference(t0)
    pose = np.stack([ref[:, 0] + rng.uniform(-2, 2, n), ref[:, 1] + rng.uniform(-2, 2, n), ref[:, 2]])
    pose[2] += rng.uniform(-1.3, 1.3, n)
    vel = np.stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)])
    return path, t0, pose, vel


def test_eq7_error_dynamics_match_finite_differences_with_tangent_heading():
    rng = np.random.default_rng(3)
    path, t0, pose, vel = leader_motion(rng)

    def e(s, offset=0.0):
        q = moved(pose, vel, s)
        ref = path.reference(t0 + s).T
        return np.array(tracking_error(q[0], q[1], q[2], ref[0], ref[1], ref[2] + offset))

    ref = path.reference(t0).T
    e0 = e(0.0)
    fd = central(e)
    fd[2] = wrapped_central(lambda s: e(s)[2])
    rate = np.array(tracking_error_rate(*e0, *vel, ref[3], ref[4]))
    np.testing.assert_allclose(rate, fd, atol=1e-7)


def test_eq7_needs_minus_v_d_when_heading_is_not_the_tangent():
    """With phi_d = tangent + 0.3 the reference has sway v_d = -u sin 0.3 and row 2 gains -v_d."""
    rng = np.random.default_rng(4)
    path, t0, pose, vel = leader_motion(rng)
    off = 0.3

    def e(s):
        q = moved(pose, vel, s)
        ref = path.reference(t0 + s).T
        return np.array(tracking_error(q[0], q[1], q[2], ref[0], ref[1], ref[2] + off))

    ref = path.reference(t0).T
    e0 = e(0.0)
    fd = central(e)
    u_d, v_d = ref[3] * math.cos(off), -ref[3] * math.sin(off)
    printed = np.array(tracking_error_rate(*e0, *vel, u_d, ref[4]))
    np.testing.assert_allclose(printed[0], fd[0], atol=1e-7)  # row 1 holds
    assert np.max(np.abs(printed[1] - fd[1])) > 0.2  # row 2 as printed does not
    np.testing.assert_allclose(printed[1] - v_d, fd[1], atol=1e-7)  # ... it gains -v_d


# ----------------------------------------------------------------------------- Eqs. 8-10, 14 (leader)


def omegas(e1, e2, e3, u_d, k=(K1, K2, K3), omega2_sign=-1.0):
    """Eq. 9; omega2_sign = +1 is the printed Omega2, -1 the corrected one."""
    k1, k2, k3 = k
    z3 = np.tan(e3)
    o1 = -np.abs(u_d) * (k1 * e1 + k2 * e2 * z3)
    o2 = -np.abs(u_d) * (k2 * e2 + omega2_sign * k1 * e1 * z3)
    o3 = -(k2 / k3) * e2 * u_d - np.abs(u_d) * z3
    return o1, o2, o3


def test_eq9_implemented_v_c_uses_corrected_omega2():
    rng = np.random.default_rng(5)
    e1, e2 = rng.uniform(-2, 2, (2, 200))
    e3 = rng.uniform(-1.3, 1.3, 200)
    u_d, r_d = rng.uniform(0.9, 1.6, 200), rng.uniform(-0.4, 0.4, 200)
    z = np.zeros(200)
    for rmap in RMAPS.values():
        uc, vc, rc, *_ = leader_kinematic_law(e1, e2, e3, z, z, z, u_d, r_d, z, z, K1, K2, K3, rmap)
        o1, o2, o3 = omegas(e1, e2, e3, u_d)
        np.testing.assert_allclose(uc * np.cos(e3), o1 + u_d, rtol=1e-12, atol=1e-12)  # Eq. 10 row 1
        np.testing.assert_allclose(vc * np.cos(e3), o2, rtol=1e-12, atol=1e-12)  # Eq. 10 row 2
        _, printed_o2, _ = omegas(e1, e2, e3, u_d, omega2_sign=+1.0)
        assert np.max(np.abs(vc * np.cos(e3) - printed_o2)) > 1.0


def kinematic_leader_U1(e0, omega2_sign, rmap, duration=3.0, h=1e-3, k=(K1, K2, K3)):
    """Integrate Eq. 7 with the commanded velocities applied directly (V = V_c), three-corner path.

    Stops when |e3| > 1.5 (the transformation z3 = tan e3 is about to break down).
    """
    path = three_corner()
    k1, k2, k3 = k

    def rhs(t, e):
        ref = path.reference(t)
        u_d, r_d = ref[3], ref[4]
        o1, o2, o3 = omegas(e[0], e[1], e[2], u_d, k, omega2_sign)
        c3 = np.cos(e[2])
        u, v = (o1 + u_d) / c3, o2 / c3
        r = r_d + o3 * c3 * c3 if rmap == "exact" else r_d + o3
        return np.array(tracking_error_rate(e[0], e[1], e[2], u, v, r, u_d, r_d))

    e = np.array(e0, float)
    U = [leader_lyapunov(*e, k)]
    t = 0.0
    while t < duration - 1e-12 and np.all(np.abs(e[2]) < 1.5):
        e = rk4_step(rhs, t, e, h)
        t += h
        U.append(leader_lyapunov(*e, k))
    return np.array(U), e, t


def test_eq9_printed_omega2_lets_U1_grow_and_e3_reach_pi_over_2():
    U, e, t = kinematic_leader_U1((1.0, 0.0, 1.2), omega2_sign=+1.0, rmap="exact")
    assert np.max(np.diff(U)) > 0  # U1 increases ...
    assert U.max() > 10 * U[0]
    assert abs(e[2]) >= 1.5 and t < 0.5  # ... and e3 runs to pi/2 within a fraction of a second


@pytest.mark.parametrize("rmap", ["exact", "printed"])
def test_eq9_corrected_omega2_keeps_U1_non_increasing(rmap):
    U, e, t = kinematic_leader_U1((1.0, 0.0, 1.2), omega2_sign=-1.0, rmap=rmap)
    assert t == pytest.approx(3.0)
    assert np.all(np.diff(U) <= 1e-12 * U[0])
    assert U[-1] < 1e-3 * U[0]  # the slowest mode, z3, decays like exp(-2 |u_d| t)


def leader_state_for_law(rng, n=N):
    path, t0, pose, _ = leader_motion(rng, n)
    ref = path.reference(t0).T
    e = np.array(tracking_error(pose[0], pose[1], pose[2], ref[0], ref[1], ref[2]))
    return path, t0, pose, ref, e


def command(ref, e, rmap, k=(K1, K2, K3)):
    z = np.zeros_like(e[0])
    return np.array(leader_kinematic_law(*e, z, z, z, ref[3], ref[4], z, z, *k, RMAPS[rmap])[:3])


def U1_rate_along_commanded_motion(rng, rmap, k=(K1, K2, K3)):
    """FD of U1 while the leader moves with V = V_c; returns (fd, e, ref)."""
    path, t0, pose, ref, e = leader_state_for_law(rng)
    vel = command(ref, e, rmap, k)

    def U(s):
        q = moved(pose, vel, s)
        r = path.reference(t0 + s).T
        return leader_lyapunov(*tracking_error(q[0], q[1], q[2], r[0], r[1], r[2]), k)

    return central(U), e, ref, (path, t0, pose, vel)


@pytest.mark.parametrize("rmap", ["exact", "printed"])
def test_eq10_exact_r_map_makes_dz3_dt_equal_omega3(rmap):
    rng = np.random.default_rng(6)
    path, t0, pose, ref, e = leader_state_for_law(rng)
    vel = command(ref, e, rmap)

    def z3(s):
        q = moved(pose, vel, s)
        r = path.reference(t0 + s).T
        return np.tan(tracking_error(q[0], q[1], q[2], r[0], r[1], r[2])[2])

    fd = central(z3)
    _, _, o3 = omegas(*e, ref[3])
    if rmap == "exact":
        np.testing.assert_allclose(fd, o3, rtol=1e-6, atol=1e-6)
    else:  # printed r = r_d + Omega3 gives dz3/dt = Omega3 / cos^2 e3
        np.testing.assert_allclose(fd, o3 / np.cos(e[2]) ** 2, rtol=1e-6, atol=1e-6)
        assert np.max(np.abs(fd - o3)) > 1.0


def test_eq14_corrected_U1_dot_equals_numerical_derivative():
    """k1 = k2 = k, corrected Omega2, exact r map: U1' = -|u_d| [k^2 (z1^2 + z2^2)(1 + z3^2) + k3 z3^2]."""
    rng = np.random.default_rng(7)
    fd, e, ref, _ = U1_rate_along_commanded_motion(rng, "exact")
    z1, z2, z3 = e[0], e[1], np.tan(e[2])
    formula = -np.abs(ref[3]) * (K1**2 * (z1**2 + z2**2) * (1 + z3**2) + K3 * z3**2)
    np.testing.assert_allclose(fd, formula, rtol=1e-6, atol=1e-6)
    assert np.all(fd < 0)


def test_eq14_printed_form_needs_k1_equal_k2():
    """With k1 != k2 the two squares of Eq. 14 miss the (k1 - k2) z1 z2 r_d term of Eq. 13."""
    rng = np.random.default_rng(8)
    k = (4.0, 10.0, 60.0)
    fd, e, ref, _ = U1_rate_along_commanded_motion(rng, "exact", k)
    z1, z2, z3 = e[0], e[1], np.tan(e[2])
    ad = np.abs(ref[3])
    printed14 = -ad * (k[0] * z1 + k[1] * z2 * z3) ** 2 - ad * (k[1] * z2 - k[0] * z1 * z3) ** 2 - k[2] * ad * z3**2
    assert np.max(np.abs(fd - printed14)) > 0.1
    np.testing.assert_allclose(fd, printed14 + (k[0] - k[1]) * z1 * z2 * ref[4], rtol=1e-6, atol=1e-6)


def test_eq10_robust_r_map_adds_minus_k3_ud_z3_pow4():
    rng = np.random.default_rng(9)
    fd, e, ref, _ = U1_rate_along_commanded_motion(rng, "robust")
    z1, z2, z3 = e[0], e[1], np.tan(e[2])
    ad = np.abs(ref[3])
    formula = -ad * (K1**2 * (z1**2 + z2**2) * (1 + z3**2) + K3 * z3**2) - K3 * ad * z3**4
    np.testing.assert_allclose(fd, formula, rtol=1e-6, atol=1e-6)


def test_eq10_printed_r_map_still_negative_definite_for_k1_eq_k2_and_k3_ge_quarter():
    rng = np.random.default_rng(10)
    fd, e, ref, _ = U1_rate_along_commanded_motion(rng, "printed")
    z1, z2, z3 = e[0], e[1], np.tan(e[2])
    ad = np.abs(ref[3])
    derived = -ad * (K1**2 * (z1**2 + z2**2) + K3 * z3**2) * (1 + z3**2) - K2 * ref[3] * z2 * z3**3
    np.testing.assert_allclose(fd, derived, rtol=1e-6, atol=1e-6)
    assert np.all(fd < 0)


# ----------------------------------------------------------------------------- Eq. 16


def test_eq16_velocity_loop_gives_eps_dot_equal_minus_K_eps():
    rng = np.random.default_rng(11)
    nu = rng.uniform(-2, 2, (3, 500))
    vc, dvc = rng.uniform(-2, 2, (2, 3, 500))
    F = velocity_loop(*nu, *vc, *dvc, *G.K, *COEF)
    acc = np.array(body_accel(*nu, *F, *COEF))
    np.testing.assert_allclose(acc - dvc, -np.array(G.K)[:, None] * (nu - vc), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("rmap", sorted(RMAPS))
def test_eq16_leader_command_derivative_is_exact(rmap):
    """V_c' returned by leader_kinematic_law equals the FD of V_c along the motion (any velocities)."""
    rng = np.random.default_rng(12)
    path, t0, pose, vel = leader_motion(rng)

    def cmd(s):
        q = moved(pose, vel, s)
        ref = path.reference(t0 + s).T
        e = np.array(tracking_error(q[0], q[1], q[2], ref[0], ref[1], ref[2]))
        return command(ref, e, rmap)

    ref = path.reference(t0).T
    e = np.array(tracking_error(pose[0], pose[1], pose[2], ref[0], ref[1], ref[2]))
    de = tracking_error_rate(*e, *vel, ref[3], ref[4])
    out = leader_kinematic_law(*e, *de, ref[3], ref[4], ref[5], ref[6], K1, K2, K3, RMAPS[rmap])
    fd = central(cmd)
    scale = 1 + np.abs(fd)
    assert np.max(np.abs(np.array(out[3:]) - fd) / scale) < 1e-6


@pytest.mark.parametrize("law", [LAW_PAPER, LAW_THREE_INPUT])
def test_eq16_follower_command_derivative_is_exact(law):
    """follower_law_rate (with leader_feedforward_rate, time-varying slot) equals the FD of the command."""
    rng = np.random.default_rng(13)
    leader, foll, vl, vf, _, _ = random_pair(rng)
    al = rng.uniform(-1, 1, (3, N))  # leader accelerations
    rho_d, phibar, kappa, omega_s = 2.5, 0.7, 1.0, 0.05
    t0 = 3.0
    phiref0 = foll[2] + rng.uniform(-2.5, 2.5, N)  # e_phi kept away from the +-pi wrap

    def state(s):
        q = moved(leader, vl, s, al)
        qi = moved(foll, vf, s)
        v = vl + al * s
        phi_d, dphi_d = slot(phibar, kappa, omega_s, t0 + s, q[2], v[2])
        return q, qi, v, phi_d, dphi_d

    # the internal heading reference of the paper law moves at its Eq. 28 rate
    q, qi, v, phi_d, dphi_d = state(0.0)
    psi = q[2] - qi[2]
    l1, l2 = leader_feedforward(psi, phi_d + psi, v[0], v[1], v[2] + dphi_d, rho_d)
    e0 = formation_error(q[0], q[1], q[2], qi[0], qi[1], qi[2], phiref0, rho_d, phi_d, A_)
    paper_ref_rate = follower_law(LAW_PAPER, *e0, l1, l2, v[2], G1, G2, G3, A_)[3]

    def cmd(s, rate=False):
        q, qi, v, phi_d, dphi_d = state(s)
        om = v[2] + dphi_d
        psi = q[2] - qi[2]
        beta = phi_d + psi
        l1, l2 = leader_feedforward(psi, beta, v[0], v[1], om, rho_d)
        if law == LAW_PAPER:
            phiref = phiref0 + s * paper_ref_rate
        else:
            phiref = q[2]
        e = formation_error(q[0], q[1], q[2], qi[0], qi[1], qi[2], phiref, rho_d, phi_d, A_)
        out = follower_law(law, *e, l1, l2, v[2], G1, G2, G3, A_)
        if not rate:
            return np.array(out[:3])
        de = formation_error_rate(*e[:2], l1, l2, *vf, out[3], A_)
        dom = al[2] - kappa * al[2]
        dl1, dl2 = leader_feedforward_rate(psi, beta, v[0], v[1], om, *al[:2], dom, v[2] - vf[2], om - vf[2], rho_d)
        return np.array(follower_law_rate(law, *e, *de, l1, l2, dl1, dl2, v[2], al[2], G1, G2, G3, A_))

    fd = central(cmd)
    exact = cmd(0.0, rate=True)
    scale = 1 + np.abs(fd)
    assert np.max(np.abs(exact - fd) / scale) < 1e-6


# ----------------------------------------------------------------------------- Eqs. 21, 22 (measurement)


def test_eq21_atan2_recovers_the_bearing_in_every_quadrant():
    rng = np.random.default_rng(14)
    leader, foll, _, _, rho, bearing = random_pair(rng, 2000)
    got_rho, got_bearing = measured_slot(*leader, *foll, A_)
    np.testing.assert_allclose(got_rho, rho, rtol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got_bearing - bearing))), 0.0, atol=1e-10)
    # printed tan^-1(rho_iy / rho_ix) - phi + pi: off by exactly pi whenever rho_ix < 0
    rx = leader[0] - foll[0] - A_ * np.cos(foll[2])
    ry = leader[1] - foll[1] - A_ * np.sin(foll[2])
    printed = np.arctan(ry / rx) - leader[2] + math.pi
    miss = np.abs(np.angle(np.exp(1j * (printed - bearing))))
    assert np.all((miss < 1e-9) == (rx > 0))
    np.testing.assert_allclose(miss[rx < 0], math.pi, atol=1e-9)
    assert 0.3 < np.mean(rx < 0) < 0.7


def test_eq22_corrected_sign_matches_finite_differences():
    rng = np.random.default_rng(15)
    leader, foll, vl, vf, _, _ = random_pair(rng)

    def meas(s):
        return np.array(measured_slot(*moved(leader, vl, s), *moved(foll, vf, s), A_))

    rho, ph = meas(0.0)
    d_rho = central(lambda s: meas(s)[0])
    d_ph = wrapped_central(lambda s: meas(s)[1])
    u, v, r = vl
    ui, vi, ri = vf
    alpha = ph + leader[2] - foll[2]
    rho_dot = -u * np.cos(ph) - v * np.sin(ph) + ui * np.cos(alpha) + vi * np.sin(alpha) + A_ * ri * np.sin(alpha)
    np.testing.assert_allclose(rho_dot, d_rho, atol=1e-7)

    def phi_dot(vi_sign):
        lateral = vi_sign * vi * np.cos(alpha) + A_ * ri * np.cos(alpha)
        return (u * np.sin(ph) - v * np.cos(ph) - ui * np.sin(alpha) + lateral) / rho - r

    np.testing.assert_allclose(phi_dot(+1.0), d_ph, atol=1e-6)  # corrected: + v_i cos(alpha_i)
    printed_err = np.abs(phi_dot(-1.0) - d_ph)  # printed: - v_i cos(alpha_i)
    np.testing.assert_allclose(printed_err, np.abs(2 * vi * np.cos(alpha) / rho), atol=1e-6)
    assert printed_err.max() > 0.5


# ----------------------------------------------------------------------------- Eqs. 23-26 (formation error)


def test_eq24_printed_form_vanishes_for_wrong_distance_corrected_does_not():
    """Follower on the desired bearing (phi_i = phi_i^d) but at rho_i != rho_d."""
    rng = np.random.default_rng(16)
    n = 300
    x, y, phi = rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), rng.uniform(-math.pi, math.pi, n)
    phi_d = rng.uniform(-math.pi, math.pi, n)
    rho_d = rng.uniform(1, 4, n)
    rho_i = rho_d + rng.choice([-1, 1], n) * rng.uniform(0.2, 0.9, n)
    phii = rng.uniform(-math.pi, math.pi, n)
    cx, cy = x + rho_i * np.cos(phi_d + phi), y + rho_i * np.sin(phi_d + phi)
    xi, yi = cx - A_ * np.cos(phii), cy - A_ * np.sin(phii)
    rho_m, bearing = measured_slot(x, y, phi, xi, yi, phii, A_)
    np.testing.assert_allclose(np.angle(np.exp(1j * (bearing - phi_d))), 0.0, atol=1e-10)
    psi = phi - phii
    alpha = bearing + psi
    printed = np.stack(
        [rho_d * np.cos(phi_d + psi) - rho_d * np.cos(alpha), rho_d * np.sin(phi_d + psi) - rho_d * np.sin(alpha)]
    )
    np.testing.assert_allclose(printed, 0.0, atol=1e-10)  # blind to the distance error
    ex, ey, _ = formation_error(x, y, phi, xi, yi, phii, phi, rho_d, phi_d, A_)
    np.testing.assert_allclose(np.hypot(ex, ey), np.abs(rho_d - rho_i), rtol=1e-10)
    corrected = np.stack(
        [rho_d * np.cos(phi_d + psi) - rho_m * np.cos(alpha), rho_d * np.sin(phi_d + psi) - rho_m * np.sin(alpha)]
    )
    np.testing.assert_allclose(np.stack([ex, ey]), corrected, atol=1e-10)


def test_eq23_formation_error_is_rotated_slot_offset_with_eq19_desired_pose():
    rng = np.random.default_rng(17)
    leader, foll, _, _, _, _ = random_pair(rng)
    rho_d, phi_d = rng.uniform(1, 4, N), rng.uniform(-math.pi, math.pi, N)
    phiref = rng.uniform(-math.pi, math.pi, N)
    e = formation_error(*leader, *foll, phiref, rho_d, phi_d, A_)
    xd, yd = desired_pose(leader[0], leader[1], leader[2], foll[2], rho_d, phi_d, A_)
    c, s = np.cos(foll[2]), np.sin(foll[2])
    dx, dy = xd - foll[0], yd - foll[1]
    np.testing.assert_allclose(e[0], c * dx + s * dy, atol=1e-12)
    np.testing.assert_allclose(e[1], -s * dx + c * dy, atol=1e-12)
    np.testing.assert_allclose(e[2], wrap_angle(phiref - foll[2]), atol=1e-12)


def formation_fd(rng, kappa=0.0, omega_s=0.0):
    """Random motion with phi_ref = leader heading; returns e, FD of e, the pieces of Eq. 26."""
    leader, foll, vl, vf, _, _ = random_pair(rng)
    rho_d, phibar, t0 = 2.0, 1.1, 4.0

    def err(s):
        q, qi = moved(leader, vl, s), moved(foll, vf, s)
        phi_d, _ = slot(phibar, kappa, omega_s, t0 + s, q[2], vl[2])
        return np.array(formation_error(*q, *qi, q[2], rho_d, phi_d, A_))

    e = err(0.0)
    fd = central(err)
    fd[2] = wrapped_central(lambda s: err(s)[2])
    phi_d, dphi_d = slot(phibar, kappa, omega_s, t0, leader[2], vl[2])
    psi = leader[2] - foll[2]
    beta = phi_d + psi
    return e, fd, vl, vf, psi, beta, rho_d, dphi_d, leader, foll


def test_eq25_product_rule_not_twice_the_same_term():
    """de/dt = dT/dt (xi^d - xi) + T (xi^d' - xi'); the printed T (xi^d' - xi') + T (xi^d' - xi') is off."""
    rng = np.random.default_rng(24)
    leader, foll, vl, vf, _, _ = random_pair(rng)
    rho_d, phi_d = 2.0, 1.1

    def diff(s):  # xi^d - xi in the earth frame (Eqs. 19, 23), heading row phi - phi_i
        q, qi = moved(leader, vl, s), moved(foll, vf, s)
        xd, yd = desired_pose(q[0], q[1], q[2], qi[2], rho_d, phi_d, A_)
        return np.stack([xd - qi[0], yd - qi[1], q[2] - qi[2]])

    def T(phi):
        c, s_ = np.cos(phi), np.sin(phi)
        z, o = np.zeros_like(phi), np.ones_like(phi)
        return np.array([[c, s_, z], [-s_, c, z], [z, z, o]])

    def dT(phi, rate):
        c, s_ = np.cos(phi), np.sin(phi)
        z = np.zeros_like(phi)
        return rate * np.array([[-s_, c, z], [-c, -s_, z], [z, z, z]])

    def err(s):
        qi = moved(foll, vf, s)
        return np.einsum("ijn,jn->in", T(qi[2]), diff(s))

    fd = central(err)
    d0, dd = diff(0.0), central(diff)
    product = np.einsum("ijn,jn->in", dT(foll[2], vf[2]), d0) + np.einsum("ijn,jn->in", T(foll[2]), dd)
    printed = 2 * np.einsum("ijn,jn->in", T(foll[2]), dd)
    np.testing.assert_allclose(product, fd, atol=1e-7)
    assert np.max(np.abs(printed - fd)) > 1.0


def test_eq26_follower_matrix_corrected_matches_fd_printed_is_off():
    rng = np.random.default_rng(18)
    e, fd, vl, vf, psi, beta, rho_d, dphi_d, leader, foll = formation_fd(rng)
    l1, l2 = leader_feedforward(psi, beta, vl[0], vl[1], vl[2] + dphi_d, rho_d)
    corrected = np.array(formation_error_rate(e[0], e[1], l1, l2, *vf, vl[2], A_))
    np.testing.assert_allclose(corrected, fd, atol=1e-7)
    # printed follower matrix [-1, -sin 2a, e_y; 0, cos 2a, -(a + e_x); 0, 0, -1]
    _, bearing = measured_slot(*leader, *foll, A_)
    alpha = bearing + psi
    ui, vi, ri = vf
    printed = np.stack(
        [
            l1 - ui - np.sin(2 * alpha) * vi + e[1] * ri,
            l2 + np.cos(2 * alpha) * vi - (A_ + e[0]) * ri,
            vl[2] - ri,
        ]
    )
    assert np.max(np.abs(printed - fd)) > 1.0
    assert np.median(np.abs(printed[1] - fd[1])) > 0.1


def test_eq26_leader_matrix_needs_slot_rate_for_time_varying_slot():
    """Formation 3 slot phi_d = phibar - phi (kappa = 1) plus a spin: Om = r + d(phi_d)/dt in L1, L2."""
    rng = np.random.default_rng(19)
    e, fd, vl, vf, psi, beta, rho_d, dphi_d, _, _ = formation_fd(rng, kappa=1.0, omega_s=0.2)
    rate = {}
    for name, om in (("with slot rate", vl[2] + dphi_d), ("printed (constant slot)", vl[2])):
        l1, l2 = leader_feedforward(psi, beta, vl[0], vl[1], om, rho_d)
        rate[name] = np.array(formation_error_rate(e[0], e[1], l1, l2, *vf, vl[2], A_))
    np.testing.assert_allclose(rate["with slot rate"], fd, atol=1e-7)
    assert np.max(np.abs(rate["printed (constant slot)"][:2] - fd[:2])) > 1.0


# ----------------------------------------------------------------------------- Eqs. 27-31 (formation laws)


def law_fd(rng, law, kappa=0.0):
    """Follower moving with the law's command; FD of e and U2 along the motion."""
    leader, foll, vl, _, _, _ = random_pair(rng)
    rho_d, phibar, t0 = 2.0, -0.8, 1.0
    phiref0 = foll[2] + rng.uniform(-2.5, 2.5, N)  # e_phi kept away from the +-pi wrap
    phi_d, dphi_d = slot(phibar, kappa, 0.0, t0, leader[2], vl[2])
    psi = leader[2] - foll[2]
    om = vl[2] + dphi_d
    l1, l2 = leader_feedforward(psi, phi_d + psi, vl[0], vl[1], om, rho_d)
    ref0 = phiref0 if law == LAW_PAPER else leader[2]
    e0 = np.array(formation_error(*leader, *foll, ref0, rho_d, phi_d, A_))
    ui, vi, ri, dref = follower_law(law, *e0, l1, l2, vl[2], G1, G2, G3, A_)
    vf = np.stack([ui, vi, ri])

    def err(s):
        q, qi = moved(leader, vl, s), moved(foll, vf, s)
        pd, _ = slot(phibar, kappa, 0.0, t0 + s, q[2], vl[2])
        ref = phiref0 + dref * s if law == LAW_PAPER else q[2]
        return np.array(formation_error(*q, *qi, ref, rho_d, pd, A_))

    fd = central(err)
    fd[2] = wrapped_central(lambda s: err(s)[2])
    dU2 = central(lambda s: formation_lyapunov(*err(s), G.gamma, A_))
    return e0, fd, dU2, ri, dref


@pytest.mark.parametrize("kappa", [0.0, 1.0])
def test_eq27_three_input_law_gives_decoupled_exponential_error(kappa):
    rng = np.random.default_rng(20)
    e, fd, dU2, _, _ = law_fd(rng, LAW_THREE_INPUT, kappa)
    np.testing.assert_allclose(fd, -np.array(G.gamma)[:, None] * e, rtol=1e-6, atol=1e-6)
    assert np.all(dU2 < 0)


def test_eq28_internal_heading_reference_gives_ephi_rate():
    """phi_i^d' = (L2 + 2 g2 e_y)/a, so e_phi' = (g2 e_y - g3 e_phi)/a."""
    rng = np.random.default_rng(21)
    e, fd, _, _, dref = law_fd(rng, LAW_PAPER)
    np.testing.assert_allclose(fd[2], (G2 * e[1] - G3 * e[2]) / A_, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kappa", [0.0, 1.0])
def test_eq29_corrected_matrix_matches_fd_printed_does_not(kappa):
    rng = np.random.default_rng(22)
    e, fd, _, ri, _ = law_fd(rng, LAW_PAPER, kappa)
    z = np.zeros_like(ri)

    def apply(M):
        return np.einsum("ijn,jn->in", M, e)

    corrected = np.array([[-G1 + z, ri, z], [-ri, -G2 + z, -G3 + z], [z, G2 / A_ + z, -G3 / A_ + z]])
    printed = np.array([[G1 + z, ri, z], [ri, -G2 + z, -G3 + z], [z, -G2 / A_ + z, -G3 / A_ + z]])
    np.testing.assert_allclose(apply(corrected), fd, rtol=1e-6, atol=1e-6)
    assert np.max(np.abs(apply(printed) - fd)) > 1.0


def test_eq31_U2_dot_corrected_coefficient():
    rng = np.random.default_rng(23)
    e, _, dU2, _, _ = law_fd(rng, LAW_PAPER)
    corrected = -G1 * e[0] ** 2 - G2 * e[1] ** 2 - G3**2 / G2 * e[2] ** 2
    printed = -G1 * e[0] ** 2 - G2 * e[1] ** 2 - G3 / G2 * e[2] ** 2
    np.testing.assert_allclose(dU2, corrected, rtol=1e-6, atol=1e-6)
    assert np.max(np.abs(printed - dU2)) > 1.0
    assert np.all(dU2 < 0)


def test_eq30_U2_value():
    e = np.array([0.3, -0.4, 0.2])
    assert formation_lyapunov(*e, G.gamma, A_) == pytest.approx(0.5 * 0.25 + A_ * G3 * 0.04 / (2 * G2))


# ----------------------------------------------------------------------------- kinematic loops (Lyapunov certificates)


def kinematic_formation_loop(scenario, law, phiref_mode="internal", duration=1.0, h=5e-4, follower_offsets=None):
    """Leader and followers move with their commands directly (V = V_c): the loops Eqs. 14 and 31 certify.

    phiref_mode: "internal" (paper law: Eq. 28 integrated), "leader" (e_phi = phi - phi_i).
    Returns t, U1 (T,), U2 (T, N), e (T, N, 3).
    """
    path = scenario.path
    slots = scenario.slots
    rho_d = np.array([s.rho_d for s in slots])
    bar = np.array([s.phibar for s in slots])
    kap = np.array([s.kappa for s in slots])
    oms = np.array([s.omega_s for s in slots])
    n = len(slots)
    y0 = np.concatenate([np.array(scenario.leader0[:3]), np.array([f[:3] for f in scenario.followers0]).T.ravel()])
    y0 = np.concatenate([y0, np.full(n, scenario.leader0[2])])

    def parts(t, y):
        x, yl, phi = y[:3]
        fx, fy, fphi = y[3 : 3 + 3 * n].reshape(3, n)
        pref = y[3 + 3 * n :]
        ref = path.reference(t)
        e = tracking_error(x, yl, phi, ref[0], ref[1], ref[2])
        uc, vc, rc = leader_kinematic_law(*e, 0.0, 0.0, 0.0, ref[3], ref[4], 0.0, 0.0, K1, K2, K3, RMAPS["exact"])[:3]
        phi_d, dphi_d = slot(bar, kap, oms, t, phi, rc)
        psi = phi - fphi
        l1, l2 = leader_feedforward(psi, phi_d + psi, uc, vc, rc + dphi_d, rho_d)
        use = pref if (law == LAW_PAPER and phiref_mode == "internal") else phi + 0 * pref
        ef = np.array(formation_error(x, yl, phi, fx, fy, fphi, use, rho_d, phi_d, A_))
        ui, vi, ri, dref = follower_law(law, *ef, l1, l2, rc, G1, G2, G3, A_)
        return e, (uc, vc, rc), ef, (ui, vi, ri), dref

    def rhs(t, y):
        _, (uc, vc, rc), _, (ui, vi, ri), dref = parts(t, y)
        lx = kinematics(y[2], uc, vc, rc)
        fx = kinematics(y[3 + 2 * n : 3 + 3 * n], ui, vi, ri)
        return np.concatenate([np.array(lx), np.concatenate(fx), dref + 0 * y[:n]])

    ts, U1, U2, E = [], [], [], []
    y = y0.copy()
    steps = int(round(duration / h))
    for k in range(steps + 1):
        t = k * h
        e, _, ef, _, _ = parts(t, y)
        ts.append(t)
        U1.append(leader_lyapunov(*e, G.k))
        U2.append(formation_lyapunov(*ef, G.gamma, A_))
        E.append(ef.T)
        if k < steps:
            y = rk4_step(rhs, t, y, h)
    return np.array(ts), np.array(U1), np.array(U2), np.array(E)


@pytest.mark.parametrize("law", [LAW_PAPER, LAW_THREE_INPUT])
@pytest.mark.parametrize("name", ["F1", "F3-1"])
def test_kinematic_loops_U1_and_U2_never_increase(law, name):
    """From the paper's initial errors (leader 2 m, followers 3 and 4 m off), V = V_c."""
    t, U1, U2, E = kinematic_formation_loop(SCENARIOS[name], law, duration=1.0)
    assert np.all(np.diff(U1) <= 1e-12 * U1[0])
    assert np.all(np.diff(U2, axis=0) <= 1e-12 * U2[0])
    assert U1[-1] < 1e-3 * U1[0]
    assert np.all(U2[-1] < 1e-6 * U2[0])


def test_eq27_reading_ephi_as_leader_heading_leaves_steady_lateral_error():
    """Eq. 27 with e_phi = phi - phi_i (no Eq. 28 reference): e_y -> -(g3/g2) psi, a few cm, not 0."""
    sc = get_scenario("circle")
    lead = sc.path.reference(0.0)
    sc = sc.with_options(
        leader0=(lead[0], lead[1], lead[2], 0, 0, 0),
        followers0=tuple(
            (
                lead[0] + s.rho_d * math.cos(s.phibar + lead[2]) - A_ * math.cos(lead[2]),
                lead[1] + s.rho_d * math.sin(s.phibar + lead[2]) - A_ * math.sin(lead[2]),
                lead[2],
                0,
                0,
                0,
            )
            for s in sc.slots
        ),
    )
    t, _, _, E = kinematic_formation_loop(sc, LAW_PAPER, phiref_mode="leader", duration=2.0, h=1e-3)
    ey, ephi = E[-1, :, 1], E[-1, :, 2]  # here e_phi = phi - phi_i = psi
    np.testing.assert_allclose(ey, -(G3 / G2) * ephi, rtol=1e-2)
    assert np.all(np.abs(ey) > 0.01) and np.all(np.abs(ey) < 0.05)
    # the internal heading reference of Eq. 28 removes it
    _, _, _, E2 = kinematic_formation_loop(sc, LAW_PAPER, phiref_mode="internal", duration=2.0, h=1e-3)
    assert np.all(np.abs(E2[-1, :, :2]) < 1e-6)


# ----------------------------------------------------------------------------- Table II and Section 6 readings


def test_table2_gain_names():
    g = get_scenario("F1").gains
    assert (g.k, g.K, g.gamma) == ((10.0, 10.0, 60.0), (10.0, 10.0, 10.0), (50.0, 70.0, 20.0))


def test_table2_formation2_offers_four_and_five_followers():
    four, five = get_scenario("F2-1"), get_scenario("F2-five")
    assert four.n_followers == 4 and five.n_followers == 5
    assert [(s.rho_d, s.phibar) for s in five.slots[:4]] == [(s.rho_d, s.phibar) for s in four.slots]
    assert (five.slots[4].rho_d, five.slots[4].phibar) == (2.0, math.pi)


@pytest.mark.parametrize("name", ["F3-1", "F3-2"])
def test_table2_formation3_slots_are_world_fixed_offsets(name):
    """phi_d = phibar - theta_r with theta_r the leader heading: C_i^d - P = rho_d (cos phibar, sin phibar)."""
    sc = get_scenario(name)
    for s in sc.slots:
        assert s.kappa == 1.0 and s.rho_d == 4.0  # rho in metres
        for heading in np.linspace(-3, 3, 7):
            phi_d, dphi_d = slot(s.phibar, s.kappa, s.omega_s, 5.0, heading, 0.3)
            cx = s.rho_d * math.cos(phi_d + heading)
            cy = s.rho_d * math.sin(phi_d + heading)
            assert (cx, cy) == pytest.approx((4 * math.cos(s.phibar), 4 * math.sin(s.phibar)), abs=1e-12)
            assert dphi_d == pytest.approx(-0.3)  # the feed-forward d(phi_d)/dt = -r


def test_path_speed_bound_used_by_eq14_certificate():
    """u_d >= 0.96 m/s on every Section 6 path, so Eq. 14's decay rate is bounded away from zero."""
    t = np.linspace(0, 2 * math.pi / 0.12, 20001)
    for name in ("three-corner", "four-corner", "circle", "sine"):
        assert get_path(name).reference(t)[:, 3].min() >= 0.96 - 1e-9
