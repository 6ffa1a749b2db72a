"""The Lyapunov baseline driven through the PettingZoo env reproduces the foundation's closed loop.

The env holds every command over ``control_dt`` = 0.02 s and tracks it with Eq. 16 at V_c' = 0,
so where the continuous-time reference (``baselines.closed_loop.simulate``) reaches 1e-12 m
the env keeps a steady error of about 1e-4 - 3e-3 m. Transients differ too: the env's action
space caps the velocity commands at the realistic speed limits even when ``limits="none"``.

Both termination rules are switched off (``safety_radius=0``, ``lost_bound=1e3``) because the
foundation's closed loop has neither. Formation lost: under ``limits="none"`` the leader is
unlimited but the followers' commands are capped by the action scale (realistic speeds), so in
F2-2 (start ~20 m from the path) the leader races ahead and the followers are more than the
default lost_bound (20 m) behind at t ~ 0.2 s, 24 m at 1 s (test_f2_2_default_limits_loses_formation). Collision: the
baseline has no collision avoidance: with the default 0.3 m radius the env ends
F2-1 / F2-3 / F2-five (default limits) and F2-3 / disturbance (realistic limits) early, and the
reference itself brings two vehicles within 0.003 m (F2-3, realistic), 0.009 m (disturbance,
realistic) and 0.22 m (F2-five, none) of each other.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import auvform_env
from auvform_env.params import Gains
from auvform_env.scenarios import SCENARIOS
from baselines.brains import LyapunovFollower
from baselines.closed_loop import simulate

TOL_SETTLED = 0.05  # m
TOL_MATCH = 5e-3  # m: env (ZOH, V_c' = 0) vs continuous-time reference, both near zero


def _duration(name):
    s = SCENARIOS[name]
    ends = [w.t1 for w in (*s.disturbances, *s.param_changes)]
    if not ends:
        # F2-2 starts ~20 m from the path: under 0.05 m at ~12 s (reference ~11.2 s), 1e-2 m at ~13 s
        return 20.0 if name == "F2-2" else 15.0
    # after the window the errors must settle again: 40 s for the disturbance (window 20-25 s);
    # the 16x mass window (15-30 s) under realistic limits throws followers ~16 m off and they are
    # back under 0.05 m at ~41.5 s (reference: ~39.8 s), under 5e-3 m a few seconds later
    return 40.0 if max(ends) <= 25.0 else 50.0


def run_env(name, limits=None, law="three-input", duration=None, gains=None, **options):
    """Drive every follower with LyapunovFollower through the ParallelEnv; (t, |e_xy| per follower)."""
    opts = dict(duration=duration or _duration(name), safety_radius=0.0, lost_bound=1e3)
    opts.update(options)
    if limits is not None:
        opts["limits"] = limits
    env = auvform_env.parallel_env(name, **opts)
    brain = LyapunovFollower(law, gains=gains, config=env.config)
    obs, _ = env.reset(seed=0)
    agents = env.possible_agents
    ts, errs = [], []
    while env.agents:
        act = brain.act(np.stack([obs[a] for a in agents]))
        obs, _, term, _, info = env.step({a: act[i] for i, a in enumerate(agents)})
        assert not term[agents[0]], {k: info[agents[0]][k] for k in ("formation_lost", "numerical_error")}
        ts.append(info[agents[0]]["t"])
        errs.append([info[a]["position_error"] for a in agents])
    return np.array(ts), np.array(errs)


@functools.cache
def reference(name, duration):
    tr = simulate(name, law="three-input", limits="realistic", duration=duration)
    return tr.t, tr.position_error()[:, 1:]


def _last_above(t, e, tol=TOL_SETTLED):
    above = np.flatnonzero(e.max(axis=1) >= tol)
    return t[above[-1]] if len(above) else 0.0


@pytest.mark.parametrize("limits", ["realistic", None], ids=["realistic", "default"])
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_three_input_baseline_matches_closed_loop(name, limits):
    T = _duration(name)
    t, e = run_env(name, limits)
    assert t[-1] == pytest.approx(T) and e.shape[1] == SCENARIOS[name].n_followers
    tr, er = reference(name, T)
    s = SCENARIOS[name]
    window_end = max([w.t1 for w in (*s.disturbances, *s.param_changes)], default=0.0)
    # every follower falls under 0.05 m and stays there (after the window, if any) for >= 2 s
    settle = _last_above(t, e)
    assert settle <= T - 2.0, f"still above {TOL_SETTLED} m at t = {settle:.2f} s"
    assert e[t > T - 2.0].max() < TOL_SETTLED
    ref_settle = _last_above(tr, er)
    assert ref_settle <= T - 2.0
    if window_end:
        assert settle > window_end or e[t > window_end].max() < TOL_SETTLED
    # final errors: both near zero and within TOL_MATCH of each other, over the last second as well
    assert np.all(e[-1] < TOL_MATCH) and np.all(er[-1] < 1e-6)
    assert np.abs(e[-1] - er[-1]).max() < TOL_MATCH
    last = t > T - 1.0
    idx = np.searchsorted(tr, t[last] - 1e-9)
    assert np.allclose(tr[idx], t[last])
    assert np.abs(e[last] - er[idx]).max() < TOL_MATCH


def test_f2_2_default_limits_loses_formation():
    # characterisation of the asymmetry described in the module docstring (not a failure of the baseline)
    env = auvform_env.parallel_env("F2-2", duration=3.0, safety_radius=0.0)
    brain = LyapunovFollower(config=env.config)
    obs, _ = env.reset(seed=0)
    while env.agents:
        act = brain.act(np.stack([obs[a] for a in env.possible_agents]))
        obs, _, term, _, info = env.step({a: act[i] for i, a in enumerate(env.possible_agents)})
    assert term["follower_0"] and info["follower_0"]["formation_lost"]
    assert 0.1 < info["follower_0"]["t"] < 1.5
    t, e = run_env("F2-2", "realistic", duration=3.0)
    assert e.max() < 10.0  # with the leader limited too, the followers stay within a few metres


def test_zoh_steady_error_is_sub_millimetre_on_the_corner_paths():
    # the ZOH residual documented in the env: ~7e-4 m on the three-/four-corner paths
    t, e = run_env("F1", "realistic")
    assert 1e-5 < e[t > 10.0].max() < 1e-3


# ---------------------------------------------------------------------------- the paper's law (Eqs. 27-28)
def test_paper_law_through_env_F1_is_bounded_but_does_not_settle():
    """Documented limitation (README): Eqs. 27-28 (g2/a = 140 1/s through the heading) do not settle
    through the env's velocity interface, whose held command is tracked by Eq. 16 with V_c' = 0
    (a 1/K = 0.1 s lag) and whose action scale caps r_i at 1.5 rad/s. The errors stay bounded
    (no loss, no collision) but keep oscillating. If this starts to settle, update the README.
    """
    t, e = run_env("F1", None, law="paper", duration=20.0)
    assert np.all(np.isfinite(e))
    assert e[t > 5.0].max() < 1.0
    assert e[t > 15.0].max() > TOL_SETTLED


def test_paper_law_converges_with_a_fast_inner_loop():
    """Diagnosis of the limitation above: the brain's paper law is right, the velocity interface's lag is not.

    With the inner loop sped up (K = 200 1/s), commands unbounded and a 2 ms period, the same
    LyapunovFollower('paper') settles F1 in ~0.13 s, as the continuous-time reference does (~0.3 s).
    """
    s = SCENARIOS["F1"].with_options(gains=Gains(K=(200.0, 200.0, 200.0)))
    t, e = run_env(s, None, law="paper", duration=3.0, control_dt=0.002, substeps=2, action_scale=(1e4,) * 3)
    assert _last_above(t, e) < 1.0
    assert e[-1].max() < 1e-3
    tr = simulate("F1", law="paper", limits="none", duration=3.0)
    assert _last_above(tr.t, tr.position_error()[:, 1:]) < 1.0


def test_paper_law_heading_error_is_wrapped():
    """e_phi = phi_i^d - phi_i enters Eq. 27 wrapped to (-pi, pi], as formation_error wraps it in the closed loop."""
    env = auvform_env.parallel_env("F1")
    obs, _ = env.reset(seed=0)
    o = np.stack([obs[a] for a in env.possible_agents])
    a, b = LyapunovFollower("paper", config=env.config), LyapunovFollower("paper", config=env.config)
    a._offset = np.array([0.3, -0.2])
    b._offset = a._offset + np.array([2 * np.pi, -6 * np.pi])
    np.testing.assert_allclose(a.command(o), b.command(o), atol=1e-9)
