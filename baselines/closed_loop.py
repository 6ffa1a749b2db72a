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
)
from auvform_env.world import (
    EDGE_TOL,
    N_AUX,
    command_force,
    disturbance_force,
    gains_vector,
    kernel_params,
    leader_rhs,
    plant_coefficients,
    vehicle_rates,
)

from .lyapunov import follower_law, follower_law_rate


@jitable
def env_rhs(t, y, dy, aux, ref, slots, b, law, rmap, gains, c_nom, c_pl, fd, cur, fmax, vmax):
    """d/dt of one environment's flat state; fills ``aux`` with commands, forces, errors.

    ref: (x_d, y_d, phi_d, u_d, r_d, u_d', r_d') at t. slots[b] (N, 4): rho_d, phibar, kappa,
    omega_s. c_nom / c_pl: controller / plant Eq. 2 coefficients (9-tuples). fd: disturbance
    force (3-tuple) added to every vehicle's input. cur: steady current (2-tuple), earth frame.
    """
    g1, g2, g3, a = gains[6], gains[7], gains[8], gains[9]
    leader_rhs(y, dy, aux, ref, gains, rmap, c_nom, c_pl, fd, cur, fmax, vmax)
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
        aux[j + 1, 9] = 0.5 * (ex * ex + ey * ey) + a * g3 * ephi * ephi / (2.0 * g2)


