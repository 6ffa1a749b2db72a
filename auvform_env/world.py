"""The world's compiled pieces: windows, the leader (autopilot + plant), a vehicle under Eq. 16.

Everything a follower cannot choose lives here: the Eq. 2 plant with its disturbance and
parameter windows and current, the scripted leader (Eqs. 3-10 + 16 on the scenario's path),
and the velocity loop (Eq. 16) that turns a follower's velocity command into forces.
``advance`` integrates B environments over one control period with zero-order-hold follower
inputs; :mod:`baselines.closed_loop` reuses the same pieces with the formation law evaluated
inside the integrator.
"""

from __future__ import annotations

import numpy as np

from ._jit import kernel
from .control import leader_kinematic_law, saturate, tracking_error, tracking_error_rate, velocity_loop
from .dynamics import body_accel, kinematics

N_AUX = 10  # per vehicle: V_c (3), F (3), error (3), Lyapunov value (1)
MODE_VELOCITY, MODE_FORCE = 0, 1


@kernel
def plant_coefficients(t, c_nom, pwin, out):
    """Plant Eq. 2 coefficients at t: nominal times the factors of every active window.

    pwin rows: (t0, t1, f_m11, f_m22, f_m33, f_Xu, f_Yv, f_Nr, f_Xuu, f_Yvv, f_Nrr), active on
    t0 <= t < t1 (the Section 6 case is one row with 16 on the three masses, 15 <= t < 30 s).
    """
    for i in range(9):
        out[i] = c_nom[i]
    for w in range(pwin.shape[0]):
        if pwin[w, 0] <= t < pwin[w, 1]:
            for i in range(9):
                out[i] *= pwin[w, 2 + i]


@kernel
def disturbance_force(t, dwin, out):
    """Sum of active disturbance windows, rows (t0, t1, F_u, F_v, tau_r) (N, N, N m)."""
    out[0] = 0.0
    out[1] = 0.0
    out[2] = 0.0
    for w in range(dwin.shape[0]):
        if dwin[w, 0] <= t < dwin[w, 1]:
            out[0] += dwin[w, 2]
            out[1] += dwin[w, 3]
            out[2] += dwin[w, 4]


@kernel
def command_force(u, v, r, uc, vc, rc, duc, dvc, drc, gains, c, fmax, vmax, out):
    """Eq. 16 for a velocity command: saturate V_c (its rate is zero while clipped), then F.

    Writes (u_c, v_c, r_c, F_u, F_v, tau_r) to out[0:6] as actually applied.
    """
    uc, duc = saturate(uc, duc, vmax[0])
    vc, dvc = saturate(vc, dvc, vmax[1])
    rc, drc = saturate(rc, drc, vmax[2])
    fu, fv, tr = velocity_loop(
        u, v, r, uc, vc, rc, duc, dvc, drc, gains[3], gains[4], gains[5],
        c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8],
    )  # fmt: skip
    out[0] = uc
    out[1] = vc
    out[2] = rc
    out[3] = min(max(fu, -fmax[0]), fmax[0])
    out[4] = min(max(fv, -fmax[1]), fmax[1])
    out[5] = min(max(tr, -fmax[2]), fmax[2])


@kernel
def vehicle_rhs(y, o, fu, fv, tr, fd, c, cur, dy):
    """Eqs. 1-2 for the vehicle at y[o:o+6] (input F + disturbance), written to dy[o:o+6]."""
    phi, u, v, r = y[o + 2], y[o + 3], y[o + 4], y[o + 5]
    du, dv, dr = body_accel(
        u, v, r, fu + fd[0], fv + fd[1], tr + fd[2], c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
    )
    xd, yd, pd = kinematics(phi, u, v, r)
    dy[o] = xd + cur[0]
    dy[o + 1] = yd + cur[1]
    dy[o + 2] = pd
    dy[o + 3] = du
    dy[o + 4] = dv
    dy[o + 5] = dr


@kernel
def leader_rhs(y, dy, aux, ref, gains, rmap, c_nom, c_pl, fd, cur, fmax, vmax):
    """The scripted leader: Eqs. 5, 7, 9-10 (corrected) and 16 with the exact V_c', then Eq. 1-2.

    ref = (x_d, y_d, phi_d, u_d, r_d, u_d', r_d'). Fills aux[0] with V_c, F, the tracking
    error (x - x_d, y - y_d, phi - phi_d) and U1 (Eq. 11).
    """
    x, yl, phi, u, v, r = y[0], y[1], y[2], y[3], y[4], y[5]
    e1, e2, e3 = tracking_error(x, yl, phi, ref[0], ref[1], ref[2])
    de1, de2, de3 = tracking_error_rate(e1, e2, e3, u, v, r, ref[3], ref[4])
    uc, vc, rc, duc, dvc, drc = leader_kinematic_law(
        e1, e2, e3, de1, de2, de3, ref[3], ref[4], ref[5], ref[6], gains[0], gains[1], gains[2], rmap
    )
    command_force(u, v, r, uc, vc, rc, duc, dvc, drc, gains, c_nom, fmax, vmax, aux[0])
    vehicle_rhs(y, 0, aux[0, 3], aux[0, 4], aux[0, 5], fd, c_pl, cur, dy)
    aux[0, 6] = x - ref[0]
    aux[0, 7] = yl - ref[1]
    aux[0, 8] = e3
    aux[0, 9] = 0.5 * (gains[0] * e1 * e1 + gains[1] * e2 * e2 + gains[2] * np.tan(e3) ** 2)


