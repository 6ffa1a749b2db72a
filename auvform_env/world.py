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

import types

import numpy as np

from ._jit import jitable, kernel, parallel_kernel, prange
from .control import (
    leader_kinematic_law,
    leader_recovery_law,
    saturate,
    tracking_error,
    tracking_error_rate,
    velocity_loop,
)
from .dynamics import BLOWUP, body_accel, kinematics, rk4_point, rk4_update
from .references import radial_reference

N_AUX = 10  # per vehicle: V_c (3), F (3), error (3), Lyapunov value (1)
MODE_VELOCITY, MODE_FORCE = 0, 1
# gains vector: k1, k2, k3 (Eq. 9), K1, K2, K3 (Eq. 16), gamma1-3 (Eq. 27), a, and the leader's
# heading-recovery threshold on cos e3 (0 = off, the paper's law everywhere).
RECOVERY_COS = 0.2  # engage below cos e3 = 0.2 (|e3| > 1.37 rad); Section 6 runs peak at 1.25 rad
RECOVERY_GAIN = 1.0  # 1/s


def gains_vector(g, leader_recovery: bool) -> np.ndarray:
    """The kernels' gains vector from a :class:`~auvform_env.params.Gains`."""
    return np.array([*g.k, *g.K, *g.gamma, g.a, RECOVERY_COS if leader_recovery else 0.0], dtype=float)


@jitable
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


@jitable
def disturbance_force(t, dwin, b):
    """Sum of env b's active disturbance windows, rows (t0, t1, F_u, F_v, tau_r) (N, N, N m)."""
    fu = fv = tr = 0.0
    for w in range(dwin.shape[1]):
        if dwin[b, w, 0] <= t < dwin[b, w, 1]:
            fu += dwin[b, w, 2]
            fv += dwin[b, w, 3]
            tr += dwin[b, w, 4]
    return fu, fv, tr


@jitable
def command_force(u, v, r, uc, vc, rc, duc, dvc, drc, gains, c, fmax, vmax):
    """Eq. 16 for a velocity command: saturate V_c (its rate is zero while clipped), then F.

    Returns (u_c, v_c, r_c, F_u, F_v, tau_r) as actually applied.
    """
    uc, duc = saturate(uc, duc, vmax[0])
    vc, dvc = saturate(vc, dvc, vmax[1])
    rc, drc = saturate(rc, drc, vmax[2])
    fu, fv, tr = velocity_loop(
        u, v, r, uc, vc, rc, duc, dvc, drc, gains[3], gains[4], gains[5],
        c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8],
    )  # fmt: skip
    return (
        uc, vc, rc,
        min(max(fu, -fmax[0]), fmax[0]), min(max(fv, -fmax[1]), fmax[1]), min(max(tr, -fmax[2]), fmax[2]),
    )  # fmt: skip


@jitable
def vehicle_rates(phi, u, v, r, fu, fv, tr, fd, c, cur):
    """Eqs. 1-2 of one vehicle with input F plus disturbance fd: (x', y', phi', u', v', r')."""
    du, dv, dr = body_accel(
        u, v, r, fu + fd[0], fv + fd[1], tr + fd[2], c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
    )
    xd, yd, pd = kinematics(phi, u, v, r)
    return xd + cur[0], yd + cur[1], pd, du, dv, dr


