"""Gymnasium views: one follower (``AUVFormation-v0``) and its natively batched vector env.

``AUVFormation-v0`` is one follower's view of the ParallelEnv: the same observation (layout 2 by
default, :mod:`auvform_env.perceive`; ``obs_layout=1`` for the 15 floats of layout 1) and 3-float
action. Each episode draws the scenario (``scenario="random"``, default) or one slot of a named
scenario (``scenario="F1"``); the other followers are absent (its neighbour block holds at most the
leader). A policy trained here drops into any follower of the ParallelEnv unchanged. The vector
env's ``state()`` is the batched global state (:mod:`auvform_env.global_state`).

Options: those of :class:`auvform_env.batch.EnvConfig`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import validate as V
from .actions import check_actions
from .batch import FormationBatch
from .config import EnvConfig
from .global_state import state_space
from .rendering_env import RenderMixin

_INFO_KEYS = ("reward_position", "reward_heading", "reward_action", "U2", "position_error", "action_clipped", "cost",
              "min_separation", "filter_active", "filter_correction")
_ENV_INFO_KEYS = ("U1_leader", "numerical_error", "formation_lost", "collision", "t")


def _config(options) -> EnvConfig:
    options = dict(options)
    options.setdefault("scenario", "random")
    options["single"] = True
    if options["scenario"] == "random":
        rnd = options.get("random", {})
        if isinstance(rnd, dict):
            options["random"] = {**rnd, "n_followers": 1}
    return EnvConfig.from_options(**options)


class AUVFormationEnv(RenderMixin, gym.Env):
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, render_mode=None, **options):
        if render_mode not in (None, "rgb_array", "human"):
            raise ValueError(f"render_mode must be one of [None, 'rgb_array', 'human'], got {render_mode!r}")
        self.config = _config(options)
        self.batch = FormationBatch(self.config, 1)
        self.observation_space = self.config.layout.space()
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.render_mode = render_mode
        self._renderer = None

    def state(self):
        """The global state of this env (:mod:`auvform_env.global_state`, N = 1)."""
        return self.batch.state()[0]

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None or not self.batch._started:
            # one generator per env, derived from gymnasium's seeded np_random
            self.batch.seed(int(self.np_random.integers(2**63)))
            self.batch._started = True
        self.batch.reset_envs(np.ones(1, bool))
        return self.batch.obs[0, 0].copy(), {"scenario": self.batch.scenarios[0].name}

    def step(self, action):
        if not self.batch._started:
            raise RuntimeError("step() called before reset()")
        obs, rew, term, trunc, info = self.batch.step_checked(check_actions(action, (3,), "action")[None, None])
        out = {k: info[k][0, 0].item() for k in _INFO_KEYS}
        out.update({k: info[k][0].item() for k in _ENV_INFO_KEYS})
        return obs[0, 0], float(rew[0, 0]), bool(term[0]), bool(trunc[0]), out


class AUVFormationVectorEnv(VectorEnv):
    """B single-follower environments stepped by one batched call (next-step autoreset)."""

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, render_mode=None, max_episode_steps=None, **options):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        max_episode_steps = V.check_number("max_episode_steps", max_episode_steps, lo=1, integer=True, allow_none=True)
        self.config = _config(options)
        self.batch = FormationBatch(self.config, num_envs)
        self.batch.step_limit = max_episode_steps
        self.num_envs = self.batch.num_envs
        self.render_mode = render_mode
        self.single_observation_space = self.config.layout.space()
        self.single_state_space = state_space(1)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            if isinstance(seed, (list, tuple)):
                raise ValueError("seed must be one int for the batched env (each env is derived from it)")
        obs = self.batch.reset(seed=seed)
        self._autoreset[:] = False
        return obs[:, 0].copy(), {}

    def step(self, actions):
        if not self.batch._started:
            raise RuntimeError("step() called before reset()")
        act = check_actions(actions, (self.num_envs, 3)).reshape(self.num_envs, 1, 3)
        reset_now = self._autoreset.copy()
        if reset_now.any():
            act[reset_now] = 0.0
            self.batch.done[reset_now] = False  # stepped once more below, then reset
        obs, rew, term, trunc, info = self.batch.step_checked(act)
        if reset_now.any():
            self.batch.reset_envs(reset_now)
            obs[reset_now] = self.batch.obs[reset_now]
            rew[reset_now] = 0.0
            term[reset_now] = False
            trunc[reset_now] = False
            self.batch.done[reset_now] = False
        self._autoreset = term | trunc
        out = {k: info[k][:, 0] for k in _INFO_KEYS}
        out.update({k: info[k] for k in _ENV_INFO_KEYS})
        return obs[:, 0], rew[:, 0], term, trunc, out

    def state(self):
        """(num_envs, 12 + 11) float32: every env's global state (:mod:`auvform_env.global_state`), batched."""
        return self.batch.state()

    def render(self):
        from .rendering_env import FrameRenderer

        if not self.batch._started:
            raise RuntimeError("render() called before reset(): there is nothing to draw yet")
        if not hasattr(self, "_renderer"):
            self._renderer = FrameRenderer()
        return (self._renderer.draw(self.batch.snapshot(0)),)
