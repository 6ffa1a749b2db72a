"""Compiled paths: closed-form families, waypoint splines, fitted user paths, and their use in every view."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import auvform_env
from auvform_env.references import (
    PAPER_PATHS,
    PATH_LISSAJOUS,
    PATH_PPOLY,
    PATH_RADIAL,
    LissajousPath,
    Path,
    WaypointPath,
    ellipse,
    fit_path,
    get_path,
    register_path,
)
from auvform_env.scenarios import get_scenario, place_followers


class UserEllipse(Path):
    """A user path: only derivatives(t). The same curve as ellipse(10, 6, 0.1)."""

    name = "user-ellipse"

    def derivatives(self, t):
        t = np.asarray(t, dtype=float)
        w, a, b = 0.1, 10.0, 6.0
        e, s = np.cos(w * t), np.sin(w * t)
        return (a * e + 1j * b * s, w * (-a * s + 1j * b * e), -(w**2) * (a * e + 1j * b * s),
                w**3 * (a * s - 1j * b * e))  # fmt: skip


def on_path(path, duration=20.0):
    s = get_scenario("F1")
    x, y, phi = path.reference(np.array(0.0))[:3]
    lead = (x - 1.0, y, phi, 0.0, 0.0, 0.0)
    fol = place_followers(lead, s.slots, ((1.5, 0.0), (0.0, -1.5)))
    return s.with_options(name=f"F1-{path.name}", path=path, leader0=lead, followers0=fol, duration=duration)


def fd_check(path, t, h=1e-4):
    """Each derivative returned by derivatives() against a central difference of the one before."""
    d = [np.asarray(z) for z in path.derivatives(t)]
    for k in range(3):
        hi, lo = path.derivatives(t + h)[k], path.derivatives(t - h)[k]
        np.testing.assert_allclose((hi - lo) / (2 * h), d[k + 1], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", PAPER_PATHS)
def test_radial_paths_compile_to_their_closed_form(name):
    p = get_path(name)
    cp = p.compile(60.0)
    assert cp.kind == PATH_RADIAL
    t = np.linspace(0, 60, 1001)
    assert np.array_equal(cp.reference(t), p.reference(t))


def test_lissajous_derivatives_and_reference():
    p = LissajousPath(cx=1.0, cy=-2.0, ax=8.0, ay=5.0, wx=0.1, wy=0.2, dx=0.3, dy=0.0)
    t = np.linspace(0, 80, 97)
    fd_check(p, t)
    from auvform_env.references import reference_table

    np.testing.assert_allclose(p.reference(t), reference_table(*p.derivatives(t)), rtol=1e-12, atol=1e-12)
    assert p.compile(10.0).kind == PATH_LISSAJOUS


def test_lissajous_that_stops_is_rejected():
    with pytest.raises(ValueError, match="LissajousPath: the path stops"):
        LissajousPath(wx=0.1, wy=0.1, dx=0.0, dy=0.0)  # both cosines vanish together


def test_user_path_fit_meets_its_stated_tolerances():
    cp = fit_path(UserEllipse(), 60.0)
    assert cp.kind == PATH_PPOLY and cp.fit_error["position_m"] <= 1e-9
    assert max(cp.fit_error["phi_d_rad"], cp.fit_error["u_d"], cp.fit_error["r_d"]) <= 1e-7
    # independent points (not the ones the fit checked), compared with the exact closed-form ellipse
    t = np.random.default_rng(0).uniform(0, 60, 2000)
    got, want = cp.reference(t), ellipse().reference(t)
    assert np.max(np.hypot(*(got[:, :2] - want[:, :2]).T)) < 1e-9
    np.testing.assert_allclose(got[:, 3:6], want[:, 3:6], atol=1e-7)


def test_fit_refuses_a_path_that_stops():
    class Stops(Path):
        def derivatives(self, t):
            t = np.asarray(t, float)
            return t**3 + 0j, 3 * t**2 + 0j, 6 * t + 0j, 6 + 0 * t + 0j

    with pytest.raises(ValueError, match="p'\\(t\\) = 0"):
        fit_path(Stops(), 10.0)


def test_waypoint_spline_passes_its_waypoints_at_cruise_speed():
    pts = ((0, 0), (10, 0), (18, 5), (20, 15), (12, 22))
    p = WaypointPath(pts, speed=1.5)
    chord = np.concatenate([[0], np.cumsum(np.hypot(*np.diff(np.asarray(pts, float), axis=0).T))])
    z, dz, _, _ = p.derivatives(chord / 1.5)
    np.testing.assert_allclose(np.c_[z.real, z.imag], pts, atol=1e-9)
    np.testing.assert_allclose(np.abs(dz), 1.5, rtol=1e-9)
    fd_check(p, np.linspace(0.3, p.duration + 5, 211))
    # C2 at the knots: p, p', p'' equal from both sides
    tk = chord[1:-1] / 1.5
    for k in range(3):
        left, right = p.derivatives(tk - 1e-9)[k], p.derivatives(tk + 1e-9)[k]
        np.testing.assert_allclose(left, right, atol=1e-6 * (10 ** k))
    # after the last waypoint: straight on at the cruise speed
    z, dz, ddz, _ = p.derivatives(np.array([p.duration + 10.0]))
    np.testing.assert_allclose(np.abs(dz), 1.5, rtol=1e-9)
    np.testing.assert_allclose(ddz, 0.0, atol=1e-12)
    cp = p.compile(30.0)
    t = np.linspace(0, p.duration + 20, 501)
    np.testing.assert_allclose(cp.reference(t), p.reference(t), rtol=1e-12, atol=1e-12)


def test_lawnmower_speed_stays_near_cruise():
    p = WaypointPath.lawnmower(legs=4, length=40.0, spacing=8.0, speed=1.0)
    t = np.linspace(0, p.duration, 5000)
    sp = p.reference(t)[:, 3]
    assert 0.95 < sp.min() and sp.max() < 1.05
    assert np.max(np.abs(p.reference(t)[:, 4])) < 0.5  # turn rate well under the realistic 1.5 rad/s


@pytest.mark.parametrize("bad", [((0, 0),), ((0, 0), (0, 0)), ((0, 0), (1, np.nan)), "ab", ((0, 0, 0), (1, 1, 1))])
def test_waypoint_path_rejects_bad_points(bad):
    with pytest.raises(ValueError, match="WaypointPath.points"):
        WaypointPath(bad)


@pytest.mark.parametrize("speed", [0.0, -1.0, np.inf, True])
def test_waypoint_path_rejects_bad_speed(speed):
    with pytest.raises(ValueError, match="WaypointPath.speed"):
        WaypointPath(((0, 0), (1, 0)), speed=speed)


def _leader_run(scenario, steps=300, num_envs=1):
    b = auvform_env.parallel_env(scenario).batch if num_envs == 1 else None
    if b is None:
        from auvform_env.batch import FormationBatch
        from auvform_env.config import EnvConfig

        b = FormationBatch(EnvConfig(scenario=scenario), num_envs)
    b.reset(seed=0)
    out = []
    for _ in range(steps):
        b.step(np.zeros((b.num_envs, b.n, 3)))
        out.append(b.y[:, :3].copy())
    return np.array(out)


def test_user_path_runs_compiled_and_matches_the_closed_form_family():
    """The same ellipse as a user subclass (fitted) and as the closed-form family: the leader flies the same."""
    user, closed = _leader_run(on_path(UserEllipse())), _leader_run(on_path(ellipse()))
    assert np.max(np.abs(user - closed)) < 1e-7
    env = auvform_env.parallel_env(on_path(UserEllipse()))
    env.reset(seed=0)
    assert env.batch.world.path_kind[0] == PATH_PPOLY


@pytest.mark.parametrize("path", [UserEllipse(), WaypointPath.lawnmower(), ellipse()], ids=lambda p: p.name)
def test_new_paths_pass_the_pettingzoo_api_test_and_the_leader_tracks(path):
    s = on_path(path, duration=30.0)
    parallel_api_test(auvform_env.parallel_env(s), num_cycles=200)
    from baselines.brains import LyapunovFollower

    env = auvform_env.parallel_env(s, limits="realistic")
    brain = LyapunovFollower("three-input", config=env.config)
    obs, _ = env.reset(seed=0)
    while env.agents:
        a = brain.act(np.stack([obs[k] for k in env.possible_agents]))
        obs, _, term, trunc, info = env.step({k: a[i] for i, k in enumerate(env.possible_agents)})
    assert all(trunc.values()), info  # ran to the end: no collision, formation kept
    b = env.batch
    assert abs(b.aux[0, 0, 6]) < 0.05 and abs(b.aux[0, 0, 7]) < 0.05  # leader x - x_d, y - y_d after 30 s
    assert np.max(b.pos_err[0]) < 0.05  # and the followers in their slots


def test_user_path_in_the_vector_env():
    env = gym.make_vec("AUVFormation-v0", num_envs=8, vectorization_mode="vector_entry_point",
                       scenario=on_path(UserEllipse()))  # fmt: skip
    obs, _ = env.reset(seed=1)
    for _ in range(50):
        obs, r, term, trunc, _ = env.step(np.zeros((8, 3), np.float32))
    assert np.isfinite(obs).all() and np.isfinite(r).all()
    assert (env.unwrapped.batch.world.path_kind == PATH_PPOLY).all()


def test_a_registered_path_reaches_the_random_family():
    register_path("test-wide-ellipse", lambda: ellipse(14.0, 9.0, 0.08))
    env = auvform_env.parallel_env("random", random={"paths": ("test-wide-ellipse",)})
    env.reset(seed=0)
    assert env.batch.scenarios[0].path.name == "ellipse" and env.batch.scenarios[0].path.ax == 14.0
    with pytest.raises(ValueError, match="RandomSpec.paths entries must be in"):
        auvform_env.parallel_env("random", random={"paths": ("no-such-path",)})


def test_place_followers_puts_control_points_at_the_offsets():
    s = get_scenario("F4")
    lead = s.leader0
    offs = np.random.default_rng(0).uniform(-2, 2, (5, 2))
    fol = place_followers(lead, s.slots, offs, headings=[0.3] * 5)
    from auvform_env.formation import slot_points

    pts = slot_points(*lead[:3], [[sl.rho_d, sl.phibar, sl.kappa, sl.omega_s] for sl in s.slots], 0.0)
    c = np.array([(f[0] + 0.5 * math.cos(f[2]), f[1] + 0.5 * math.sin(f[2])) for f in fol])
    np.testing.assert_allclose(c - pts, offs, atol=1e-12)
    with pytest.raises(ValueError, match="offsets must be one finite"):
        place_followers(lead, s.slots, offs[:3])


USER_MODULE = '''
import numpy as np
from auvform_env.references import Path


class FileEllipse(Path):
    name = "file-ellipse"

    def derivatives(self, t):
        t = np.asarray(t, dtype=float)
        e, s = np.cos(0.1 * t), np.sin(0.1 * t)
        return (10 * e + 6j * s, 0.1 * (-10 * s + 6j * e), -0.01 * (10 * e + 6j * s), 0.001 * (10 * s - 6j * e))
'''


def test_user_path_scenario_file_round_trip(tmp_path, monkeypatch):
    """A user Path subclass importable from a module is written as type = "python" and runs from the file."""
    from auvform_env.scenario_io import load_scenario, save_scenario

    (tmp_path / "user_paths_mod.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import user_paths_mod

    s = on_path(user_paths_mod.FileEllipse())
    save_scenario(s, tmp_path / "u.toml")
    assert 'class = "user_paths_mod:FileEllipse"' in (tmp_path / "u.toml").read_text()
    back = load_scenario(tmp_path / "u.toml")
    assert type(back.path) is user_paths_mod.FileEllipse and back.followers0 == s.followers0
    np.testing.assert_array_equal(_leader_run(back, 100), _leader_run(s, 100))
    (tmp_path / "bad.toml").write_text((tmp_path / "u.toml").read_text().replace("FileEllipse", "Nope"))
    with pytest.raises(ValueError, match=r"bad.toml:\d+: path.class: cannot import"):
        load_scenario(tmp_path / "bad.toml")


def test_waypoint_scenario_file_round_trip(tmp_path):
    from auvform_env.scenario_io import load_scenario, save_scenario

    s = on_path(WaypointPath.lawnmower(legs=2, length=20.0))
    save_scenario(s, tmp_path / "w.toml")
    back = load_scenario(tmp_path / "w.toml")
    assert back == s
    np.testing.assert_array_equal(_leader_run(back, 100), _leader_run(s, 100))
