"""The compiled Section 6 closed loop: accuracy, convergence of every paper scenario, documented failures."""

from __future__ import annotations

import functools
import math
from collections import defaultdict

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from auvform_env.formation import (
    formation_error,
    formation_error_rate,
    leader_feedforward,
    leader_feedforward_rate,
    slot,
)
from auvform_env.references import Path
from auvform_env.scenarios import PAPER_SCENARIOS, SCENARIOS, Disturbance, ParamChange, Scenario, Slot, get_scenario
from auvform_env.world import N_AUX, command_force, disturbance_force, leader_rhs, plant_coefficients, vehicle_rates
from baselines.closed_loop import (
    ADAPTIVE,
    DEFAULT_H,
    _pack_closed_loop,
    closed_loop_rhs,
    default_step,
    simulate,
    simulate_batch,
)
from baselines.lyapunov import follower_law, follower_law_rate, law_code

LAWS = ["three-input", "paper"]
TOL = 0.05  # m, "converged"
RECOVERY = 2.0  # s after a disturbance / uncertainty window before errors must be small again (limits none)
K = np.array([10.0, 10.0, 10.0])  # Table II dynamic gains


@functools.cache
def paper_runs(law, limits):
    """Every paper scenario (default rmap), batched by follower count (one compiled call per batch)."""
    groups = defaultdict(list)
    for name in PAPER_SCENARIOS:
        groups[SCENARIOS[name].n_followers].append(SCENARIOS[name])
    out = {}
    for scs in groups.values():
        for sc, tr in zip(scs, simulate_batch(scs, law=law, limits=limits)):
            out[sc.name] = tr
    return out


@functools.cache
def disturbance_run(law, rmap):
    return simulate("disturbance", law=law, rmap=rmap, limits="none")


def windows(sc):
    return [(w.t0, w.t1) for w in (*sc.disturbances, *sc.param_changes)]


def outside(sc, t, recovery):
    ok = np.ones_like(t, dtype=bool)
    for t0, t1 in windows(sc):
        ok &= ~((t >= t0) & (t < t1 + recovery))
    return ok


def last_bad_time(tr, mask):
    """Last recorded time in ``mask`` at which some vehicle is TOL or more off (0 if never)."""
    bad = (tr.position_error() >= TOL).any(axis=1) & mask
    return float(tr.t[bad].max()) if bad.any() else 0.0


def stack_states(tr):
    return np.concatenate([tr.poses, tr.velocities], axis=-1)


def ivp_states(sol, n):
    y = sol.y.T
    m = len(y)
    return np.concatenate([y[:, :6][:, None], y[:, 6:].reshape(m, n, 7)[:, :, :6]], axis=1)


# ----------------------------------------------------------------------------- integrator accuracy


def reference_solution(sc, law, duration=3.0):
    f, y0 = closed_loop_rhs(sc, law=law)
    t_eval = np.round(np.arange(0, duration + 1e-9, 0.01), 10)
    sol = solve_ivp(f, (0.0, duration), y0, method="DOP853", rtol=1e-10, atol=1e-12, t_eval=t_eval)
    assert sol.status == 0
    return ivp_states(sol, sc.n_followers)


def segment_scenario(sc, ta, tb):
    """sc with the windows active on (ta, tb) made permanent and the others dropped."""
    tm = 0.5 * (ta + tb)
    return sc.with_options(
        disturbances=tuple(Disturbance(0.0, 1e6, w.force) for w in sc.disturbances if w.t0 <= tm < w.t1),
        param_changes=tuple(ParamChange(0.0, 1e6, w.factors) for w in sc.param_changes if w.t0 <= tm < w.t1),
    )


