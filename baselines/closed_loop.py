"""Continuous-time closed loop of Section 6: leader autopilot + N followers under a formation law.

Every controller is evaluated inside the integrator (no sampling), as in the paper, so the
simulation reproduces the certified error dynamics. The compiled kernel calls only the
``jitable`` equations of :mod:`auvform_env` and :mod:`baselines.lyapunov`.

State of one environment, flat (6 + 7 N,): leader (x, y, phi, u, v, r), then per follower
(x_i, y_i, phi_i, u_i, v_i, r_i, phi_i^d) where phi_i^d is the heading reference (Eq. 28's
internal state for the paper law; it integrates the leader's r for the three-input law).
Auxiliary outputs per vehicle (N + 1, 10): V_c (3), F (3), error (3), Lyapunov value (1);
leader error is (x - x_d, y - y_d, phi - phi_d) and its Lyapunov value U1 (Eq. 11);
follower error is e_i (Eq. 24) with U2 (Eq. 30).
"""

from __future__ import annotations

import numpy as np

from auvform_env._jit import jitable, kernel
from auvform_env.dynamics import BLOWUP, rk4_point, rk4_update
from auvform_env.formation import (
    formation_error,
    formation_error_rate,
    leader_feedforward,
    leader_feedforward_rate,
    slot,
    u2,
)
from auvform_env.scenarios import Scenario
from auvform_env.world import (
    EDGE_TOL,
    N_AUX,
    command_force,
    disturbance_force,
    leader_rhs,
    plant_coefficients,
    vehicle_rates,
)

from .lyapunov import follower_law, follower_law_rate


@jitable
def env_rhs(t, y, dy, aux, ref, slots, b, law, gains, c_nom, c_pl, fd, cur, fmax, vmax):
    """d/dt of one environment's flat state; fills ``aux`` with commands, forces, errors.

    ref: (x_d, y_d, phi_d, u_d, r_d, u_d', r_d') at t. slots[b] (N, 4): rho_d, phibar, kappa,
    omega_s. gains: pack.GainsRec. c_nom / c_pl: controller / plant Eq. 2 coefficients (9-tuples).
    fd: disturbance force (3-tuple) added to every vehicle's input. cur: steady current (2-tuple).
    """
    g1, g2, g3, a = gains.g1, gains.g2, gains.g3, gains.a
    leader_rhs(y, dy, aux, ref, gains, c_nom, c_pl, fd, cur, fmax, vmax)
    x, yl, phi, u, v, r = y[0], y[1], y[2], y[3], y[4], y[5]
    du, dv, dr = dy[3], dy[4], dy[5]  # the leader's actual acceleration feeds V_c' (Eq. 16)
    for j in range(slots.shape[1]):
        o = 6 + 7 * j
        xi, yi, phii, ui, vi, ri, phiref = y[o], y[o + 1], y[o + 2], y[o + 3], y[o + 4], y[o + 5], y[o + 6]
        rho_d = slots[b, j, 0]
        phi_d, dphi_d = slot(slots[b, j, 1], slots[b, j, 2], slots[b, j, 3], t, phi, r)
        om = r + dphi_d
        dom = dr - slots[b, j, 2] * dr
        ex, ey, ephi = formation_error(x, yl, phi, xi, yi, phii, phiref, rho_d, phi_d, a)
        psi = phi - phii
        beta = phi_d + psi
        l1, l2 = leader_feedforward(psi, beta, u, v, om, rho_d)
        ucf, vcf, rcf, dphiref = follower_law(law, ex, ey, ephi, l1, l2, r, g1, g2, g3, a)
        dex, dey, dephi = formation_error_rate(ex, ey, l1, l2, ui, vi, ri, dphiref, a)
        dl1, dl2 = leader_feedforward_rate(psi, beta, u, v, om, du, dv, dom, r - ri, om - ri, rho_d)
        ducf, dvcf, drcf = follower_law_rate(law, ex, ey, ephi, dex, dey, dephi, l1, l2, dl1, dl2, r, dr, g1, g2, g3, a)
        ucf, vcf, rcf, fu, fv, tr = command_force(ui, vi, ri, ucf, vcf, rcf, ducf, dvcf, drcf, gains, c_nom, fmax, vmax)
        dy[o], dy[o + 1], dy[o + 2], dy[o + 3], dy[o + 4], dy[o + 5] = vehicle_rates(
            phii, ui, vi, ri, fu, fv, tr, fd, c_pl, cur
        )
        dy[o + 6] = dphiref
        aux[j + 1, 0], aux[j + 1, 1], aux[j + 1, 2] = ucf, vcf, rcf
        aux[j + 1, 3], aux[j + 1, 4], aux[j + 1, 5] = fu, fv, tr
        aux[j + 1, 6] = ex
        aux[j + 1, 7] = ey
        aux[j + 1, 8] = ephi
        aux[j + 1, 9] = u2(ex, ey, ephi, gains.w_phi)