@kernel
def integrate(y0, ref, path_idx, slots, law, rmap, gains_a, c_a, pwin, dwin, cur_a, fmax_a, vmax_a,
              t0, h, n_steps, rec_every, Y, AUX, div_t):  # fmt: skip
    """Fixed-step RK4 of :func:`env_rhs` for B environments (compiled loop, no Python per step).

    y0 (B, S); ref (P, 2 n_steps + 1, 7) sampled every h/2 from t0; path_idx (B,) row of ref;
    slots (B, N, 4); pwin (B, W, 11); dwin (B, W', 5); cur (B, 2). Records every
    ``rec_every`` steps into Y (B, R, S) and AUX (B, R, N + 1, 10) (pre-filled with NaN by
    the caller); div_t[b] is the time of numerical blow-up, or NaN.
    """
    nb, ns = y0.shape
    n = slots.shape[1]
    gains, c_nom, fmax, vmax = kernel_params(gains_a, c_a, fmax_a, vmax_a)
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
            env_rhs(t, y, k1, aux, ref0, slots, b, law, rmap, gains, c_nom,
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
            env_rhs(th, yt, k2, aux, refh, slots, b, law, rmap, gains, c_nom, ch, fdh, cur, fmax, vmax)
            rk4_point(yt, y, 0.5 * h, k2)
            env_rhs(th, yt, k3, aux, refh, slots, b, law, rmap, gains, c_nom, ch, fdh, cur, fmax, vmax)
            rk4_point(yt, y, h, k3)
            env_rhs(t1, yt, k4, aux, ref1, slots, b, law, rmap, gains, c_nom,
                    plant_coefficients(t1 - EDGE_TOL, c_nom, pwin, b), disturbance_force(t1 - EDGE_TOL, dwin, b), cur,
                    fmax, vmax)  # fmt: skip
            if not rk4_update(y, k1, k2, k3, k4, h, BLOWUP):
                div_t[b] = t1
                break


@kernel
def _env_rhs_compiled(t, y, ref_a, slots, law, rmap, gains_a, c_a, pwin, dwin, cur_a, fmax_a, vmax_a):
    """:func:`env_rhs` of env 0 at (t, y), compiled, for scipy's solve_ivp."""
    gains, c_nom, fmax, vmax = kernel_params(gains_a, c_a, fmax_a, vmax_a)
    ref = (ref_a[0], ref_a[1], ref_a[2], ref_a[3], ref_a[4], ref_a[5], ref_a[6])
    dy = np.empty_like(y)
    aux = np.empty((slots.shape[1] + 1, N_AUX))
    env_rhs(t, y, dy, aux, ref, slots, 0, law, rmap, gains, c_nom, plant_coefficients(t, c_nom, pwin, 0),
            disturbance_force(t, dwin, 0), (cur_a[0, 0], cur_a[0, 1]), fmax, vmax)  # fmt: skip
    return dy


# ----------------------------------------------------------------------------- Python API

DEFAULT_H = 1e-3  # s; RK4 at 1e-2 s blows up in the start-from-rest transient (ERRATA)


def _pack(scenarios, law: str, rmap: str, limits: str | None, leader_recovery: bool = False):
    from auvform_env.control import RMAPS
    from auvform_env.params import get_limits

    from .lyapunov import law_code

    if rmap not in RMAPS:
        raise ValueError(f"rmap must be one of {sorted(RMAPS)}, got {rmap!r}")
    n = scenarios[0].n_followers
    if any(s.n_followers != n for s in scenarios):
        raise ValueError("scenarios of one batch must have the same number of followers")
    g = scenarios[0].gains
    veh = scenarios[0].vehicle
    lim = get_limits(scenarios[0].limits if limits is None else limits)
    y0 = np.array(
        [np.concatenate([s.leader0, *[np.r_[f, s.leader0[2]] for f in s.followers0]]) for s in scenarios],
        dtype=float,
    )
    slots = np.array([[[sl.rho_d, sl.phibar, sl.kappa, sl.omega_s] for sl in s.slots] for s in scenarios])
    w1 = max(1, max(len(s.param_changes) for s in scenarios))
    w2 = max(1, max(len(s.disturbances) for s in scenarios))
    pwin = np.zeros((len(scenarios), w1, 11))
    pwin[:, :, 2:] = 1.0
    dwin = np.zeros((len(scenarios), w2, 5))
    for b, s in enumerate(scenarios):
        for w, pc in enumerate(s.param_changes):
            pwin[b, w] = pc.row()
        for w, d in enumerate(s.disturbances):
            dwin[b, w] = d.row()
    cur = np.array([s.current for s in scenarios], dtype=float)
    gains = gains_vector(g, leader_recovery)
    return dict(
        y0=y0,
        slots=slots,
        law=law_code(law),
        rmap=RMAPS[rmap],
        gains=gains,
        c_nom=veh.coefficients(),
        pwin=pwin,
        dwin=dwin,
        cur=cur,
        fmax=lim.force_array().astype(float),
        vmax=lim.speed_array().astype(float),
    )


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
    p = _pack(scenarios, law, rmap, limits, leader_recovery)
    paths, path_idx = [], np.empty(len(scenarios), dtype=np.int64)
    for b, s in enumerate(scenarios):
        if s.path not in paths:
            paths.append(s.path)
        path_idx[b] = paths.index(s.path)
    tg = np.arange(2 * n_steps + 1) * (0.5 * h)
    ref = np.stack([pth.reference(tg) for pth in paths])
    nb, ns = p["y0"].shape
    n = p["slots"].shape[1]
    n_rec = n_steps // rec_every + 1
    Y = np.full((nb, n_rec, ns), np.nan)
    AUX = np.full((nb, n_rec, n + 1, N_AUX), np.nan)
    div_t = np.full(nb, np.nan)
    integrate(
        p["y0"],
        ref,
        path_idx,
        p["slots"],
        p["law"],
        p["rmap"],
        p["gains"],
        p["c_nom"],
        p["pwin"],
        p["dwin"],
        p["cur"],
        p["fmax"],
        p["vmax"],
        0.0,
        h,
        n_steps,
        rec_every,
        Y,
        AUX,
        div_t,
    )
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
                slots=p["slots"][b],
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
    """Simulate one scenario (object or registered name); see :func:`simulate_batch`."""
    from auvform_env.scenarios import get_scenario

    if isinstance(scenario, str):
        scenario = get_scenario(scenario)
    return simulate_batch([scenario], law, rmap, limits, duration, h, record_dt, leader_recovery)[0]


def closed_loop_rhs(scenario, law="three-input", rmap="robust", limits=None):
    """f(t, y) of the same closed loop for scipy's ``solve_ivp`` (accuracy reference)."""
    p = _pack([scenario], law, rmap, limits)
    path = scenario.path

    def f(t, y):
        return _env_rhs_compiled(
            float(t), np.ascontiguousarray(y, dtype=float), path.reference(np.array(float(t))), p["slots"], p["law"],
            p["rmap"], p["gains"], p["c_nom"], p["pwin"], p["dwin"], p["cur"], p["fmax"], p["vmax"],
        )  # fmt: skip

    return f, p["y0"][0].copy()
