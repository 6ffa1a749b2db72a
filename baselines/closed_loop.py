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
    reference_at,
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


# Dormand-Prince 5(4) tableau (Hairer, Norsett & Wanner; scipy's RK45): c, a rows, 5th-order weights, error weights
_DP_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_DP_A = (
    (1 / 5, 0.0, 0.0, 0.0, 0.0, 0.0),
    (3 / 40, 9 / 40, 0.0, 0.0, 0.0, 0.0),
    (44 / 45, -56 / 15, 32 / 9, 0.0, 0.0, 0.0),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0.0, 0.0),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656, 0.0),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_DP_E = (71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40)


@kernel
def integrate_adaptive(y0, world, law, gains, plant, limits, t_rec, edges, rtol, atol, h0, hmin, hmax, Y, AUX, div_t,
                       n_acc, n_rej):  # fmt: skip
    """Adaptive Dormand-Prince 5(4) of :func:`env_rhs` for B environments (compiled, no Python per step).

    Steps land on every record time t_rec (R,) and never cross a window edge (edges (B, E), +inf padded):
    each step reads the window inputs at its midpoint, so the plant switches exactly at the edges.
    Local error control (scipy's RMS norm, atol + rtol |y|) shrinks the step at the closed loop's
    discontinuities (e_phi wraps, command saturation) instead of stepping across them. The reference is
    the compiled path (world.reference_at). Records Y (B, R, S), AUX (B, R, N + 1, 10) at t_rec, with the
    window inputs just after t (as :func:`integrate`); div_t[b] is the time of blow-up (or at which the step
    control asks for a step below hmin: a singular right-hand side), else NaN; n_acc / n_rej count accepted
    and rejected steps. The reference is the compiled path: a user path's fitted quintics (within their
    ``fit_error``) where RK4 reads the path itself.
    """
    nb, ns = y0.shape
    slots, pwin, dwin, cur_a = world.slots, world.pwin, world.dwin, world.cur
    n = slots.shape[1]
    c_nom, fmax, vmax = plant, limits.force, limits.speed
    k = np.empty((7, ns))
    yt = np.empty(ns)
    y = np.empty(ns)
    y5 = np.empty(ns)
    aux = np.empty((n + 1, N_AUX))
    for b in range(nb):
        for i in range(ns):
            y[i] = y0[b, i]
        div_t[b] = np.nan
        n_acc[b] = 0
        n_rej[b] = 0
        cur = (cur_a[b, 0], cur_a[b, 1])
        t = t_rec[0]
        h = h0
        ok = True
        rejected = False
        for rec in range(t_rec.shape[0]):
            t_target = t_rec[rec]
            while ok and t < t_target:
                te = t_target
                for j in range(edges.shape[1]):
                    if t < edges[b, j] < te:
                        te = edges[b, j]
                land = h >= te - t
                hh = te - t if land else h
                tm = t + 0.5 * hh
                c_pl = plant_coefficients(tm, c_nom, pwin, b)
                fd = disturbance_force(tm, dwin, b)
                for s in range(7):
                    ts = t + _DP_C[s] * hh
                    for i in range(ns):
                        acc = y[i]
                        for q in range(s):
                            acc += hh * _DP_A[s - 1][q] * k[q, i]
                        yt[i] = acc
                    if s == 6:
                        for i in range(ns):
                            y5[i] = yt[i]
                    env_rhs(ts, yt, k[s], aux, reference_at(ts, b, world), slots, b, law, gains, c_nom, c_pl, fd,
                            cur, fmax, vmax)  # fmt: skip
                err = 0.0
                for i in range(ns):
                    e = 0.0
                    for q in range(7):
                        e += _DP_E[q] * k[q, i]
                    sc = atol + rtol * max(abs(y[i]), abs(y5[i]))
                    err += (hh * e / sc) ** 2
                err = np.sqrt(err / ns)
                if err <= 1.0:
                    n_acc[b] += 1
                    t = te if land else t + hh
                    for i in range(ns):
                        y[i] = y5[i]
                        if not (abs(y[i]) < BLOWUP):
                            ok = False
                    if not ok:
                        div_t[b] = t
                    fac = 10.0 if err == 0.0 else min(10.0, 0.9 * err**-0.2)
                    if rejected:  # no growth right after a rejection (Hairer, Norsett & Wanner II.4)
                        fac = min(fac, 1.0)
                    rejected = False
                    h = min(hmax, max(h, hh * fac) if land else hh * fac)
                else:
                    rejected = True
                    n_rej[b] += 1
                    h = hh * max(0.2, 0.9 * err**-0.2) if err == err else 0.2 * hh  # NaN: shrink
                    if h < hmin:
                        ok = False
                        div_t[b] = t
            if not ok:
                break
            env_rhs(t, y, yt, aux, reference_at(t, b, world), slots, b, law, gains, c_nom,
                    plant_coefficients(t + EDGE_TOL, c_nom, pwin, b), disturbance_force(t + EDGE_TOL, dwin, b), cur,
                    fmax, vmax)  # fmt: skip
            for i in range(ns):
                Y[b, rec, i] = y[i]
            AUX[b, rec] = aux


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
ADAPTIVE = "adaptive"  # h = ADAPTIVE: integrate_adaptive (Dormand-Prince 5(4)) instead of fixed-step RK4
ADAPTIVE_TOL = 1e-10  # rtol = atol of the adaptive integrator
ADAPTIVE_HMIN = 1e-10  # s; a smaller step is reported as divergence (diverged_time)
# h = None: the law's default. RK4 at 1 ms is 4e-8 m from a tight DOP853 solution with the three-input law,
# but the paper law's e_phi wraps while its followers spin in the start-from-rest transient (each wrap a jump
# of 2 pi g3/a in r_c): a fixed step is then first-order there (7e-4-2.6e-3 m off at 1 ms, 7e-5-2e-4 m at
# 0.1 ms), and the adaptive step is as close as RK4 is for the three-input law (README, "Integration accuracy").
DEFAULT_STEP = {"three-input": DEFAULT_H, "paper": ADAPTIVE}


