"""The world's compiled pieces: windows, the leader (autopilot + plant), a vehicle under Eq. 16.

Everything a follower cannot choose lives here: the Eq. 2 plant with its disturbance and
parameter windows and current, the scripted leader (Eqs. 3-10 + 16 on the scenario's path),
and the velocity loop (Eq. 16) that turns a follower's velocity command into forces.
:func:`advance` integrates B environments over one control period with zero-order-hold
follower inputs; :mod:`baselines.closed_loop` reuses the same pieces with the formation law
evaluated inside the integrator.

The pieces take and return scalars and tuples (no array views), so the compiled kernels
inline them without reference-counting or view construction in the inner loop.
"""

from __future__ import annotations

import numpy as np

from ._jit import inlined, jitable, kernel, parallel_kernel, prange, renamed
from .control import (
    leader_kinematic_law,
    leader_recovery_law,
    saturate,
    tracking_error,
    tracking_error_rate,
    velocity_loop,
)
from .dynamics import BLOWUP, body_accel, bounded, kinematics, rk4_combine, rk4_stage
from .references import path_reference

N_AUX = 10  # per vehicle: V_c (3), F (3), error (3), Lyapunov value (1)
MODE_VELOCITY, MODE_FORCE = 0, 1
RECOVERY_GAIN = 1.0  # 1/s, the leader's heading recovery (threshold: pack.GainsRec.recovery_cos)
# Windows switch the plant discontinuously. An RK4 step must see the inputs of its own interval, so
# its first and last stages read them 1 ns inside it: a window edge on a step boundary is then
# integrated exactly (the step before sees none of it, the step after all of it), whatever the
# rounding of t. An edge strictly inside a step is integrated to first order.
EDGE_TOL = 1e-9  # s


@inlined
def plant_coefficients(t, c, pwin, b):
    """Plant Eq. 2 coefficients of env b at t: nominal ``c`` (9-tuple) times the active windows' factors.

    pwin (B, W, 11) rows: (t0, t1, f_m11, f_m22, f_m33, f_Xu, f_Yv, f_Nr, f_Xuu, f_Yvv, f_Nrr),
    active on t0 <= t < t1 (Section 6's case: 16 on the three masses, 15 <= t < 30 s).
    """
    f0 = f1 = f2 = f3 = f4 = f5 = f6 = f7 = f8 = 1.0
    for w in range(pwin.shape[1]):
        if pwin[b, w, 0] <= t < pwin[b, w, 1]:
            f0 *= pwin[b, w, 2]
            f1 *= pwin[b, w, 3]
            f2 *= pwin[b, w, 4]
            f3 *= pwin[b, w, 5]
            f4 *= pwin[b, w, 6]
            f5 *= pwin[b, w, 7]
            f6 *= pwin[b, w, 8]
            f7 *= pwin[b, w, 9]
            f8 *= pwin[b, w, 10]
    return (c[0] * f0, c[1] * f1, c[2] * f2, c[3] * f3, c[4] * f4, c[5] * f5, c[6] * f6, c[7] * f7, c[8] * f8)


@inlined
def disturbance_force(t, dwin, b):
    """Sum of env b's active disturbance windows, rows (t0, t1, F_u, F_v, tau_r) (N, N, N m)."""
    fu = fv = tr = 0.0
    for w in range(dwin.shape[1]):
        if dwin[b, w, 0] <= t < dwin[b, w, 1]:
            fu += dwin[b, w, 2]
            fv += dwin[b, w, 3]
            tr += dwin[b, w, 4]
    return fu, fv, tr


@inlined
def command_force(u, v, r, uc, vc, rc, duc, dvc, drc, gains, c, fmax, vmax):
    """Eq. 16 for a velocity command: saturate V_c (its rate is zero while clipped), then F.

    Returns (u_c, v_c, r_c, F_u, F_v, tau_r) as actually applied.
    """
    uc, duc = saturate(uc, duc, vmax[0])
    vc, dvc = saturate(vc, dvc, vmax[1])
    rc, drc = saturate(rc, drc, vmax[2])
    fu, fv, tr = velocity_loop(
        u, v, r, uc, vc, rc, duc, dvc, drc, gains.K1, gains.K2, gains.K3,
        c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8],
    )  # fmt: skip
    return (
        uc, vc, rc,
        min(max(fu, -fmax[0]), fmax[0]), min(max(fv, -fmax[1]), fmax[1]), min(max(tr, -fmax[2]), fmax[2]),
    )  # fmt: skip


