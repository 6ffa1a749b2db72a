"""MAPPO: the shared PPO actor of :mod:`agents.train` with a centralised critic on the agent-specific global state.

Design (Yu et al. 2022, "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games"): one actor
shared by every follower acts on that follower's LOCAL observation only (the env's layout, D floats), exactly
as in shared-policy independent PPO (IPPO, ``--algorithm ppo``); the critic sees the *agent-specific global
state*: the follower's own observation, the global ``state()`` of its env (:mod:`auvform_env.global_state`,
12 + 11 N floats, the true poses, velocities, slot points and errors of the leader and every follower) and a
one-hot of the follower's index. Centralised training, decentralised execution: the critic exists only in
training, the exported policy (:func:`agents.policy.export_policy`) is the actor alone and runs in
``auvform evaluate`` like any other policy file.

Observation seen by SB3 (``wrap_env``), per follower j of env b, float32, ``D + 12 + 11 N + N`` entries::

    [0, D)                    the follower's local observation (the env's layout; the actor reads only this)
    [D, D + 12 + 11 N)        state() of env b (auvform_env.global_state; the same for every follower of b)
    [D + 12 + 11 N, ... + N)  one-hot of j (the follower index in its scenario)

VecNormalize normalises the whole vector element-wise, so the actor's normalisation is exactly the first D
entries of its statistics (what the export keeps).

Why on SB3, not RLlib or TorchRL/BenchMARL: SB3 is the project's main engine (every shipped policy, the
checkpoint/resume and evaluation machinery of :mod:`agents.train`), and on one engine IPPO and MAPPO differ
in exactly one thing, the critic's input, at identical seeds, sample budget and hyper-parameters, so the
comparison measures the critic and nothing else. RLlib 2.61's new API stack ships no centralised-critic
module (its only example, ``rllib/examples/_old_api_stack/centralized_critic.py``, is on the deprecated old
stack). TorchRL is installable here (torchrl 0.15.0 wheel from the package mirror; it pins torch >= 2.11 and
tensordict >= 0.15.2, < 0.16, and BenchMARL 1.5.2 sits on top of it), but it would be a second training
stack whose versions move in lockstep with torch's, with its own rollout, normalisation and checkpoint
code to keep equal to SB3's for a fair comparison.

Implementation: :class:`GlobalStateVecEnv` is a ``VecEnvWrapper`` placed right after the FormationVecEnv
stack (after the residual and action-repeat wrappers, before VecMonitor and VecNormalize); it reads the
state from the :class:`~auvform_env.batch.FormationBatch` underneath after every reset and step, and the
state at the end of an episode (before the auto-reset) from the ``terminal_state`` info that
:class:`~agents.sb3_vec.FormationVecEnv` adds when asked (so a truncated episode's bootstrap value is the
critic's value of its true terminal state). :class:`MAPPOPolicy` is an ``ActorCriticPolicy`` with separate
features extractors: the actor's slices ``obs[:, :local_dim]`` (:class:`LocalSlice`), the critic's flattens
the whole vector; the actor's MLP (``mlp_extractor.policy_net``) and ``action_net`` have IPPO's shapes.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, MlpExtractor
from stable_baselines3.common.vec_env import VecEnvWrapper

from auvform_env.global_state import STATE_BOUND, state_dim


def formation_vec_env(venv):
    """The :class:`~agents.sb3_vec.FormationVecEnv` under ``venv``'s wrappers (ValueError if there is none)."""
    from agents.sb3_vec import FormationVecEnv

    v = venv
    while not isinstance(v, FormationVecEnv):
        v = getattr(v, "venv", None)
        if v is None:
            raise ValueError(f"no FormationVecEnv under {type(venv).__name__}: MAPPO reads the FormationBatch state()")
    return v


class GlobalStateVecEnv(VecEnvWrapper):
    """Appends the global state of each follower's env and a one-hot of its index to its observation
    (layout: module docstring). ``terminal_observation`` infos are extended the same way, with the state at
    the episode's end."""

    def __init__(self, venv, local_dim: int):
        base = formation_vec_env(venv)
        base.record_terminal_state = True
        self.base = base
        self.n = base.n
        self.local_dim = int(local_dim)
        self.state_dim = state_dim(self.n)
        local = venv.observation_space
        if local.shape != (self.local_dim,):
            raise ValueError(f"the env's observation has shape {local.shape}, expected ({self.local_dim},)")
        low = np.concatenate([local.low, np.full(self.state_dim, -STATE_BOUND), np.zeros(self.n)]).astype(np.float32)
        high = np.concatenate([local.high, np.full(self.state_dim, STATE_BOUND), np.ones(self.n)]).astype(np.float32)
        super().__init__(venv, observation_space=gym.spaces.Box(low, high, dtype=np.float32))
        self._onehot = np.tile(np.eye(self.n, dtype=np.float32), (base.batch.num_envs, 1))  # row b*N+j: e_j

    @property
    def dim(self) -> int:
        return self.local_dim + self.state_dim + self.n

    def _extend(self, obs, state):
        """(B*N, D) local observations + (B, S) states -> (B*N, D + S + N)."""
        per_follower = np.repeat(np.asarray(state, dtype=np.float32), self.n, axis=0)
        return np.concatenate([np.asarray(obs, dtype=np.float32), per_follower, self._onehot], axis=1)

    def reset(self):
        obs = self.venv.reset()
        return self._extend(obs, self.base.batch.state())

    def step_wait(self):
        obs, rew, done, infos = self.venv.step_wait()
        for i in np.flatnonzero(done):
            info = infos[i]
            if "terminal_observation" in info:
                st = info.pop("terminal_state")
                info["terminal_observation"] = np.concatenate(
                    [np.asarray(info["terminal_observation"], np.float32), np.asarray(st, np.float32),
                     self._onehot[i]])  # fmt: skip
        return self._extend(obs, self.base.batch.state()), rew, done, infos


