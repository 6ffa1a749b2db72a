"""The CBF safety filter (auvform_env/safety.py): the QP against a reference solver, exact no-op, the barrier kept
on two vehicles driven head-on, the CBF condition's derivative model against finite differences, options."""

import math

import numpy as np
import pytest

import auvform_env
from auvform_env.config import EnvConfig
from auvform_env.safety import CBFParams, solve_qp2
from auvform_env.scenarios import get_scenario

quadprog = pytest.importorskip("quadprog")  # the dev extra installs it: the reference solver


def _reference(x_nom, A, b, lo, hi):
    """quadprog (Goldfarb-Idnani) on min |x - x_nom|^2 s.t. A x <= b, lo <= x <= hi."""
    G = np.eye(2)
    a = np.asarray(x_nom, float)
    C = np.vstack([-A, np.eye(2), -np.eye(2)]).T  # quadprog: C^T x >= d
    d = np.concatenate([-b, lo, -hi])
    return quadprog.solve_qp(G, a, C, d)[0]


def test_qp_matches_quadprog_on_random_feasible_instances():
    rng = np.random.default_rng(0)
    n_checked = n_active = 0
    for _ in range(3000):
        m = int(rng.integers(1, 9))
        A = rng.normal(size=(m, 2))
        x_feas = rng.uniform(-0.5, 0.5, 2)  # a known feasible point keeps the instance feasible
        b = A @ x_feas + rng.exponential(0.3, m)
        lo, hi = -rng.uniform(0.6, 1.0, 2), rng.uniform(0.6, 1.0, 2)
        x_nom = rng.uniform(-2, 2, 2)
        x, ok = solve_qp2(x_nom, A, b, lo, hi)
        ref = _reference(x_nom, A, b, lo, hi)
        assert ok
        assert np.allclose(x, ref, atol=1e-7), (x, ref)
        assert np.all(A @ x <= b + 1e-7) and np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)
        n_checked += 1
        n_active += not np.array_equal(x, x_nom)
    assert n_checked == 3000 and n_active > 1000  # most instances have active constraints


def test_qp_returns_the_nominal_point_exactly_when_it_is_feasible():
    rng = np.random.default_rng(1)
    for _ in range(500):
        A = rng.normal(size=(4, 2))
        x_nom = rng.uniform(-0.9, 0.9, 2)
        b = A @ x_nom + rng.uniform(0, 1, 4)
        x, ok = solve_qp2(x_nom, A, b, -np.ones(2), np.ones(2))
        assert ok and x[0] == x_nom[0] and x[1] == x_nom[1]


def test_qp_infeasible_keeps_the_box_and_flags_it():
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    b = np.array([-0.5, -0.5])  # x0 <= -0.5 and x0 >= 0.5: empty
    x_nom = np.array([0.9, 0.3])
    x, ok = solve_qp2(x_nom, A, b, -np.ones(2), np.ones(2))
    assert not ok and np.all(np.abs(x) <= 1.0)
    # no worse than the nominal command: of the candidates, the one of least worst violation
    assert np.max(A @ x - b) == pytest.approx(0.5, abs=1e-12) and x[0] == pytest.approx(0.0, abs=1e-12)
    assert x[1] == pytest.approx(0.3, abs=1e-12)  # of the minimax points, the nearest to the nominal command


def test_infeasible_fallback_is_the_minimax_point():
    """Against scipy's LP on random infeasible instances: same least worst violation."""
    from scipy.optimize import linprog

    rng = np.random.default_rng(3)
    seen = 0
    for _ in range(400):
        m = int(rng.integers(2, 6))
        A = rng.normal(size=(m, 2))
        A /= np.linalg.norm(A, axis=1, keepdims=True)
        b = rng.normal(-0.8, 0.5, m)
        lo, hi = -np.ones(2), np.ones(2)
        x, ok = solve_qp2(rng.uniform(-1, 1, 2), A, b, lo, hi)
        if ok:
            continue
        seen += 1
        res = linprog([0, 0, 1], A_ub=np.c_[A, -np.ones(m)], b_ub=b, bounds=[(-1, 1), (-1, 1), (None, None)])
        assert np.max(A @ x - b) == pytest.approx(res.fun, abs=1e-9)
    assert seen > 50