@inlined
def vehicle_rates(phi, u, v, r, fu, fv, tr, fd, c, cur):
    """Eqs. 1-2 of one vehicle with input F plus disturbance fd: (x', y', phi', u', v', r')."""
    du, dv, dr = body_accel(
        u, v, r, fu + fd[0], fv + fd[1], tr + fd[2], c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
    )
    xd, yd, pd = kinematics(phi, u, v, r)
    return xd + cur[0], yd + cur[1], pd, du, dv, dr


@inlined
def leader_rates(s, ref, gains, c_nom, c_pl, fd, cur, fmax, vmax):
    """The scripted leader: Eqs. 5, 7, 9-10 (corrected) and 16 with the exact V_c', then Eqs. 1-2.

    ref = (x_d, y_d, phi_d, u_d, r_d, u_d', r_d'). Returns the leader's rates (x', y', phi', u',
    v', r') followed by what it applied and saw: V_c (3), F (3), and the tracking error
    (e1, e2, e3) of Eqs. 3-5. s = (x, y, phi, u, v, r). Tuples in and out, so a compiled driver
    keeps the state in registers.
    """
    x, yl, phi, u, v, r = s[0], s[1], s[2], s[3], s[4], s[5]
    e1, e2, e3 = tracking_error(x, yl, phi, ref[0], ref[1], ref[2])
    de1, de2, de3 = tracking_error_rate(e1, e2, e3, u, v, r, ref[3], ref[4])
    if gains.recovery_cos > 0.0 and np.cos(e3) < gains.recovery_cos:
        uc, vc, rc, duc, dvc, drc = leader_recovery_law(e3, de3, ref[4], ref[6], RECOVERY_GAIN)
    else:
        uc, vc, rc, duc, dvc, drc = leader_kinematic_law(
            e1, e2, e3, de1, de2, de3, ref[3], ref[4], ref[5], ref[6], gains.k1, gains.k2, gains.k3, gains.rmap
        )
    uc, vc, rc, fu, fv, tr = command_force(u, v, r, uc, vc, rc, duc, dvc, drc, gains, c_nom, fmax, vmax)
    xd, yd, pd, du, dv, dr = vehicle_rates(phi, u, v, r, fu, fv, tr, fd, c_pl, cur)
    return xd, yd, pd, du, dv, dr, uc, vc, rc, fu, fv, tr, e1, e2, e3


@jitable
def leader_record(aux, x, yl, ref, out, gains):
    """aux[0] = V_c, F, (x - x_d, y - y_d, e3) and U1 (Eq. 11) from a leader_rates result ``out``."""
    aux[0, 0], aux[0, 1], aux[0, 2], aux[0, 3], aux[0, 4], aux[0, 5] = out[6], out[7], out[8], out[9], out[10], out[11]
    e1, e2, e3 = out[12], out[13], out[14]
    aux[0, 6] = x - ref[0]
    aux[0, 7] = yl - ref[1]
    aux[0, 8] = e3
    aux[0, 9] = 0.5 * (gains.k1 * e1 * e1 + gains.k2 * e2 * e2 + gains.k3 * np.tan(e3) ** 2)


@jitable
def leader_rhs(y, dy, aux, ref, gains, c_nom, c_pl, fd, cur, fmax, vmax):
    """:func:`leader_rates` on a flat state: rates to dy[0:6], V_c, F, error and U1 to aux[0]."""
    out = leader_rates((y[0], y[1], y[2], y[3], y[4], y[5]), ref, gains, c_nom, c_pl, fd, cur, fmax, vmax)
    dy[0], dy[1], dy[2], dy[3], dy[4], dy[5] = out[0], out[1], out[2], out[3], out[4], out[5]
    leader_record(aux, y[0], y[1], ref, out, gains)


@inlined
def held_input(u_in, b, j, mode, fmax, vmax):
    """Follower j's input over the hold: its velocity command saturated once (MODE_VELOCITY; with
    V_c' = 0 that is exactly Eq. 16's saturation at every instant) or its clipped force (MODE_FORCE)."""
    lim = vmax if mode == 0 else fmax
    return (
        min(max(u_in[b, j, 0], -lim[0]), lim[0]), min(max(u_in[b, j, 1], -lim[1]), lim[1]),
        min(max(u_in[b, j, 2], -lim[2]), lim[2]),
    )  # fmt: skip


