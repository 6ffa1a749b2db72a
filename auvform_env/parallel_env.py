"""PettingZoo ParallelEnv: the followers are the agents; the leader is part of the world.

Agents ``follower_0 ... follower_{N-1}``; observation of each as documented in :mod:`auvform_env.perceive`
(layout 2, default: 19 + 6 n_neighbours floats) or :mod:`auvform_env.observe` (``obs_layout=1``: 15 floats), 3
actions in [-1, 1]. ``state()`` / ``state_space``: the global state for centralised critics
(:mod:`auvform_env.global_state`). Reward per follower:
``-(e_x^2 + e_y^2) - c_phi e_phi^2 - c_u |action|^2`` (Eq. 24 error). Episode end: truncated
at the scenario duration; terminated when the formation is lost (|e_xy| > lost_bound), on a
collision (two vehicles closer than safety_radius), or on numerical blow-up
(``info["numerical_error"]``). Every agent ends together. ``info["cost"]`` (per agent, Safety-Gymnasium
convention: 1 inside the safety radius, a near-miss ramp below 1 m; :mod:`auvform_env.outcome`) and
``info["min_separation"]`` (to the agent's nearest other vehicle); ``on_collision="continue"`` keeps an
episode running through collisions so that constrained RL can learn from the cost.

Version history: v0 (0.1.0) first release, observation layout 1; (0.3.0) layout 2 the default, layout 1
selectable, sensing models, ``state()``.
"""

from __future__ import annotations

import functools

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from .actions import check_actions
from .batch import FormationBatch
from .config import EnvConfig
from .global_state import state_space
from .rendering_env import RenderMixin


class AUVFormationParallelEnv(RenderMixin, ParallelEnv):
    metadata = {"name": "auvform_v0", "render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(self, render_mode=None, **options):
        if render_mode not in (None, "rgb_array", "human"):
            raise ValueError(f"render_mode must be one of [None, 'rgb_array', 'human'], got {render_mode!r}")
        self.config = EnvConfig.from_options(**options)
        self.render_mode = render_mode
        self.batch = FormationBatch(self.config, 1)
        self.possible_agents = [f"follower_{i}" for i in range(self.batch.n)]
        self.state_space = state_space(self.batch.n)
        self.agents = []
        self._renderer = None

    @functools.cache  # noqa: B019 - PettingZoo's documented pattern
    def observation_space(self, agent):
        return self.config.layout.space()

    @functools.cache  # noqa: B019
    def action_space(self, agent):
        return gymnasium.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)

    def reset(self, seed=None, options=None):
        obs = self.batch.reset(seed=seed)[0]
        self.agents = list(self.possible_agents)
        if self.render_mode == "human":
            self.render()
        return {a: obs[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("step() called with no live agents: call reset() first (the episode has ended)")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict of agent name -> action of shape (3,), "
                             f"got {type(actions).__name__}")
        missing = set(self.agents) - set(actions)
        if missing:
            raise ValueError(f"actions missing for agents {sorted(missing)}")
        unknown = set(actions) - set(self.agents)
        if unknown:
            raise ValueError(f"actions given for unknown agents {sorted(unknown)}; live agents: {self.agents}")
        given = [actions[a] for a in self.possible_agents]
        if all(type(x) is np.ndarray and x.dtype.kind == "f" and x.shape == (3,) for x in given):
            act = np.array(given, dtype=np.float64)[None]  # the common case: one finiteness check for all agents
            if not np.isfinite(act).all():
                act = None
        else:
            act = None
        if act is None:  # the per-agent check names the agent at fault
            checked = [check_actions(x, (3,), f"action of {a}") for a, x in zip(self.possible_agents, given)]
            act = np.stack(checked)[None]
        obs, rew, term, trunc, info = self.batch.step_checked(act)
        agents = self.agents
        infos = {}
        for i, a in enumerate(agents):
            infos[a] = {
                "reward_position": float(info["reward_position"][0, i]),
                "reward_heading": float(info["reward_heading"][0, i]),
                "reward_action": float(info["reward_action"][0, i]),
                "U2": float(info["U2"][0, i]),
                "U1_leader": float(info["U1_leader"][0]),
                "action_clipped": bool(info["action_clipped"][0, i]),
                "position_error": float(info["position_error"][0, i]),
                "numerical_error": bool(info["numerical_error"][0]),
                "formation_lost": bool(info["formation_lost"][0]),
                "collision": bool(info["collision"][0]),
                "cost": float(info["cost"][0, i]),
                "min_separation": float(info["min_separation"][0, i]),
                "filter_active": bool(info["filter_active"][0, i]),
                "filter_correction": float(info["filter_correction"][0, i]),
                "t": float(info["t"][0]),
            }
        observations = {a: obs[0, i] for i, a in enumerate(agents)}
        rewards = {a: float(rew[0, i]) for i, a in enumerate(agents)}
        terminations = {a: bool(term[0]) for a in agents}
        truncations = {a: bool(trunc[0]) for a in agents}
        if term[0] or trunc[0]:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self):
        """The global state (:mod:`auvform_env.global_state`): every pose and velocity, slot points, the
        leader's reference, true errors, time."""
        return self.batch.state()[0]


def parallel_env(scenario="F1", render_mode=None, **options):
    """The PettingZoo ParallelEnv for ``scenario`` (a registered name, ``"random"`` or a Scenario)."""
    return AUVFormationParallelEnv(render_mode=render_mode, scenario=scenario, **options)


def env(scenario="F1", render_mode=None, **options):
    """AEC version (PettingZoo's ``parallel_to_aec``)."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(scenario, render_mode, **options))