def _head_on(speed_action=1.0, gap=8.0, offset=0.0, **options):
    """Two followers 8 m apart, facing each other (optionally offset sideways), driven full ahead."""
    s = get_scenario("F1")
    x0, y0 = s.leader0[0] + 15.0, s.leader0[1] + 15.0
    fol = ((x0, y0, 0.0, 0.0, 0.0, 0.0), (x0 + gap, y0 + offset, math.pi, 0.0, 0.0, 0.0))
    env = auvform_env.parallel_env(s.with_options(followers0=fol, duration=12.0), lost_bound=1e3,
                                   on_collision="continue", **options)  # fmt: skip
    env.reset(seed=0)
    act = {a: np.array([speed_action, 0.0, 0.0], np.float32) for a in env.possible_agents}
    d = []
    active = []
    while env.agents:
        _, _, _, _, info = env.step(act)
        y = env.batch.y[0]
        d.append(math.hypot(y[6] - y[12], y[7] - y[13]))
        active.append(info["follower_0"]["filter_active"] if "filter_active" in info["follower_0"] else False)
    return np.array(d), env


@pytest.mark.parametrize("limits", ["none", "realistic"])
@pytest.mark.parametrize("offset", [0.0, 0.2])
def test_head_on_barrier_stays_non_negative(limits, offset):
    """Unfiltered, the two collide; filtered, h = d^2 - D^2 >= 0 (D = 0.3 + 0.3 m) at every step, within the
    zero-order hold's travel (<= 1 cm here), under either limits."""
    d_free, _ = _head_on(limits=limits, offset=offset)
    d_cbf, env = _head_on(limits=limits, offset=offset, safety_filter="cbf")
    D = env.config.safety_radius + env.config.cbf.margin_m
    assert d_free.min() < 0.3
    assert d_cbf.min() >= D - 0.01, d_cbf.min()
    assert d_cbf[-1] > D  # and they do not stay stuck on the barrier's edge (the filter acts only on approach)


def test_filter_is_an_exact_no_op_when_no_constraint_is_active():
    """Small random commands of two followers far from each other and from the leader: no row is active, and the
    filtered batch's states equal the unfiltered batch's bit for bit at every step."""
    from auvform_env.batch import FormationBatch

    s = get_scenario("F1")
    x0, y0 = s.leader0[0] + 15.0, s.leader0[1] + 15.0
    s = s.with_options(followers0=((x0, y0, 0.0, 0.0, 0.0, 0.0), (x0 + 10.0, y0, 0.0, 0.0, 0.0, 0.0)))
    batches = [FormationBatch(EnvConfig(scenario=s, limits="realistic", safety_filter=f, lost_bound=1e3), 4)
               for f in ("none", "cbf")]  # fmt: skip
    for b in batches:
        b.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(150):
        a = 0.05 * rng.standard_normal((4, 2, 3))
        for b in batches:
            _, _, _, _, info = b.step(a.copy())
        assert not info["filter_active"].any()
        assert np.array_equal(batches[0].y, batches[1].y)


def test_filtered_commands_equal_nominal_where_inactive_in_a_batch():
    b = auvform_env.batch.FormationBatch(EnvConfig(scenario="F2-1", safety_filter="cbf"), 8)
    b.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.uniform(-1, 1, (8, 4, 3))
        _, _, _, _, info = b.step(a)
        assert np.all(info["filter_correction"][~info["filter_active"]] == 0.0)
        assert np.all(info["filter_correction"][info["filter_active"]] > 0.0)


