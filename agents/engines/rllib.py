"""The Ray RLlib engine: PPO on the PettingZoo ParallelEnv, one policy shared by every follower.

::

    auvform train --engine rllib --out runs/rl                        # a local Ray, sampling in this process
    auvform train --engine rllib --num-env-runners 2 --out runs/rl    # two env-runner processes
    auvform train --engine rllib --address HEAD:6379 --num-env-runners 16 --out runs/rl   # a running cluster
    auvform train --out runs/rl --resume                              # continue (the run's engine is kept)

Extra ``rllib`` (``ray[rllib]``), in a venv of its own: RLlib pins gymnasium (README: Training on Ray RLlib).

What runs. RLlib's new API stack (RLModule / Learner / EnvRunner), torch: :class:`FormationRLlibEnv` (one scenario,
the followers its agents, plus what PPO sees in the SB3 path: action repeat, residual action, reward scale,
termination penalty and bootstrap) is vectorised ``num_scenarios`` times over the env runners; every agent maps to
the one module :data:`MODULE_ID`; the learner is local (in the driver). ``num_env_runners`` 0 samples in the driver
process, K > 0 in K Ray actors (one CPU each), on this machine or a cluster's. The scenario is stepped as a
thin MultiAgentEnv over :class:`~auvform_env.batch.FormationBatch` (one scenario, the checked step that the
ParallelEnv itself calls): sampling alone is 12-15 % faster than through RLlib's ``ParallelPettingZooEnv`` around
:class:`~auvform_env.parallel_env.AUVFormationParallelEnv`, which builds per-agent info dicts every control period
(``benchmarks/bench_train.py --sample-only``, medians of 3 interleaved rounds on 2 loaded cores, two runs: 3,533
against 3,155 and 4,301 against 3,742 follower decisions/s); ``env_config["inner"] = "pettingzoo"`` selects that
wrapper, and both give the same episodes (tests/test_rllib.py).

Ray. ``address`` None: ``ray.init`` of a local Ray for the run (``num_cpus = max(1, num_env_runners)``, no
dashboard, a small object store), ``ray.shutdown`` at the end. ``address`` given (``HOST:PORT`` or ``auto``): joins
that cluster and only disconnects at the end (the cluster keeps running). Ray workers import this package by name:
every node needs the same venv with auvform installed (an editable install of the same checkout, or a
``PYTHONPATH`` that ``ray start`` inherits); nothing is shipped through a ``runtime_env``.

Hyper-parameters (TrainConfig -> RLlib ``PPOConfig``):

====================== ==================================================================================
learning_rate          ``lr`` (constant; torch Adam with its default eps 1e-8, SB3's is 1e-5)
n_steps                per scenario per iteration: ``train_batch_size_per_learner = n_steps x num_scenarios x
                       n_followers`` (follower decisions, ``count_steps_by="agent_steps"``), the SB3 rollout
num_scenarios          sub-envs in all: ``num_envs_per_env_runner = ceil(num_scenarios / max(1, K))``
batch_size             ``minibatch_size`` (follower decisions; at most the train batch: a larger one is one
                       minibatch of the whole rollout, as in SB3, where RLlib would refuse it)
n_epochs               ``num_epochs`` (``shuffle_batch_per_epoch=True``)
gamma, gae_lambda      ``gamma``, ``lambda_``
clip_range             ``clip_param``
ent_coef, vf_coef      ``entropy_coeff``, ``vf_loss_coeff``
max_grad_norm          ``grad_clip`` with ``grad_clip_by="global_norm"`` (torch clip_grad_norm_, as SB3)
net_arch               ``fcnet_hiddens``, ``fcnet_activation="tanh"``, ``vf_share_layers=False`` (separate actor
                       and critic MLPs, SB3's), ``head_fcnet_hiddens=[]`` (linear mean and value outputs)
log_std_init           ``free_log_std=True`` (a state-independent log std, SB3's) initialised to it; the weights
                       are initialised as SB3's (orthogonal, gain sqrt 2 / 0.01 / 1, zero biases):
                       :class:`SB3InitPPOModule`
seed                   ``debugging(seed=...)`` (torch, sampling); every scenario stream is distinct per env runner
                       and sub-env (:meth:`FormationRLlibEnv.reset`)
reward_scale, termination_penalty, bootstrap_terminations, action_repeat, residual, residual_scale,
residual_gate_m        in :class:`FormationRLlibEnv`, as the SB3 wrappers do them (a bootstrapped termination is
                       reported to RLlib as a truncation, whose value RLlib bootstraps)
scenario ... safety_filter   the env's :class:`~auvform_env.config.EnvConfig` (``cfg.env_config()``, built once in
                       the driver and shipped to the workers, so a scenario file need not exist on them)
torch_threads          ``torch.set_num_threads`` in the driver (learner) and in every env-runner process
eval_*, checkpoint_every, out_dir, total_timesteps   as in SB3 (steps are follower decisions; training stops at the
                       first iteration boundary at or past total_timesteps, as SB3 rounds up to whole rollouts)
====================== ==================================================================================

Fixed to match SB3's PPO: ``use_kl_loss=False`` (RLlib's default adds an adaptive KL penalty),
``vf_clip_param=inf`` (SB3 does not clip the value loss). Left as RLlib does them: advantages are standardised
over the whole train batch (SB3: per minibatch), value targets are computed by the learner before the update
(the same weights that sampled). Observations: RLlib's ``MeanStdFilter`` connector with one shared statistic for
all followers (:class:`SharedMeanStdFilter`, clip 10 as VecNormalize), merged over the env runners after each
iteration; the export writes its mean and ``(std + 1e-8)^2`` as ``obs_mean`` / ``obs_var`` (with ``obs_eps`` 0),
which is exactly the filter's ``(x - mean) / (std + 1e-8)``.

Not honoured (a ValueError naming the field): ``algorithm="mappo"`` (this engine trains the shared-critic-free
PPO), ``init_from`` / ``reset_log_std`` (fine-tuning loads an SB3 model), ``progress_bar="bar"`` (RLlib has no
live bar: status lines are printed instead, ``auto`` and ``lines`` are accepted), ``abs_error_weight`` > 0,
``learning_rate_final``, ``error_obs_gain`` and ``neighbour_obs_gain`` != 1 (refused by
:class:`~agents.train.TrainConfig`: the shaping, the schedule and the gains live in the SB3 engine).

Run directory: ``config.json``; ``checkpoint/`` (``algo/``: ``Algorithm.save_to_path``, weights, optimiser and
filter statistics; ``state.json``: ``num_timesteps``, ``wall_s``), written every ``checkpoint_every`` steps, on
SIGINT/SIGTERM (after the iteration under way, which is trained on) and at the end; ``curve.csv``
(:data:`agents.train.CURVE_FIELDS`; ``train_ep_return_mean`` is the mean env return per follower of the episodes
finished in the last iteration); at the end ``result.json`` and ``policy.npz`` (:mod:`agents.policy`, run by
``auvform evaluate --controllers NAME=RUN/policy.npz``). No ``monitor.csv``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
import time

import numpy as np
import ray
from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
from ray.rllib.connectors.env_to_module.mean_std_filter import MeanStdFilter
from ray.rllib.env.multi_agent_env import MultiAgentEnv
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.rllib.utils.filter import MeanStdFilter as _RunningFilter

from agents.engines.common import StopFlag, append_curve, curve_row, held_out_eval, resumed_config, signals_to
from agents.policy import residual_action

MODULE_ID = "shared_policy"
"""the RLModule every follower maps to"""
ALGO_DIR = "algo"
"""``checkpoint/ALGO_DIR``: the Algorithm's own checkpoint"""
OBS_CLIP = 10.0
FILTER_EPS = 1e-8  # ray.rllib.utils.filter's SMALL_NUMBER: the filter divides by (std + 1e-8)
_UNSUPPORTED = {
    "algorithm": (("ppo",), "the rllib engine trains 'ppo' (one shared policy and critic per follower observation)"),
    "init_from": ((None,), "fine-tuning from a run directory loads an SB3 model; not available on the rllib engine"),
    "reset_log_std": ((False,), "only with init_from, which the rllib engine does not support"),
    "progress_bar": (("auto", "lines"), "RLlib has no live progress bar: the rllib engine prints status lines"),
}