def window_aware_reference(sc, law, duration, limits=None, tol=1e-10):
    """DOP853 (rtol = atol = tol) of closed_loop_rhs, integrated piecewise between window edges, so that the
    plant switches exactly at each edge (as the compiled integrators do); states every 0.01 s."""
    inner = {e for w in windows(sc) for e in w if 0.0 < e < duration}
    edges = sorted({0.0, duration, *inner})
    y, out = None, []
    for ta, tb in zip(edges[:-1], edges[1:]):
        f, y0 = closed_loop_rhs(segment_scenario(sc, ta, tb), law=law, limits=limits)
        y = y0 if y is None else y
        t_eval = np.round(np.arange(round(ta / 0.01), round(tb / 0.01) + 1) * 0.01, 10)
        sol = solve_ivp(f, (ta, tb), y, method="DOP853", rtol=tol, atol=tol, t_eval=t_eval)
        assert sol.status == 0
        y = sol.y[:, -1]
        out.append(ivp_states(sol, sc.n_followers)[0 if not out else 1 :])
    return np.concatenate(out)


def gentle_start(sc):
    """F1 slots, every vehicle at rest 0.1-0.2 m off: no heading wrap in the transient."""
    lead = sc.path.reference(0.0)
    fol = tuple(
        (
            lead[0] + s.rho_d * math.cos(s.phibar + lead[2]) - 0.5 * math.cos(lead[2]) + 0.2,
            lead[1] + s.rho_d * math.sin(s.phibar + lead[2]) - 0.5 * math.sin(lead[2]) - 0.1,
            lead[2],
            0.0,
            0.0,
            0.0,
        )
        for s in sc.slots
    )
    return sc.with_options(leader0=(lead[0] - 0.1, lead[1] + 0.1, lead[2], 0.0, 0.0, 0.0), followers0=fol)


def test_default_step_per_law():
    """h=None picks each law's default: RK4 at 1 ms (three-input), adaptive Dormand-Prince (paper)."""
    assert default_step("three-input") == DEFAULT_H and default_step("paper") == ADAPTIVE
    assert simulate("F1", duration=0.1).info["h"] == DEFAULT_H
    tr = simulate("F1", law="paper", duration=0.1)
    assert tr.info["h"] == ADAPTIVE and tr.info["tol"] == 1e-10 and tr.info["steps_accepted"] > 0


@pytest.mark.parametrize("law", LAWS)
def test_default_integrator_matches_window_aware_dop853(law):
    """Each law's default integrator against DOP853 (rtol = atol = 1e-10) on the same RHS, integrated piecewise
    between the window edges: F1 over its transient, and the disturbance case through its 20-25 s window.

    Three-input law: RK4 at 1 ms, measured 4.7e-8 m (F1 and the disturbance case, in the start transient).
    Paper law: adaptive Dormand-Prince 5(4) at rtol = atol = 1e-10, measured 7.7e-9 m; RK4 at 1 ms is
    7.2e-4 m off (first-order across the e_phi wraps) and 6.6e-5 m at 0.1 ms.
    """
    sc = get_scenario("F1")
    ref = window_aware_reference(sc, law, 3.0)
    e = np.linalg.norm(stack_states(simulate(sc, law=law, duration=3.0))[..., :2] - ref[..., :2], axis=-1)
    assert e.max() < 1e-7
    if law == "paper":
        e_rk4 = np.linalg.norm(stack_states(simulate(sc, law=law, duration=3.0, h=DEFAULT_H))[..., :2] - ref[..., :2],
                               axis=-1)  # fmt: skip
        assert e_rk4.max() > 1e-4  # measured 7.2e-4 m
    sc = get_scenario("disturbance")
    ref = window_aware_reference(sc, law, 26.0)
    tr = simulate(sc, law=law, duration=26.0)
    e = np.linalg.norm(stack_states(tr)[..., :2] - ref[..., :2], axis=-1)
    assert e.max() < 1e-7  # measured 4.7e-8 m (three-input), 7.7e-9 m (paper)
    win = (tr.t >= 20.0) & (tr.t <= 26.0)
    assert e[win].max() < 1e-8  # through the window: the plant switches at the same instants