def test_barrier_derivatives_against_finite_differences():
    """The filter's model of h' and h'' (module docstring) against finite differences of h along the simulated
    motion of two followers under held commands (limits none: nu' = K (V_c - nu) holds exactly)."""
    s = get_scenario("F1")
    x0, y0 = s.leader0[0] + 15.0, s.leader0[1] + 15.0
    fol = ((x0, y0, 0.3, 0.5, 0.1, 0.05), (x0 + 5.0, y0 + 1.0, 2.5, 0.8, -0.2, -0.1))
    env = auvform_env.parallel_env(s.with_options(followers0=fol, duration=5.0), control_dt=0.001, substeps=1,
                                   lost_bound=1e3)  # fmt: skip
    env.reset(seed=0)
    cmd = {"follower_0": np.array([0.4, 0.3, 0.2], np.float32), "follower_1": np.array([0.1, -0.2, 0.0], np.float32)}
    K1, K2 = 10.0, 10.0
    hs, pred_d, pred_dd = [], [], []
    scale = env.config.scale()
    for _ in range(3):
        y = env.batch.y[0].copy()
        p0, p1 = y[6:8], y[12:14]
        phi0, (u, v, r) = y[8], y[9:12]
        c, s_ = math.cos(phi0), math.sin(phi0)
        R = np.array([[c, s_], [-s_, c]])  # earth -> follower 0 frame
        ob = env.batch.perceived.obs[0, 0]
        # neighbour slot of follower 1 in follower 0's block
        q = next(19 + 6 * k for k in range(3) if ob[19 + 6 * k + 5] == 1 and ob[19 + 6 * k + 4] == 0)
        d = ob[q : q + 2].astype(float)
        w = ob[q + 2 : q + 4].astype(float)
        assert np.allclose(d, R @ (p1 - p0), atol=1e-5)
        uc, vc = cmd["follower_0"][0] * scale[0], cmd["follower_0"][1] * scale[1]
        # follower 1's acceleration in follower 0's frame (it is not zero here: the model bounds it by a_nb)
        phi1, (u1, v1, r1) = y[14], y[15:18]
        uc1, vc1 = cmd["follower_1"][0] * scale[0], cmd["follower_1"][1] * scale[1]
        a1_body = np.array([K1 * (uc1 - u1) - r1 * v1, K2 * (vc1 - v1) + r1 * u1])
        c1, s1 = math.cos(phi1 - phi0), math.sin(phi1 - phi0)
        a1 = np.array([[c1, -s1], [s1, c1]]) @ a1_body
        a0 = np.array([K1 * (uc - u) - r * v, K2 * (vc - v) + r * u])
        pred_d.append(2 * d @ w)
        pred_dd.append(2 * w @ w + 2 * d @ (a1 - a0))
        for _ in range(1):
            env.step(cmd)
    env.reset(seed=0)
    for _ in range(5):
        y = env.batch.y[0]
        hs.append((y[6] - y[12]) ** 2 + (y[7] - y[13]) ** 2)
        env.step(cmd)
    dt = 0.001
    fd1 = (hs[2] - hs[0]) / (2 * dt)
    fd2 = (hs[2] - 2 * hs[1] + hs[0]) / dt**2
    assert fd1 == pytest.approx(pred_d[1], rel=2e-3)  # float32 observation: ~1e-6 relative per entry
    assert fd2 == pytest.approx(pred_dd[1], rel=2e-2, abs=2e-2)


@pytest.mark.parametrize("opts,match", [
    ({"safety_filter": "qp"}, "safety_filter"),
    ({"safety_filter": "cbf", "action_mode": "force"}, "action_mode"),
    ({"safety_filter": "cbf", "n_neighbours": -1}, "n_neighbours"),  # 0 is fine: the filter perceives every vehicle
    ({"cbf": {"alpha1": 0.0}}, "alpha1"),
    ({"cbf": {"margin_m": -1.0}}, "margin_m"),
    ({"cbf": {"alpha2_recover": 0.0}}, "alpha2_recover"),
    ({"cbf": {"alpha1_scanner": 0.0}}, "alpha1_scanner"),
    ({"cbf": {"alpha2_scanner": float("nan")}}, "alpha2_scanner"),
    ({"cbf": {"backup_horizon_s": -1.0}}, "backup_horizon_s"),
    ({"cbf": {"alpha2_recover": float("nan")}}, "alpha2_recover"),
    ({"cbf": {"detour_after_s": -1.0}}, "detour_after_s"),
    ({"cbf": {"detour_speed": 0.0}}, "detour_speed"),
    ({"cbf": {"detour_max_s": float("inf")}}, "detour_max_s"),
    ({"cbf": {"gain": 1.0}}, "gain"),
    ({"cbf": 3}, "cbf"),
])  # fmt: skip
def test_bad_filter_options_name_the_field(opts, match):
    with pytest.raises(ValueError, match=match):
        EnvConfig(**opts)