def check_config(cfg) -> None:
    """ValueError naming the field for what this engine cannot do (see the module docstring)."""
    if cfg.engine != "rllib":
        raise ValueError(f"engine must be 'rllib' for agents.engines.rllib, got {cfg.engine!r}")
    for name, (allowed, why) in _UNSUPPORTED.items():
        if getattr(cfg, name) not in allowed:
            raise ValueError(f"{name}={getattr(cfg, name)!r} is not supported by the rllib engine: {why}")
    if cfg.address is not None and not (isinstance(cfg.address, str) and cfg.address.strip()):
        raise ValueError(f"address must be HOST:PORT, 'auto' or None, got {cfg.address!r}")


def check(cfg, resume: bool) -> None:
    """The engine's preflight (:mod:`agents.engines`): what it cannot do (:func:`check_config`) and, with
    ``resume``, a complete checkpoint in ``cfg.out_dir`` (``checkpoint/state.json`` and ``checkpoint/algo``)."""
    if resume:
        ckpt = os.path.join(cfg.out_dir, "checkpoint")
        for name in ("state.json", ALGO_DIR):
            if not os.path.exists(os.path.join(ckpt, name)):
                what = "no checkpoint" if name == "state.json" else f"an incomplete checkpoint ({name} is missing)"
                raise FileNotFoundError(f"--resume: {what} in {ckpt}; start the run without --resume, or give the "
                                        f"--out of an interrupted run")  # fmt: skip
    check_config(cfg)