@kernel
def integrate(y0, ref, path_idx, world, law, gains, plant, limits, t0, h, n_steps, rec_every, Y, AUX, div_t):
    """Fixed-step RK4 of :func:`env_rhs` for B environments (compiled loop, no Python per step).

    y0 (B, S); ref (P, 2 n_steps + 1, 7) sampled every h/2 from t0; path_idx (B,) row of ref;
    world, gains, plant, limits: the records of :mod:`auvform_env.pack` (slots, windows, current
    per env). Records every ``rec_every`` steps into Y (B, R, S) and AUX (B, R, N + 1, 10)
    (pre-filled with NaN by the caller); div_t[b] is the time of numerical blow-up, or NaN.
    """
    nb, ns = y0.shape
    slots, pwin, dwin, cur_a = world.slots, world.pwin, world.dwin, world.cur
    n = slots.shape[1]
    c_nom, fmax, vmax = plant, limits.force, limits.speed
    k1 = np.empty(ns)
    k2 = np.empty(ns)
    k3 = np.empty(ns)
    k4 = np.empty(ns)
    yt = np.empty(ns)
    y = np.empty(ns)
    aux = np.empty((n + 1, N_AUX))
    for b in range(nb):
        for i in range(ns):
            y[i] = y0[b, i]
        div_t[b] = np.nan
        p = path_idx[b]
        cur = (cur_a[b, 0], cur_a[b, 1])
        rec = 0
        for k in range(n_steps + 1):
            t = t0 + k * h
            r0 = ref[p, 2 * k]
            ref0 = (r0[0], r0[1], r0[2], r0[3], r0[4], r0[5], r0[6])
            # window inputs read EDGE_TOL inside the step, as in the env (world.EDGE_TOL)
            env_rhs(t, y, k1, aux, ref0, slots, b, law, gains, c_nom,
                    plant_coefficients(t + EDGE_TOL, c_nom, pwin, b), disturbance_force(t + EDGE_TOL, dwin, b), cur,
                    fmax, vmax)  # fmt: skip
            if k % rec_every == 0:
                for i in range(ns):
                    Y[b, rec, i] = y[i]
                AUX[b, rec] = aux
                rec += 1
            if k == n_steps:
                break
            th = t + 0.5 * h
            t1 = t + h
            rh = ref[p, 2 * k + 1]
            refh = (rh[0], rh[1], rh[2], rh[3], rh[4], rh[5], rh[6])
            r1 = ref[p, 2 * k + 2]
            ref1 = (r1[0], r1[1], r1[2], r1[3], r1[4], r1[5], r1[6])
            ch = plant_coefficients(th, c_nom, pwin, b)
            fdh = disturbance_force(th, dwin, b)
            rk4_point(yt, y, 0.5 * h, k1)
            env_rhs(th, yt, k2, aux, refh, slots, b, law, gains, c_nom, ch, fdh, cur, fmax, vmax)
            rk4_point(yt, y, 0.5 * h, k2)
            env_rhs(th, yt, k3, aux, refh, slots, b, law, gains, c_nom, ch, fdh, cur, fmax, vmax)
            rk4_point(yt, y, h, k3)
            env_rhs(t1, yt, k4, aux, ref1, slots, b, law, gains, c_nom,
                    plant_coefficients(t1 - EDGE_TOL, c_nom, pwin, b), disturbance_force(t1 - EDGE_TOL, dwin, b), cur,
                    fmax, vmax)  # fmt: skip
            if not rk4_update(y, k1, k2, k3, k4, h, BLOWUP):
                div_t[b] = t1
                break


@kernel
def _env_rhs_compiled(t, y, ref_a, world, law, gains, plant, limits):
    """:func:`env_rhs` of env 0 at (t, y), compiled, for scipy's solve_ivp."""
    ref = (ref_a[0], ref_a[1], ref_a[2], ref_a[3], ref_a[4], ref_a[5], ref_a[6])
    dy = np.empty_like(y)
    aux = np.empty((world.slots.shape[1] + 1, N_AUX))
    env_rhs(t, y, dy, aux, ref, world.slots, 0, law, gains, plant, plant_coefficients(t, plant, world.pwin, 0),
            disturbance_force(t, world.dwin, 0), (world.cur[0, 0], world.cur[0, 1]), limits.force,
            limits.speed)  # fmt: skip
    return dy


# ----------------------------------------------------------------------------- Python API

DEFAULT_H = 1e-3  # s; RK4 at 1e-2 s blows up in the start-from-rest transient (ERRATA)


def _pack_closed_loop(scenarios, rmap: str, limits: str | None, leader_recovery: bool = False):
    """:func:`auvform_env.pack.pack` of the scenarios, and the closed loop's initial state: each follower's
    state is extended by its heading reference phi_i^d(0) = phi(0) (the leader's heading)."""
    from auvform_env.pack import pack

    p = pack(scenarios, rmap, limits, leader_recovery)
    n = scenarios[0].n_followers
    lead = p.y0[:, :6]
    fol = p.y0[:, 6:].reshape(len(scenarios), n, 6)
    y0 = np.concatenate([lead, np.concatenate([fol, np.repeat(lead[:, None, 2:3], n, axis=1)], -1).reshape(
        len(scenarios), 7 * n)], axis=1)  # fmt: skip
    return p, y0