def test_cbf_params_defaults_are_documented_values():
    p = CBFParams()
    assert (p.margin_m, p.alpha1, p.alpha2, p.neighbour_accel, p.alpha2_scanner, p.alpha1_scanner, p.alpha2_recover,
            p.backup_horizon_s, p.detour_after_s, p.detour_speed, p.detour_max_s) == (0.3, 1.0, 4.0, 0.3, 20.0, 2.0,
                                                                                     10.0, 0.6, 1.0, 0.2, 10.0)


@pytest.mark.parametrize("detour", [0.0, 1.0])
def test_a_head_on_stall_is_resolved_by_a_right_hand_detour(detour):
    """Two followers driven full ahead at each other under the realistic limits: the filter alone stops them
    face to face for good (a CBF deadlock: each one's command points straight at the other); with the detour
    (module docstring, "Deadlock") each goes round the other on its right-hand side, so they pass port to port,
    and the barrier holds throughout."""
    d, env = _head_on(limits="realistic", safety_filter="cbf", cbf={"detour_after_s": detour})
    y = env.batch.y[0]
    D = env.config.safety_radius + env.config.cbf.margin_m
    assert d.min() >= D - 0.01
    if detour == 0.0:
        assert d[-1] < 1.0 and y[6] < y[12]  # still face to face
    else:
        assert y[6] > y[12] + 10.0 and d[-1] > 10.0  # passed each other
        assert y[7] < y[13]  # follower 0 (heading +x) turned to its starboard (-y), follower 1 to its own (+y)


@pytest.mark.parametrize("alpha2, holds", [(2.0, False), (4.0, True)])
def test_six_followers_on_a_tight_ring_are_held_at_the_default_rate(alpha2, holds, monkeypatch):
    """random-6 seed 5 under the realistic limits: six slots on one ring 2 m around the leader on the sine path,
    1.53 m apart. The three-input law with the filter at alpha2 = 2 keeps the rear followers cycling metres from
    their slots (steady RMS 1.9 m); at the default 4 it holds the formation (0.063 m), scored from the true state
    as auvform evaluate scores it (CBFParams docstring)."""
    import importlib

    from agents.evaluate import episode_scenario, make_controller, resolve_spec, run_episode, score_trajectory

    scen = episode_scenario(resolve_spec("random-6"), 5, "realistic", 0.5)
    ctrl = make_controller("lyapunov-3in+cbf", EnvConfig(limits="realistic"))
    pe = importlib.import_module("auvform_env.parallel_env")  # the module (the package exports the function)
    orig = pe.parallel_env
    monkeypatch.setattr(pe, "parallel_env", lambda scenario, **kw: orig(scenario, **kw, cbf={"alpha2": alpha2}))
    traj, ep = run_episode(ctrl, scen, 5, "realistic")
    m = score_trajectory(traj, ep)
    assert not ep["collision"]
    assert (m["steady_rms_m"] < 0.2) == holds


def test_the_detour_changes_nothing_where_no_follower_stalls(monkeypatch):
    """F1@realistic from a perturbed start: the filter acts (the start transient) but no follower stays stalled
    for detour_after_s, so the filtered episode with the detour equals the one without it, bit for bit."""
    import importlib

    from agents.evaluate import episode_scenario, make_controller, resolve_spec, run_episode

    scen = episode_scenario(resolve_spec("F1"), 0, "realistic", 0.5)
    pe = importlib.import_module("auvform_env.parallel_env")
    orig = pe.parallel_env
    runs, used = [], []

    def with_detour(d):
        def make(scenario, **kw):
            env = orig(scenario, **kw, cbf={"detour_after_s": d})
            used.append(env.config.cbf.detour_after_s)
            return env
        return make

    for detour in (0.0, 1.0):
        monkeypatch.setattr(pe, "parallel_env", with_detour(detour))
        ctrl = make_controller("lyapunov-3in+cbf", EnvConfig(limits="realistic"))
        runs.append(run_episode(ctrl, scen, 0, "realistic"))
    (t0, e0), (t1, e1) = runs
    assert used == [0.0, 1.0] and e0["filter_steps"] > 0
    assert np.array_equal(t0.poses, t1.poses) and np.array_equal(t0.commands, t1.commands, equal_nan=True)