# ----------------------------------------------------------------------------- the env RLlib samples


def _env_options(ec) -> dict:
    return {f.name: getattr(ec, f.name) for f in dataclasses.fields(ec)}


class FormationRLlibEnv(MultiAgentEnv):
    """One training scenario as RLlib sees it: the followers of one :class:`~auvform_env.batch.FormationBatch`
    scenario (or ``ParallelPettingZooEnv(AUVFormationParallelEnv)``, ``inner="pettingzoo"``) and what PPO sees in
    the SB3 path (:func:`agents.train.build_env`):

    - ``action_repeat`` k: one RLlib step holds the action for k control periods (rewards summed; the episode's
      end stops the repeat); with ``residual`` the Lyapunov part is recomputed every period from the raw obs;
    - the reward PPO sees is ``reward_scale * (env reward - termination_penalty on an early termination)``;
    - ``bootstrap_terminations``: an early termination is reported as a truncation (RLlib bootstraps its value);
    - the infos are empty except at the episode's end: ``env_return``, the follower's env return of the episode.

    ``config`` (RLlib's EnvContext): ``env_config`` (an :class:`~auvform_env.config.EnvConfig`) and ``train``
    (the TrainConfig fields above); ``inner``: ``"batch"`` (default) or ``"pettingzoo"`` (module docstring).
    """

    def __init__(self, config=None):
        super().__init__()
        c = dict(config or {})
        ec = c["env_config"]
        t = dict(c.get("train", {}))
        self.worker_index = int(getattr(config, "worker_index", 0) or 0)
        threads = t.get("torch_threads")
        if threads:
            import torch

            torch.set_num_threads(int(threads))
        self.inner_kind = c.get("inner", "batch")
        if self.inner_kind == "pettingzoo":
            from auvform_env.parallel_env import AUVFormationParallelEnv

            self.par_env = AUVFormationParallelEnv(**_env_options(ec))
            self.env = ParallelPettingZooEnv(self.par_env)
            n = self.par_env.batch.n
        elif self.inner_kind == "batch":
            from auvform_env.batch import FormationBatch

            self.par_env = None
            self.batch = FormationBatch(ec, 1)
            n = self.batch.n
        else:
            raise ValueError(f"inner must be 'pettingzoo' or 'batch', got {self.inner_kind!r}")
        self.possible_agents = [f"follower_{i}" for i in range(n)]
        self.agents = list(self.possible_agents)
        import gymnasium

        space = ec.layout.space()
        act = gymnasium.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
        self.observation_spaces = {a: space for a in self.possible_agents}
        self.action_spaces = {a: act for a in self.possible_agents}
        self.repeat = int(t.get("action_repeat", 1))
        self.reward_scale = float(t.get("reward_scale", 1.0))
        self.penalty = float(t.get("termination_penalty", 0.0))
        self.bootstrap = bool(t.get("bootstrap_terminations", False))
        self.residual = bool(t.get("residual", False))
        self.residual_scale = float(t.get("residual_scale", 0.0))
        self.residual_gate_m = float(t.get("residual_gate_m", 0.0))
        self.baseline = None
        if self.residual:
            from baselines.brains import LyapunovFollower

            self.baseline = LyapunovFollower("three-input", config=ec)
        self._raw = None
        self._ret = np.zeros(n)

    def _inner_reset(self, seed):
        if self.par_env is not None:
            obs, _ = self.env.reset(seed=seed)
            return np.stack([obs[a] for a in self.possible_agents])
        return self.batch.reset(seed=seed)[0]

    def _inner_step(self, act):
        """(raw obs (N, D), env rewards (N,), terminated, truncated) of one control period."""
        if self.par_env is not None:
            obs, rew, term, trunc, _ = self.env.step({a: act[i] for i, a in enumerate(self.possible_agents)})
            if not obs:  # defensive: the ParallelEnv always returns the final observation
                raise RuntimeError("the ParallelEnv returned no observation")
            raw = np.stack([obs[a] for a in self.possible_agents])
            return raw, np.array([rew[a] for a in self.possible_agents]), term["__all__"], trunc["__all__"]
        obs, rew, term, trunc, _ = self.batch.step_checked(act[None].astype(np.float64))
        return obs[0], rew[0], bool(term[0]), bool(trunc[0])

    def reset(self, *, seed=None, options=None):
        if seed is not None:  # RLlib seeds sub-env i of runner w with seed + w + i: make every stream distinct
            seed = int(np.random.SeedSequence([int(seed), self.worker_index]).generate_state(1)[0])
        self._raw = self._inner_reset(seed)
        if self.baseline is not None:
            self.baseline.reset()
        self._ret[:] = 0.0
        self.agents = list(self.possible_agents)
        return {a: self._raw[i] for i, a in enumerate(self.possible_agents)}, {a: {} for a in self.possible_agents}

    def step(self, action_dict):
        policy = np.stack([np.asarray(action_dict[a], dtype=np.float32) for a in self.possible_agents])
        total = np.zeros(len(self.possible_agents))
        term = trunc = False
        for _ in range(self.repeat):
            act = policy
            if self.baseline is not None:
                act = residual_action(self.baseline.act(self._raw), policy, self.residual_scale, self._raw,
                                      self.residual_gate_m)  # fmt: skip
            self._raw, rew, term, trunc = self._inner_step(np.asarray(act, dtype=np.float32))
            total += rew
            if term or trunc:
                break
        self._ret += total
        r = total - (self.penalty if term else 0.0)
        r = r * self.reward_scale
        if term and self.bootstrap:
            term, trunc = False, True
        agents = self.possible_agents
        done = term or trunc
        infos = {a: ({"env_return": float(self._ret[i])} if done else {}) for i, a in enumerate(agents)}
        terms = {a: term for a in agents}
        truncs = {a: trunc for a in agents}
        terms["__all__"], truncs["__all__"] = term, trunc
        if done:
            self.agents = []
        obs = {a: self._raw[i] for i, a in enumerate(agents)}
        return obs, {a: float(r[i]) for i, a in enumerate(agents)}, terms, truncs, infos