@inlined
def follower_rates(phi, u, v, r, hold, mode, gains, c_nom, c_pl, fd, cur, fmax):
    """A follower under a held input: Eq. 16 with V_c' = 0 (MODE_VELOCITY) or the force itself, then Eqs. 1-2.

    Returns the rates (x', y', phi', u', v', r') and the applied force (F_u, F_v, tau_r).
    """
    fu, fv, tr = velocity_loop(
        u, v, r, hold[0], hold[1], hold[2], 0.0, 0.0, 0.0, gains.K1, gains.K2, gains.K3,
        c_nom[0], c_nom[1], c_nom[2], c_nom[3], c_nom[4], c_nom[5], c_nom[6], c_nom[7], c_nom[8],
    )  # fmt: skip
    if mode != 0:  # force mode: the held (already clipped) force; no branch-local names, for numba's inliner
        fu, fv, tr = hold[0], hold[1], hold[2]
    fu = min(max(fu, -fmax[0]), fmax[0])
    fv = min(max(fv, -fmax[1]), fmax[1])
    tr = min(max(tr, -fmax[2]), fmax[2])
    xd, yd, pd, du, dv, dr = vehicle_rates(phi, u, v, r, fu, fv, tr, fd, c_pl, cur)
    return xd, yd, pd, du, dv, dr, fu, fv, tr


@inlined
def reference_at(t, b, world):
    """Reference of env b at t from its compiled path (pack.WorldRec)."""
    row = world.path_row[b]
    return path_reference(t, world.path_kind[b], world.path_params[b], world.pp_breaks[row], world.pp_coefs[row],
                          world.pp_n[row])  # fmt: skip