def test_rk4_default_step_matches_dop853_three_input_law():
    """F1 from the paper's initial errors, 3 s including the start-from-rest transient."""
    sc = get_scenario("F1")
    ref = reference_solution(sc, "three-input")
    errs = {}
    for h in (DEFAULT_H, 1e-2):
        tr = simulate(sc, law="three-input", duration=3.0, h=h)
        assert tr.diverged_time is None
        errs[h] = np.abs(stack_states(tr) - ref)
    e = errs[DEFAULT_H]
    assert e[..., :3].max() < 1e-6  # measured 3.8e-8 m
    assert e[..., 3:].max() < 1e-4  # measured 3.3e-6 m/s, during the first instants
    assert e[50:, :, :2].max() < 1e-9  # after 0.5 s: measured 1.6e-11 m
    # fourth order: ten times the step, about 10^4 times the error (measured 6.6e-4 m at h = 0.01 s)
    assert errs[1e-2][..., :2].max() > 1e3 * e[..., :2].max()


def test_rk4_at_one_millisecond_is_first_order_with_the_paper_law():
    """Why the paper law's default is the adaptive step. The Eq. 27/28 law: e_phi wraps while the followers
    spin (r_c ~ 500 rad/s) in the first instants.

    Each wrap is a jump of 2 pi g3/a in r_c, which costs a fixed step first-order accuracy there; from a
    gentle start (no wrap) the agreement is as tight as for the three-input law.
    """
    sc = get_scenario("F1")
    ref = reference_solution(sc, "paper")
    tr = simulate(sc, law="paper", duration=3.0, h=DEFAULT_H)
    e = np.abs(stack_states(tr) - ref)
    assert e[..., :2].max() < 5e-3  # measured 6.9e-4 m
    assert e[50:, :, :2].max() < 1e-4  # measured 2.3e-5 m after 0.5 s
    gentle = gentle_start(sc)
    ref_g = reference_solution(gentle, "paper")
    e_g = np.abs(stack_states(simulate(gentle, law="paper", duration=3.0, h=DEFAULT_H)) - ref_g)
    assert e_g[..., :2].max() < 1e-6  # measured 7.5e-8 m


def test_rk4_at_ten_milliseconds_blows_up_with_the_paper_law():
    """ERRATA: the reason for the 1 ms default step."""
    tr = simulate("F1", law="paper", duration=3.0, h=1e-2)
    assert tr.diverged_time is not None and tr.diverged_time < 1.0  # measured 0.06 s
    assert simulate("F1", law="paper", duration=3.0, h=DEFAULT_H).diverged_time is None


# ----------------------------------------------------------------------------- convergence, limits none


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_paper_scenario_converges_within_one_second_and_stays(name, law):
    sc = SCENARIOS[name]
    tr = paper_runs(law, "none")[name]
    assert tr.diverged_time is None
    t, pe = tr.t, tr.position_error()
    assert pe.shape == (len(t), sc.n_followers + 1)
    assert pe[0].max() > 2.0 and np.all(pe[0] > 0.45)  # starts off (the paper's initial errors)
    mask = outside(sc, t, RECOVERY)
    assert last_bad_time(tr, mask) < 1.0  # Section 6 says ~11 s; measured 0.47-0.67 s
    assert np.all(pe[(t >= 1.0) & mask] < TOL)
    tail = (t >= t[-1] * 2 / 3) & mask
    rms = np.sqrt(np.mean(pe[tail] ** 2, axis=0))
    assert np.all(rms < 1e-6)  # measured <= 1e-9 m


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_recorded_lyapunov_functions_never_increase(name, law):
    """U1 (leader) and U2 (followers) along the full dynamic loop, outside disturbance windows.

    The three-input law's U2 decreases from t = 0; the paper law's can rise while eps = V - V_c is
    large (measured: only before t = 0.13 s), so it is checked once the velocity loop has settled.
    """
    sc = SCENARIOS[name]
    tr = paper_runs(law, "none")[name]
    t = tr.t
    start = 0.0 if law == "three-input" else 0.3
    mask = outside(sc, t, 10.0)
    keep = (t >= start) & mask
    seg = tr.lyapunov[keep]
    dt_ok = np.isclose(np.diff(t[keep]), t[1] - t[0])  # only consecutive samples
    rises = np.diff(seg, axis=0)[dt_ok]
    assert np.all(rises <= 1e-15)
    assert np.all(tr.lyapunov[-1] < 1e-12 * tr.lyapunov[0])


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("start", ["paper", "gentle"])
def test_velocity_loop_error_decays_as_exp_minus_K_t(law, start):
    """eps = V - V_c obeys eps(t) = eps(0) exp(-K t) (Eq. 17) without limits.

    From the paper's start the paper law's followers spin (r_c ~ 500 rad/s) and e_phi wraps, a jump of
    2 pi g3/a in r_c, so for them eps restarts at every wrap: only the leader is checked there, and every
    vehicle from a gentle start.
    """
    sc = get_scenario("F1") if start == "paper" else gentle_start(get_scenario("F1"))
    tr = simulate(sc, law=law, duration=1.5, limits="none")
    eps = tr.velocities - tr.commands
    t = tr.t
    pred = eps[0] * np.exp(-K * t[:, None, None])
    scale = np.abs(eps[0]).max()
    assert scale > 1.0  # a real transient: every vehicle starts from rest
    vehicles = slice(0, 1) if (law == "paper" and start == "paper") else slice(None)
    rel = 1e-7 if law == "three-input" else 1e-6  # measured 3e-11 and 2e-7 (paper law, gentle start)
    np.testing.assert_allclose(eps[:, vehicles], pred[:, vehicles], atol=rel * scale)
    i1, i2 = np.searchsorted(t, [0.2, 0.5])
    np.testing.assert_allclose(eps[i2, 0] / eps[i1, 0], np.exp(-K * (t[i2] - t[i1])), rtol=1e-6)