def _log_env_return(*, episode, metrics_logger=None, **kwargs):
    """on_episode_end: the followers' mean env return of the episode (what SB3's VecMonitor logs)."""
    infos = episode.get_infos(-1)
    vals = [i["env_return"] for i in infos.values() if isinstance(i, dict) and "env_return" in i]
    if vals and metrics_logger is not None:
        metrics_logger.log_value("env_return_per_follower", float(np.mean(vals)), reduce="mean", window=1000)


def _to_shared_module(agent_id, episode=None, **kwargs):
    return MODULE_ID


# ----------------------------------------------------------------------------- module and filter


class SB3InitPPOModule(DefaultPPOTorchRLModule):
    """RLlib's default PPO module (separate actor and critic MLPs, free log std) initialised as SB3's MlpPolicy:
    orthogonal weights with gain sqrt(2) in the hidden layers, 0.01 on the mean output, 1 on the value output,
    zero biases, and ``log_std = model_config["log_std_init"]``."""

    def setup(self):
        super().setup()
        import torch

        def init(seq, gain_last):
            linears = [m for m in seq.modules() if isinstance(m, torch.nn.Linear)]
            for k, lin in enumerate(linears):
                torch.nn.init.orthogonal_(lin.weight, gain=gain_last if k == len(linears) - 1 else math.sqrt(2))
                torch.nn.init.zeros_(lin.bias)

        with torch.no_grad():
            for part in ("actor_encoder", "critic_encoder", "encoder"):
                enc = getattr(self.encoder, part, None)
                if enc is not None:
                    init(enc, math.sqrt(2))
            init(self.pi.net, 0.01)
            if getattr(self, "vf", None) is not None:
                init(self.vf, 1.0)
            self.pi.log_std.fill_(float(self.model_config.get("log_std_init", 0.0)))