def default_step(law: str):
    """The integration step ``simulate`` uses for ``law`` when ``h`` is None: a float (RK4) or ADAPTIVE."""
    from .lyapunov import law_code

    law_code(law)
    return DEFAULT_STEP[law]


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
    h=None,
    record_dt=0.01,
    leader_recovery=False,
):
    """Simulate several scenarios (same number of followers) with the analytic controllers.

    Returns a list of :class:`~auvform_env.trajectory.Trajectory`, one per scenario.
    ``h``: None for the law's default (:data:`DEFAULT_STEP`: RK4 at 1 ms for the three-input law, the
    adaptive step for the paper law), a float for fixed-step RK4 at that step, or ``"adaptive"`` for
    :func:`integrate_adaptive` (info gets ``tol``, ``steps_accepted``, ``steps_rejected``).
    ``limits`` overrides each scenario's own (``"none"`` or ``"realistic"``). ``leader_recovery``
    turns on the world leader's heading recovery (off here, to reproduce the paper's law; on in
    the environments); see :func:`auvform_env.control.leader_recovery_law`.
    """
    from auvform_env.trajectory import Trajectory

    scenarios = list(scenarios)
    from .lyapunov import law_code

    law_c = law_code(law)
    if h is None:
        h = default_step(law)
    adaptive = isinstance(h, str) and h == ADAPTIVE
    if not adaptive and not (isinstance(h, (int, float)) and h > 0 and np.isfinite(h)):
        raise ValueError(f"h must be a positive step (s), {ADAPTIVE!r} or None, got {h!r}")
    duration = float(duration if duration is not None else scenarios[0].duration)
    if not duration > 0:
        raise ValueError(f"duration must be > 0 (s), got {duration!r}")
    p, y0 = _pack_closed_loop(scenarios, rmap, limits, leader_recovery)
    paths, path_idx = [], np.empty(len(scenarios), dtype=np.int64)
    for b, s in enumerate(scenarios):
        if s.path not in paths:
            paths.append(s.path)
        path_idx[b] = paths.index(s.path)
    nb, ns = y0.shape
    n = scenarios[0].n_followers
    if adaptive:
        if not (record_dt > 0 and np.isfinite(record_dt)):
            raise ValueError(f"record_dt must be > 0 (s), got {record_dt!r}")
        n_rec = int(np.floor(duration / record_dt + 1e-9)) + 1
        t = np.arange(n_rec) * record_dt
        ref = np.stack([pth.reference(t) for pth in paths])
        rec_every = 1
    else:
        rec_every = max(1, int(round(record_dt / h)))
        n_steps = int(round(duration / h))
        tg = np.arange(2 * n_steps + 1) * (0.5 * h)
        ref = np.stack([pth.reference(tg) for pth in paths])
        n_rec = n_steps // rec_every + 1
        t = np.arange(n_rec) * rec_every * h
    Y = np.full((nb, n_rec, ns), np.nan)
    AUX = np.full((nb, n_rec, n + 1, N_AUX), np.nan)
    div_t = np.full(nb, np.nan)
    steps = None
    if adaptive:
        edges = np.full((nb, max(1, 2 * (p.world.pwin.shape[1] + p.world.dwin.shape[1]))), np.inf)
        for b in range(nb):
            e = np.concatenate([p.world.pwin[b, :, :2].ravel(), p.world.dwin[b, :, :2].ravel()])
            e = e[np.isfinite(e)]
            edges[b, : len(e)] = e
        n_acc, n_rej = np.zeros(nb, dtype=np.int64), np.zeros(nb, dtype=np.int64)
        integrate_adaptive(y0, p.world, law_c, p.gains, p.plant, p.limits, t, edges, ADAPTIVE_TOL, ADAPTIVE_TOL,
                           1e-4, ADAPTIVE_HMIN, 0.1, Y, AUX, div_t, n_acc, n_rej)  # fmt: skip
        steps = np.stack([n_acc, n_rej], axis=1)
    else:
        integrate(y0, ref, path_idx, p.world, law_c, p.gains, p.plant, p.limits, 0.0, h, n_steps, rec_every, Y, AUX,
                  div_t)  # fmt: skip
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
                ref=ref[path_idx[b]] if adaptive else ref[path_idx[b], :: 2 * rec_every],
                slots=p.world.slots[b].copy(),
                a=s.gains.a,
                diverged_time=None if np.isnan(div_t[b]) else float(div_t[b]),
                info={
                    "law": law,
                    "rmap": rmap,
                    "limits": s.limits if limits is None else limits,
                    "h": h,
                    **({} if steps is None else {"tol": ADAPTIVE_TOL, "steps_accepted": int(steps[b, 0]),
                                                 "steps_rejected": int(steps[b, 1])}),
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
    h=None,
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
