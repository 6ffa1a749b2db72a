"""The env's compiled period integrator against a plain RK4 of the coupled state, and its accuracy.

:func:`auvform_env.world.advance` integrates each vehicle on its own with its state in
registers (exact for RK4 because the held-input system is decoupled). The oracle here is the
textbook form: :func:`auvform_env.dynamics.rk4_step` on the whole flat state, with the same
equations run as plain Python. Also: the default step's convergence, and the geometry and windows of
the random family's draws.
"""

from __future__ import annotations

import numpy as np
import pytest

from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.dynamics import rk4_step
from auvform_env.references import PATH_LISSAJOUS, PATH_PPOLY, LinePath, LissajousPath, WaypointPath, ellipse
from auvform_env.scenarios import get_scenario
from auvform_env.world import (
    advance,
    advance_parallel,
    disturbance_force,
    follower_rates,
    held_input,
    leader_rates,
    plant_coefficients,
    reference_at,
)


def _args(bt, u_in):
    return (bt.y, bt.t, u_in, bt.world, bt.gains, bt.plant, bt.limits, bt.mode, bt.h, bt.config.substeps, bt.aux,
            bt._ok)  # fmt: skip


def python_period(bt, u_in):
    """One control period of every env by rk4_step on the coupled (6 + 6N) state, in plain Python."""
    y, t, w = bt.y.copy(), bt.t, bt.world
    g, c_nom = bt.gains, bt.plant
    fmax, vmax, h = bt.limits.force, bt.limits.speed, bt.h
    for b in range(y.shape[0]):
        cur = tuple(w.cur[b])
        holds = [held_input(u_in, b, j, bt.mode, fmax, vmax) for j in range(bt.n)]

        def rhs(tt, state, b=b, cur=cur, holds=holds):
            ref = reference_at(tt, b, w)
            c = plant_coefficients(tt, c_nom, w.pwin, b)
            fd = disturbance_force(tt, w.dwin, b)
            d = np.empty_like(state)
            d[:6] = leader_rates(tuple(state[:6]), ref, g, c_nom, c, fd, cur, fmax, vmax)[:6]
            for j, hold in enumerate(holds):
                o = 6 + 6 * j
                d[o : o + 6] = follower_rates(*state[o + 2 : o + 6], hold, bt.mode, g, c_nom, c, fd, cur, fmax)[:6]
            return d

        for k in range(bt.config.substeps):
            y[b] = rk4_step(rhs, t[b] + k * h, y[b], h)
    return y


def _batch(scenario, mode, limits, substeps=2, B=6, seed=3, **opts):
    cfg = EnvConfig.from_options(scenario=scenario, action_mode=mode, limits=limits, substeps=substeps, **opts)
    bt = FormationBatch(cfg, B)
    bt.reset(seed=seed)
    return bt


