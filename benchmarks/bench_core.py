"""Throughput of the core: closed-loop simulation against the bare Eq. 2 RK4 step as a ceiling.

Prints one table:

(a) one Formation 1 closed-loop run of 60 s (after warm-up; best of 3): wall s per simulated s;
(b) a batch of B Formation 1 environments (``simulate_batch`` of B copies): vehicle-steps/s,
    where vehicle-steps = envs x vehicles x RK4 steps;
(c) the ceiling: a compiled RK4 loop of Eq. 1-2 alone (``kinematics`` + ``body_accel``, the same
    jitable functions the closed loop calls) for the same vehicles and steps, constant forces;
    and the ratio closed loop / bare;
(d) numpy-batched ``plant_rhs`` + ``rk4_step`` over (B x vehicles, 6) arrays, as another reference.

Targets (issue "Foundation"): (a) under 1 s wall for the 60 s run; (b) at least 1/3 of the bare
rate. Three ceilings are printed: the compiled loop with each vehicle's state in registers (c), the
same compiled dynamics in the closed loop's integrator layout (c'), and the numpy batched step (d).

Usage: ``python benchmarks/bench_core.py [--envs 1024] [--seconds 10] [--record-dt 0.1]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from auvform_env._jit import HAVE_NUMBA, kernel  # noqa: E402
from auvform_env.dynamics import body_accel, kinematics, plant_rhs, rk4_step  # noqa: E402
from auvform_env.params import VehicleParams  # noqa: E402
from auvform_env.scenarios import get_scenario  # noqa: E402
from auvform_env.world import vehicle_rates  # noqa: E402
from baselines.closed_loop import DEFAULT_H, simulate, simulate_batch  # noqa: E402


@kernel
def bare_rk4(states, forces, c, h, n_steps):
    """RK4 of Eq. 1-2 for every row of states (V, 6) under constant forces (V, 3); in place."""
    m11, m22, m33, xu, yv, nr, xuu, yvv, nrr = c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8]
    for i in range(states.shape[0]):
        x, y, p, u, v, r = states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4], states[i, 5]
        fu, fv, tr = forces[i, 0], forces[i, 1], forces[i, 2]
        for _ in range(n_steps):
            dx1, dy1, dp1 = kinematics(p, u, v, r)
            du1, dv1, dr1 = body_accel(u, v, r, fu, fv, tr, m11, m22, m33, xu, yv, nr, xuu, yvv, nrr)
            p2, u2, v2, r2 = p + 0.5 * h * dp1, u + 0.5 * h * du1, v + 0.5 * h * dv1, r + 0.5 * h * dr1
            dx2, dy2, dp2 = kinematics(p2, u2, v2, r2)
            du2, dv2, dr2 = body_accel(u2, v2, r2, fu, fv, tr, m11, m22, m33, xu, yv, nr, xuu, yvv, nrr)
            p3, u3, v3, r3 = p + 0.5 * h * dp2, u + 0.5 * h * du2, v + 0.5 * h * dv2, r + 0.5 * h * dr2
            dx3, dy3, dp3 = kinematics(p3, u3, v3, r3)
            du3, dv3, dr3 = body_accel(u3, v3, r3, fu, fv, tr, m11, m22, m33, xu, yv, nr, xuu, yvv, nrr)
            p4, u4, v4, r4 = p + h * dp3, u + h * du3, v + h * dv3, r + h * dr3
            dx4, dy4, dp4 = kinematics(p4, u4, v4, r4)
            du4, dv4, dr4 = body_accel(u4, v4, r4, fu, fv, tr, m11, m22, m33, xu, yv, nr, xuu, yvv, nrr)
            w = h / 6.0
            x += w * (dx1 + 2.0 * dx2 + 2.0 * dx3 + dx4)
            y += w * (dy1 + 2.0 * dy2 + 2.0 * dy3 + dy4)
            p += w * (dp1 + 2.0 * dp2 + 2.0 * dp3 + dp4)
            u += w * (du1 + 2.0 * du2 + 2.0 * du3 + du4)
            v += w * (dv1 + 2.0 * dv2 + 2.0 * dv3 + dv4)
            r += w * (dr1 + 2.0 * dr2 + 2.0 * dr3 + dr4)
        states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4], states[i, 5] = x, y, p, u, v, r


@kernel
def bare_rk4_layout(y0, forces, c_a, h, n_steps):
    """The closed loop's integrator with the controllers removed: same flat per-env state, stage arrays
    and vehicle loop (world.vehicle_rates under constant forces), for y0 (B, 6 V) and forces (B, V, 3)."""
    nb, ns = y0.shape
    nv = ns // 6
    c = (c_a[0], c_a[1], c_a[2], c_a[3], c_a[4], c_a[5], c_a[6], c_a[7], c_a[8])
    fd = (0.0, 0.0, 0.0)
    cur = (0.0, 0.0)
    k1 = np.empty(ns)
    k2 = np.empty(ns)
    k3 = np.empty(ns)
    k4 = np.empty(ns)
    yt = np.empty(ns)
    y = np.empty(ns)
    for b in range(nb):
        for i in range(ns):
            y[i] = y0[b, i]
        for _ in range(n_steps):
            for stage in range(4):
                src = y
                if stage > 0:
                    w = 0.5 * h if stage < 3 else h
                    prev = k1 if stage == 1 else (k2 if stage == 2 else k3)
                    for i in range(ns):
                        yt[i] = y[i] + w * prev[i]
                    src = yt
                dst = k1 if stage == 0 else (k2 if stage == 1 else (k3 if stage == 2 else k4))
                for j in range(nv):
                    o = 6 * j
                    dst[o], dst[o + 1], dst[o + 2], dst[o + 3], dst[o + 4], dst[o + 5] = vehicle_rates(
                        src[o + 2], src[o + 3], src[o + 4], src[o + 5], forces[b, j, 0], forces[b, j, 1],
                        forces[b, j, 2], fd, c, cur,
                    )  # fmt: skip
            for i in range(ns):
                y[i] += (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        for i in range(ns):
            y0[b, i] = y[i]


def best_of(fn, repeats=3):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=1024, help="batch size for (b)-(d)")
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per env in (b)-(c)")
    ap.add_argument("--record-dt", type=float, default=0.1, help="recording interval of (b) (s)")
    ap.add_argument("--numpy-steps", type=int, default=200, help="RK4 steps of (d)")
    args = ap.parse_args(argv)

    h = DEFAULT_H
    sc = get_scenario("F1")
    n_veh = sc.n_followers + 1
    print(f"numba: {'on' if HAVE_NUMBA else 'OFF'}; RK4 step h = {h:g} s; Formation 1 ({n_veh} vehicles)")
    rows = []

    # (a) one 60 s run
    t0 = time.perf_counter()
    simulate(sc, duration=4 * h)
    compile_s = time.perf_counter() - t0
    wall = best_of(lambda: simulate(sc, duration=60.0))
    steps = int(round(60.0 / h))
    rows.append(
        (
            "(a) closed loop, 1 env x 60 s",
            f"{wall:.3f} s wall = {wall / 60.0:.2e} wall s / sim s",
            f"{n_veh * steps / wall:.3g}",
            "target < 1 s: " + ("PASS" if wall < 1.0 else "FAIL"),
        )
    )

    # (b) batch of B envs
    B = args.envs
    steps_b = int(round(args.seconds / h))
    batch = [sc] * B
    simulate_batch(batch[:2], duration=4 * h, record_dt=args.record_dt)
    wall_b = best_of(lambda: simulate_batch(batch, duration=args.seconds, record_dt=args.record_dt), repeats=2)
    vs_b = B * n_veh * steps_b / wall_b
    rows.append(
        (
            f"(b) closed loop, {B} envs x {args.seconds:g} s",
            f"{wall_b:.3f} s wall (record every {args.record_dt:g} s)",
            f"{vs_b:.3g}",
            "",
        )
    )

    # (c) bare compiled RK4 of Eq. 1-2, same vehicles and steps
    c = VehicleParams().coefficients().astype(float)
    rng = np.random.default_rng(0)
    s0 = np.zeros((B * n_veh, 6))
    s0[:, 3] = 1.0
    nv = B * n_veh
    forces = np.column_stack([rng.uniform(100, 400, nv), rng.uniform(-50, 50, nv), np.full(nv, 5.0)])
    bare_rk4(s0[:2].copy(), forces[:2], c, h, 2)  # compile
    wall_c = best_of(lambda: bare_rk4(s0.copy(), forces, c, h, steps_b), repeats=2)
    vs_c = B * n_veh * steps_b / wall_c
    ratio = vs_b / vs_c
    rows.append(
        (
            f"(c) bare Eq. 2 RK4 (numba), {B * n_veh} vehicles",
            f"{wall_c:.3f} s wall",
            f"{vs_c:.3g}",
            f"(b)/(c) = {ratio:.2f}; target >= 0.33: " + ("PASS" if ratio >= 1 / 3 else "FAIL"),
        )
    )

    # (c') the same bare dynamics in the closed loop's integrator layout
    yl = np.zeros((B, 6 * n_veh))
    yl[:, 3::6] = 1.0
    fl = forces.reshape(B, n_veh, 3).copy()
    bare_rk4_layout(yl[:2].copy(), fl[:2], c, h, 2)  # compile
    wall_l = best_of(lambda: bare_rk4_layout(yl.copy(), fl, c, h, steps_b), repeats=2)
    vs_l = B * n_veh * steps_b / wall_l
    rows.append(
        (
            "(c') bare Eq. 2 RK4, closed-loop layout",
            f"{wall_l:.3f} s wall",
            f"{vs_l:.3g}",
            f"(b)/(c') = {vs_b / vs_l:.2f}; target >= 0.33: " + ("PASS" if vs_b / vs_l >= 1 / 3 else "FAIL"),
        )
    )

    # (d) numpy-batched plant_rhs + rk4_step
    state = np.zeros((B * n_veh, 6))
    state[:, 3] = 1.0

    def f(_t, y):
        return plant_rhs(y, forces, c)

    def run_numpy():
        y = state.copy()
        for k in range(args.numpy_steps):
            y = rk4_step(f, k * h, y, h)
        return y

    run_numpy()
    wall_d = best_of(run_numpy, repeats=2)
    vs_d = B * n_veh * args.numpy_steps / wall_d
    rows.append(
        (
            f"(d) numpy plant_rhs + rk4_step, ({B * n_veh}, 6)",
            f"{wall_d:.3f} s wall for {args.numpy_steps} steps",
            f"{vs_d:.3g}",
            f"(b)/(d) = {vs_b / vs_d:.2f}; target >= 0.33 vs the numpy step: "
            + ("PASS" if vs_b / vs_d >= 1 / 3 else "FAIL"),
        )
    )

    head = ("benchmark", "wall time", "vehicle-steps/s", "note")
    widths = [max(len(r[i]) for r in [*rows, head]) for i in range(4)]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    print(f"(kernel load/compile before (a): {compile_s:.2f} s)")
    print(line.format(*head))
    print(line.format(*("-" * w for w in widths)))
    for r in rows:
        print(line.format(*r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
