"""Stable-Baselines3 ``VecEnv`` over :class:`FormationBatch` with parameter sharing.

Every follower of every scenario is one SB3 environment: num_envs = B x N. Episodes end for
all followers of a scenario together; the scenario is then reset in the same step (SB3's
convention) and each of its followers gets ``terminal_observation`` and
``TimeLimit.truncated`` in its info, so PPO bootstraps truncated episodes correctly (the
SuperSuit route gets both wrong). ``seed(s)`` seeds the next reset, as SB3 expects.

Observations are the config's layout (``config.layout``: 37 floats by default, 15 with ``obs_layout=1``) under
its ``sensing``; the observation space is the layout's.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from auvform_env.actions import check_actions
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig


class FormationVecEnv(VecEnv):
    def __init__(self, config: EnvConfig, num_scenarios: int = 8):
        if not isinstance(config, EnvConfig):
            raise ValueError(f"config must be an EnvConfig, got {type(config).__name__}")
        if isinstance(num_scenarios, (bool, np.bool_)) or not (
            isinstance(num_scenarios, (int, np.integer)) and 1 <= num_scenarios <= 1_000_000
        ):
            raise ValueError(f"num_scenarios must be an int in [1, 1000000], got {num_scenarios!r}")
        self.batch = FormationBatch(config, num_scenarios)
        self.n = self.batch.n
        self.layout = self.batch.layout
        obs_space = self.layout.space()
        act_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.render_mode = None  # read by SB3 through get_attr during __init__
        super().__init__(num_scenarios * self.n, obs_space, act_space)
        self._actions = None
        self._next_seed = None
        self.record_terminal_state = False
        """also put the ended env's global state (FormationBatch.state(), before the reset) in each of its
        followers' info as ``terminal_state`` (agents.mappo's centralised critic bootstraps from it)"""

    def seed(self, seed=None):
        self._next_seed = seed
        return [seed] * self.num_envs

    def reset(self):
        obs = self.batch.reset(seed=self._next_seed)
        self._next_seed = None
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs.reshape(-1, self.layout.dim)

    def step_async(self, actions):
        self._actions = check_actions(actions, (self.num_envs, 3))

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async(actions) first")
        if not self.batch._started:
            raise RuntimeError("step_wait() called before reset()")
        B, N = self.batch.num_envs, self.n
        actions, self._actions = self._actions, None
        obs, rew, term, trunc, info = self.batch.step_checked(actions.reshape(B, N, 3))
        self.last_position_error = info["position_error"].reshape(-1)  # (B*N,) true |e_xy| of this step, m
        ended = term | trunc
        infos = [{} for _ in range(self.num_envs)]
        if ended.any():
            final = obs.copy()
            final_state = self.batch.state() if self.record_terminal_state else None
            self.batch.reset_envs(ended)
            obs[ended] = self.batch.obs[ended]
            for b in np.flatnonzero(ended):
                for j in range(N):
                    infos[b * N + j] = {
                        "terminal_observation": final[b, j],
                        "TimeLimit.truncated": bool(trunc[b] and not term[b]),
                        "position_error": float(info["position_error"][b, j]),
                    }
                    if final_state is not None:
                        infos[b * N + j]["terminal_state"] = final_state[b]
        return obs.reshape(-1, self.layout.dim), rew.reshape(-1).astype(np.float32), np.repeat(ended, N), infos

    def close(self):
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise AttributeError(f"FormationVecEnv has no per-environment method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))