@jitable
def leader_rhs(y, dy, aux, ref, gains, rmap, c_nom, c_pl, fd, cur, fmax, vmax):
    """The scripted leader: Eqs. 5, 7, 9-10 (corrected) and 16 with the exact V_c', then Eqs. 1-2.

    ref = (x_d, y_d, phi_d, u_d, r_d, u_d', r_d'). Writes the leader's rates to dy[0:6] and to
    aux[0] its V_c, F, tracking error (x - x_d, y - y_d, phi - phi_d) and U1 (Eq. 11).
    """
    x, yl, phi, u, v, r = y[0], y[1], y[2], y[3], y[4], y[5]
    e1, e2, e3 = tracking_error(x, yl, phi, ref[0], ref[1], ref[2])
    de1, de2, de3 = tracking_error_rate(e1, e2, e3, u, v, r, ref[3], ref[4])
    if gains[10] > 0.0 and np.cos(e3) < gains[10]:
        uc, vc, rc, duc, dvc, drc = leader_recovery_law(e3, de3, ref[4], ref[6], RECOVERY_GAIN)
    else:
        uc, vc, rc, duc, dvc, drc = leader_kinematic_law(
            e1, e2, e3, de1, de2, de3, ref[3], ref[4], ref[5], ref[6], gains[0], gains[1], gains[2], rmap
        )
    uc, vc, rc, fu, fv, tr = command_force(u, v, r, uc, vc, rc, duc, dvc, drc, gains, c_nom, fmax, vmax)
    dy[0], dy[1], dy[2], dy[3], dy[4], dy[5] = vehicle_rates(phi, u, v, r, fu, fv, tr, fd, c_pl, cur)
    aux[0, 0], aux[0, 1], aux[0, 2], aux[0, 3], aux[0, 4], aux[0, 5] = uc, vc, rc, fu, fv, tr
    aux[0, 6] = x - ref[0]
    aux[0, 7] = yl - ref[1]
    aux[0, 8] = e3
    aux[0, 9] = 0.5 * (gains[0] * e1 * e1 + gains[1] * e2 * e2 + gains[2] * np.tan(e3) ** 2)


@jitable
def zoh_rhs(t, y, dy, aux, ref, u_in, b, mode, gains, rmap, c_nom, c_pl, fd, cur, fmax, vmax):
    """One environment (index b of u_in) with followers under zero-order-hold inputs u_in[b] (N, 3).

    mode MODE_VELOCITY: u_in are velocity commands, turned into forces by Eq. 16 with
    V_c' = 0 (the command is constant over the hold); MODE_FORCE: u_in are (F_u, F_v, tau_r),
    clipped to the force limits. State: leader then (x_i, y_i, phi_i, u_i, v_i, r_i) per follower.
    """
    leader_rhs(y, dy, aux, ref, gains, rmap, c_nom, c_pl, fd, cur, fmax, vmax)
    for j in range(u_in.shape[1]):
        o = 6 + 6 * j
        if mode == 0:
            uc, vc, rc, fu, fv, tr = command_force(
                y[o + 3], y[o + 4], y[o + 5], u_in[b, j, 0], u_in[b, j, 1], u_in[b, j, 2], 0.0, 0.0, 0.0,
                gains, c_nom, fmax, vmax,
            )  # fmt: skip
        else:
            uc = vc = rc = np.nan
            fu = min(max(u_in[b, j, 0], -fmax[0]), fmax[0])
            fv = min(max(u_in[b, j, 1], -fmax[1]), fmax[1])
            tr = min(max(u_in[b, j, 2], -fmax[2]), fmax[2])
        aux[j + 1, 0], aux[j + 1, 1], aux[j + 1, 2] = uc, vc, rc
        aux[j + 1, 3], aux[j + 1, 4], aux[j + 1, 5] = fu, fv, tr
        dy[o], dy[o + 1], dy[o + 2], dy[o + 3], dy[o + 4], dy[o + 5] = vehicle_rates(
            y[o + 2], y[o + 3], y[o + 4], y[o + 5], fu, fv, tr, fd, c_pl, cur
        )


@jitable
def reference_at(t, b, k, path_params, ref_table):
    """Reference of env b at t: analytic for a radial path, else row k of its precomputed table."""
    if path_params[b, 0] == path_params[b, 0]:  # not NaN: a RadialPath
        return radial_reference(
            t, path_params[b, 0], path_params[b, 1], path_params[b, 2], path_params[b, 3], path_params[b, 4],
            path_params[b, 5],
        )  # fmt: skip
    r = ref_table[b, k]
    return r[0], r[1], r[2], r[3], r[4], r[5], r[6]


