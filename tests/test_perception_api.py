"""API conformance with observation layout 2 under every sensing mode and neighbour count, and with layout 1:
PettingZoo (parallel API, seeding, rendering), Gymnasium's and SB3's env checkers, and the vector env."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test

import auvform_env
from auvform_env.gym_env import AUVFormationEnv
from auvform_env.perceive import NB0, NBW
from auvform_env.sensing import MODES

CYCLES = 50
# every sensing mode at the default K = 3; K in {0, 1, 8} with ideal sensing and with both sensors; layout 1
CONFIGS = [(m, 3, 2) for m in MODES]
CONFIGS += [(m, k, 2) for m in ("ideal", "scanner+acoustic") for k in (0, 1, 8)]
CONFIGS += [(m, 3, 1) for m in ("ideal", "scanner+acoustic")]
IDS = [f"{m}-K{k}-layout{v}" for m, k, v in CONFIGS]


def options(mode, K, layout):
    return {"sensing": mode, "n_neighbours": K, "obs_layout": layout}


def dim(K, layout):
    return 15 if layout == 1 else NB0 + NBW * K


@pytest.mark.parametrize("mode,K,layout", CONFIGS, ids=IDS)
def test_parallel_api(mode, K, layout):
    env = auvform_env.parallel_env("F2-five", **options(mode, K, layout))
    for a in env.possible_agents:
        assert env.observation_space(a).shape == (dim(K, layout),)
    parallel_api_test(env, num_cycles=CYCLES)
    obs, _ = env.reset(seed=0)
    for _ in range(CYCLES):
        for a in env.agents:
            assert env.observation_space(a).contains(obs[a])
        obs = env.step({a: env.action_space(a).sample() for a in env.agents})[0]
        if not env.agents:
            obs, _ = env.reset()
    assert env.state_space.contains(env.state())


@pytest.mark.parametrize("mode,K,layout", CONFIGS, ids=IDS)
def test_parallel_seed(mode, K, layout):
    parallel_seed_test(lambda: auvform_env.parallel_env("random", random={"n_followers": 3},
                                                        **options(mode, K, layout)), num_cycles=CYCLES)  # fmt: skip


@pytest.mark.parametrize("mode,K,layout", [("scanner+acoustic", 3, 2), ("acoustic", 8, 2), ("scanner", 3, 1)])
def test_render(mode, K, layout):
    """As tests/test_envs.py: render_test over every render mode through the AEC API, then one rgb_array frame."""

    def make(render_mode=None):
        return auvform_env.env("F4", render_mode=render_mode, **options(mode, K, layout))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # matplotlib's non-interactive-backend warning in human mode
        render_test(make)
    env = auvform_env.parallel_env("F4", render_mode="rgb_array", **options(mode, K, layout))
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.std() > 0
    env.close()


@pytest.mark.parametrize("mode,K,layout", CONFIGS, ids=IDS)
def test_gym_check_env(mode, K, layout):
    from gymnasium.utils.env_checker import check_env

    for scenario in ("random", "F2-five"):
        env = gym.make("AUVFormation-v0", scenario=scenario, **options(mode, K, layout))
        assert env.observation_space.shape == (dim(K, layout),)
        check_env(env.unwrapped, skip_render_check=(mode, K) != ("scanner+acoustic", 3))
        env.close()


@pytest.mark.parametrize("mode,K,layout", CONFIGS, ids=IDS)
def test_sb3_check_env(mode, K, layout):
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no checker warnings either
        check_env(AUVFormationEnv(**options(mode, K, layout)), warn=True)


@pytest.mark.parametrize("mode,K,layout", CONFIGS, ids=IDS)
def test_vector_env(mode, K, layout):
    """Reset/step shapes, every row in single_observation_space, the batched spaces, state() shape, across
    auto-resets; one follower per env: its neighbour block holds at most the leader (none under "acoustic")."""
    B = 4
    venv = gym.make_vec("AUVFormation-v0", num_envs=B, vectorization_mode="vector_entry_point", duration=1.0,
                        **options(mode, K, layout))  # fmt: skip
    D = dim(K, layout)
    assert venv.single_observation_space.shape == (D,) and venv.observation_space.shape == (B, D)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (B, D) and obs.dtype == np.float32 and venv.observation_space.contains(obs)
    venv.action_space.seed(0)
    ends = 0
    for _ in range(120):  # 1 s episodes: two auto-resets of every env
        obs, rew, term, trunc, info = venv.step(venv.action_space.sample())
        assert obs.shape == (B, D) and rew.shape == term.shape == trunc.shape == (B,)
        assert rew.dtype == np.float64 and term.dtype == trunc.dtype == bool
        assert all(venv.single_observation_space.contains(o) for o in obs)
        assert venv.observation_space.contains(obs)
        if layout == 2 and K:
            mask = obs[:, NB0 + 5 :: NBW]
            assert (mask.sum(-1) <= (0 if mode == "acoustic" else 1)).all()
            np.testing.assert_array_equal(obs[:, NB0 + 4 :: NBW], mask)  # the one neighbour is the leader
        ends += int(trunc.sum())
        s = venv.state()
        assert s.shape == (B, 23) and all(venv.single_state_space.contains(row) for row in s)
    assert ends >= 2 * B
    venv.close()