def test_start_from_rest_transient_is_violent():
    """ERRATA, Section 6 claims: commands ~30 m/s (leader) and ~200 m/s (followers), forces ~70 kN / ~500 kN."""
    tr = simulate_batch([get_scenario("F1")], law="three-input", duration=0.3, record_dt=1e-3)[0]
    cmd = np.abs(tr.commands[..., :2]).max(axis=(0, 2))
    force = np.abs(tr.forces).max(axis=(0, 2))
    assert 20 < cmd[0] < 40 and np.all(cmd[1:] > 150)  # measured 29, 201, 268 m/s
    assert 5e4 < force[0] < 9e4 and np.all(force[1:] > 4e5)  # measured 67 kN, 552 kN, 689 kN


# ----------------------------------------------------------------------------- disturbance and uncertainty cases


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("rmap", ["robust", "printed"])
def test_disturbance_case_survives_with_robust_and_printed_r_maps(rmap, law):
    tr = disturbance_run(law, rmap)
    assert tr.diverged_time is None
    pe = tr.position_error()
    win = (tr.t >= 20.0) & (tr.t < 26.0)
    assert pe[win, 0].max() > TOL  # the disturbance does push the leader off ...
    assert pe[win].max() < 0.2  # ... by about 0.11 m (followers 0.02-0.04 m)
    assert np.abs(tr.errors[:, 0, 2]).max() < 1.3  # max |e3| measured 1.25 rad, below pi/2
    assert np.all(pe[tr.t >= 20.0 + 5.0 + RECOVERY] < TOL)


@pytest.mark.parametrize("law", LAWS)
def test_disturbance_case_diverges_with_the_exact_r_map(law):
    """Documented failure (ERRATA): the exact Eq. 10 inverse loses yaw authority near e3 = pi/2."""
    tr = disturbance_run(law, "exact")
    assert tr.diverged_time is not None
    assert 20.0 < tr.diverged_time < 21.5  # measured 20.69 s
    before = tr.t < 20.0
    assert np.all(tr.position_error()[before & (tr.t >= 1.0)] < TOL)  # fine until the disturbance


def test_uncertainty_case_three_input_law_keeps_errors_small():
    tr = paper_runs("three-input", "none")["uncertainty"]
    pe = tr.position_error()
    late = tr.t >= 1.0
    assert np.all(pe[late, 1:] < 0.1)  # measured 0.012 m
    assert pe[late, 0].max() < 0.06  # leader, measured 0.058 m


