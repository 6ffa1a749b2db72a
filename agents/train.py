"""Train learned followers with SB3 PPO on :class:`agents.sb3_vec.FormationVecEnv` (parameter sharing).

::

    python -m agents.train --total-timesteps 2500000 --seed 0 --out runs/ppo
    python -m agents.train --out runs/ppo --resume          # continue an interrupted run
    python -m agents.train --residual --log-std-init -1 --total-timesteps 1000000 --out runs/residual
    python -m agents.train --scenario-file my_formation.toml --out runs/mine   # a scenario from a TOML file
    python -m agents.train --sensing scanner+acoustic --n-neighbours 3 --out runs/sensed   # under sensing
    python -m agents.train --obs-layout 1 --init-from runs/ppoFT1 ...   # the 15 floats of the shipped policies

The observation is the env's layout (``--obs-layout``, default 2: 19 + 6 ``--n-neighbours`` floats,
:mod:`auvform_env.perceive`) under ``--sensing`` (default ideal, :mod:`auvform_env.sensing`); the exported
policy records both (:mod:`agents.policy`), and ``auvform evaluate`` runs it on its own layout.

The shipped ``agents/policies/ppo_velocity.npz`` is that first run followed by two fine-tuning
stages (``--init-from``, lower exploration noise and learning rate); ``agents/policies/README.md``
has the exact commands, wall times and results.

A run directory holds ``config.json`` (the :class:`TrainConfig`), TensorBoard logs (``tb_*``),
``monitor.csv`` (VecMonitor episodes; a resumed run appends to it, its ``t`` continuing), ``curve.csv``
(periodic evaluation on held-out seeds), ``checkpoint/`` (model zip + VecNormalize stats + ``state.json``; written every
``checkpoint_every`` steps and on SIGINT/SIGTERM) and, when training completes, ``model.zip``,
``vecnormalize.pkl`` and ``policy.npz`` (the plain-array export, :mod:`agents.policy`).

Step counts are follower-steps: one control period of one follower is one step.

Command line: every user error (a bad flag value, ``--total-timesteps 0``, ``--resume`` without a
checkpoint, malformed ``--random-options``, an unknown random-family key, a missing ``--init-from``
run or ``--scenario-file``) is one line on stderr and exit status 2, checked before any work starts;
``--debug`` shows the traceback instead.

Residual mode: the policy's action is a bounded correction of the three-input Lyapunov law,
``action = clip(lyapunov_3in(obs) + residual_scale * policy_action, -1, 1)``, the baseline being
computed from the raw (unnormalised) observation by :class:`ResidualVecEnv`, which sits between the
simulator and VecNormalize.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from agents.policy import residual_action  # numpy only; the exported policy applies the same function

CHECKPOINT_DIR = "checkpoint"
ENGINES = ("sb3", "rllib")
ALGORITHMS = ("ppo", "mappo")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (saved as ``config.json`` beside the run)."""

    engine: str = "sb3"
    """training engine: 'sb3' (stable-baselines3, in-process) or 'rllib' (Ray RLlib, extra 'rllib'; env runners
    in Ray workers, on this machine or a cluster)"""
    algorithm: str = "ppo"
    """'ppo' (one shared policy, independent critics on each follower's own observation) or 'mappo' (the same
    actor, a centralised critic that also sees the global state(); auvform_env.global_state)"""
    num_env_runners: int = 0
    """rllib: Ray env-runner workers collecting samples (0: sample in the driver process)"""
    address: str | None = None
    """rllib: join the running Ray cluster at this address (e.g. 127.0.0.1:6379, or 'auto'); None starts a local
    Ray for the run and stops it afterwards"""
    total_timesteps: int = 2_500_000
    """total follower decisions to train for (rounded up to whole rollouts of n_steps x num_envs)"""
    seed: int = 0
    """seed of PPO (torch, action sampling) and of the training scenarios"""
    num_scenarios: int = 16
    """scenarios simulated in parallel; SB3 sees num_scenarios x n_followers environments"""
    scenario: str = "random"
    """training scenario: 'random' (the RandomSpec family) or a registered name such as 'F1'"""
    scenario_file: str | None = None
    """train on the scenario in this TOML file (auvform_env.scenario_io.load_scenario) instead of --scenario"""
    n_followers: int = 3
    """followers per random scenario (ignored for a registered scenario, which fixes its own)"""
    random_options: dict = field(default_factory=dict)
    """overrides of the random family's RandomSpec fields (e.g. {"disturbance_prob": 0.0})"""
    single: bool = False
    """one follower's view of a registered scenario (one slot per episode, the others absent)"""
    limits: str = "realistic"
    """actuator limits: 'none' or 'realistic'"""
    action_mode: str = "velocity"
    """'velocity' (u, v, r commands into Eq. 16) or 'force' (F_u, F_v, tau_r)"""
    obs_layout: int = 2
    """observation layout: 2 (the leader information's age and validity and the neighbour block,
    auvform_env.perceive) or 1 (the 15 floats of release 0.1, e.g. to fine-tune the shipped policies)"""
    n_neighbours: int = 3
    """K, the neighbour slots of layout 2 (0-64; layout 1 has none)"""
    sensing: str = "ideal"
    """what the followers sense of the leader: ideal, scanner, acoustic or scanner+acoustic (auvform_env.sensing,
    default parameters; the Python API also takes a dict of SensingSpec options)"""
    safety_filter: str = "none"
    """'none' or 'cbf': train under the env's CBF safety filter (auvform_env.safety; velocity mode), so the
    policy learns with the filter in the loop; evaluate it as NAME+cbf"""
    duration: float | None = None
    """episode length override (s); None keeps the scenario's (random family: 30 s)"""
    action_repeat: int = 5
    """hold each policy action for this many control periods (the env's control_dt is unchanged and the
    baseline of a residual policy is still recomputed every period); SB3 then counts policy decisions, so
    total_timesteps x action_repeat control periods are simulated. The exported policy holds its actions
    likewise. A 50 Hz decision rate makes one action's effect on the return tiny next to the exploration
    noise of the following ones; 5 (10 Hz decisions) learns far faster."""
    residual: bool = False
    """learn a correction of the three-input Lyapunov law instead of the whole action"""
    residual_scale: float = 0.3
    """bound on the learned correction, as a fraction of the action range (action units)"""
    residual_gate_m: float = 0.0
    """0: ungated residual; > 0: the correction is scaled by tanh(|e_xy| / residual_gate_m), so it vanishes
    on the formation and the Lyapunov law (and its local certificate) is untouched there"""
    learning_rate: float = 3e-4
    """Adam learning rate (constant, so that resuming needs no schedule state)"""
    n_steps: int = 128
    """rollout length per environment; one rollout is n_steps x num_scenarios x n_followers steps"""
    batch_size: int = 2048
    """PPO minibatch size"""
    n_epochs: int = 10
    """PPO epochs per rollout"""
    gamma: float = 0.97
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    clip_range: float = 0.2
    """PPO clip range"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient clipping norm"""
    net_arch: tuple = (64, 64)
    """hidden layers of both the actor and the critic (separate networks, Tanh)"""
    log_std_init: float = -0.5
    """initial log standard deviation of the Gaussian policy"""
    reward_scale: float = 0.01
    """constant factor on the env reward seen by PPO (keeps value targets O(1); the optimum is unchanged)"""
    bootstrap_terminations: bool = True
    """treat early terminations (formation lost, collision) as truncations for PPO's value bootstrap:
    the env's rewards are all <= 0, so a zero-value terminal state would reward ending the episode"""
    termination_penalty: float = 100.0
    """penalty (env reward units) PPO sees on an early termination (training only; the env is unchanged)"""
    init_from: str | None = None
    """start from the final policy and VecNormalize statistics of this earlier run directory (fine-tuning);
    the hyper-parameters, optimiser and step count are this run's own"""
    reset_log_std: bool = False
    """with init_from: set the policy's log standard deviation to log_std_init (e.g. to explore less)"""
    eval_every: int = 100_000
    """evaluate the deterministic policy every this many steps (0: only at the start and the end)"""
    eval_seeds: tuple = (10_001, 10_002)
    """held-out seeds of the evaluation (never used for training): each runs eval_scenarios random scenarios"""
    eval_scenarios: int = 4
    """random scenarios per evaluation seed"""
    eval_f1: bool = True
    """also evaluate on Formation 1 (F1, the run's limits) and log its steady RMS error"""
    checkpoint_every: int = 500_000
    """write checkpoint/ every this many steps (0: only on interruption and at the end)"""
    out_dir: str = "runs/ppo"
    """run directory"""
    progress_bar: bool = False
    """show SB3's tqdm/rich progress bar"""
    torch_threads: int = 1
    """torch.set_num_threads; 1 is by far the fastest for these tiny networks"""
    verbose: int = 0
    """SB3 verbosity"""
    extra: dict = field(default_factory=dict)
    """free-form notes stored with the config"""

    def __post_init__(self):
        from auvform_env.config import ACTION_MODES

        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm must be one of {', '.join(ALGORITHMS)}, got {self.algorithm!r}")
        v = self.num_env_runners
        if not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            raise ValueError(f"num_env_runners must be an int >= 0, got {v!r}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if self.limits not in ("none", "realistic"):
            raise ValueError(f"limits must be 'none' or 'realistic', got {self.limits!r}")
        from auvform_env.perceive import LAYOUTS, MAX_NEIGHBOURS
        from auvform_env.sensing import MODES

        if isinstance(self.obs_layout, bool) or self.obs_layout not in LAYOUTS:
            raise ValueError(f"obs_layout must be one of {list(LAYOUTS)}, got {self.obs_layout!r}")
        k = self.n_neighbours
        if not (isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= MAX_NEIGHBOURS):
            raise ValueError(f"n_neighbours must be an int in [0, {MAX_NEIGHBOURS}], got {k!r}")
        if self.safety_filter not in ("none", "cbf"):
            raise ValueError(f"safety_filter must be one of none, cbf, got {self.safety_filter!r}")
        if self.safety_filter == "cbf" and self.action_mode != "velocity":
            raise ValueError("safety_filter cbf needs action_mode velocity")
        if isinstance(self.sensing, str):
            if self.sensing not in MODES:
                raise ValueError(f"sensing must be one of {', '.join(MODES)}, got {self.sensing!r}")
        elif isinstance(self.sensing, dict):
            from agents.sensing_options import from_json

            from_json(self.sensing, "sensing")
        else:
            raise ValueError(f"sensing must be one of {', '.join(MODES)} or a dict of SensingSpec options, "
                             f"got {self.sensing!r}")  # fmt: skip
        if not (self.residual_scale > 0):
            raise ValueError(f"residual_scale must be > 0, got {self.residual_scale!r}")
        for name in ("total_timesteps", "num_scenarios", "n_steps", "batch_size", "n_epochs", "action_repeat",
                     "n_followers"):  # fmt: skip
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        if not isinstance(self.random_options, dict):
            raise ValueError(f"random_options must be a JSON object of RandomSpec fields, got {self.random_options!r}")
        from auvform_env.random_family import RandomSpec

        known = [f.name for f in dataclasses.fields(RandomSpec)]
        known = [k for k in known if k != "n_followers"]  # its own flag
        unknown = [k for k in self.random_options if k not in known]
        if unknown:
            raise ValueError(f"random_options has unknown keys {unknown}; known: {known} (n_followers is its own flag)")
        if self.scenario_file is not None and self.scenario != "random":
            raise ValueError(f"give scenario or scenario_file, not both (scenario={self.scenario!r}, "
                             f"scenario_file={self.scenario_file!r})")  # fmt: skip
        for name in ("learning_rate", "gamma", "gae_lambda", "clip_range", "reward_scale"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")

    @property
    def is_random(self) -> bool:
        """Training on the random family (not a registered scenario, not a scenario file)."""
        return self.scenario_file is None and self.scenario == "random"

    def scenario_object(self):
        """The training scenario: 'random', a registered name, or the Scenario read from ``scenario_file``."""
        if self.scenario_file is None:
            return self.scenario
        try:
            from auvform_env.scenario_io import load_scenario
        except ImportError:
            raise ValueError("scenario_file needs auvform_env.scenario_io, which this installation lacks") from None
        return load_scenario(self.scenario_file)

    def env_config(self):
        """The :class:`~auvform_env.config.EnvConfig` of the training environments."""
        from auvform_env.config import EnvConfig
        from auvform_env.random_family import RandomSpec

        kw = {}
        if self.is_random:
            spec = RandomSpec(n_followers=self.n_followers, **self.random_options)
            if self.duration is not None:
                spec = dataclasses.replace(spec, duration=self.duration)
            kw["random"] = spec
        return EnvConfig(
            scenario=self.scenario_object(),
            limits=self.limits,
            action_mode=self.action_mode,
            duration=self.duration,
            single=self.single,
            obs_layout=self.obs_layout,
            n_neighbours=self.n_neighbours if self.obs_layout == 2 or self.safety_filter == "none" else 3,
            sensing=self.sensing,
            safety_filter=self.safety_filter,
            **kw,
        )

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["net_arch"] = list(self.net_arch)
        d["eval_seeds"] = list(self.eval_seeds)
        return d

    @classmethod
    def from_json(cls, d: dict) -> TrainConfig:
        d = dict(d)
        if "obs_layout" not in d:  # a run of release 0.1, before layout 2: the 15 floats, exact sensing
            d.update(obs_layout=1, n_neighbours=0, sensing="ideal")
        d["net_arch"] = tuple(d.get("net_arch", (64, 64)))
        d["eval_seeds"] = tuple(d.get("eval_seeds", ()))
        allowed = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in allowed})