def wrap_env(venv, env_config) -> GlobalStateVecEnv:
    """``venv`` (a FormationVecEnv, possibly under the residual / action-repeat wrappers of :mod:`agents.train`)
    with each follower's observation extended by the agent-specific global state (module docstring)."""
    return GlobalStateVecEnv(venv, env_config.layout.dim)


class LocalSlice(BaseFeaturesExtractor):
    """The actor's features: the first ``local_dim`` entries of the observation (the follower's own)."""

    def __init__(self, observation_space, local_dim: int):
        super().__init__(observation_space, int(local_dim))
        self.local_dim = int(local_dim)

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return th.flatten(observations, start_dim=1)[:, : self.local_dim]


class MAPPOPolicy(ActorCriticPolicy):
    """Actor on ``obs[:, :local_dim]``, critic on the whole (agent-specific global state) vector.

    Separate features extractors (``share_features_extractor=False``): :class:`LocalSlice` for the actor, SB3's
    FlattenExtractor for the critic; ``mlp_extractor.policy_net`` takes ``local_dim`` inputs and
    ``mlp_extractor.value_net`` the full width, both with the ``net_arch`` hidden layers.
    """

    def __init__(self, observation_space, action_space, lr_schedule, local_dim: int, **kwargs):
        self.local_dim = int(local_dim)
        width = int(np.prod(observation_space.shape))
        if not 1 <= self.local_dim < width:
            raise ValueError(f"local_dim must be in [1, {width}) (the observation has {width} entries), "
                             f"got {local_dim!r}")  # fmt: skip
        kwargs["share_features_extractor"] = False
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build(self, lr_schedule) -> None:
        # ActorCriticPolicy.__init__ made two FlattenExtractors; the actor's becomes the slice (before the MLPs
        # are built, so that policy_net's input is local_dim)
        self.features_extractor = self.pi_features_extractor = LocalSlice(self.observation_space, self.local_dim)
        self.features_dim = self.local_dim
        super()._build(lr_schedule)

    def _build_mlp_extractor(self) -> None:
        arch = self.net_arch
        pi, vf = (arch.get("pi", []), arch.get("vf", [])) if isinstance(arch, dict) else (list(arch), list(arch))
        self.mlp_extractor = MlpExtractor(self.local_dim, dict(pi=pi, vf=[]), self.activation_fn, self.device)
        critic = MlpExtractor(self.vf_features_extractor.features_dim, dict(pi=[], vf=vf), self.activation_fn,
                              self.device)  # fmt: skip
        self.mlp_extractor.value_net = critic.value_net
        self.mlp_extractor.latent_dim_vf = critic.latent_dim_vf

    def _get_constructor_parameters(self) -> dict:
        return {**super()._get_constructor_parameters(), "local_dim": self.local_dim}


def policy_kwargs(local_dim: int, base_kwargs: dict):
    """``(policy_class, policy_kwargs)`` for SB3's PPO: :class:`MAPPOPolicy` with ``base_kwargs`` (net_arch,
    activation_fn, log_std_init, ... as for IPPO's MlpPolicy) and the actor's input width."""
    kw = {k: v for k, v in dict(base_kwargs or {}).items() if k != "share_features_extractor"}
    return MAPPOPolicy, {**kw, "local_dim": int(local_dim)}


def actor_input(model, obs: np.ndarray) -> np.ndarray:
    """Raw local observations (M, D) as ``model``'s observation space takes them: unchanged for IPPO; for a
    MAPPO model, padded with zeros to the critic's width (the actor never reads the padding)."""
    local_dim = getattr(model.policy, "local_dim", None)
    obs = np.asarray(obs, dtype=np.float32)
    if local_dim is None or obs.shape[-1] != local_dim:
        return obs
    width = int(np.prod(model.observation_space.shape))
    return np.concatenate([obs, np.zeros(obs.shape[:-1] + (width - local_dim,), np.float32)], axis=-1)


__all__ = ["wrap_env", "policy_kwargs", "actor_input", "GlobalStateVecEnv", "MAPPOPolicy", "LocalSlice",
           "formation_vec_env"]  # fmt: skip