def test_filter_parallel_batch_equals_serial():
    """B = 64 envs on every numba thread equal the same envs run one thread (the filter's memory is written in the
    parallel kernel too: the leader's acceleration estimate changes the commands right after the start)."""
    import numba

    from auvform_env.batch import FormationBatch

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one numba thread on this machine: serial and parallel kernels are the same code path")
    out = []
    for threads in (2, 1):
        numba.set_num_threads(threads)
        try:
            b = FormationBatch(EnvConfig(scenario="F2-five", limits="realistic", safety_filter="cbf"), 64)
            b.reset(seed=3)
            rng = np.random.default_rng(1)
            n_active = 0
            for _ in range(60):
                b.step(rng.uniform(-1, 1, (64, 5, 3)))
                n_active += int(b.filter_active.sum())
            out.append((b.y.copy(), b.filter_memory.t.copy(), n_active))
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    assert np.array_equal(out[0][0], out[1][0]) and np.array_equal(out[0][1], out[1][1])
    assert out[0][2] > 0 and np.isfinite(out[0][1]).any()


@pytest.mark.parametrize("field", ["alpha2_scanner", "alpha1_scanner"])
@pytest.mark.parametrize("mode", ["ideal", "acoustic", "scanner", "scanner+acoustic"])
def test_scanner_rates_act_only_under_the_scanner(mode, field):
    """``alpha2_scanner`` and ``alpha1_scanner`` replace alpha2 and alpha1 in the scanner modes' rows only:
    under ideal and acoustic sensing another value changes nothing, bit for bit; under the scanner it changes
    the filtered commands (the filter acts)."""
    from auvform_env.batch import FormationBatch

    runs = []
    for rate in (10.0, 3.0) if field == "alpha2_scanner" else (2.0, 0.5):
        b = FormationBatch(EnvConfig(scenario="F2-five", limits="realistic", safety_filter="cbf", sensing=mode,
                                     cbf={field: rate}, lost_bound=1e3), 2)  # fmt: skip
        b.reset(seed=3)
        rng = np.random.default_rng(0)
        a = np.zeros((2, 5, 3))
        active = 0
        for _ in range(200):
            a = np.clip(0.9 * a + 0.4 * rng.standard_normal(a.shape), -1.0, 1.0)
            _, _, _, _, info = b.step(a.copy())
            active += int(info["filter_active"].sum())
        runs.append((b.y.copy(), active))
    assert runs[0][1] > 0 and runs[1][1] > 0
    same = np.array_equal(runs[0][0], runs[1][0])
    assert same == (mode in ("ideal", "acoustic"))


def _filtered_run(mode, cbf, steps=200):
    from auvform_env.batch import FormationBatch

    b = FormationBatch(EnvConfig(scenario="F2-five", limits="realistic", safety_filter="cbf", sensing=mode, cbf=cbf,
                                 lost_bound=1e3), 2)  # fmt: skip
    b.reset(seed=3)
    rng = np.random.default_rng(0)
    a = np.zeros((2, 5, 3))
    active = 0
    for _ in range(steps):
        a = np.clip(0.9 * a + 0.4 * rng.standard_normal(a.shape), -1.0, 1.0)
        _, _, _, _, info = b.step(a.copy())
        active += int(info["filter_active"].sum())
    return b.y.copy(), active


@pytest.mark.parametrize("mode", ["scanner", "scanner+acoustic"])
def test_alpha2_recover_changes_nothing_under_the_scanner(mode):
    """The scanner modes use alpha2_scanner on both sides of psi_1 = 0, so another ``alpha2_recover`` changes
    nothing there, bit for bit (its effect under ideal sensing: the head-on test below)."""
    (y0, n0), (y1, n1) = _filtered_run(mode, {"alpha2_recover": 10.0}), _filtered_run(mode, {"alpha2_recover": 3.0})
    assert n0 > 0 and n1 > 0
    assert np.array_equal(y0, y1)