# ----------------------------------------------------------------------------- residual wrapper


def _vec_env_wrapper():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    return VecEnvWrapper


def make_residual_env(venv, scale: float, env_config, gate_m: float = 0.0):
    """Wrap a raw (unnormalised) VecEnv so that its actions are residuals on the three-input Lyapunov law."""
    from baselines.brains import LyapunovFollower

    class ResidualVecEnv(_vec_env_wrapper()):
        """Action = clip(LyapunovFollower('three-input')(raw obs) + scale * action, -1, 1)."""

        def __init__(self, venv, scale, env_config):
            super().__init__(venv)
            self.scale = float(scale)
            self.gate_m = float(gate_m)
            self.baseline = LyapunovFollower("three-input", config=env_config)
            self._obs = None

        def reset(self):
            self._obs = self.venv.reset()
            self.baseline.reset()
            return self._obs

        def step_async(self, actions):
            base = self.baseline.act(self._obs)
            self.venv.step_async(residual_action(base, np.asarray(actions), self.scale, self._obs, self.gate_m))

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            self._obs = obs  # after auto-reset: the new episode's first observation, as SB3 sees it
            return obs, rew, done, infos

    return ResidualVecEnv(venv, scale, env_config)


def make_repeat_env(venv, k: int):
    """Each action is applied for ``k`` consecutive env steps (rewards summed; an episode end stops the repeat).

    Every environment of a FormationVecEnv ends on the same schedule only per scenario, so the wrapper
    keeps stepping all envs k times and, for an env whose episode ended inside the repeat, returns the
    end (done, terminal info) and the first observation of its new episode; the steps after the end in
    that window are the new episode's first steps under the held action (at most k - 1 of them).
    """
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class RepeatVecEnv(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_async(self, actions):
            self._actions = actions

        def step_wait(self):
            actions = self._actions
            total = None
            done_any = None
            infos_out = None
            for _ in range(k):
                obs, rew, done, infos = self.venv.step(actions)
                if total is None:
                    total = np.zeros_like(rew)
                    done_any = np.zeros_like(done)
                    infos_out = [{} for _ in infos]
                live = ~done_any
                total[live] += rew[live]
                for i in np.flatnonzero(done & live):
                    infos_out[i] = infos[i]
                done_any |= done
            return obs, total, done_any, infos_out

    return RepeatVecEnv(venv)


def _make_training_reward(venv, scale, bootstrap, penalty):
    """What PPO optimises (after VecMonitor, which logs the env's own reward): scale * (reward - penalty on
    early termination); early terminations optionally bootstrapped like truncations."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class TrainingReward(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            rew = np.asarray(rew, dtype=np.float32).copy()
            for i in np.flatnonzero(done):
                info = infos[i]
                if not info.get("TimeLimit.truncated", False):
                    rew[i] -= penalty
                    if bootstrap:
                        info["TimeLimit.truncated"] = True
            return obs, rew * scale, done, infos

    return TrainingReward(venv)


def _monitor_elapsed(path: str) -> float:
    """The ``t`` (s since the monitor started) of the last episode in an existing monitor.csv (0 if none)."""
    last = 0.0
    try:
        with open(path, newline="") as fh:
            rows = [line for line in fh if line.strip() and not line.startswith("#")]
        for row in csv.DictReader(rows):
            try:
                last = max(last, float(row.get("t", 0.0)))
            except (TypeError, ValueError):
                pass
    except OSError:
        pass
    return last


def _attach_monitor_file(venv, path: str, append: bool):
    """Give a VecMonitor its episode file; with ``append`` (a resumed run) keep the existing rows and
    continue their ``t`` column, instead of SB3's truncate-and-rewrite."""
    from stable_baselines3.common.monitor import ResultsWriter

    keep = append and os.path.exists(path) and os.path.getsize(path) > 0
    if keep:
        venv.t_start -= _monitor_elapsed(path)
    venv.results_writer = ResultsWriter(path, header={"t_start": venv.t_start, "env_id": "None"},
                                        override_existing=not keep)  # fmt: skip
    return venv


def build_env(cfg: TrainConfig, monitor_path: str | None = None, append_monitor: bool = False):
    """Raw FormationVecEnv -> [ResidualVecEnv] -> VecMonitor (true env reward) -> training reward -> (VecNormalize).

    ``append_monitor``: add to an existing ``monitor_path`` (a resumed run) rather than overwrite it.
    """
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.sb3_vec import FormationVecEnv

    ec = cfg.env_config()
    venv = FormationVecEnv(ec, cfg.num_scenarios)
    venv.seed(cfg.seed)
    if cfg.residual:
        venv = make_residual_env(venv, cfg.residual_scale, ec, cfg.residual_gate_m)
    if cfg.action_repeat > 1:
        venv = make_repeat_env(venv, cfg.action_repeat)
    venv = VecMonitor(venv)
    if monitor_path is not None:
        _attach_monitor_file(venv, monitor_path, append_monitor)
    return _make_training_reward(venv, cfg.reward_scale, cfg.bootstrap_terminations, cfg.termination_penalty)


# ----------------------------------------------------------------------------- evaluation during training


def rollout_batch(act_fn, env_config, num_envs: int, seed: int, settle_frac: float = 1 / 3):
    """Run ``num_envs`` scenarios of ``env_config`` to their end with ``act_fn(obs (M, D)) -> (M, 3)``
    (D = ``env_config.layout.dim``).

    Returns per-follower episode returns (B, N) and steady RMS position error over the last
    ``settle_frac`` of each episode (B, N); NaN where an episode ended early.
    """
    from auvform_env.batch import FormationBatch

    batch = FormationBatch(env_config, num_envs)
    dim = batch.layout.dim
    obs = batch.reset(seed=seed)
    B, N = batch.num_envs, batch.n
    max_steps = batch.max_steps.copy()
    errs = np.full((int(max_steps.max()), B, N), np.nan)
    ret = np.zeros((B, N))
    alive = np.ones(B, dtype=bool)
    k = 0
    while alive.any():
        act = np.asarray(act_fn(obs.reshape(-1, dim)), dtype=float).reshape(B, N, 3)
        obs, rew, term, trunc, info = batch.step(np.where(alive[:, None, None], act, 0.0))
        ret[alive] += rew[alive]
        errs[k, alive] = info["position_error"][alive]
        ended = term | trunc
        alive &= ~ended
        if ended.any():
            batch.reset_envs(ended)  # keep stepping the others; the reset envs are masked out
        k += 1
    steady = np.full((B, N), np.nan)
    for b in range(B):
        n = int(max_steps[b])
        e = errs[:n, b]
        lo = int(math.floor(n * (1 - settle_frac)))
        w = e[lo:]
        if np.all(np.isfinite(w)):
            steady[b] = np.sqrt(np.mean(w * w, axis=0))
    return ret, steady


def _sb3_act_fn(model, vecnorm, residual: bool, scale: float, env_config, repeat: int = 1, gate_m: float = 0.0):
    """Deterministic action function on raw observations, as the exported policy computes it
    (a fresh one per episode: with ``repeat`` > 1 it holds the policy action for ``repeat`` calls)."""
    from baselines.brains import LyapunovFollower

    base = LyapunovFollower("three-input", config=env_config) if residual else None
    state = {"n": 0, "held": None}

    def act(obs):
        if state["n"] % repeat == 0:
            state["held"], _ = model.predict(vecnorm.normalize_obs(obs), deterministic=True)
        state["n"] += 1
        a = state["held"]
        if residual:
            a = residual_action(base.act(obs), a, scale, obs, gate_m)
        return a

    return act


# ----------------------------------------------------------------------------- training


class _StopFlag:
    """Set by the SIGINT/SIGTERM handler (and by tests); the callback stops learning when it is set."""

    def __init__(self):
        self.requested = False
        self.signum = None

    def __call__(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now, without the checkpoint
        self.requested = True
        self.signum = signum


def _save_checkpoint(model, vecnorm, out_dir, num_timesteps, wall_s):
    d = os.path.join(out_dir, CHECKPOINT_DIR)
    os.makedirs(d, exist_ok=True)
    saved = model.num_timesteps
    model.num_timesteps = int(num_timesteps)
    tmp = os.path.join(d, "model.tmp.zip")
    model.save(tmp)
    os.replace(tmp, os.path.join(d, "model.zip"))
    model.num_timesteps = saved
    vecnorm.save(os.path.join(d, "vecnormalize.tmp.pkl"))
    os.replace(os.path.join(d, "vecnormalize.tmp.pkl"), os.path.join(d, "vecnormalize.pkl"))
    with open(os.path.join(d, "state.json.tmp"), "w") as fh:
        json.dump({"num_timesteps": int(num_timesteps), "wall_s": float(wall_s)}, fh)
    os.replace(os.path.join(d, "state.json.tmp"), os.path.join(d, "state.json"))


CURVE_FIELDS = ("timesteps", "control_periods", "wall_s", "eval_return_mean", "eval_steady_rms_mean",
                "f1_steady_rms_max", "f1_return_mean", "train_ep_return_mean")  # fmt: skip


def _make_callback(trainer):
    from stable_baselines3.common.callbacks import BaseCallback

    class TrainCallback(BaseCallback):
        """Checkpoints and evaluations at rollout boundaries; stops when the stop flag is set."""

        def _on_rollout_start(self):
            trainer.rollout_start_steps = self.model.num_timesteps
            n = self.model.num_timesteps
            if trainer.cfg.checkpoint_every and n - trainer.last_ckpt >= trainer.cfg.checkpoint_every:
                trainer.checkpoint(n)
            if trainer.cfg.eval_every and n - trainer.last_eval >= trainer.cfg.eval_every:
                trainer.evaluate(n)
            if trainer.step_hook is not None:
                trainer.step_hook(trainer)

        def _on_step(self):
            if trainer.stop.requested:
                trainer.interrupted = True
                return False
            return True

    return TrainCallback()


class _Trainer:
    def __init__(self, cfg: TrainConfig, model, vecnorm, wall0: float, step_hook=None):
        self.cfg = cfg
        self.model = model
        self.vecnorm = vecnorm
        self.stop = _StopFlag()
        self.interrupted = False
        self.rollout_start_steps = model.num_timesteps
        self.last_ckpt = model.num_timesteps
        self.last_eval = -(10**18)
        self.t0 = time.perf_counter()
        self.wall0 = wall0
        self.step_hook = step_hook
        self.curve_path = os.path.join(cfg.out_dir, "curve.csv")

    def wall(self):
        return self.wall0 + time.perf_counter() - self.t0

    def checkpoint(self, n):
        _save_checkpoint(self.model, self.vecnorm, self.cfg.out_dir, n, self.wall())
        self.last_ckpt = n

    def evaluate(self, n):
        cfg = self.cfg
        self.last_eval = n
        ec = cfg.env_config()
        act = _sb3_act_fn(
            self.model, self.vecnorm, cfg.residual, cfg.residual_scale, ec, cfg.action_repeat, cfg.residual_gate_m
        )
        rets, rms = [], []
        if cfg.is_random:
            for s in cfg.eval_seeds:
                r, e = rollout_batch(act, ec, cfg.eval_scenarios, s)
                rets.append(r.ravel())
                rms.append(e.ravel())
        else:
            r, e = rollout_batch(act, ec, 1, cfg.eval_seeds[0] if cfg.eval_seeds else 0)
            rets.append(r.ravel())
            rms.append(e.ravel())
        row = {
            "timesteps": int(n),
            "control_periods": int(n) * cfg.action_repeat,
            "wall_s": round(self.wall(), 2),
            "eval_return_mean": float(np.mean(np.concatenate(rets))),
            "eval_steady_rms_mean": float(np.nanmean(np.concatenate(rms))) if np.isfinite(np.concatenate(rms)).any()
            else float("nan"),
            "f1_steady_rms_max": float("nan"),
            "f1_return_mean": float("nan"),
            "train_ep_return_mean": float(np.mean([ep["r"] for ep in self.model.ep_info_buffer]))
            if len(self.model.ep_info_buffer)
            else float("nan"),
        }  # fmt: skip
        if cfg.eval_f1:
            from auvform_env.config import EnvConfig

            f1 = EnvConfig(scenario="F1", limits=cfg.limits, action_mode=cfg.action_mode, obs_layout=cfg.obs_layout,
                           n_neighbours=cfg.n_neighbours, sensing=cfg.sensing)  # fmt: skip
            act1 = _sb3_act_fn(
                self.model, self.vecnorm, cfg.residual, cfg.residual_scale, f1, cfg.action_repeat, cfg.residual_gate_m
            )
            r, e = rollout_batch(act1, f1, 1, 0)
            row["f1_steady_rms_max"] = float(np.max(e)) if np.isfinite(e).all() else float("nan")
            row["f1_return_mean"] = float(np.mean(r))
        new = not os.path.exists(self.curve_path)
        with open(self.curve_path, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=CURVE_FIELDS)
            if new:
                w.writeheader()
            w.writerow(row)
        for name in ("eval_return_mean", "eval_steady_rms_mean", "f1_steady_rms_max"):
            self.model.logger.record(f"eval/{name}", row[name])
        if cfg.verbose:
            print(f"[eval] {row}", flush=True)
        return row


def _layout_text(obs_layout: int, n_neighbours: int) -> str:
    return "--obs-layout 1" if obs_layout == 1 else f"--obs-layout 2 --n-neighbours {n_neighbours}"


def check_init_from_layout(cfg: TrainConfig) -> None:
    """ValueError unless ``cfg.init_from``'s run was trained on ``cfg``'s observation layout (the network's input
    size and the VecNormalize statistics are the layout's). A run without config.json is not checked."""
    path = os.path.join(cfg.init_from, "config.json")
    if not os.path.exists(path):
        return
    try:
        with open(path) as fh:
            src = TrainConfig.from_json(json.load(fh))
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"--init-from {cfg.init_from}: cannot read its config.json: {exc}") from None
    mine = (cfg.obs_layout, cfg.n_neighbours if cfg.obs_layout == 2 else 0)
    theirs = (src.obs_layout, src.n_neighbours if src.obs_layout == 2 else 0)
    if mine != theirs:
        raise ValueError(f"--init-from {cfg.init_from} was trained with {_layout_text(*theirs)}, this run has "
                         f"{_layout_text(*mine)}; give the same observation layout")  # fmt: skip


def _ppo_kwargs(cfg: TrainConfig):
    import torch

    return dict(
        learning_rate=cfg.learning_rate,
        n_steps=cfg.n_steps,
        batch_size=cfg.batch_size,
        n_epochs=cfg.n_epochs,
        gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clip_range,
        ent_coef=cfg.ent_coef,
        vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm,
        policy_kwargs=dict(
            net_arch=dict(pi=list(cfg.net_arch), vf=list(cfg.net_arch)),
            activation_fn=torch.nn.Tanh,
            log_std_init=cfg.log_std_init,
        ),
        seed=cfg.seed,
        device="cpu",
        verbose=cfg.verbose,
    )


def _run_engine(cfg: TrainConfig, resume: bool) -> str:
    """The engine a run uses: ``cfg.engine``, or with ``resume`` the engine recorded in the run's config.json."""
    if resume:
        try:
            with open(os.path.join(cfg.out_dir, "config.json")) as fh:
                return json.load(fh).get("engine", "sb3")
        except (OSError, ValueError, AttributeError):
            pass
    return cfg.engine


def train(cfg: TrainConfig, resume: bool = False, step_hook=None, export: bool = True) -> str:
    """Train (or, with ``resume``, continue) the run of ``cfg``; returns the run directory.

    ``step_hook(trainer)`` is called at every rollout start (tests use it to request a stop).
    Stops cleanly on SIGINT/SIGTERM: the model, VecNormalize stats and the step count of the last
    complete (trained-on) rollout are saved to ``checkpoint/``; ``resume=True`` continues from there
    with ``reset_num_timesteps=False`` so the final step count equals an uninterrupted run's.
    """
    if _run_engine(cfg, resume) == "rllib":  # temporary dispatch until the engine registry lands
        from agents.engines.rllib import train as _train_rllib

        return _train_rllib(cfg, resume=resume, step_hook=step_hook, export=export)
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(cfg.torch_threads)
    out = cfg.out_dir
    os.makedirs(out, exist_ok=True)
    ckpt = os.path.join(out, CHECKPOINT_DIR)
    cfg_path = os.path.join(out, "config.json")
    if resume:
        if not os.path.exists(os.path.join(ckpt, "state.json")):
            raise FileNotFoundError(f"resume=True but no checkpoint in {ckpt}")
        with open(cfg_path) as fh:
            saved = TrainConfig.from_json(json.load(fh))
        # the run's own config wins, except how long to train and where the run lives
        cfg = dataclasses.replace(saved, total_timesteps=cfg.total_timesteps, out_dir=out,
                                  progress_bar=cfg.progress_bar, verbose=cfg.verbose)  # fmt: skip
    with open(cfg_path, "w") as fh:
        json.dump(cfg.to_json(), fh, indent=2)

    venv = build_env(cfg, monitor_path=os.path.join(out, "monitor.csv"), append_monitor=resume)
    if resume:
        with open(os.path.join(ckpt, "state.json")) as fh:
            state = json.load(fh)
        vecnorm = VecNormalize.load(os.path.join(ckpt, "vecnormalize.pkl"), venv)
        vecnorm.training = True
        model = PPO.load(os.path.join(ckpt, "model.zip"), env=vecnorm, device="cpu")
        model.num_timesteps = int(state["num_timesteps"])
        wall0 = float(state.get("wall_s", 0.0))
    else:
        vecnorm = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0)
        model = PPO("MlpPolicy", vecnorm, tensorboard_log=out, **_ppo_kwargs(cfg))
        wall0 = 0.0
        if cfg.init_from:
            check_init_from_layout(cfg)
            src = PPO.load(os.path.join(cfg.init_from, "model.zip"), device="cpu")
            model.policy.load_state_dict(src.policy.state_dict())
            if cfg.reset_log_std:
                with torch.no_grad():
                    model.policy.log_std.fill_(cfg.log_std_init)
            src_norm = VecNormalize.load(os.path.join(cfg.init_from, "vecnormalize.pkl"), venv)
            vecnorm.obs_rms = src_norm.obs_rms.copy()
    trainer = _Trainer(cfg, model, vecnorm, wall0, step_hook)
    if not resume:
        trainer.last_eval = -(10**18)  # evaluate the initial policy (curve starts at step 0)
    else:
        trainer.last_eval = model.num_timesteps  # the previous run evaluated here already

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, trainer.stop)
        except ValueError:  # not the main thread
            pass
    try:
        remaining = cfg.total_timesteps - model.num_timesteps
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=_make_callback(trainer),
                reset_num_timesteps=False,
                tb_log_name="tb",
                progress_bar=cfg.progress_bar,
            )
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
    if trainer.interrupted:
        # the partial rollout was never trained on: record the last complete one, so nothing is lost or repeated
        trainer.checkpoint(trainer.rollout_start_steps)
        print(f"interrupted at {trainer.rollout_start_steps} steps; checkpoint in {ckpt} (resume with --resume)",
              file=sys.stderr, flush=True)  # fmt: skip
        return out
    n = model.num_timesteps
    trainer.evaluate(n)
    trainer.checkpoint(n)
    model.save(os.path.join(out, "model.zip"))
    vecnorm.save(os.path.join(out, "vecnormalize.pkl"))
    with open(os.path.join(out, "result.json"), "w") as fh:
        json.dump({"num_timesteps": int(n), "wall_s": trainer.wall()}, fh, indent=2)
    if export:
        from agents.policy import export_policy

        ec = cfg.env_config()
        meta = {"train_config": cfg.to_json(), "num_timesteps": int(n), "wall_s": trainer.wall(),
                "action_mode": cfg.action_mode, "control_dt": ec.control_dt, "env_substeps": ec.substeps,
                "residual": cfg.residual, "residual_scale": cfg.residual_scale if cfg.residual else 0.0,
                "residual_gate_m": cfg.residual_gate_m if cfg.residual else 0.0}  # fmt: skip
        export_policy(model, vecnorm, meta, os.path.join(out, "policy.npz"), config=ec)
    return out