class SharedMeanStdFilter(MeanStdFilter):
    """RLlib's MeanStdFilter with one running statistic for every agent (their policy is one, so is its input
    normalisation; the stock multi-agent filter keeps one per agent ID)."""

    KEY = "shared"

    def _init_new_filters(self):
        space = self.input_observation_space
        sub = next(iter(space.spaces.values())) if hasattr(space, "spaces") else space
        self._filters = {self.KEY: _RunningFilter(np.array(sub.shape), demean=self.de_mean_to_zero,
                                                  destd=self.de_std_to_one, clip=self.clip_by_value)}  # fmt: skip

    def __call__(self, *, rl_module, batch, episodes, explore=None, persistent_data=None, **kwargs):
        if self._filters is None:
            self._init_new_filters()
        f = self._filters[self.KEY]
        for sa_episode in self.single_agent_episode_iterator(episodes):
            obs = sa_episode.get_observations(indices=-1)
            sa_episode.set_observations(at_indices=-1, new_data=f(obs, update=self._update_stats))
            sa_episode.observation_space = self.observation_space
        return batch


def _make_filter(env=None, spaces=None, device=None):
    return SharedMeanStdFilter(multi_agent=True, clip_by_value=OBS_CLIP)


# ----------------------------------------------------------------------------- the algorithm


def sample_layout(cfg, n_followers: int) -> dict:
    """How a run's samples are laid out: sub-envs per runner, train batch (follower decisions)."""
    k = cfg.num_env_runners
    per = math.ceil(cfg.num_scenarios / max(1, k))
    return {"num_envs_per_env_runner": per, "train_batch": cfg.n_steps * per * max(1, k) * n_followers}