def simulate_batch(
    scenarios,
    law="three-input",
    rmap="robust",
    limits=None,
    duration=None,
    h=DEFAULT_H,
    record_dt=0.01,
    leader_recovery=False,
):
    """Simulate several scenarios (same number of followers) with the analytic controllers.

    Returns a list of :class:`~auvform_env.trajectory.Trajectory`, one per scenario.
    ``limits`` overrides each scenario's own (``"none"`` or ``"realistic"``). ``leader_recovery``
    turns on the world leader's heading recovery (off here, to reproduce the paper's law; on in
    the environments); see :func:`auvform_env.control.leader_recovery_law`.
    """
    from auvform_env.trajectory import Trajectory

    scenarios = list(scenarios)
    if not (h > 0 and np.isfinite(h)):
        raise ValueError(f"h must be a positive step (s), got {h!r}")
    rec_every = max(1, int(round(record_dt / h)))
    duration = float(duration if duration is not None else scenarios[0].duration)
    if not duration > 0:
        raise ValueError(f"duration must be > 0 (s), got {duration!r}")
    n_steps = int(round(duration / h))
    from .lyapunov import law_code

    p, y0 = _pack_closed_loop(scenarios, rmap, limits, leader_recovery)
    law_c = law_code(law)
    paths, path_idx = [], np.empty(len(scenarios), dtype=np.int64)
    for b, s in enumerate(scenarios):
        if s.path not in paths:
            paths.append(s.path)
        path_idx[b] = paths.index(s.path)
    tg = np.arange(2 * n_steps + 1) * (0.5 * h)
    ref = np.stack([pth.reference(tg) for pth in paths])
    nb, ns = y0.shape
    n = scenarios[0].n_followers
    n_rec = n_steps // rec_every + 1
    Y = np.full((nb, n_rec, ns), np.nan)
    AUX = np.full((nb, n_rec, n + 1, N_AUX), np.nan)
    div_t = np.full(nb, np.nan)
    integrate(y0, ref, path_idx, p.world, law_c, p.gains, p.plant, p.limits, 0.0, h, n_steps, rec_every, Y, AUX, div_t)
    t = np.arange(n_rec) * rec_every * h
    out = []
    for b, s in enumerate(scenarios):
        veh = np.concatenate([Y[b, :, None, 0:6], Y[b, :, 6:].reshape(n_rec, n, 7)[:, :, :6]], axis=1)
        out.append(
            Trajectory(
                scenario=s.name,
                controller=f"lyapunov-{law}",
                t=t,
                poses=veh[..., :3],
                velocities=veh[..., 3:6],
                commands=AUX[b, :, :, 0:3],
                forces=AUX[b, :, :, 3:6],
                errors=AUX[b, :, :, 6:9],
                lyapunov=AUX[b, :, :, 9],
                ref=ref[path_idx[b], :: 2 * rec_every],
                slots=p.world.slots[b].copy(),
                a=s.gains.a,
                diverged_time=None if np.isnan(div_t[b]) else float(div_t[b]),
                info={
                    "law": law,
                    "rmap": rmap,
                    "limits": s.limits if limits is None else limits,
                    "h": h,
                    "phi_ref": Y[b, :, 6:].reshape(n_rec, n, 7)[:, :, 6],
                },
            )
        )
    return out


def simulate(
    scenario,
    law="three-input",
    rmap="robust",
    limits=None,
    duration=None,
    h=DEFAULT_H,
    record_dt=0.01,
    leader_recovery=False,
):
    """Simulate one scenario (a Scenario, a registered name or a ``.toml`` file); see :func:`simulate_batch`."""
    from auvform_env.scenario_io import resolve_scenario

    scenario = resolve_scenario(scenario)
    if not isinstance(scenario, Scenario):
        raise ValueError("simulate: the random family has no fixed scenario; draw one with "
                         "auvform_env.random_family.random_scenario")
    return simulate_batch([scenario], law, rmap, limits, duration, h, record_dt, leader_recovery)[0]


def closed_loop_rhs(scenario, law="three-input", rmap="robust", limits=None):
    """f(t, y) of the same closed loop for scipy's ``solve_ivp`` (accuracy reference)."""
    from .lyapunov import law_code

    p, y0 = _pack_closed_loop([scenario], rmap, limits)
    path = scenario.path
    law_c = law_code(law)

    def f(t, y):
        return _env_rhs_compiled(float(t), np.ascontiguousarray(y, dtype=float), path.reference(np.array(float(t))),
                                 p.world, law_c, p.gains, p.plant, p.limits)  # fmt: skip

    return f, y0[0].copy()