# ----------------------------------------------------------------------------- command line


def field_docs(cls=None) -> dict:
    """Field name -> the docstring written under it in the dataclass body (CleanRL ``Args`` style)."""
    import ast
    import inspect
    import textwrap

    cls = cls or TrainConfig
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = " ".join(str(b.value.value).split())
    return docs


class UsageError(Exception):
    """A user error on the command line: printed as one line on stderr, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of argparse's usage block (the exit status stays 2)
        raise UsageError(f"{message} (see --help)")


def _int_arg(text: str) -> int:
    """An int, also written as a float literal (2.5e6); 2.5 is refused rather than truncated."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not (math.isfinite(v) and v == int(v)):
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    return int(v)


def _int_list_arg(text: str) -> tuple:
    try:
        return tuple(_int_arg(x) for x in text.split(","))
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _json_object_arg(text: str) -> dict:
    try:
        v = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc.msg} at char {exc.pos}): {text!r}") from None
    if not isinstance(v, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object {{...}}, got {text!r}")
    return v


_int_arg.__name__ = "integer"
_int_list_arg.__name__ = "integer list"
_json_object_arg.__name__ = "JSON object"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="python -m agents.train",
        description="Train PPO / residual followers (flags are the TrainConfig fields)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        allow_abbrev=False,  # a misspelt flag is an error, not silently another flag
    )
    defaults = TrainConfig()
    try:
        docs = field_docs()
    except (OSError, TypeError, SyntaxError):  # no source available
        docs = {}
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("extra",):
            continue
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        doc = docs.get(f.name, "").replace("%", "%%")
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=doc)
        elif f.name in ("net_arch", "eval_seeds"):
            p.add_argument(flag, type=_int_list_arg, default=default, help=doc + " (comma separated ints)")
        elif f.name == "random_options":
            p.add_argument(flag, type=_json_object_arg, default={}, help=doc + " (JSON)")
        elif f.name in ("duration", "init_from", "scenario_file"):
            p.add_argument(flag, type=float if f.name == "duration" else str, default=default, help=doc,
                           metavar="PATH" if f.name != "duration" else None)  # fmt: skip
        elif isinstance(default, int):
            p.add_argument(flag, type=_int_arg, default=default, help=doc)
        elif isinstance(default, float):
            p.add_argument(flag, type=float, default=default, help=doc)
        else:
            p.add_argument(flag, default=default, help=doc)
    p.add_argument("--out", dest="out_dir", default=argparse.SUPPRESS, help="alias of --out-dir")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    p.add_argument("--export", default=None, help="also copy the exported policy.npz here")
    p.add_argument("--curve", default=None, help="also copy curve.csv here")
    p.add_argument("--debug", action="store_true", help="show tracebacks of user errors")
    return p