@pytest.mark.parametrize("mode", ["velocity", "force"])
@pytest.mark.parametrize("limits", ["none", "realistic"])
@pytest.mark.parametrize("scenario", ["random", "disturbance", "uncertainty", "F3-1", "current"])
def test_advance_equals_plain_rk4(scenario, mode, limits):
    bt = _batch(scenario, mode, limits, random={"n_followers": 3, "disturbance_prob": 0.7, "mass_change_prob": 0.7})
    rng = np.random.default_rng(0)
    for _ in range(3):
        # start inside the scenario's windows too (the disturbance case acts from 20 s)
        bt.t[:] = rng.choice([0.0, 15.01, 20.0, 25.0], size=bt.num_envs)
        u_in = rng.uniform(-1.5, 1.5, (bt.num_envs, bt.n, 3)) * bt._scale
        want = python_period(bt, u_in)
        advance(*_args(bt, u_in), 1)
        assert bt._ok.all()
        np.testing.assert_allclose(bt.y, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("path", [LinePath(x0=0.0, y0=0.0, heading=0.3, speed=1.0),
                                  WaypointPath(((0, 0), (8, 1), (14, 6), (15, 14)), speed=1.2), ellipse()])
def test_advance_compiled_path_equals_plain_rk4(path):
    """Line and waypoint paths run as piecewise quintics in the kernel, the ellipse in closed form."""
    s = get_scenario("F1").with_options(path=path)
    bt = _batch(s, "velocity", "realistic", substeps=3, B=3)
    assert (bt.world.path_kind == (PATH_LISSAJOUS if isinstance(path, LissajousPath) else PATH_PPOLY)).all()
    bt.t[:] = [0.0, 3.3, 11.0]
    u_in = np.random.default_rng(1).uniform(-1, 1, (3, bt.n, 3)) * bt._scale
    want = python_period(bt, u_in)
    advance(*_args(bt, u_in), 1)
    np.testing.assert_allclose(bt.y, want, rtol=1e-12, atol=1e-12)


def test_parallel_advance_is_bitwise_serial():
    bt = _batch("random", "velocity", "realistic", B=67)
    y0 = bt.y.copy()
    u_in = np.random.default_rng(2).uniform(-1, 1, (67, bt.n, 3)) * bt._scale
    advance(*_args(bt, u_in), 1)
    serial, aux = bt.y.copy(), bt.aux.copy()
    bt.y[:] = y0
    advance_parallel(*_args(bt, u_in), 4)
    assert np.array_equal(bt.y, serial) and np.array_equal(bt.aux, aux)


def test_blow_up_is_flagged_per_env():
    bt = _batch("random", "force", "none", B=4)
    bt.y[2, 6 + 3] = 2e6  # one follower's surge speed beyond the blow-up bound
    u_in = np.zeros((4, bt.n, 3))
    advance(*_args(bt, u_in), 1)
    assert bt._ok.tolist() == [True, True, False, True]


def _trajectory(scenario, substeps, limits, actions):
    rnd = {"n_followers": 3, "disturbance_prob": 0.7, "mass_change_prob": 0.7}
    bt = _batch(scenario, "velocity", limits, substeps=substeps, B=actions.shape[1], random=rnd, safety_radius=0.0,
                lost_bound=1e6)  # fmt: skip
    out = []
    for a in actions:
        bt.step(a)
        out.append(bt.y.copy())
    return np.array(out)


@pytest.mark.parametrize("scenario", ["F2-2", "random"])
def test_default_substeps_converge_to_fine_steps(scenario):
    """The default RK4 step (10 ms) is within 2e-4 m of a 40x finer one over 30 s of random held
    commands without saturation (F2-2: the far-start leader transient; random: with disturbance
    and mass windows), and the error falls like h^4 (12x or more per halving)."""
    n = get_scenario("F2-2").n_followers if scenario == "F2-2" else 3
    acts = np.random.default_rng(5).uniform(-1, 1, (1500, 4, n, 3)) * 0.3  # commands of up to 1 m/s
    ref = _trajectory(scenario, 80, "none", acts)
    err = {}
    for sub in (1, 2, 4):
        d = _trajectory(scenario, sub, "none", acts) - ref
        err[sub] = np.hypot(d[..., 0::6], d[..., 1::6]).max()
    assert err[EnvConfig().substeps] < 2e-4
    assert err[1] / err[2] > 12 and err[2] / err[4] > 12


# ----------------------------------------------------------------------------- the random family's draws
def _slot_points(s):
    return np.array([[sl.rho_d * np.cos(sl.phibar), sl.rho_d * np.sin(sl.phibar)] for sl in s.slots])


@pytest.mark.parametrize("n", [1, 3, 6, 16])
def test_random_family_geometry(n):
    """Slots keep min_slot_gap from each other and the leader; followers start offset_range from their
    slots, clear of the vehicles placed before them; the leader within leader_offset_range of the path."""
    from auvform_env.random_family import RandomSpec, random_scenario

    spec = RandomSpec(n_followers=n)
    for seed in range(40):
        s = random_scenario(np.random.default_rng(seed), spec)
        pts = _slot_points(s)
        gaps = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n) * 1e9
        assert gaps.min() >= spec.min_slot_gap - 1e-9 and np.hypot(*pts.T).min() >= spec.min_slot_gap - 1e-9
        assert s.path.name in spec.paths
        lx, ly, lphi = s.leader0[:3]
        x0, y0, p0 = s.path.reference(np.array(0.0))[:3]
        assert np.hypot(lx - x0, ly - y0) <= spec.leader_offset_range[1] + 1e-9 and abs(lphi - p0) <= 0.3
        placed = [np.array([lx, ly])]
        for sl, f in zip(s.slots, s.followers0):
            ang = sl.phibar + (1.0 - sl.kappa) * lphi
            cx, cy = f[0] + 0.5 * np.cos(f[2]), f[1] + 0.5 * np.sin(f[2])  # control point C_i
            d = np.hypot(cx - lx - sl.rho_d * np.cos(ang), cy - ly - sl.rho_d * np.sin(ang))
            assert spec.offset_range[0] - 1e-9 <= d <= spec.offset_range[1] + 1e-9
            assert abs(f[2] - lphi) <= 0.5 and f[3:] == (0.0, 0.0, 0.0)
            if n <= 6:  # dense teams may exhaust the candidates; then the last one is used
                assert min(np.hypot(*(np.array(f[:2]) - p)) for p in placed) > spec.min_slot_gap
            placed.append(np.array(f[:2]))


def test_random_family_windows_on_grid_and_options_honoured():
    from auvform_env.random_family import RandomSpec, random_scenario

    spec = RandomSpec(disturbance_prob=1.0, mass_change_prob=1.0, paths=("circle",), current_max=0.1)
    for seed in range(30):
        s = random_scenario(np.random.default_rng(seed), spec)
        for w in (*s.disturbances, *s.param_changes):
            for t in (w.t0, w.t1):
                assert abs(t / 0.01 - round(t / 0.01)) < 1e-6  # on the 10 ms grid
            assert 0.2 * spec.duration - 0.01 <= w.t0 <= 0.8 * spec.duration + 0.01 and w.t1 > w.t0
        assert len(s.disturbances) == 1 and len(s.param_changes) == 1 and s.path.name == "circle"
        assert np.hypot(*s.current) <= 0.1
    none = RandomSpec(disturbance_prob=0.0, mass_change_prob=0.0, current_max=0.0)
    s = random_scenario(np.random.default_rng(0), none)
    assert s.disturbances == () and s.param_changes == () and s.current == (0.0, 0.0)
    a, b = (random_scenario(np.random.default_rng(7), spec) for _ in range(2))
    assert a == b  # a seed fixes the scenario