def algo_config(cfg, ec):
    """The RLlib PPOConfig of ``cfg`` (the module docstring's table)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    n = ec.n_followers
    lay = sample_layout(cfg, n)
    train_opts = {k: getattr(cfg, k) for k in ("action_repeat", "reward_scale", "termination_penalty",
                                                "bootstrap_terminations", "residual", "residual_scale",
                                                "residual_gate_m", "torch_threads")}  # fmt: skip
    model_config = {"fcnet_hiddens": list(cfg.net_arch), "fcnet_activation": "tanh", "vf_share_layers": False,
                    "head_fcnet_hiddens": [], "free_log_std": True,
                    "log_std_init": float(cfg.log_std_init)}  # fmt: skip
    return (
        PPOConfig()
        .api_stack(enable_rl_module_and_learner=True, enable_env_runner_and_connector_v2=True)
        .framework("torch")
        .environment(FormationRLlibEnv, env_config={"env_config": ec, "train": train_opts},
                     disable_env_checking=True)  # fmt: skip
        .env_runners(num_env_runners=cfg.num_env_runners, num_envs_per_env_runner=lay["num_envs_per_env_runner"],
                     num_cpus_per_env_runner=1, rollout_fragment_length="auto", batch_mode="truncate_episodes",
                     env_to_module_connector=_make_filter, sample_timeout_s=None)  # fmt: skip
        .multi_agent(policies={MODULE_ID}, policy_mapping_fn=_to_shared_module, count_steps_by="agent_steps")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={
            MODULE_ID: RLModuleSpec(module_class=SB3InitPPOModule, model_config=model_config)}))  # fmt: skip
        .learners(num_learners=0)
        .training(lr=cfg.learning_rate, gamma=cfg.gamma, lambda_=cfg.gae_lambda, clip_param=cfg.clip_range,
                  num_epochs=cfg.n_epochs, minibatch_size=min(cfg.batch_size, lay["train_batch"]),
                  shuffle_batch_per_epoch=True,
                  train_batch_size_per_learner=lay["train_batch"], vf_loss_coeff=cfg.vf_coef,
                  entropy_coeff=cfg.ent_coef, grad_clip=cfg.max_grad_norm, grad_clip_by="global_norm",
                  use_kl_loss=False, vf_clip_param=float("inf"))  # fmt: skip
        .callbacks(on_episode_end=_log_env_return)
        .debugging(seed=cfg.seed, log_level="WARN")
        .reporting(min_time_s_per_iteration=0, min_sample_timesteps_per_iteration=0)
    )


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int):
    """``address`` None: a local Ray for the block (no dashboard, small object store), shut down after it;
    else join that cluster and disconnect after the block (the cluster keeps running). A Ray already initialised
    in this process (a caller's) is used as it is and left alone."""
    if ray.is_initialized():
        yield
        return
    if address is None:
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # a training run does not report usage statistics
        ray.init(num_cpus=num_cpus, include_dashboard=False, object_store_memory=200 * 2**20,
                 logging_level="WARNING", log_to_driver=True, configure_logging=True)  # fmt: skip
    else:
        ray.init(address=address, logging_level="WARNING", log_to_driver=True)
    try:
        yield
    finally:
        ray.shutdown()


# ----------------------------------------------------------------------------- export


class RLlibPPO:
    """The module's deterministic actor in the shape :func:`agents.policy.export_policy` reads (an SB3
    ``ActorCriticPolicy``'s ``mlp_extractor.policy_net`` and ``action_net``), so one writer keeps the format."""

    class _Policy:
        features_extractor_class = None

    def __init__(self, module):
        import types

        p = self._Policy()
        p.mlp_extractor = types.SimpleNamespace(policy_net=module.encoder.actor_encoder.net.mlp)
        (p.action_net,) = list(module.pi.net.mlp)
        self.policy = p


class _FilterStats:
    """The shared MeanStdFilter's statistics in VecNormalize's shape: ``(x - mean) / sqrt(var + 0)`` with
    ``var = (std + 1e-8)^2`` is the filter's ``(x - mean) / (std + 1e-8)``."""

    norm_obs = True
    epsilon = 0.0
    clip_obs = OBS_CLIP

    def __init__(self, mean, std):
        import types

        self.obs_rms = types.SimpleNamespace(mean=np.asarray(mean, float),
                                             var=(np.asarray(std, float) + FILTER_EPS) ** 2)  # fmt: skip


def filter_stats(algo):
    """(mean, std) of the shared observation filter of the driver's env runner (merged over all runners)."""
    from ray.rllib.core import COMPONENT_ENV_TO_MODULE_CONNECTOR

    state = algo.env_runner.get_state(components=COMPONENT_ENV_TO_MODULE_CONNECTOR)[COMPONENT_ENV_TO_MODULE_CONNECTOR]
    (f,) = [v for k, v in state.items() if "MeanStdFilter" in k]
    (rs,) = f[SharedMeanStdFilter.KEY]["running_stats"]
    from ray.rllib.utils.filter import RunningStat

    stat = RunningStat.from_state(rs)
    return np.asarray(stat.mean, float), np.asarray(stat.std, float)


def learner_module(algo):
    """The trained module (the local learner's)."""
    return algo.learner_group._learner.module[MODULE_ID]


def write_policy(algo, cfg, path: str, num_timesteps: int, wall_s: float) -> str:
    """Write ``algo``'s deterministic policy and filter statistics to ``path`` (:mod:`agents.policy` format)."""
    from agents.policy import export_policy

    ec = cfg.env_config()
    mean, std = filter_stats(algo)
    meta = {"train_config": cfg.to_json(), "num_timesteps": int(num_timesteps), "wall_s": float(wall_s),
            "engine": "rllib", "ray_version": ray.__version__, "action_mode": cfg.action_mode,
            "control_dt": ec.control_dt, "env_substeps": ec.substeps, "residual": cfg.residual,
            "residual_scale": cfg.residual_scale if cfg.residual else 0.0,
            "residual_gate_m": cfg.residual_gate_m if cfg.residual else 0.0}  # fmt: skip
    return export_policy(RLlibPPO(learner_module(algo)), _FilterStats(mean, std), meta, path, config=ec)


def module_action(module, obs_normalized):
    """The module's deterministic action on normalised observations, as RLlib's env runner computes it:
    forward_inference, the inference distribution's deterministic sample, clipped to the Box [-1, 1]."""
    import torch
    from ray.rllib.core.columns import Columns

    with torch.no_grad():
        out = module.forward_inference({Columns.OBS: torch.as_tensor(np.asarray(obs_normalized, np.float32))})
        dist = module.get_inference_action_dist_cls().from_logits(out[Columns.ACTION_DIST_INPUTS])
        a = dist.to_deterministic().sample().numpy()
    return np.clip(a, -1.0, 1.0)


# ----------------------------------------------------------------------------- training


class Trainer:
    """What ``step_hook(trainer)`` sees before every iteration: ``cfg``, ``algo``, ``num_timesteps``,
    ``last_result`` (the previous iteration's RLlib result dict) and ``stop`` (set ``stop.requested = True`` to stop
    after checkpointing)."""

    def __init__(self, cfg, algo, num_timesteps: int, wall0: float):
        self.cfg = cfg
        self.algo = algo
        self.num_timesteps = int(num_timesteps)
        self.stop = StopFlag()
        self.interrupted = False
        self.wall0 = wall0
        self.t0 = time.perf_counter()
        self.last_ckpt = self.num_timesteps
        self.last_eval = -(10**18)
        self.train_ep_return = float("nan")
        self.last_rms = None
        self.last_result = None
        self.curve_path = os.path.join(cfg.out_dir, "curve.csv")

    def wall(self) -> float:
        return self.wall0 + time.perf_counter() - self.t0

    def checkpoint(self):
        d = os.path.join(self.cfg.out_dir, "checkpoint")
        os.makedirs(d, exist_ok=True)
        self.algo.save_to_path(os.path.join(d, ALGO_DIR))
        tmp = os.path.join(d, "state.json.tmp")
        with open(tmp, "w") as fh:
            json.dump({"num_timesteps": self.num_timesteps, "wall_s": self.wall(), "engine": "rllib"}, fh)
        os.replace(tmp, os.path.join(d, "state.json"))
        self.last_ckpt = self.num_timesteps

    def numpy_policy(self):
        """The current policy as the exported file would run it (written to a temporary file and loaded)."""
        from agents.policy import NumpyPolicy

        with tempfile.TemporaryDirectory() as tmp:
            path = write_policy(self.algo, self.cfg, os.path.join(tmp, "policy.npz"), self.num_timesteps, self.wall())
            return NumpyPolicy.load(path, config=self.cfg.env_config())

    def iterate(self) -> int:
        """One RLlib iteration (sample, update), its decisions counted; then the checkpoint and the held-out
        evaluation when they are due. Returns the step count."""
        cfg = self.cfg
        result = self.last_result = self.algo.train()
        self.num_timesteps += _agent_steps(result)
        ret = result.get("env_runners", {}).get("env_return_per_follower")
        if ret is not None and math.isfinite(float(ret)):
            self.train_ep_return = float(ret)
        n = self.num_timesteps
        if cfg.checkpoint_every and n - self.last_ckpt >= cfg.checkpoint_every:
            self.checkpoint()
        if cfg.eval_every and n - self.last_eval >= cfg.eval_every and n < cfg.total_timesteps:
            self.evaluate()
        return n

    def evaluate(self) -> dict:
        """A curve.csv row: the exported policy on the held-out episodes, through ``auvform evaluate``'s code."""
        n = self.num_timesteps
        self.last_eval = n
        scores = held_out_eval(self.numpy_policy(), self.cfg)
        row = curve_row(self.cfg, n, self.wall(), scores, self.train_ep_return)
        self.last_rms = row["eval_steady_rms_mean"]
        append_curve(self.curve_path, row)
        if self.cfg.verbose:
            print(f"[eval] {row}", flush=True)
        return row


def _agent_steps(result) -> int:
    """Follower decisions sampled in this iteration."""
    er = result.get("env_runners", {})
    v = er.get("num_agent_steps_sampled")
    if isinstance(v, dict):
        return int(sum(v.values()))
    if v is None:
        raise KeyError("num_agent_steps_sampled missing from the RLlib result")
    return int(v)


def train(cfg, resume: bool = False, step_hook=None, export: bool = True) -> str:
    """Train (or, with ``resume``, continue) the run of ``cfg`` on RLlib; returns the run directory.

    ``step_hook(trainer)`` (:class:`Trainer`) is called before every iteration. SIGINT/SIGTERM stop after the
    iteration under way: its samples are trained on and counted, then ``checkpoint/`` is written; ``resume=True``
    continues from it to ``total_timesteps`` (the run's config wins except
    :data:`agents.engines.common.THIS_INVOCATION`).
    """
    import torch

    from agents.progress import StatusLine, is_terminal, status_text

    check(cfg, resume)
    if resume:
        cfg = resumed_config(cfg)
        check_config(cfg)
    torch.set_num_threads(cfg.torch_threads)
    out = cfg.out_dir
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.json"), "w") as fh:
        json.dump(cfg.to_json(), fh, indent=2)
    ec = cfg.env_config()
    n0, wall0 = 0, 0.0
    if resume:
        with open(os.path.join(out, "checkpoint", "state.json")) as fh:
            state = json.load(fh)
        n0, wall0 = int(state["num_timesteps"]), float(state.get("wall_s", 0.0))

    with ray_session(cfg.address, num_cpus=max(1, cfg.num_env_runners)):
        algo = algo_config(cfg, ec).build_algo()
        try:
            if resume:
                algo.restore_from_path(os.path.join(out, "checkpoint", ALGO_DIR))
            trainer = Trainer(cfg, algo, n0, wall0)
            if resume:
                trainer.last_eval = n0  # the previous session evaluated here
            # its clock gives the rate of the per-iteration lines on a terminal too; status_every 0: no lines
            status = StatusLine(cfg.total_timesteps, cfg.status_every or cfg.total_timesteps, start=n0)
            lines = bool(cfg.status_every)
            tty = is_terminal()
            shown = None
            with signals_to(trainer.stop):
                if not resume:
                    trainer.evaluate()  # the curve starts at step 0
                while trainer.num_timesteps < cfg.total_timesteps:
                    if step_hook is not None:
                        step_hook(trainer)
                    if trainer.stop.requested:
                        trainer.interrupted = True
                        break
                    n = trainer.iterate()
                    if tty:  # a line per iteration
                        print(status_text(n, cfg.total_timesteps, status.rate(n), trainer.last_rms, "train"),
                              flush=True)  # fmt: skip
                        shown = (n, trainer.last_rms)
                    elif lines and status.update(n, trainer.last_rms) is not None:  # a line every status_every
                        shown = (n, trainer.last_rms)
                    if trainer.stop.requested:
                        trainer.interrupted = True
                        break
            if trainer.interrupted:
                trainer.checkpoint()
                print(f"interrupted at {trainer.num_timesteps} steps; checkpoint in {os.path.join(out, 'checkpoint')}"
                      " (resume with --resume)", file=sys.stderr, flush=True)  # fmt: skip
                return out
            trainer.evaluate()
            if lines and shown != (trainer.num_timesteps, trainer.last_rms):  # the final line, unless just shown
                status.finish(trainer.num_timesteps, trainer.last_rms)
            trainer.checkpoint()
            n, wall = trainer.num_timesteps, trainer.wall()
            with open(os.path.join(out, "result.json"), "w") as fh:
                json.dump({"num_timesteps": n, "wall_s": wall, "engine": "rllib"}, fh, indent=2)
            if export:
                write_policy(algo, cfg, os.path.join(out, "policy.npz"), n, wall)
        finally:
            algo.stop()
    return out