def test_uncertainty_case_paper_law_is_worse():
    """The Eq. 27/28 law oscillates in heading under the 16x mass error (ERRATA: ~0.45 m, ~485 kN m)."""
    tr = paper_runs("paper", "none")["uncertainty"]
    win = (tr.t >= 15.0) & (tr.t < 31.0)
    pe = tr.position_error()
    assert pe[win, 1:].max() > 0.1  # measured 0.23 m
    assert np.abs(tr.forces[win, 1:, 2]).max() > 1e5  # measured 2.6e5 N m
    assert np.all(pe[tr.t >= 31.0] < TOL)  # and recovers


# ----------------------------------------------------------------------------- realistic limits


@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_realistic_limits_three_input_law_converges(name):
    sc = SCENARIOS[name]
    tr = paper_runs("three-input", "realistic")[name]
    assert tr.diverged_time is None
    t, pe = tr.t, tr.position_error()
    first_window = min([w[0] for w in windows(sc)], default=math.inf)
    assert last_bad_time(tr, t < first_window) < 15.0  # measured 3.3-11.2 s (F2-2, 20 m away, is the slowest)
    for _, t1 in windows(sc):
        recovery = last_bad_time(tr, t >= t1) - t1
        assert recovery < 15.0  # measured 3.3 s (disturbance), 9.8 s (uncertainty)
    assert np.all(pe[t >= t[-1] - 10.0] < TOL)
    f = np.abs(tr.forces)
    assert np.all(f[..., 0] <= 2000.0) and np.all(f[..., 1] <= 1000.0) and np.all(f[..., 2] <= 500.0)
    c = np.abs(tr.commands)
    assert np.all(c[..., 0] <= 3.5) and np.all(c[..., 1] <= 1.5) and np.all(c[..., 2] <= 1.5)


@pytest.mark.parametrize("name", PAPER_SCENARIOS)
def test_realistic_limits_paper_law_does_not_converge(name):
    """Documented failure: with both force and command limits the Eq. 27/28 law ends in a bounded limit cycle.

    Its heading reference keeps turning at (L2 + 2 g2 e_y)/a while r_c is clipped at 1.5 rad/s; with force
    limits only, or command limits only, F1 converges.
    """
    tr = paper_runs("paper", "realistic")[name]
    assert tr.diverged_time is None
    t, pe = tr.t, tr.position_error()
    tail = t >= 45.0
    assert pe[t >= 10.0].max() < 20.0  # bounded ...
    assert np.sqrt(np.mean(pe[tail, 1:] ** 2)) > 0.1  # ... but not converged (measured RMS 0.48-0.91 m)
    assert np.all(pe[tail, 0] < TOL)  # the leader's autopilot is unaffected


# ----------------------------------------------------------------------------- batching, paths, trajectories


def test_simulate_batch_equals_one_by_one():
    names = ["F1", "disturbance", "uncertainty", "circle", "sine", "current"]
    scs = [get_scenario(n) for n in names]
    for law in LAWS:
        batch = simulate_batch(scs, law=law, duration=30.0)
        for sc, tb in zip(scs, batch):
            ts = simulate(sc, law=law, duration=30.0)
            assert tb.scenario == ts.scenario == sc.name
            for field in ("t", "poses", "velocities", "commands", "forces", "errors", "lyapunov", "ref"):
                np.testing.assert_array_equal(getattr(tb, field), getattr(ts, field), err_msg=f"{sc.name} {field}")
            np.testing.assert_array_equal(tb.info["phi_ref"], ts.info["phi_ref"])


def test_current_scenario_leader_keeps_an_offset_followers_do_not():
    """Not in the paper: an unmodelled 0.3 m/s current leaves the leader ~6 cm behind; followers drift with it."""
    tr = simulate("current")
    pe = tr.position_error()
    tail = tr.t >= 40.0
    assert 0.03 < pe[tail, 0].min() and pe[tail, 0].max() < 0.1  # measured 0.059 m
    assert np.all(pe[tail, 1:] < 1e-6)


class Ellipse(Path):
    name = "ellipse"

    def derivatives(self, t):
        t = np.asarray(t, dtype=float)
        w, a, b = 0.1, 12.0, 8.0
        e = np.exp(1j * w * t)
        p = a * e.real + 1j * b * e.imag
        dp = w * (-a * e.imag + 1j * b * e.real)
        ddp = -(w**2) * p
        return p, dp, ddp, -(w**2) * dp


