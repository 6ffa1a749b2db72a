"""API conformance: PettingZoo (parallel, AEC, seeding, rendering), Gymnasium and SB3 checkers."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec

import auvform_env
from auvform_env.gym_env import AUVFormationEnv, AUVFormationVectorEnv
from auvform_env.parallel_env import AUVFormationParallelEnv
from auvform_env.scenarios import SCENARIOS

ALL = sorted(SCENARIOS) + ["random"]
CYCLES = 50


@pytest.mark.parametrize("name", ALL)
def test_parallel_api(name):
    parallel_api_test(auvform_env.parallel_env(name), num_cycles=CYCLES)


@pytest.mark.parametrize("name", ALL)
def test_parallel_seed(name):
    parallel_seed_test(lambda: auvform_env.parallel_env(name), num_cycles=CYCLES)


@pytest.mark.parametrize("name", ALL)
def test_aec_api(name):
    api_test(parallel_to_aec(auvform_env.parallel_env(name)), num_cycles=CYCLES)
    api_test(auvform_env.env(name), num_cycles=CYCLES)


@pytest.mark.parametrize("name", ALL)
def test_render(name):
    # render_test builds the env for every mode of metadata["render_modes"] ("human" included) and drives it
    # through the AEC API; rgb_array must give HxWx3 uint8 frames, human must return None.
    def make(render_mode=None):
        return auvform_env.env(name, render_mode=render_mode)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # matplotlib's non-interactive-backend warning in human mode
        render_test(make)
    env = auvform_env.parallel_env(name, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 0  # something was drawn
    env.close()


def test_package_function_survives_submodule_import():
    # importing auvform_env.parallel_env (the submodule) must not shadow auvform_env.parallel_env (the function)
    import auvform_env.parallel_env  # noqa: F401

    for _ in range(2):
        assert isinstance(auvform_env.parallel_env("F1"), AUVFormationParallelEnv)


def test_parallel_env_state_and_spaces():
    env = auvform_env.parallel_env("F4")
    obs, infos = env.reset(seed=1)
    assert env.agents == env.possible_agents == [f"follower_{i}" for i in range(5)]
    for a in env.agents:
        assert env.observation_space(a).contains(obs[a])
        assert env.observation_space(a) is env.observation_space(a)
    assert env.observation_space("follower_0").shape == (19 + 6 * 3,)  # layout 2, three neighbours
    assert env.state().shape == (12 + 11 * 5,) and env.state_space.contains(env.state())
    assert np.array_equal(env.state()[1:7], env.batch.y[0, :6].astype(np.float32))


def test_gym_check_env_default():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("AUVFormation-v0")
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


@pytest.mark.parametrize("name", ["F1", "F4", "F3-1"])
def test_gym_check_env_named(name):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("AUVFormation-v0", scenario=name)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert info["scenario"] == name
    env.close()


def test_gym_make_module_prefix():
    env = gym.make("auvform_env:AUVFormation-v0")
    assert isinstance(env.unwrapped, AUVFormationEnv)
    assert env.spec.max_episode_steps == 3000
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and env.observation_space.contains(obs)


def test_gym_make_vec_entry_point():
    venv = gym.make_vec("AUVFormation-v0", num_envs=4, vectorization_mode="vector_entry_point")
    assert isinstance(venv, AUVFormationVectorEnv)
    assert venv.num_envs == 4
    obs, _ = venv.reset(seed=0)
    assert obs.shape == (4, 37) and venv.observation_space.contains(obs)
    obs, r, term, trunc, info = venv.step(venv.action_space.sample())
    assert obs.shape == (4, 37) and r.shape == (4,) and term.shape == trunc.shape == (4,)
    assert venv.state().shape == (4, 12 + 11) and venv.single_state_space.contains(venv.state()[0])
    venv.close()


def test_sb3_check_env():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no checker warnings either
        check_env(AUVFormationEnv(), warn=True)
        check_env(AUVFormationEnv(scenario="F2-1"), warn=True)