def preflight(cfg: TrainConfig, resume: bool) -> TrainConfig:
    """Every check of a user's request that needs no training: raises UsageError (one line) on the first
    problem. Returns the config the run will use (with ``resume``, the run's own, as :func:`train` does)."""
    out = cfg.out_dir
    engine = _run_engine(cfg, resume)
    if engine == "rllib":
        try:
            from agents.engines.rllib import EXECUTION_FIELDS, check_config
        except ImportError as exc:
            raise UsageError(f"--engine rllib needs Ray RLlib, the 'rllib' extra (pip install -e \".[rl,rllib]\" in a "
                             f"venv of its own, README: Training on Ray RLlib): {exc}") from None  # fmt: skip
    if resume:
        ckpt = os.path.join(out, CHECKPOINT_DIR)
        state = os.path.join(ckpt, "state.json")
        if not os.path.exists(state):
            raise UsageError(f"--resume: no checkpoint in {out} ({state} does not exist); start the run without "
                             f"--resume, or give the --out of an interrupted run")  # fmt: skip
        for name in ("model.zip", "vecnormalize.pkl") if engine == "sb3" else ("algo",):
            if not os.path.exists(os.path.join(ckpt, name)):
                raise UsageError(f"--resume: the checkpoint in {ckpt} is incomplete ({name} is missing)")
        try:
            with open(os.path.join(out, "config.json")) as fh:
                saved = TrainConfig.from_json(json.load(fh))
            with open(state) as fh:
                int(json.load(fh)["num_timesteps"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise UsageError(f"--resume: cannot read the run's config.json / state.json in {out}: {exc}") from None
        if engine == "rllib":
            cfg = dataclasses.replace(saved, **{k: getattr(cfg, k) for k in EXECUTION_FIELDS})
        else:
            cfg = dataclasses.replace(saved, total_timesteps=cfg.total_timesteps, out_dir=out,
                                      progress_bar=cfg.progress_bar, verbose=cfg.verbose)  # fmt: skip
    if engine == "rllib":
        try:
            check_config(cfg)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if cfg.init_from and not resume:
        for name in ("model.zip", "vecnormalize.pkl"):
            if not os.path.exists(os.path.join(cfg.init_from, name)):
                raise UsageError(f"--init-from {cfg.init_from}: {name} is missing (a finished training run "
                                 f"directory is expected)")  # fmt: skip
        try:
            check_init_from_layout(cfg)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    if cfg.scenario_file is not None and not os.path.isfile(cfg.scenario_file):
        raise UsageError(f"--scenario-file {cfg.scenario_file}: no such file")
    try:
        ec = cfg.env_config()  # scenario names, the random family's values, a scenario file's contents
    except (ValueError, TypeError) as exc:
        raise UsageError(str(exc).splitlines()[0] if str(exc) else type(exc).__name__) from None
    if cfg.single and ec.n_followers != 1:
        raise UsageError("--single needs a registered scenario or a scenario file")
    return cfg


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    prog = "python -m agents.train"
    try:
        args = build_parser().parse_args(argv)
        kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig) if hasattr(args, f.name)}
        try:
            cfg = TrainConfig(**kw)
        except (ValueError, TypeError) as exc:
            raise UsageError(str(exc)) from None
        preflight(cfg, args.resume)
    except UsageError as exc:
        if debug:
            raise
        print(f"{prog}: error: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
        return 2
    t0 = time.perf_counter()
    out = train(cfg, resume=args.resume)
    print(f"run {out}: {time.perf_counter() - t0:.1f} s wall this session", flush=True)
    import shutil

    if args.export and os.path.exists(os.path.join(out, "policy.npz")):
        os.makedirs(os.path.dirname(args.export) or ".", exist_ok=True)
        shutil.copy(os.path.join(out, "policy.npz"), args.export)
        print(f"exported {args.export}")
    if args.curve and os.path.exists(os.path.join(out, "curve.csv")):
        shutil.copy(os.path.join(out, "curve.csv"), args.curve)
    return 0


if __name__ == "__main__":
    sys.exit(main())
