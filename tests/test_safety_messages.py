"""The CBF filter's leader by message under ``sensing="acoustic"`` (auvform_env/safety.py, "Leader by message")."""

from __future__ import annotations

import math

import numpy as np
import pytest

import auvform_env
from auvform_env.config import EnvConfig
from auvform_env.safety import CBFParams, _barrier_row, _message_leader
from auvform_env.scenarios import get_scenario


def test_message_leader_is_the_constant_twist_arc():
    """The dead-reckoned leader against a fine Euler integration of its message's constant twist, seen from a
    moving follower: position, velocity and acceleration in the follower's frame."""
    msg = np.array([3.0, -2.0, 0.7, 1.4, 0.2, 0.25])
    tau = 2.6
    x, y, phi, u, v = 1.0, 0.5, -0.4, 0.8, -0.3
    n = 200_000
    h = tau / n
    px, py, th = msg[0], msg[1], msg[2]
    for _ in range(n):  # midpoint rule: second order, ~1e-10 m here
        tm = th + 0.5 * h * msg[5]
        px += h * (math.cos(tm) * msg[3] - math.sin(tm) * msg[4])
        py += h * (math.sin(tm) * msg[3] + math.cos(tm) * msg[4])
        th += h * msg[5]
    vx, vy = math.cos(th) * msg[3] - math.sin(th) * msg[4], math.sin(th) * msg[3] + math.cos(th) * msg[4]
    ax, ay = -msg[5] * vy, msg[5] * vx
    c, s = math.cos(phi), math.sin(phi)
    R = np.array([[c, s], [-s, c]])  # earth -> follower frame
    own = np.array([c * u - s * v, s * u + c * v])
    want = np.concatenate([R @ [px - x, py - y], R @ (np.array([vx, vy]) - own), R @ [ax, ay]])
    got = np.array(_message_leader(msg, tau, x, y, phi, u, v))
    assert np.allclose(got, want, atol=1e-8), (got, want)


def test_a_growing_distance_enters_the_row_as_its_derivatives():
    """h = |d|^2 - D^2 with d = d0 + w t and D = D0 + D1 t + D2 t^2 / 2: the row's psi_1 - alpha1 h is h' and,
    for a follower at rest commanding zero (so a_i = 0) with a_nb = 0, its rhs is h'' + k1 h' + k0 h, both
    against finite differences of h."""
    from auvform_env.batch import FormationBatch

    b = FormationBatch(EnvConfig(scenario="F1", limits="none", safety_filter="cbf", cbf={"neighbour_accel": 0.0}), 1)
    b.reset(seed=0)
    rec = b.safety
    d0, w = np.array([2.0, 0.7]), np.array([-0.6, 0.15])
    D0, D1, D2 = 0.9, 0.5, 0.4

    def h(t):
        d = d0 + w * t
        D = D0 + D1 * t + 0.5 * D2 * t * t
        return d @ d - D * D

    e = 1e-4
    h1 = (h(e) - h(-e)) / (2 * e)
    h2 = (h(e) - 2 * h(0.0) + h(-e)) / e**2
    k1, k0 = rec.k1, rec.k0
    _, _, rhs, psi1 = _barrier_row(d0[0], d0[1], w[0], w[1], 0.0, 0.0, 0.0, 0.0, 0.0, D0, rec, k1, k0, k1, k0, D1, D2)
    assert psi1 - rec.a1 * h(0.0) == pytest.approx(h1, rel=1e-7)
    assert rhs == pytest.approx(h2 + k1 * h1 + k0 * h(0.0), rel=1e-5)
    # constant D: the same call without the growth terms is the constant-distance row
    _, _, rhs0, psi0 = _barrier_row(d0[0], d0[1], w[0], w[1], 0.0, 0.0, 0.0, 0.0, 0.0, D0, rec, k1, k0, k1, k0)
    assert psi0 - rec.a1 * (d0 @ d0 - D0 * D0) == pytest.approx(2 * d0 @ w, rel=1e-12)
    assert rhs0 == pytest.approx(2 * w @ w + k1 * 2 * d0 @ w + k0 * (d0 @ d0 - D0 * D0), rel=1e-12)