def _advance(y, t, u_in, world, gains, plant, limits, mode, h, substeps, aux_out, ok, n_chunks):
    """Integrate B environments over ``substeps`` RK4 steps of ``h`` with held inputs u_in (B, N, 3).

    y (B, 6 + 6N) in place; t (B,) start times; world, gains, plant, limits: the records of
    :mod:`auvform_env.pack`; mode MODE_VELOCITY or MODE_FORCE; aux_out (B, N + 1, 10) receives
    commands/forces at the start of the period; ok[b] is set False on numerical blow-up
    (non-finite or |state| > 1e6).

    Under a zero-order hold the vehicles are decoupled: the leader's autopilot reads only the
    path, and a follower's Eq. 16 loop only its own state and held command. Classic RK4 on the
    coupled state is therefore exactly RK4 on each vehicle on its own, which is how it is done
    here: one vehicle at a time, its state in registers (scalars and tuples, no array traffic),
    with the reference, plant coefficients and disturbance at the stage times computed once per env.
    Environments are independent and split into ``n_chunks`` contiguous chunks, each with its
    own scratch, run in parallel by :data:`advance_parallel` (results identical for any chunking).
    """
    nb = y.shape[0]
    n = u_in.shape[1]
    c_nom, fmax, vmax = plant, limits.force, limits.speed
    pwin, dwin, cur_a = world.pwin, world.dwin, world.cur
    size = (nb + n_chunks - 1) // n_chunks
    nt = 2 * substeps + 1  # stage times t + i h/2
    for chunk in prange(n_chunks):
        refs = np.empty((nt, 7))  # the reference at every stage time
        # per substep and stage time (start, middle, end; EDGE_TOL inside): plant coefficients (9), disturbance (3)
        stage = np.empty((substeps, 3, 12))
        for b in range(chunk * size, min(nb, (chunk + 1) * size)):
            good = True
            cur = (cur_a[b, 0], cur_a[b, 1])
            for i in range(nt):
                rq = reference_at(t[b] + i * (0.5 * h), b, world)
                for q in range(7):
                    refs[i, q] = rq[q]
            for k in range(substeps):
                tk = t[b] + k * h
                for q in range(3):
                    tq = tk + EDGE_TOL if q == 0 else (tk + 0.5 * h if q == 1 else tk + h - EDGE_TOL)
                    cq = plant_coefficients(tq, c_nom, pwin, b)
                    fq = disturbance_force(tq, dwin, b)
                    for i in range(9):
                        stage[k, q, i] = cq[i]
                    stage[k, q, 9], stage[k, q, 10], stage[k, q, 11] = fq[0], fq[1], fq[2]
            # the leader; RK4 stage st is evaluated at s + w k_(st-1), time index 2k + (st + 1) // 2
            s = (y[b, 0], y[b, 1], y[b, 2], y[b, 3], y[b, 4], y[b, 5])
            for k in range(substeps):
                kp = acc = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                for st in range(4):
                    q = (st + 1) // 2  # 0, 1, 1, 2: start, middle, middle, end
                    o = leader_rates(rk4_stage(s, kp, 0.5 * h * q), _ref(refs, 2 * k + q), gains, c_nom,
                                     _coef(stage, k, q), _dist(stage, k, q), cur, fmax, vmax)  # fmt: skip
                    if k == 0 and st == 0:
                        leader_record(aux_out[b], s[0], s[1], _ref(refs, 0), o, gains)
                    kp = (o[0], o[1], o[2], o[3], o[4], o[5])
                    acc = rk4_stage(acc, kp, 2.0 if st == 1 or st == 2 else 1.0)
                s = rk4_stage(s, acc, h / 6.0)
                if not bounded(s, BLOWUP):
                    good = False
                    break
            y[b, 0], y[b, 1], y[b, 2], y[b, 3], y[b, 4], y[b, 5] = s
            # the followers (stages unrolled: the follower RHS is small and this loop is the bulk of the work)
            for j in range(n):
                o = 6 + 6 * j
                hold = held_input(u_in, b, j, mode, fmax, vmax)
                s = (y[b, o], y[b, o + 1], y[b, o + 2], y[b, o + 3], y[b, o + 4], y[b, o + 5])
                for k in range(substeps):
                    c0, ch, c1 = _coef(stage, k, 0), _coef(stage, k, 1), _coef(stage, k, 2)
                    f0, fh, f1 = _dist(stage, k, 0), _dist(stage, k, 1), _dist(stage, k, 2)
                    o1 = follower_rates(s[2], s[3], s[4], s[5], hold, mode, gains, c_nom, c0, f0, cur, fmax)
                    if k == 0:
                        if mode == 0:
                            aux_out[b, j + 1, 0], aux_out[b, j + 1, 1], aux_out[b, j + 1, 2] = hold
                        else:
                            aux_out[b, j + 1, 0] = aux_out[b, j + 1, 1] = aux_out[b, j + 1, 2] = np.nan
                        aux_out[b, j + 1, 3], aux_out[b, j + 1, 4], aux_out[b, j + 1, 5] = o1[6], o1[7], o1[8]
                    k1 = (o1[0], o1[1], o1[2], o1[3], o1[4], o1[5])
                    q = rk4_stage(s, k1, 0.5 * h)
                    o2 = follower_rates(q[2], q[3], q[4], q[5], hold, mode, gains, c_nom, ch, fh, cur, fmax)
                    k2 = (o2[0], o2[1], o2[2], o2[3], o2[4], o2[5])
                    q = rk4_stage(s, k2, 0.5 * h)
                    o3 = follower_rates(q[2], q[3], q[4], q[5], hold, mode, gains, c_nom, ch, fh, cur, fmax)
                    k3 = (o3[0], o3[1], o3[2], o3[3], o3[4], o3[5])
                    q = rk4_stage(s, k3, h)
                    o4 = follower_rates(q[2], q[3], q[4], q[5], hold, mode, gains, c_nom, c1, f1, cur, fmax)
                    k4 = (o4[0], o4[1], o4[2], o4[3], o4[4], o4[5])
                    s = rk4_combine(s, k1, k2, k3, k4, h)
                    if not bounded(s, BLOWUP):
                        good = False
                        break
                y[b, o], y[b, o + 1], y[b, o + 2], y[b, o + 3], y[b, o + 4], y[b, o + 5] = s
            ok[b] = good


@inlined
def _ref(refs, i):
    return refs[i, 0], refs[i, 1], refs[i, 2], refs[i, 3], refs[i, 4], refs[i, 5], refs[i, 6]


@inlined
def _coef(stage, k, q):
    p = stage[k, q]
    return p[0], p[1], p[2], p[3], p[4], p[5], p[6], p[7], p[8]


@inlined
def _dist(stage, k, q):
    return stage[k, q, 9], stage[k, q, 10], stage[k, q, 11]


advance = kernel(_advance)
advance_parallel = parallel_kernel(renamed(_advance, "_advance_parallel"))