@pytest.mark.parametrize("law", LAWS)
def test_user_path_and_custom_scenario_run(law):
    path = Ellipse()
    ref0 = path.reference(0.0)
    sc = Scenario(
        "ellipse",
        "user path",
        path,
        (Slot(2.0, math.pi / 2), Slot(3.0, math.pi)),
        (ref0[0] - 1.0, ref0[1] + 0.5, ref0[2], 0.0, 0.0, 0.0),
        ((ref0[0] - 1.0, ref0[1] + 3.0, ref0[2], 0.0, 0.0, 0.0), (ref0[0] - 4.0, ref0[1], ref0[2], 0.0, 0.0, 0.0)),
        duration=10.0,
    )
    tr = simulate(sc, law=law)
    assert tr.diverged_time is None
    assert np.all(tr.position_error()[tr.t >= 2.0] < 1e-3)
    np.testing.assert_allclose(tr.ref, path.reference(tr.t), rtol=1e-12, atol=1e-12)


def test_trajectory_layout_and_slot_points():
    sc = get_scenario("F3-2")
    tr = simulate(sc, duration=20.0, record_dt=0.05)
    n = sc.n_followers
    assert tr.n_followers == n
    assert tr.t.shape == (401,) and tr.t[-1] == pytest.approx(20.0)
    np.testing.assert_allclose(np.diff(tr.t), 0.05)
    for arr in (tr.poses, tr.velocities, tr.commands, tr.forces, tr.errors):
        assert arr.shape == (401, n + 1, 3)
    assert tr.lyapunov.shape == (401, n + 1) and tr.ref.shape == (401, 7)
    np.testing.assert_allclose(tr.ref, sc.path.reference(tr.t), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(tr.poses[0, 0], sc.leader0[:3])
    np.testing.assert_allclose(tr.position_error(), np.hypot(tr.errors[..., 0], tr.errors[..., 1]))
    # converged: each follower's control point C_i sits on its slot point C_i^d
    c = tr.poses[:, 1:, :2] + tr.a * np.stack([np.cos(tr.poses[:, 1:, 2]), np.sin(tr.poses[:, 1:, 2])], axis=-1)
    late = tr.t >= 5.0
    np.testing.assert_allclose(c[late], tr.slot_points()[late], atol=1e-6)
    assert np.abs(c[0] - tr.slot_points()[0]).max() > 1.0
    # leader error columns are x - x_d, y - y_d
    np.testing.assert_allclose(tr.errors[:, 0, :2], tr.poses[:, 0, :2] - tr.ref[:, :2], atol=1e-12)
    assert tr.info["law"] == "three-input" and tr.info["rmap"] == "robust" and tr.info["h"] == DEFAULT_H


# ----------------------------------------------------------------------------- bad input


def test_unknown_law_rmap_limits_and_names():
    with pytest.raises(ValueError, match=r"law must be one of \['paper', 'three-input'\], got 'pid'"):
        simulate("F1", law="pid", duration=0.1)
    with pytest.raises(ValueError, match=r"rmap must be one of \['exact', 'printed', 'robust'\], got 'inverse'"):
        simulate("F1", rmap="inverse", duration=0.1)
    with pytest.raises(ValueError, match=r"limits must be one of \['none', 'realistic'\], got 'tight'"):
        simulate("F1", limits="tight", duration=0.1)
    with pytest.raises(ValueError, match=r"scenario must be a registered name \(F1, .*\.toml scenario file, got 'F7'"):
        simulate("F7")
    with pytest.raises(ValueError, match=r"h must be a positive step \(s\), 'adaptive' or None, got 0"):
        simulate("F1", h=0, duration=0.1)
    with pytest.raises(ValueError, match=r"duration must be > 0 \(s\), got -1"):
        simulate("F1", duration=-1)
    with pytest.raises(ValueError, match=r"law must be one of"):
        closed_loop_rhs(get_scenario("F1"), law="unicycle")


def test_batch_needs_equal_follower_counts():
    with pytest.raises(ValueError, match=r"same number of followers"):
        simulate_batch([get_scenario("F1"), get_scenario("F4")], duration=0.1)


# ----------------------------------------------------------------------------- two conventions that matter


def python_rhs(sc, law, t_window, nominal_leader_acceleration=False, unwrapped_ephi=False):
    """A plain-Python copy of closed_loop.env_rhs (window inputs read at t_window) with two switches:

    ``nominal_leader_acceleration``: Eq. 26's feedforward rate (L1', L2') and V_c' use the path's reference
    acceleration (u_d', 0, r_d') instead of the leader's actual (u', v', r') = dy[3:6];
    ``unwrapped_ephi``: e_phi = phi_i^d - phi_i without wrapping to (-pi, pi].
    Returns f(t, y, aux=None) (aux[j + 1, 6:9] gets follower j's e) and y0.
    """
    p, y0 = _pack_closed_loop([sc], "robust", None)
    g, c_nom, w = p.gains, p.plant, p.world
    fmax, vmax = p.limits.force, p.limits.speed
    lc, n = law_code(law), sc.n_followers
    c_pl = plant_coefficients(t_window, c_nom, w.pwin, 0)
    fd = disturbance_force(t_window, w.dwin, 0)
    cur = (w.cur[0, 0], w.cur[0, 1])
    g1, g2, g3, a = g.g1, g.g2, g.g3, g.a

    def f(t, y, aux=None):
        ref = tuple(float(v) for v in sc.path.reference(np.array(float(t))))
        dy = np.empty_like(y)
        aux = np.empty((n + 1, N_AUX)) if aux is None else aux
        leader_rhs(y, dy, aux, ref, g, c_nom, c_pl, fd, cur, fmax, vmax)
        x, yl, phi, u, v, r = y[:6]
        du, dv, dr = (ref[5], 0.0, ref[6]) if nominal_leader_acceleration else (dy[3], dy[4], dy[5])
        for j in range(n):
            o = 6 + 7 * j
            xi, yi, phii, ui, vi, ri, phiref = y[o : o + 7]
            rho_d, phibar, kappa, omega_s = w.slots[0, j]
            phi_d, dphi_d = slot(phibar, kappa, omega_s, t, phi, r)
            om, dom = r + dphi_d, dr - kappa * dr
            ex, ey, ephi = formation_error(x, yl, phi, xi, yi, phii, phiref, rho_d, phi_d, a)
            if unwrapped_ephi:
                ephi = phiref - phii
            psi = phi - phii
            beta = phi_d + psi
            l1, l2 = leader_feedforward(psi, beta, u, v, om, rho_d)
            uc, vc, rc, dphiref = follower_law(lc, ex, ey, ephi, l1, l2, r, g1, g2, g3, a)
            dex, dey, dephi = formation_error_rate(ex, ey, l1, l2, ui, vi, ri, dphiref, a)
            dl1, dl2 = leader_feedforward_rate(psi, beta, u, v, om, du, dv, dom, r - ri, om - ri, rho_d)
            duc, dvc, drc = follower_law_rate(lc, ex, ey, ephi, dex, dey, dephi, l1, l2, dl1, dl2, r, dr, g1, g2, g3, a)
            uc, vc, rc, fu, fv, tr = command_force(ui, vi, ri, uc, vc, rc, duc, dvc, drc, g, c_nom, fmax, vmax)
            dy[o : o + 6] = vehicle_rates(phii, ui, vi, ri, fu, fv, tr, fd, c_pl, cur)
            dy[o + 6] = dphiref
            aux[j + 1, 6:9] = ex, ey, ephi
        return dy

    return f, y0[0].copy()


def flat_state(tr, k):
    n = tr.n_followers
    parts = [tr.poses[k, 0], tr.velocities[k, 0]]
    parts += [np.r_[tr.poses[k, i], tr.velocities[k, i], tr.info["phi_ref"][k, i - 1]] for i in range(1, n + 1)]
    return np.concatenate(parts)


@pytest.mark.parametrize("law", LAWS)
def test_python_copy_of_the_rhs_equals_the_compiled_one(law):
    for name in ("F1", "disturbance", "uncertainty"):
        sc = get_scenario(name)
        tr = simulate(sc, law=law, duration=30.0, record_dt=1.0)
        fc, _ = closed_loop_rhs(sc, law=law)
        for k in (0, 3, 17, 22, 28):
            y = flat_state(tr, k)
            fp, _ = python_rhs(sc, law, tr.t[k] + 1e-9)
            want = fc(tr.t[k], y)
            np.testing.assert_allclose(fp(tr.t[k], y), want, rtol=0, atol=1e-9 * max(1.0, np.abs(want).max()))


def disturbance_follower_peaks(law, nominal):
    """Peak follower position error of the disturbance case over 19-30 s (from the converged state at 19 s,
    DOP853 piecewise over the window)."""
    sc = get_scenario("disturbance")
    y = flat_state(simulate(sc, law=law, duration=19.0, record_dt=1.0), -1)
    aux, peaks = np.empty((sc.n_followers + 1, N_AUX)), []
    for ta, tb in ((19.0, 20.0), (20.0, 25.0), (25.0, 30.0)):
        f, _ = python_rhs(sc, law, 0.5 * (ta + tb), nominal_leader_acceleration=nominal)
        sol = solve_ivp(f, (ta, tb), y, method="DOP853", rtol=1e-9, atol=1e-9, t_eval=np.linspace(ta, tb, 101))
        assert sol.status == 0
        y = sol.y[:, -1]
        for k in range(len(sol.t)):
            f(sol.t[k], sol.y[:, k], aux)
            peaks.append(np.hypot(aux[1:, 6], aux[1:, 7]))
    return np.max(peaks, axis=0)


@pytest.mark.parametrize("law", LAWS)
def test_followers_need_the_leaders_actual_acceleration_in_eq_26(law):
    """Eq. 26's feedforward rate with the leader's actual acceleration (closed_loop.env_rhs: dy[3:6]) vs the
    path's nominal one: the followers' peak error under the 2.5 kN disturbance rises from 0.043 m to
    0.059 / 0.056 m (three-input law) and from 0.024 m to 0.052 / 0.037 m (paper law), measured."""
    actual = disturbance_follower_peaks(law, nominal=False)
    nominal = disturbance_follower_peaks(law, nominal=True)
    if law == "three-input":
        np.testing.assert_allclose(actual, 0.0430, atol=5e-4)
        assert np.all(nominal > 0.055)
    else:
        np.testing.assert_allclose(actual, 0.0242, atol=5e-4)
        assert nominal.max() > 0.05 and np.all(nominal > 1.4 * actual)


def test_paper_law_wraps_e_phi():
    """The paper law's e_phi = phi_i^d - phi_i is wrapped (formation_error): read unwrapped, the F1 closed loop
    is the same until the first |phi_i^d - phi_i| > pi (t = 3.3 ms, the followers spinning up) and then parts:
    measured 1e-6 m apart at 3.5 ms, 1 mm at 6 ms, 0.11 m at 50 ms."""
    sc = get_scenario("F1")
    t = np.linspace(0.0, 0.05, 501)
    sols = {}
    for unwrapped in (False, True):
        f, y0 = python_rhs(sc, "paper", 1.0, unwrapped_ephi=unwrapped)
        sols[unwrapped] = solve_ivp(f, (0.0, 0.05), y0, method="DOP853", rtol=1e-10, atol=1e-10, t_eval=t)
    n = sc.n_followers
    fol = {k: sol.y[6:].reshape(n, 7, -1) for k, sol in sols.items()}
    gap = np.abs(fol[False][:, :2] - fol[True][:, :2]).max(axis=(0, 1))
    beyond_pi = (np.abs(fol[False][:, 6] - fol[False][:, 2]) > np.pi).any(axis=0)
    t_wrap = t[np.argmax(beyond_pi)]
    assert 0.003 <= t_wrap <= 0.004  # measured 3.3 ms
    assert gap[t < t_wrap - 1e-4].max() < 1e-9  # identical before
    assert 0.003 <= t[np.argmax(gap > 1e-6)] <= 0.004  # measured 3.5 ms
    assert gap[-1] > 0.05  # measured 0.11 m at 50 ms