def _ram_the_leader(**cbf):
    """Under acoustic sensing, follower 0 starts 6 m from the leader and pursues its *true* position at full
    speed (3.5 m/s, faster than the leader); follower 1 is far away. Returns the follower-leader distances and
    the filter's activity."""
    s = get_scenario("F1")
    x0, y0, p0 = s.leader0[:3]
    fol = ((x0 - 6.0 * math.cos(p0), y0 - 6.0 * math.sin(p0), p0, 0.0, 0.0, 0.0),
           (x0 + 30.0, y0 - 30.0, 0.0, 0.0, 0.0, 0.0))  # fmt: skip
    opts = {"safety_filter": "cbf", "cbf": cbf} if cbf.pop("filter", True) else {}
    env = auvform_env.parallel_env(s.with_options(followers0=fol, duration=20.0), lost_bound=1e3, sensing="acoustic",
                                   on_collision="continue", limits="realistic", **opts)  # fmt: skip
    env.reset(seed=0)
    d, active = [], []
    while env.agents:
        y = env.batch.y[0]
        ex, ey = y[0] - y[6], y[1] - y[7]
        bx = math.cos(y[8]) * ex + math.sin(y[8]) * ey  # the true leader in the follower's frame
        by = -math.sin(y[8]) * ex + math.cos(y[8]) * ey
        n = math.hypot(bx, by)
        act = {"follower_0": np.array([bx / n, by / n, 0.0], np.float32), "follower_1": np.zeros(3, np.float32)}
        _, _, _, _, info = env.step(act)
        y = env.batch.y[0]
        d.append(math.hypot(y[6] - y[0], y[7] - y[1]))
        active.append(info["follower_0"]["filter_active"])
    return np.array(d), np.array(active)


def test_under_acoustic_sensing_the_filter_keeps_a_follower_off_the_leader_it_knows_by_message():
    """Without the message row the filter does not see the leader under "acoustic" and the follower rams it; with
    it (the default) the follower stops short of the dead-reckoned leader's growing distance."""
    d_free, _ = _ram_the_leader(filter=False)
    d_never, act_never = _ram_the_leader(leader_messages="never", launch_plan_s=0.0)  # the launch plan sees it too
    d_msg, act_msg = _ram_the_leader()
    assert d_free.min() < 0.3 and d_never.min() < 0.3
    assert not act_never.any()
    assert act_msg.any()
    assert d_msg.min() > CBFParams().margin_m + 0.3, d_msg.min()


def test_the_message_row_is_added_only_under_acoustic_sensing_alone():
    """Ideal and the scanner modes: the leader_messages option changes nothing, bit for bit."""
    for sensing in ("ideal", "scanner", "scanner+acoustic"):
        ys = []
        for mode in ("acoustic", "never"):
            b = auvform_env.batch.FormationBatch(EnvConfig(scenario="F2-1", safety_filter="cbf", sensing=sensing,
                                                           cbf={"leader_messages": mode}), 2)  # fmt: skip
            b.reset(seed=3)
            rng = np.random.default_rng(0)
            for _ in range(60):
                b.step(rng.uniform(-1, 1, (2, 4, 3)))
            ys.append(b.y.copy())
        assert np.array_equal(ys[0], ys[1]), sensing


@pytest.mark.parametrize("opts,match", [
    ({"leader_messages": "always"}, "leader_messages"),
    ({"msg_accel": -0.1}, "msg_accel"),
    ({"msg_margin_max_m": float("nan")}, "msg_margin_max_m"),
    ({"msg_accel_gain": -1.0}, "msg_accel_gain"),
])  # fmt: skip
def test_bad_message_options_name_the_field(opts, match):
    with pytest.raises(ValueError, match=match):
        EnvConfig(cbf=opts)


