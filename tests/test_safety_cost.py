"""Safety signals (issue 11): the per-agent cost and min separation, on_collision, feasible random formations."""

import math

import numpy as np
import pytest

import auvform_env
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.random_family import FEASIBLE_SPEED_FRACTION, RandomSpec, random_scenario, slot_speed_max
from auvform_env.references import PAPER_PATHS
from auvform_env.scenarios import get_scenario


def _head_on_scenario(gap=6.0):
    """F1 with its two followers started on a line, facing each other, ``gap`` apart, well clear of the leader."""
    s = get_scenario("F1")
    x0, y0 = s.leader0[0] + 10.0, s.leader0[1] + 10.0
    fol = ((x0, y0, 0.0, 0.0, 0.0, 0.0), (x0 + gap, y0, math.pi, 0.0, 0.0, 0.0))
    return s.with_options(followers0=fol, duration=10.0)


def _nearest_numpy(y, n):
    pts = np.concatenate([y[None, :2], y[6:].reshape(n, 6)[:, :2]])
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)[1:]


def _cost_numpy(d, r_s, r_nm, c_nm):
    ramp = np.where(d < r_nm, c_nm * (r_nm - d) / (r_nm - r_s), 0.0)
    return np.where(d < r_s, 1.0, ramp)


@pytest.mark.parametrize("on_collision", ["terminate", "continue"])
def test_cost_and_min_separation_follow_the_true_distances(on_collision):
    """Two followers driven head-on at 1 m/s: cost 0 far apart, the near-miss ramp below 1 m, 1 inside the safety
    radius; min_separation per agent equals numpy's nearest-vehicle distance; on_collision decides the end."""
    env = auvform_env.parallel_env(_head_on_scenario(), on_collision=on_collision, lost_bound=1e3, obs_layout=1)
    env.reset(seed=0)
    act = {"follower_0": np.array([1 / 3.5, 0, 0], np.float32), "follower_1": np.array([1 / 3.5, 0, 0], np.float32)}
    seen_ramp = seen_hit = False
    steps_after_collision = 0
    while env.agents:
        _, _, term, _, info = env.step(act)
        y = env.batch.y[0]
        d = _nearest_numpy(y, 2)
        for i, a in enumerate(env.possible_agents):
            assert info[a]["min_separation"] == pytest.approx(d[i], abs=1e-12)
            assert info[a]["cost"] == pytest.approx(_cost_numpy(d[i], 0.3, 1.0, 0.1), abs=1e-12)
        c = info["follower_0"]["cost"]
        seen_ramp |= 0.0 < c < 0.1 + 1e-12
        seen_hit |= c == 1.0
        if info["follower_0"]["collision"]:
            steps_after_collision += 1
            if on_collision == "terminate":
                assert term["follower_0"]
    assert seen_ramp and seen_hit
    if on_collision == "continue":
        assert steps_after_collision > 1  # ran on through the collision, costed every step inside the radius


def test_cost_is_zero_in_the_paper_formations():
    env = auvform_env.parallel_env("F4", obs_layout=1)
    from baselines.brains import LyapunovFollower

    brain = LyapunovFollower("three-input", config=env.config)
    obs, _ = env.reset(seed=0)
    total = 0.0
    while env.agents:
        act = brain.act(np.stack([obs[a] for a in env.agents]))
        obs, _, _, _, info = env.step({a: act[i] for i, a in enumerate(env.agents)})
        total += sum(v["cost"] for v in info.values())
    assert total == 0.0