def _head_on_rows(psi1_negative):
    """One filter call on two vehicles head-on: follower 1 drives at the leader, which holds still ahead of it.
    Returns the filtered surge command for alpha2_recover in (2, 10)."""
    from auvform_env.batch import FormationBatch

    out = []
    for rec in (2.0, 10.0):
        sc = get_scenario("F1").with_options(slots=(get_scenario("F1").slots[0],),
                                             followers0=((-3.0, 0.0, 0.0, 0.0, 0.0, 0.0),),
                                             leader0=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # fmt: skip
        b = FormationBatch(EnvConfig(scenario=sc, limits="none", safety_filter="cbf",
                                     cbf={"alpha2_recover": rec, "neighbour_accel": 0.0, "backup_horizon_s": 0.0}),
                           1)  # fmt: skip (the QP's rate alone: no backup)
        b.reset(seed=0)
        # the follower already closes at 2 m/s from 1.2 m (psi_1 = h' + h = -4.8 + 0.72 < 0) or at 0.2 m/s
        # from 2 m (psi_1 > 0); the leader is put back at rest at the origin each time
        d, w = (1.2, 2.0) if psi1_negative else (2.0, 0.2)
        b.y[0, :6] = 0.0
        b.y[0, 6:12] = (-d, 0.0, 0.0, w, 0.0, 0.0)
        b._observe(b._all, True)
        b.filter_memory.t[:] = -np.inf
        u = np.empty((1, 1, 3))
        u[0, 0] = (3.0, 0.0, 0.0)
        from auvform_env.safety import filter_commands

        filter_commands(u, b.y, b.t, b.perceived.obs, b.perceived.nb_id, b.filter_memory, True, 0.02, b.safety,
                        b.plant, b.filter_active, b.filter_correction, b.filter_infeasible)  # fmt: skip
        out.append(float(u[0, 0, 0]))
    return out


def test_alpha2_recover_brakes_harder_only_once_psi1_is_violated():
    """psi_1 < 0 (closing fast): the recover rate asks for a smaller surge command than alpha2; psi_1 >= 0: the
    rate is alpha2 whatever alpha2_recover is (the same command, bit for bit)."""
    slow, fast = _head_on_rows(True)
    assert fast < slow < 3.0
    a, b = _head_on_rows(False)
    assert a == b < 3.0  # the filter acts there too, at the same rate


def test_the_f3_2_start_transient_can_be_escaped():
    """F3-2 without limits, start perturbed (evaluation seed 4): the leader's start transient (about 10 m/s within
    0.08 s) runs into follower 1 when it holds still or runs ahead, but the constant command (full reverse, full
    sway to starboard, full turn rate) keeps it 0.57 m from the leader at every step (a search over 1089
    constant commands in the box; docs/results/safety.md): the cell is not infeasible."""
    from agents.evaluate import episode_scenario, resolve_spec
    from auvform_env.batch import FormationBatch

    scen = episode_scenario(resolve_spec("F3-2@none"), 4, "none", 0.5)
    cmds = np.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.0], [-1.0, -1.0, 1.0]])
    b = FormationBatch(EnvConfig(scenario=scen, limits="none", on_collision="continue", lost_bound=1e3), len(cmds))
    b.reset(seed=4)
    dmin = np.full(len(cmds), np.inf)
    for _ in range(40):
        a = np.zeros((len(cmds), b.n, 3))
        a[:, 0] = cmds
        b.step(a)
        dmin = np.minimum(dmin, np.hypot(b.y[:, 0] - b.y[:, 6], b.y[:, 1] - b.y[:, 7]))
    assert dmin[0] < 0.3 and dmin[1] < 0.3  # holding still or running ahead: hit
    assert dmin[2] > 0.5  # reversing beside it while turning: missed