@kernel
def zoh_rhs(t, y, dy, aux, ref, u_in, mode, gains, rmap, c_nom, c_pl, fd, cur, fmax, vmax):
    """One environment with followers under zero-order-hold inputs u_in (N, 3).

    mode MODE_VELOCITY: u_in are velocity commands, turned into forces by Eq. 16 with
    V_c' = 0 (the command is constant over the hold); MODE_FORCE: u_in are (F_u, F_v, tau_r),
    clipped to the force limits. State: leader then (x_i, y_i, phi_i, u_i, v_i, r_i) per follower.
    """
    leader_rhs(y, dy, aux, ref, gains, rmap, c_nom, c_pl, fd, cur, fmax, vmax)
    for j in range(u_in.shape[0]):
        o = 6 + 6 * j
        if mode == 0:
            command_force(
                y[o + 3], y[o + 4], y[o + 5], u_in[j, 0], u_in[j, 1], u_in[j, 2], 0.0, 0.0, 0.0,
                gains, c_nom, fmax, vmax, aux[j + 1],
            )  # fmt: skip
        else:
            for k in range(3):
                aux[j + 1, k] = np.nan
                aux[j + 1, 3 + k] = min(max(u_in[j, k], -fmax[k]), fmax[k])
        vehicle_rhs(y, o, aux[j + 1, 3], aux[j + 1, 4], aux[j + 1, 5], fd, c_pl, cur, dy)


@kernel
def advance(y, t, ref, u_in, mode, gains, rmap, c_nom, pwin, dwin, cur, fmax, vmax, h, substeps, aux_out, ok):
    """Integrate B environments over ``substeps`` RK4 steps of ``h`` with held inputs.

    y (B, 6 + 6N) in place; t (B,) start times; ref (B, 2 substeps + 1, 7) the reference every
    h/2 from t; u_in (B, N, 3); aux_out (B, N + 1, 10) receives commands/forces at the start of
    the period; ok[b] is set False on numerical blow-up (non-finite or |state| > 1e6).
    """
    nb, ns = y.shape
    n = u_in.shape[1]
    k1 = np.empty(ns)
    k2 = np.empty(ns)
    k3 = np.empty(ns)
    k4 = np.empty(ns)
    yt = np.empty(ns)
    aux = np.empty((n + 1, N_AUX))
    c_pl = np.empty(9)
    fd = np.empty(3)
    for b in range(nb):
        ok[b] = True
        yb = y[b]
        for k in range(substeps):
            tk = t[b] + k * h
            plant_coefficients(tk, c_nom, pwin[b], c_pl)
            disturbance_force(tk, dwin[b], fd)
            zoh_rhs(tk, yb, k1, aux, ref[b, 2 * k], u_in[b], mode, gains, rmap, c_nom, c_pl, fd, cur[b], fmax, vmax)
            if k == 0:
                aux_out[b] = aux
            th = tk + 0.5 * h
            plant_coefficients(th, c_nom, pwin[b], c_pl)
            disturbance_force(th, dwin[b], fd)
            for i in range(ns):
                yt[i] = yb[i] + 0.5 * h * k1[i]
            zoh_rhs(th, yt, k2, aux, ref[b, 2 * k + 1], u_in[b], mode, gains, rmap, c_nom, c_pl, fd, cur[b], fmax, vmax)
            for i in range(ns):
                yt[i] = yb[i] + 0.5 * h * k2[i]
            zoh_rhs(th, yt, k3, aux, ref[b, 2 * k + 1], u_in[b], mode, gains, rmap, c_nom, c_pl, fd, cur[b], fmax, vmax)
            t1 = tk + h
            plant_coefficients(t1, c_nom, pwin[b], c_pl)
            disturbance_force(t1, dwin[b], fd)
            for i in range(ns):
                yt[i] = yb[i] + h * k3[i]
            zoh_rhs(t1, yt, k4, aux, ref[b, 2 * k + 2], u_in[b], mode, gains, rmap, c_nom, c_pl, fd, cur[b], fmax, vmax)
            for i in range(ns):
                yb[i] += (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
                if not (abs(yb[i]) < 1e6):
                    ok[b] = False
            if not ok[b]:
                break