def test_vector_env_reports_cost():
    import gymnasium as gym

    venv = gym.make_vec("AUVFormation-v0", num_envs=4, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    _, _, _, _, info = venv.step(np.zeros((4, 3), np.float32))
    assert info["cost"].shape == (4,) and info["min_separation"].shape == (4,)
    assert np.all(info["min_separation"] > 0)


@pytest.mark.parametrize("bad", [("on_collision", "stop"), ("on_collision", None), ("near_miss_radius", -1.0),
                                 ("near_miss_cost", 2.0), ("near_miss_cost", math.nan)])  # fmt: skip
def test_bad_safety_options_name_the_field(bad):
    key, value = bad
    with pytest.raises(ValueError, match=key):
        EnvConfig(**{key: value})


def test_random_slots_clear_the_safety_radius():
    """The env's safety radius above the family's min_slot_gap widens the gap between slots to it."""
    b = FormationBatch(EnvConfig(scenario="random", random={"n_followers": 4, "min_slot_gap": 0.2},
                                 safety_radius=2.5, lost_bound=1e3), 16)  # fmt: skip
    b.reset(seed=0)
    for s in b.scenarios:
        pts = np.array([[0.0, 0.0]] + [[sl.rho_d * math.cos(sl.phibar), sl.rho_d * math.sin(sl.phibar)]
                                         for sl in s.slots])  # fmt: skip
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        assert d.min() >= 2.5 - 1e-9


@pytest.mark.parametrize("n", [3, 6])
def test_random_layouts_are_flyable_under_realistic_limits(n):
    """The feasibility rule: under the realistic limits (surge 3.5 m/s) no slot needs more than 0.9 x 3.5 m/s on its
    path; without limits the family still draws such layouts (so the rule is what removes them)."""
    spec = RandomSpec(n_followers=n)
    from auvform_env.random_family import _path_and_start

    def peak(sc):
        name = next(p for p in PAPER_PATHS if _path_and_start(p)[0] is sc.path)
        return slot_speed_max(name, spec.duration, [s.rho_d for s in sc.slots], [s.phibar for s in sc.slots]).max()

    real = [peak(random_scenario(np.random.default_rng(s), spec, "realistic")) for s in range(300)]
    free = [peak(random_scenario(np.random.default_rng(s), spec, "none")) for s in range(300)]
    assert max(real) <= FEASIBLE_SPEED_FRACTION * 3.5 + 1e-12
    if n == 6:
        assert max(free) > FEASIBLE_SPEED_FRACTION * 3.5  # the unfiltered family does draw unflyable layouts


def test_random_disturbances_are_rejectable_under_realistic_limits():
    """The feasibility rule on forces: under the realistic limits a drawn disturbance takes at most half of each
    axis's force limit (2000 N, 1000 N, 500 N m), and reaches that bound; without limits the draws span the spec's
    +-1500 N on every axis. The rule rescales the draw only: the same generator gives the same slots, windows and
    starts, and the same force up to the per-axis factor."""
    from auvform_env.random_family import FEASIBLE_FORCE_FRACTION

    spec = RandomSpec(n_followers=3, disturbance_prob=1.0, current_max=0.0)
    bound = FEASIBLE_FORCE_FRACTION * np.array([2000.0, 1000.0, 500.0])
    real = [random_scenario(np.random.default_rng(s), spec, "realistic") for s in range(200)]
    free = [random_scenario(np.random.default_rng(s), spec, "none") for s in range(200)]
    f_real = np.array([s.disturbances[0].force for s in real])
    f_free = np.array([s.disturbances[0].force for s in free])
    assert np.all(np.abs(f_real) <= bound + 1e-9)
    assert np.all(np.abs(f_real).max(axis=0) > 0.95 * bound)
    assert np.all(np.abs(f_free).max(axis=0) > 1400.0)
    same_layout = [a.slots == b.slots for a, b in zip(real, free)]
    assert sum(same_layout) > 100
    for ok, a, b, fa, fb in zip(same_layout, real, free, f_real, f_free):
        if ok:  # the speed rule kept this layout: the same window and starts, the force rescaled per axis
            assert (a.disturbances[0].t0, a.disturbances[0].t1) == (b.disturbances[0].t0, b.disturbances[0].t1)
            assert a.followers0 == b.followers0
            assert np.allclose(fa, fb * np.minimum(1.0, bound / 1500.0), rtol=1e-12, atol=0.0)


def test_slot_speed_formula_against_finite_differences():
    """slot_speed_max (Eq. 19 differentiated) against the finite-difference speed of the slot point of a leader
    moving exactly on the path."""
    from auvform_env.formation import slot_points
    from auvform_env.random_family import SPEED_GRID_S, _path_and_start

    path, _ = _path_and_start("sine")
    rho, bear = np.array([3.0, 4.5]), np.array([0.7, -2.0])
    t = np.arange(0.0, 30.0 + SPEED_GRID_S, SPEED_GRID_S)
    h = 1e-5
    speeds = []
    for dt in (-h, h):
        ref = path.reference(t + dt)
        pts = np.stack([slot_points(ref[k, 0], ref[k, 1], ref[k, 2], np.c_[rho, bear, 0 * rho, 0 * rho], 0.0)
                        for k in range(len(t))])  # fmt: skip
        speeds.append(pts)
    fd = np.linalg.norm((speeds[1] - speeds[0]) / (2 * h), axis=-1).max(axis=0)
    assert np.allclose(slot_speed_max("sine", 30.0, rho, bear), fd, rtol=1e-6)


def test_batch_cost_shape_and_default_end_unchanged():
    b = FormationBatch(EnvConfig(scenario="F2-1"), 3)
    b.reset(seed=1)
    _, _, term, _, info = b.step(np.zeros((3, 4, 3)))
    assert info["cost"].shape == (3, 4) and info["min_separation"].shape == (3, 4)
    assert np.allclose(info["min_separation"].min(axis=1), b.min_sep)
    assert not term.any()


@pytest.mark.parametrize("sensing", ["ideal", "scanner"])
def test_filter_needs_no_neighbour_slots_in_the_observation(sensing):
    """The filter perceives every other vehicle itself: an observation without neighbour slots (layout 2 with
    K = 0, layout 1) flies exactly the filtered trajectory of one with K = 3 under the same commands, and the
    filter does act in it."""
    rng = np.random.default_rng(3)
    acts = rng.uniform(-1, 1, size=(150, 2, 4, 3))
    ys, active = [], []
    for layout, k in ((2, 3), (2, 0), (1, 0)):
        b = FormationBatch(EnvConfig(scenario="F2-1", safety_filter="cbf", obs_layout=layout, n_neighbours=k,
                                     sensing=sensing), 2)  # fmt: skip
        obs = b.reset(seed=5)
        assert obs.shape[-1] == b.layout.dim
        hits = 0
        for a in acts:
            _, _, _, _, info = b.step(a)
            hits += int(info["filter_active"].sum())
        ys.append(b.y.copy())
        active.append(hits)
    assert active[0] > 0 and active[0] == active[1] == active[2]
    assert np.array_equal(ys[0], ys[1]) and np.array_equal(ys[0], ys[2])
