"""Bad inputs fail loudly and clearly; bounded inputs never break the observation contract."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import auvform_env
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.gym_env import AUVFormationEnv, AUVFormationVectorEnv
from auvform_env.perceive import ObsLayout
from auvform_env.scenarios import SCENARIOS


def _env(name="F1", **options):
    env = auvform_env.parallel_env(name, **options)
    env.reset(seed=0)
    return env


def _same(env, value):
    return {a: value for a in env.agents}


# ---------------------------------------------------------------------------- actions
BAD_ACTIONS = {
    "short": np.zeros(2, np.float32),
    "long": np.zeros(4, np.float32),
    "2d": np.zeros((1, 3), np.float32),
    "scalar": 0.5,
    "strings": np.array(["a", "b", "c"]),
    "string": "abc",
    "complex": np.zeros(3, np.complex128),
    "bool": np.array([True, False, True]),
    "object": np.array([object()] * 3),
    "none": None,
    "nan": np.array([np.nan, 0.0, 0.0], np.float32),
    "inf": np.array([0.0, np.inf, 0.0]),
    "-inf": np.array([0.0, 0.0, -np.inf]),
}


@pytest.mark.parametrize("kind", sorted(BAD_ACTIONS))
def test_parallel_env_bad_action_raises_value_error(kind):
    env = _env()
    with pytest.raises(ValueError):
        env.step(_same(env, BAD_ACTIONS[kind]))


@pytest.mark.parametrize("kind", ["nan", "inf", "complex", "strings"])
def test_bad_action_message_is_clear(kind):
    env = _env()
    with pytest.raises(ValueError, match="finite|real numbers"):
        env.step(_same(env, BAD_ACTIONS[kind]))


def test_bad_action_of_one_agent_raises():
    env = _env()
    act = _same(env, np.zeros(3, np.float32))
    act["follower_1"] = np.array([0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="finite"):
        env.step(act)
    act["follower_1"] = np.zeros(4)
    with pytest.raises(ValueError):
        env.step(act)


def test_bad_action_leaves_env_usable():
    env = _env()
    before = env.batch.y.copy()
    with pytest.raises(ValueError):
        env.step(_same(env, BAD_ACTIONS["nan"]))
    assert np.array_equal(env.batch.y, before)  # nothing was integrated
    env.step(_same(env, np.zeros(3, np.float32)))


def test_missing_and_unknown_agents():
    env = _env()
    with pytest.raises(ValueError, match="missing.*follower_1"):
        env.step({"follower_0": np.zeros(3)})
    with pytest.raises(ValueError, match="unknown agents.*bob"):
        env.step({**_same(env, np.zeros(3)), "bob": np.zeros(3)})


@pytest.mark.parametrize("kind", ["short", "strings", "complex", "nan", "inf", "scalar"])
def test_gym_env_bad_action_raises_value_error(kind):
    env = AUVFormationEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(BAD_ACTIONS[kind])


@pytest.mark.parametrize("kind", ["short", "strings", "complex", "nan"])
def test_vector_and_batch_bad_action_raises_value_error(kind):
    venv = AUVFormationVectorEnv(num_envs=3)
    venv.reset(seed=0)
    bad = np.stack([np.broadcast_to(np.asarray(BAD_ACTIONS[kind]), np.shape(BAD_ACTIONS[kind]))] * 3)
    with pytest.raises(ValueError):
        venv.step(bad)
    batch = FormationBatch(EnvConfig.from_options(scenario="F1"), 2)
    batch.reset(seed=0)
    with pytest.raises(ValueError):
        batch.step(np.stack([np.stack([bad[0]] * 2)] * 2))
    with pytest.raises(ValueError, match=r"shape \(2, 2, 3\)"):
        batch.step(np.zeros((3, 2, 3)))


def test_out_of_range_actions_are_clipped_and_flagged():
    a, b = _env("F4"), _env("F4")
    big = _same(a, np.zeros(3, np.float32))
    big["follower_2"] = np.array([5.0, -1e30, 0.5])
    clip = dict(big, follower_2=np.array([1.0, -1.0, 0.5]))
    oa, ra, _, _, ia = a.step(big)
    ob, rb, _, _, ib = b.step(clip)
    for ag in a.possible_agents:
        assert np.array_equal(oa[ag], ob[ag])  # the env saw exactly the clipped action
        assert ia[ag]["action_clipped"] is (ag == "follower_2")
        assert not ib[ag]["action_clipped"]
    # the reward's action term is computed on the clipped action too
    assert ra == rb
    assert math.isfinite(ra["follower_2"])


def test_batch_info_action_clipped_per_follower():
    batch = FormationBatch(EnvConfig.from_options(scenario="F1"), 2)
    batch.reset(seed=0)
    act = np.zeros((2, 2, 3))
    act[1, 0, 2] = -1.0001
    info = batch.step(act)[4]
    assert info["action_clipped"].tolist() == [[False, False], [True, False]]


def test_gym_env_clips_and_flags():
    env = AUVFormationEnv(scenario="F1")
    env.reset(seed=0)
    obs, r, term, trunc, info = env.step(np.array([3.0, 0.0, 0.0]))
    assert info["action_clipped"] is True
    assert env.observation_space.contains(obs)


# ---------------------------------------------------------------------------- options
def test_unknown_option_names_it_and_lists_allowed():
    for make in (
        lambda: auvform_env.parallel_env("F1", frobnicate=1),
        lambda: auvform_env.env("F1", frobnicate=1),
        lambda: gym.make("AUVFormation-v0", frobnicate=1),
        lambda: AUVFormationVectorEnv(num_envs=2, frobnicate=1),
        lambda: EnvConfig.from_options(frobnicate=1),
    ):
        with pytest.raises(ValueError) as err:
            make()
        msg = str(err.value)
        assert "'frobnicate'" in msg
        for allowed in ("scenario", "control_dt", "action_mode", "limits", "lost_bound", "duration"):
            assert allowed in msg


def test_unknown_random_option_lists_allowed():
    with pytest.raises(ValueError, match=r"'zz'.*n_followers.*rho_range"):
        auvform_env.parallel_env("random", random={"zz": 1})


INVALID = [
    ({"action_mode": "x"}, ["velocity", "force"]),
    ({"control_dt": 0}, ["control_dt", ">= 0.0001 (s), got 0"]),
    ({"control_dt": -0.01}, ["control_dt", ">= 0.0001"]),
    ({"control_dt": 2.0}, ["control_dt", "<= 1 (s)"]),
    ({"control_dt": True}, ["control_dt", "a number"]),
    ({"control_dt": float("nan")}, ["control_dt"]),
    ({"control_dt": "fast"}, ["control_dt"]),
    ({"scenario": "F9"}, ["random", *sorted(SCENARIOS)]),
    ({"scenario": 3}, ["scenario"]),
    ({"limits": "bogus"}, ["none", "realistic"]),
    ({"rmap": "zz"}, ["exact", "printed", "robust"]),
    ({"substeps": 0}, ["substeps", ">= 1"]),
    ({"substeps": 2.5}, ["substeps"]),
    ({"substeps": True}, ["substeps", "an int"]),
    ({"duration": 2**63 - 1}, ["duration", "<= 1e+06"]),
    ({"c_u": 1e300}, ["c_u", "<= 1e+06"]),
    ({"c_phi": True}, ["c_phi", "a number"]),
    ({"action_scale": 0}, ["action_scale", "three finite numbers"]),
    ({"limits": []}, ["limits", "one of"]),
    ({"random": {"leader_offset_range": (1, 2, 3)}}, ["RandomSpec.leader_offset_range", "(lo, hi) pair"]),
    ({"random": {"leader_offset_range": []}}, ["RandomSpec.leader_offset_range"]),
    ({"random": {"current_max": -1}}, ["RandomSpec.current_max", ">= 0"]),
    ({"random": {"current_max": float("inf")}}, ["RandomSpec.current_max"]),
    ({"random": {"min_slot_gap": -91}}, ["RandomSpec.min_slot_gap", ">= 0"]),
    ({"random": {"paths": []}}, ["RandomSpec.paths", "non-empty"]),
    ({"random": {"offset_range": 1}}, ["RandomSpec.offset_range", "(lo, hi) pair"]),
    ({"random": {"duration": -1.5}}, ["RandomSpec.duration", "> 0"]),
    ({"random": {"disturbance_prob": 863}}, ["RandomSpec.disturbance_prob", "<= 1"]),
    ({"random": {"time_varying_prob": 20290}}, ["RandomSpec.time_varying_prob", "<= 1"]),
    ({"duration": -1.0}, ["duration", "> 0"]),
    ({"duration": "long"}, ["duration"]),
    ({"c_phi": -1.0}, ["c_phi", ">= 0"]),
    ({"lost_bound": float("inf")}, ["lost_bound"]),
    ({"safety_radius": float("nan")}, ["safety_radius"]),
    ({"action_scale": (1.0, 2.0)}, ["action_scale", "three"]),
    ({"action_scale": (1.0, 2.0, 0.0)}, ["action_scale"]),
    ({"single": "yes"}, ["single"]),
    ({"random": 5}, ["random"]),
    ({"random": {"n_followers": 0}}, ["n_followers"]),
    ({"random": {"paths": ("spiral",)}}, ["three-corner", "four-corner", "circle", "sine"]),
    ({"random": {"rho_range": (3.0, 1.0)}}, ["rho_range"]),
]


@pytest.mark.parametrize("options,words", INVALID, ids=[str(o) for o, _ in INVALID])
def test_invalid_option_values_raise_with_allowed_values(options, words):
    options = dict(options)
    scenario = options.pop("scenario", "random" if "random" in options else "F1")
    with pytest.raises(ValueError) as err:
        auvform_env.parallel_env(scenario, **options)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def test_invalid_render_mode():
    with pytest.raises(ValueError, match="rgb_array"):
        auvform_env.parallel_env("F1", render_mode="ascii")
    with pytest.raises(ValueError, match="rgb_array"):
        AUVFormationEnv(render_mode="ascii")


def test_invalid_num_envs():
    for n in (0, -1, 2.5, "4"):
        with pytest.raises(ValueError, match="num_envs"):
            FormationBatch(EnvConfig(), n)


# ---------------------------------------------------------------------------- episode order
def test_step_before_reset_raises_runtime_error():
    env = auvform_env.parallel_env("F1")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({a: np.zeros(3) for a in env.possible_agents})
    with pytest.raises(RuntimeError, match="reset"):
        AUVFormationEnv().step(np.zeros(3))
    with pytest.raises(RuntimeError, match="reset"):
        FormationBatch(EnvConfig(), 2).step(np.zeros((2, 2, 3)))
    with pytest.raises(gym.error.ResetNeeded):  # gym.make's OrderEnforcing says it first
        gym.make("AUVFormation-v0").step(np.zeros(3))


def test_step_after_episode_end_raises_runtime_error():
    env = auvform_env.parallel_env("F1", duration=0.1)  # 5 steps
    env.reset(seed=0)
    acts = {a: np.zeros(3) for a in env.possible_agents}
    for _ in range(5):
        _, _, term, trunc, _ = env.step(acts)
    assert all(trunc.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step(acts)
    env.reset()
    env.step(acts)  # usable again after reset

    genv = AUVFormationEnv(scenario="F1", duration=0.1)
    genv.reset(seed=0)
    for _ in range(5):
        out = genv.step(np.zeros(3))
    assert out[3]
    with pytest.raises(RuntimeError, match="ended"):
        genv.step(np.zeros(3))

    batch = FormationBatch(EnvConfig.from_options(scenario="F1", lost_bound=1.0), 2)
    batch.reset(seed=0)
    term = batch.step(np.zeros((2, 2, 3)))[2]
    assert term.all()  # followers start 3-4 m off their slots
    with pytest.raises(RuntimeError, match="ended"):
        batch.step(np.zeros((2, 2, 3)))


# ---------------------------------------------------------------------------- property test
_SPACE = ObsLayout().space()  # the default layout 2, K = 3


@st.composite
def _episodes(draw):
    name = draw(st.sampled_from(["random", "random", "F1", "F4", "F3-1", "uncertainty"]))
    mode = draw(st.sampled_from(["velocity", "force"]))
    n_fol = draw(st.integers(1, 6)) if name == "random" else SCENARIOS[name].n_followers
    steps = draw(st.integers(1, 50))
    acts = draw(
        hnp.arrays(
            np.float64,
            (steps, n_fol, 3),
            elements=st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False),
        )
    )
    seed = draw(st.integers(0, 2**32 - 1))
    control_dt = draw(st.sampled_from([0.02, 0.05, 0.1]))
    return name, mode, n_fol, acts, seed, control_dt


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_episodes())
def test_observations_stay_finite_and_in_space(ep):
    name, mode, n_fol, acts, seed, control_dt = ep
    options = dict(action_mode=mode, control_dt=control_dt)
    if name == "random":
        options["random"] = {"n_followers": n_fol, "disturbance_prob": 0.5, "mass_change_prob": 0.5, "duration": 2.0}
    env = auvform_env.parallel_env(name, **options)
    obs, _ = env.reset(seed=seed)
    for a in env.agents:
        assert _SPACE.contains(obs[a])
    for k in range(acts.shape[0]):
        if not env.agents:
            obs, _ = env.reset()
        obs, rew, term, trunc, info = env.step({ag: acts[k, i] for i, ag in enumerate(env.possible_agents)})
        for ag in env.possible_agents:
            assert obs[ag].dtype == np.float32 and np.all(np.isfinite(obs[ag]))
            assert _SPACE.contains(obs[ag]), (k, ag, obs[ag])
            assert math.isfinite(rew[ag])
            assert info[ag]["action_clipped"] == bool(np.any(np.abs(acts[k, int(ag.split("_")[1])]) > 1.0))