@pytest.mark.parametrize("horizon,collides", [(0.0, True), (0.6, False)])
def test_backup_escapes_the_f3_2_start_transient(horizon, collides):
    """The same start under the three-input law and the filter: the QP alone (backup off) sends follower 1 straight
    ahead of the leader and it is hit within 0.3 s; with the backup it takes an escape and the episode goes on."""
    from agents.evaluate import episode_scenario, make_controller, resolve_spec
    from auvform_env.parallel_env import parallel_env

    scen = episode_scenario(resolve_spec("F3-2@none"), 4, "none", 0.5)
    ctrl = make_controller("lyapunov-3in+cbf", EnvConfig(limits="none"))
    env = parallel_env(scen, limits="none", safety_filter="cbf", n_neighbours=3, cbf={"backup_horizon_s": horizon},
                       duration=2.0)  # fmt: skip
    obs, _ = env.reset(seed=4)
    ctrl.reset(4)
    agents = list(env.possible_agents)
    hit = False
    while env.agents:
        act = np.asarray(ctrl.act(np.stack([obs[a] for a in agents])), dtype=np.float32)
        obs, _, _, _, info = env.step({a: act[i] for i, a in enumerate(agents)})
        hit = hit or any(info[a]["collision"] for a in agents)
    assert hit == collides


def _backup_rec(**cbf):
    from auvform_env.batch import FormationBatch

    b = FormationBatch(EnvConfig(scenario="F1", limits="none", safety_filter="cbf", cbf=cbf), 1)
    b.reset(seed=0)
    return b.safety


def test_backup_keeps_a_command_predicted_to_clear_and_replaces_one_predicted_to_hit():
    """backup_command: a neighbour 3 m ahead at rest, the follower at rest: the QP's point clears and comes back
    unchanged (yaw rate too); a neighbour 2.5 m ahead closing at 4 m/s: holding still is predicted to hit, and the
    command chosen clears by more than the safety radius (a sidestep)."""
    from auvform_env.safety import backup_command

    rec = _backup_rec()
    nbr = np.zeros((3, 6))
    nbr[0, :2] = (3.0, 0.0)
    x0, x1, rc, d = backup_command(0.2, -0.1, 0.05, 0.0, 0.0, 0.0, nbr, 1, -1.0, 1.0, -1.0, 1.0, rec)
    assert (x0, x1, rc) == (0.2, -0.1, 0.05) and 2.5 < d < 3.0  # it drives 0.7 m/s towards it meanwhile
    nbr[0, :4] = (2.5, 0.0, -4.0, 0.0)
    x0, x1, rc, d = backup_command(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, nbr, 1, -1.0, 1.0, -1.0, 1.0, rec)
    assert d > rec.r_safe and x1 != 0.0


def test_authority_estimate_stays_nominal_on_the_nominal_plant_and_drops_under_heavier_masses():
    """The follower's acceleration authority estimate (``adapt_authority``): on the nominal plant it stays above the
    threshold, so the run equals the one without it bit for bit; inside uncertainty's window (masses x16,
    15 <= t < 30 s) it falls to about 1/16; after the window it recovers."""
    from auvform_env.batch import FormationBatch
    from auvform_env.safety import AUTH_DETECT

    def run(scenario, mode, steps):
        b = FormationBatch(EnvConfig(scenario=scenario, limits="realistic", safety_filter="cbf", lost_bound=1e3,
                                     on_collision="continue", cbf={"adapt_authority": mode}), 2)  # fmt: skip
        b.reset(seed=3)
        rng = np.random.default_rng(0)
        a = np.zeros((2, b.n, 3))
        theta = []
        for _ in range(steps):
            a = np.clip(0.9 * a + 0.4 * rng.standard_normal(a.shape), -1.0, 1.0)
            b.step(a.copy())
            theta.append((float(b.t[0]), b.filter_memory.theta[0].copy()))
        return b.y.copy(), theta

    y_never, th_never = run("F2-five", "never", 300)
    y_always, th = run("F2-five", "always", 300)
    assert np.array_equal(y_never, y_always)
    assert all((v == 1.0).all() for _, v in th_never)  # not estimated
    assert min(v.min() for _, v in th) >= AUTH_DETECT

    _, th = run("uncertainty", "always", 2000)
    inside = np.array([v for t, v in th if 20.0 <= t < 30.0])
    before = np.array([v for t, v in th if 5.0 <= t < 15.0])
    after = np.array([v for t, v in th if 35.0 <= t])
    assert before.min() >= AUTH_DETECT and after[-50:].min() >= AUTH_DETECT
    assert np.median(inside) < 0.15  # about 1/16 of the nominal authority


