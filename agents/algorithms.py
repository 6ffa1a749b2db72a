"""The training algorithms, as data: one :class:`Algorithm` entry each, its code in its own module.

An entry names the SB3 class that learns (``PPO``) and, as ``"module:function"`` targets imported only when a
run uses them, how the algorithm changes the environment and the policy:

``wrap_env(venv, env_config) -> VecEnv``
    wraps the simulator's VecEnv (after the residual and action-repeat wrappers, before the monitor and
    VecNormalize), e.g. to append what a centralised critic sees to each observation;
``policy_kwargs(local_dim, base_kwargs) -> (policy_class, policy_kwargs)``
    the SB3 policy and its keyword arguments, given the observation layout's width and the shared ones
    (``net_arch``, ``activation_fn``, ``log_std_init``).

Without them an algorithm is shared-policy PPO on the layout's observation (``MlpPolicy``). Adding an algorithm
is one entry in :data:`ALGORITHMS` and its module; the config (``TrainConfig.algorithm``), the command line
(``--algorithm``) and the SB3 engine (:mod:`agents.engines.sb3`) read this table.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


class AlgorithmUnavailable(ValueError):
    """The algorithm's module cannot be imported (not in this installation yet): a one-line user error."""


@dataclass(frozen=True)
class Algorithm:
    name: str
    doc: str
    sb3_class: str = "PPO"
    wrap_env: str | None = None
    """"module:function" wrapping the simulator's VecEnv; None: the env as it is"""
    policy_kwargs: str | None = None
    """"module:function" giving (policy_class, policy_kwargs); None: ("MlpPolicy", the shared kwargs)"""

    def _load(self, target: str):
        module, _, name = target.partition(":")
        try:
            return getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as exc:
            raise AlgorithmUnavailable(f"algorithm {self.name} is not available: {target} cannot be loaded "
                                       f"({exc})") from exc  # fmt: skip

    def check(self) -> None:
        """AlgorithmUnavailable unless every hook of this algorithm loads (called before any work starts)."""
        for target in (self.wrap_env, self.policy_kwargs):
            if target:
                self._load(target)

    def wrap(self, venv, env_config):
        return self._load(self.wrap_env)(venv, env_config) if self.wrap_env else venv

    def policy(self, local_dim: int, base_kwargs: dict):
        """(policy, policy_kwargs) for the SB3 class."""
        if not self.policy_kwargs:
            return "MlpPolicy", base_kwargs
        return self._load(self.policy_kwargs)(local_dim, base_kwargs)


ALGORITHMS = {
    a.name: a
    for a in (
        Algorithm("ppo", "one policy shared by every follower, its critic on the follower's own observation"),
        Algorithm("mappo", "the same shared actor, a centralised critic that also sees the global state",
                  wrap_env="agents.mappo:wrap_env", policy_kwargs="agents.mappo:policy_kwargs"),  # fmt: skip
    )
}


def get(name: str) -> Algorithm:
    """The registered algorithm ``name`` (ValueError naming the known ones otherwise)."""
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {name!r}")
    return ALGORITHMS[name]