def test_a_new_message_reveals_the_acceleration_its_predecessor_missed():
    """A leader that accelerates at 0.5 m/s^2 along its heading between two messages 2 s apart: the first one's
    constant-twist reckoning misses by 0.5 a T^2 = 1 m, which reveals a = 2 e / T^2 = 0.5 m/s^2."""
    from auvform_env.safety import _reveal

    s_msg, s_msg_t, s_msg_a = np.zeros((1, 1, 6)), np.full((1, 1), -np.inf), np.zeros((1, 1))
    phi = 0.6
    first = np.array([1.0, 2.0, phi, 1.0, 0.0, 0.0])
    _reveal(first, 4.0, s_msg, s_msg_t, s_msg_a, 0, 0)
    assert s_msg_a[0, 0] == 0.0 and s_msg_t[0, 0] == 4.0  # nothing to compare the first message with
    T, a = 2.0, 0.5
    run = 1.0 * T + 0.5 * a * T * T
    second = np.array([1.0 + run * math.cos(phi), 2.0 + run * math.sin(phi), phi, 1.0 + a * T, 0.0, 0.0])
    _reveal(second, 4.0 + T, s_msg, s_msg_t, s_msg_a, 0, 0)
    assert s_msg_a[0, 0] == pytest.approx(a, rel=1e-12)
    assert np.array_equal(s_msg[0, 0], second) and s_msg_t[0, 0] == 6.0


def test_message_options_defaults_are_documented_values():
    p = CBFParams()
    assert (p.leader_messages, p.msg_accel, p.msg_accel_gain, p.msg_margin_max_m) == ("acoustic", 0.0, 1.5, 2.5)
    assert p.msg_model == "autopilot"


@pytest.mark.parametrize("model", ["autopilot", "twist"])
def test_under_acoustic_sensing_the_filter_is_deterministic_and_thread_independent(model):
    """The message row's memory (the last message and the acceleration it revealed) is written inside the parallel
    kernel, and the autopilot's shadows (256 of them) are flown on every thread: B = 64 envs on every numba thread
    equal the same envs on one, and a rerun with the seed is the same. On F1 nothing disturbs the leader: its
    constant-twist reckoning misses (it turns onto its path), its autopilot prediction does not."""
    import numba

    from auvform_env.batch import FormationBatch

    threads_list = (2, 1, 1) if numba.config.NUMBA_NUM_THREADS >= 2 else (1, 1)
    out = []
    for threads in threads_list:
        numba.set_num_threads(threads)
        try:
            b = FormationBatch(EnvConfig(scenario="F1", limits="realistic", safety_filter="cbf", sensing="acoustic",
                                         cbf={"msg_model": model}), 64)  # fmt: skip
            b.reset(seed=3)
            rng = np.random.default_rng(1)
            n_active = 0
            for _ in range(250):  # 5 s: past the first messages after the one at reset
                b.step(rng.uniform(-1, 1, (64, 2, 3)))
                n_active += int(b.filter_active.sum())
            out.append((b.y.copy(), b.filter_memory.msg_a.copy(), n_active))
        finally:
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    for o in out[1:]:
        assert np.array_equal(out[0][0], o[0]) and np.array_equal(out[0][1], o[1]) and out[0][2] == o[2]
    assert out[0][2] > 0  # the filter acted
    if model == "twist":
        assert (out[0][1] > 0.1).any()  # messages revealed accelerations
    else:
        assert out[0][1].max() < 1e-9, out[0][1].max()


@pytest.mark.parametrize("mode", ["acoustic", "scanner+acoustic"])
def test_pettingzoo_and_gymnasium_api_with_the_filter_under_acoustic_sensing(mode):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test, parallel_seed_test

    opts = {"sensing": mode, "safety_filter": "cbf"}
    parallel_api_test(auvform_env.parallel_env("F2-five", **opts), num_cycles=50)
    parallel_seed_test(lambda: auvform_env.parallel_env("random", random={"n_followers": 3}, **opts), num_cycles=50)
    check_env(gym.make("AUVFormation-v0", scenario="F1", **opts).unwrapped, skip_render_check=True)