def test_bad_adapt_authority_names_the_field():
    with pytest.raises(ValueError, match="adapt_authority"):
        EnvConfig(safety_filter="cbf", cbf={"adapt_authority": "sometimes"})


def _scanner_row_command(alpha1_scanner, toward_leader, theta=None):
    """One filter call at the scanner's rates (``estimate`` False) on follower 1 driving at 3 m/s toward a
    vehicle at rest 2 m ahead, already closing at 0.2 m/s: the leader, or follower 2 with the leader 30 m away.
    ``theta``: follower 1's acceleration authority estimate, held (the authority tracking on). Returns follower
    1's filtered surge command."""
    from auvform_env.batch import FormationBatch
    from auvform_env.safety import filter_commands
    from auvform_env.world import N_AUX

    f1 = get_scenario("F1")
    n = 1 if toward_leader else 2
    sc = f1.with_options(slots=f1.slots[:n], followers0=((-2.0, 0.0, 0.0, 0.0, 0.0, 0.0),) * n,
                         leader0=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # fmt: skip
    b = FormationBatch(EnvConfig(scenario=sc, limits="none", safety_filter="cbf",
                                 cbf={"alpha1_scanner": alpha1_scanner, "neighbour_accel": 0.0,
                                      "backup_horizon_s": 0.0}), 1)  # fmt: skip
    b.reset(seed=0)
    b.y[0, :6] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0) if toward_leader else (0.0, 30.0, 0.0, 0.0, 0.0, 0.0)
    b.y[0, 6:12] = (-2.0, 0.0, 0.0, 0.2, 0.0, 0.0)
    if not toward_leader:
        b.y[0, 12:18] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    b._observe(b._all, True)
    b.filter_memory.t[:] = -np.inf
    u = np.zeros((1, n, 3))
    u[0, 0] = (3.0, 0.0, 0.0)
    adapt = theta is not None
    if adapt:
        b.filter_memory.theta[0, 0] = theta
        b.filter_memory.own_t[:] = -np.inf  # no response of a period ago: the estimate is held
    filter_commands(u, b.y, b.t, b.perceived.obs, b.perceived.nb_id, b.filter_memory, False, 0.02, b.safety,
                    b.plant, b.filter_active, b.filter_correction, b.filter_infeasible, adapt,
                    np.zeros((1, n + 1, N_AUX)))  # fmt: skip
    return float(u[0, 0, 0])


def test_alpha1_scanner_leaves_the_leader_row_alone():
    """Under the scanner ``alpha1_scanner`` is the rate of the rows between followers, which both run the
    filter; the leader's row keeps alpha1, since the leader flies its path and does not yield: against it the
    same approach gets the same room whatever alpha1_scanner is, bit for bit, against another follower a larger
    alpha1_scanner allows a faster approach (here the 3 m/s command unchanged). At 1 1/s both rows are the
    same row."""
    lead = [_scanner_row_command(a, True) for a in (1.0, 2.0)]
    other = [_scanner_row_command(a, False) for a in (1.0, 2.0)]
    assert lead[0] == lead[1] < 3.0
    assert other[0] == lead[0]
    assert other[0] < other[1]


def test_a_low_authority_follower_keeps_alpha1_in_every_row():
    """A follower whose acceleration authority is estimated below AUTH_DETECT brakes slower than the rate
    between followers presumes, so under the scanner every row of it keeps alpha1: against another follower
    alpha1_scanner then changes nothing (bit for bit); at the nominal estimate (0.9) it does."""
    from auvform_env.safety import AUTH_DETECT

    low = [_scanner_row_command(a, False, theta=0.5 * AUTH_DETECT) for a in (1.0, 2.0)]
    nominal = [_scanner_row_command(a, False, theta=0.9) for a in (1.0, 2.0)]
    assert low[0] == low[1] < 3.0
    assert nominal[0] == low[0] < nominal[1]