def _advance(y, t, path_params, ref_table, u_in, mode, gains_a, rmap, c_a, pwin, dwin, cur_a, fmax_a, vmax_a,
             h, substeps, aux_out, ok, n_chunks):  # fmt: skip
    """Integrate B environments over ``substeps`` RK4 steps of ``h`` with held inputs u_in (B, N, 3).

    y (B, 6 + 6N) in place; t (B,) start times; path_params (B, 6) RadialPath parameters (NaN
    rows use ref_table (B, 2 substeps + 1, 7), the reference every h/2 from t); aux_out
    (B, N + 1, 10) receives commands/forces at the start of the period; ok[b] is set False on
    numerical blow-up (non-finite or |state| > 1e6). Environments are independent: they are
    split into ``n_chunks`` contiguous chunks, each with its own scratch, run in parallel by
    :data:`advance_parallel` (results are identical for any chunking).
    """
    nb, ns = y.shape
    n = u_in.shape[1]
    gains = (gains_a[0], gains_a[1], gains_a[2], gains_a[3], gains_a[4], gains_a[5], gains_a[6], gains_a[7],
             gains_a[8], gains_a[9], gains_a[10])  # fmt: skip
    c_nom = (c_a[0], c_a[1], c_a[2], c_a[3], c_a[4], c_a[5], c_a[6], c_a[7], c_a[8])
    fmax = (fmax_a[0], fmax_a[1], fmax_a[2])
    vmax = (vmax_a[0], vmax_a[1], vmax_a[2])
    size = (nb + n_chunks - 1) // n_chunks
    for chunk in prange(n_chunks):
        k1 = np.empty(ns)
        k2 = np.empty(ns)
        k3 = np.empty(ns)
        k4 = np.empty(ns)
        yt = np.empty(ns)
        yb = np.empty(ns)
        aux = np.empty((n + 1, N_AUX))
        for b in range(chunk * size, min(nb, (chunk + 1) * size)):
            ok[b] = True
            cur = (cur_a[b, 0], cur_a[b, 1])
            for i in range(ns):
                yb[i] = y[b, i]
            for k in range(substeps):
                tk = t[b] + k * h
                th = tk + 0.5 * h
                t1 = tk + h
                ref0 = reference_at(tk, b, 2 * k, path_params, ref_table)
                refh = reference_at(th, b, 2 * k + 1, path_params, ref_table)
                ref1 = reference_at(t1, b, 2 * k + 2, path_params, ref_table)
                c0 = plant_coefficients(tk, c_nom, pwin, b)
                ch = plant_coefficients(th, c_nom, pwin, b)
                c1 = plant_coefficients(t1, c_nom, pwin, b)
                fd0 = disturbance_force(tk, dwin, b)
                fdh = disturbance_force(th, dwin, b)
                fd1 = disturbance_force(t1, dwin, b)
                zoh_rhs(tk, yb, k1, aux, ref0, u_in, b, mode, gains, rmap, c_nom, c0, fd0, cur, fmax, vmax)
                if k == 0:
                    aux_out[b] = aux
                rk4_point(yt, yb, 0.5 * h, k1)
                zoh_rhs(th, yt, k2, aux, refh, u_in, b, mode, gains, rmap, c_nom, ch, fdh, cur, fmax, vmax)
                rk4_point(yt, yb, 0.5 * h, k2)
                zoh_rhs(th, yt, k3, aux, refh, u_in, b, mode, gains, rmap, c_nom, ch, fdh, cur, fmax, vmax)
                rk4_point(yt, yb, h, k3)
                zoh_rhs(t1, yt, k4, aux, ref1, u_in, b, mode, gains, rmap, c_nom, c1, fd1, cur, fmax, vmax)
                ok[b] = rk4_update(yb, k1, k2, k3, k4, h, BLOWUP)
                if not ok[b]:
                    break
            for i in range(ns):
                y[b, i] = yb[i]


def _renamed(fn, name):
    """The same function under another name: numba's disk cache is keyed by the qualified name, and the
    serial and parallel compilations of one function would otherwise overwrite each other's entry."""
    g = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    g.__qualname__ = name
    g.__doc__ = fn.__doc__
    return g


advance = kernel(_advance)
advance_parallel = parallel_kernel(_renamed(_advance, "_advance_parallel"))
