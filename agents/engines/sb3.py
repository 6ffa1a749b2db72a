"""The SB3 engine: shared-policy PPO (or another :mod:`agents.algorithms` entry) in this process.

Every follower of every scenario is one SB3 environment (:class:`agents.sb3_vec.FormationVecEnv`, parameter
sharing). The environment stack (:func:`build_env`)::

    FormationVecEnv -> [AbsErrorReward] -> [LawVecEnv] -> [FollowersOnly] -> [RepeatVecEnv]
        -> [the algorithm's wrapper] -> VecMonitor -> TrainingReward -> VecNormalize

(:class:`LawVecEnv` for a residual, or with ``policy_input="estimated"``: the network then reads the law's
leader estimate, and a residual is composed from the same estimate. :class:`FollowersOnly` with
``neighbours="followers"``: the network's neighbour block without the leader.)

Residual mode: the policy's action is a bounded correction of the three-input Lyapunov law,
``action = clip(lyapunov_3in(obs) + residual_scale * policy_action, -1, 1)``, the baseline computed from the raw
(unnormalised) observation by :class:`LawVecEnv`, below VecNormalize. VecMonitor logs the env's own
reward; :class:`TrainingReward` is what PPO optimises.

The run directory holds ``config.json``, TensorBoard logs (``tb_*``), ``monitor.csv`` (a resumed run appends to
it, its ``t`` continuing), ``curve.csv`` (:func:`agents.engines.common.held_out_eval` of the deterministic policy
every ``eval_every`` steps, as exported), ``checkpoint/`` (model zip + VecNormalize statistics + ``state.json``;
every ``checkpoint_every`` steps and on SIGINT/SIGTERM) and, when training completes, ``model.zip``,
``vecnormalize.pkl``, ``result.json`` and ``policy.npz`` (:mod:`agents.policy`). A checkpoint records the last
complete, trained-on rollout, so that a resumed run ends with the step count of an uninterrupted one.
"""

from __future__ import annotations

import copy
import csv
import json
import os
import sys
import tempfile
import time

import numpy as np
import stable_baselines3
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import ResultsWriter
from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor, VecNormalize

from agents import algorithms
from agents.engines.common import (
    StopFlag,
    append_curve,
    check_init_from_layout,
    curve_row,
    held_out_eval,
    policy_meta,
    resumed_config,
    signals_to,
)
from agents.policy import NumpyPolicy, estimated_input, export_policy, residual_action
from agents.progress import StatusLine, shows_bar
from agents.sb3_vec import FormationVecEnv
from auvform_env.perceive import NB0, followers_only

CHECKPOINT_DIR = "checkpoint"
CHECKPOINT_FILES = ("state.json", "model.zip", "vecnormalize.pkl")

# ----------------------------------------------------------------------------- the environment stack


class LawVecEnv(VecEnvWrapper):
    """The three-input Lyapunov law beside the network, on the raw (unnormalised) observation, for a residual
    policy and/or a network that reads the law's leader estimate (:attr:`TrainConfig.policy_input` "estimated").

    Every control period the law (:class:`baselines.brains.LyapunovFollower`; under sensing on layout 2 its
    estimator runs) reads the raw observation. With ``estimated``, :func:`agents.policy.estimated_input` is what
    goes up, terminal observations included (through a copy of the estimator, whose rows go on into the new
    episode), and a follower with no leader pose yet gets the zero action; otherwise the observation goes up as
    it is. With ``residual`` = (scale, gate_m) the action is :func:`agents.policy.residual_action` of the law's
    on that same input, exactly as :class:`~agents.policy.NumpyPolicy` composes it at evaluation.
    """

    def __init__(self, venv, env_config, residual=None, estimated: bool = False):
        from baselines.brains import LyapunovFollower

        super().__init__(venv)
        self.law = LyapunovFollower("three-input", config=env_config)
        self.layout = env_config.layout
        self.residual = residual
        self.estimated = bool(estimated)
        self._base = self._est = self._x = None

    def _read(self, raw):
        self._base, self._est = self.law.act_and_estimate(raw)
        self._x = estimated_input(raw, self._est, self.layout) if self.estimated else raw
        return self._x

    def reset(self):
        self.law.reset()
        return self._read(self.venv.reset())

    def step_async(self, actions):
        a = np.asarray(actions)
        if self.residual is not None:
            a = residual_action(self._base, a, self.residual[0], self._x, self.residual[1])
        if self.estimated:
            a = np.where(self._est.hold[:, None], 0.0, a).astype(np.float32)
        self.venv.step_async(a)

    def step_wait(self):
        raw, rew, done, infos = self.venv.step_wait()  # after auto-reset: the new episode's first observation
        ended = [i for i, info in enumerate(infos) if "terminal_observation" in info] if self.estimated else []
        if ended:
            final = raw.copy()
            final[ended] = [infos[i]["terminal_observation"] for i in ended]
            x = estimated_input(final, copy.deepcopy(self.law._estimator)(np.asarray(final, float)), self.layout)
            for i in ended:
                infos[i]["terminal_observation"] = x[i]
        return self._read(raw), rew, done, infos


class FollowersOnly(VecEnvWrapper):
    """The network's neighbour block without the leader (:attr:`TrainConfig.neighbours` "followers"): every
    observation, terminal ones included, through :func:`auvform_env.perceive.followers_only` to the network's
    ``layout`` (the env below perceives one slot more), exactly as :class:`~agents.policy.NumpyPolicy` reads it."""

    def __init__(self, venv, layout):
        super().__init__(venv, observation_space=layout.space())
        self.k = layout.n_neighbours

    def reset(self):
        return followers_only(self.venv.reset(), self.k)

    def step_wait(self):
        obs, rew, done, infos = self.venv.step_wait()
        ended = [i for i, info in enumerate(infos) if "terminal_observation" in info]
        if ended:  # one batched call for every env that ended this step
            final = followers_only(np.stack([infos[i]["terminal_observation"] for i in ended]), self.k)
            for i, x in zip(ended, final):
                infos[i]["terminal_observation"] = x
        return followers_only(obs, self.k), rew, done, infos


class AbsErrorReward(VecEnvWrapper):
    """Training-only shaping directly above FormationVecEnv: ``reward - weight * |e_xy|`` every control period
    (:attr:`TrainConfig.abs_error_weight`; |e_xy| the true position error the env's step reported). Eq. 24's
    -e^2 has a vanishing gradient at the slot; the |e| term does not."""

    def __init__(self, venv, weight: float):
        super().__init__(venv)
        self.weight = float(weight)

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rew, done, infos = self.venv.step_wait()
        err = self.venv.last_position_error
        return obs, (rew - self.weight * err).astype(np.float32), done, infos


class RepeatVecEnv(VecEnvWrapper):
    """Each action is applied for ``k`` consecutive env steps (rewards summed; an episode end stops the repeat).

    The environments of a FormationVecEnv end on one schedule only per scenario, so every env is stepped k
    times and one whose episode ended inside the repeat returns that end (done, terminal info) and the first
    observation of its new episode; the steps after the end in that window are the new episode's first steps
    under the held action (at most k - 1 of them).
    """

    def __init__(self, venv, k: int):
        super().__init__(venv)
        self.k = int(k)
        self._actions = None

    def reset(self):
        return self.venv.reset()

    def step_async(self, actions):
        self._actions = actions

    def step_wait(self):
        total = done_any = infos_out = None
        for _ in range(self.k):
            obs, rew, done, infos = self.venv.step(self._actions)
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


class TrainingReward(VecEnvWrapper):
    """What PPO optimises (above VecMonitor, which logs the env's own reward): ``scale * (reward - penalty on an
    early termination)``; early terminations optionally bootstrapped like truncations."""

    def __init__(self, venv, scale: float, bootstrap: bool, penalty: float):
        super().__init__(venv)
        self.scale, self.bootstrap, self.penalty = scale, bootstrap, penalty

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rew, done, infos = self.venv.step_wait()
        rew = np.asarray(rew, dtype=np.float32).copy()
        for i in np.flatnonzero(done):
            info = infos[i]
            if not info.get("TimeLimit.truncated", False):
                rew[i] -= self.penalty
                if self.bootstrap:
                    info["TimeLimit.truncated"] = True
        return obs, rew * self.scale, done, infos


ERROR_DIMS = (0, 1)
"""e_x, e_y: the first two entries of every observation layout (auvform_env.observe)"""
NEIGHBOUR_START = NB0  # the first entry of layout 2's neighbour block


class GainVecNormalize(VecNormalize):
    """VecNormalize whose normalised e_x, e_y are multiplied by ``obs_gain`` (:attr:`TrainConfig.error_obs_gain`)
    and whose normalised layout-2 neighbour block (entries 19 on) by ``neighbour_gain``
    (:attr:`TrainConfig.neighbour_obs_gain`), before the clip. :func:`exported_obs_var` folds the gains into the
    variance that :func:`agents.policy.export_policy` writes: ``(var + eps) / gain^2 - eps``, so that the policy
    file's ``(x - mean) / sqrt(obs_var + eps)`` is exactly this normalisation."""

    def __init__(self, venv, obs_gain: float = 1.0, neighbour_gain: float = 1.0, **kwargs):
        super().__init__(venv, **kwargs)
        self.obs_gain = float(obs_gain)
        self.neighbour_gain = float(neighbour_gain)

    def gain_vector(self, dim: int) -> np.ndarray:
        g = np.ones(dim)
        g[list(ERROR_DIMS)] = self.obs_gain
        if dim > NEIGHBOUR_START:  # a layout-2 observation with neighbour slots (layout 1 has 15 entries)
            g[NEIGHBOUR_START:] = getattr(self, "neighbour_gain", 1.0)  # statistics saved before the option: 1
        return g

    def _normalize_obs(self, obs, obs_rms):
        z = (obs - obs_rms.mean) / np.sqrt(obs_rms.var + self.epsilon) * self.gain_vector(obs_rms.mean.shape[-1])
        return np.clip(z, -self.clip_obs, self.clip_obs)

    def _unnormalize_obs(self, obs, obs_rms):
        return obs / self.gain_vector(obs_rms.mean.shape[-1]) * np.sqrt(obs_rms.var + self.epsilon) + obs_rms.mean

    def exported_obs_var(self) -> np.ndarray:
        var = np.asarray(self.obs_rms.var, dtype=np.float64)
        g = self.gain_vector(var.shape[-1])
        return (var + self.epsilon) / g**2 - self.epsilon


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
    keep = append and os.path.exists(path) and os.path.getsize(path) > 0
    if keep:
        venv.t_start -= _monitor_elapsed(path)
    venv.results_writer = ResultsWriter(path, header={"t_start": venv.t_start, "env_id": "None"},
                                        override_existing=not keep)  # fmt: skip
    return venv


def build_env(cfg, monitor_path: str | None = None, append_monitor: bool = False):
    """The environment stack of the module docstring, without VecNormalize.

    ``append_monitor``: add to an existing ``monitor_path`` (a resumed run) rather than overwrite it.
    """
    ec = cfg.env_config()
    venv = FormationVecEnv(ec, cfg.num_scenarios)
    venv.seed(cfg.seed)
    if getattr(cfg, "abs_error_weight", 0.0) > 0:
        venv = AbsErrorReward(venv, cfg.abs_error_weight)
    estimated = getattr(cfg, "policy_input", "observed") == "estimated"
    if cfg.residual or estimated:
        venv = LawVecEnv(venv, ec, (cfg.residual_scale, cfg.residual_gate_m) if cfg.residual else None, estimated)
    if getattr(cfg, "neighbours", "all") == "followers":
        venv = FollowersOnly(venv, cfg.network_config().layout)
    if cfg.action_repeat > 1:
        venv = RepeatVecEnv(venv, cfg.action_repeat)
    venv = VecMonitor(algorithms.get(cfg.algorithm).wrap(venv, ec))
    if monitor_path is not None:
        _attach_monitor_file(venv, monitor_path, append_monitor)
    return TrainingReward(venv, cfg.reward_scale, cfg.bootstrap_terminations, cfg.termination_penalty)


# ----------------------------------------------------------------------------- the model


def _sb3_class(cfg):
    return getattr(stable_baselines3, algorithms.get(cfg.algorithm).sb3_class)


class LinearLR:
    """SB3 learning-rate schedule: ``start`` at progress_remaining 1 (the run's first step), ``end`` at 0 (its
    total_timesteps; the last rollout, rounded up past it, stays at ``end``). A module-level class, so that
    model.zip pickles it by reference and a resumed run gets the same schedule."""

    def __init__(self, start: float, end: float):
        self.start, self.end = float(start), float(end)

    def __call__(self, progress_remaining: float) -> float:
        p = min(max(float(progress_remaining), 0.0), 1.0)
        return self.end + (self.start - self.end) * p


def learning_rate(cfg):
    """SB3's ``learning_rate`` for ``cfg``: the constant, or :class:`LinearLR` with ``learning_rate_final``."""
    final = getattr(cfg, "learning_rate_final", None)
    return cfg.learning_rate if final is None else LinearLR(cfg.learning_rate, final)


def _new_model(cfg, vecnorm):
    """A fresh model of ``cfg``'s algorithm: its policy from the algorithm entry, the shared hyper-parameters."""
    shared = dict(net_arch=dict(pi=list(cfg.net_arch), vf=list(cfg.net_arch)), activation_fn=torch.nn.Tanh,
                  log_std_init=cfg.log_std_init)  # fmt: skip
    policy, policy_kwargs = algorithms.get(cfg.algorithm).policy(cfg.network_config().layout.dim, shared)
    return _sb3_class(cfg)(
        policy, vecnorm, tensorboard_log=cfg.out_dir, policy_kwargs=policy_kwargs, learning_rate=learning_rate(cfg),
        n_steps=cfg.n_steps, batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma,
        gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
        max_grad_norm=cfg.max_grad_norm, seed=cfg.seed, device="cpu", verbose=cfg.verbose,
    )  # fmt: skip


def _start(cfg, venv):
    """(model, VecNormalize) of a new run; with ``init_from``, that run's policy and observation statistics."""
    gain, nb_gain = getattr(cfg, "error_obs_gain", 1.0), getattr(cfg, "neighbour_obs_gain", 1.0)
    if gain == 1 and nb_gain == 1:
        vecnorm = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=10.0)
    else:
        vecnorm = GainVecNormalize(venv, obs_gain=gain, neighbour_gain=nb_gain, norm_obs=True, norm_reward=False,
                                   clip_obs=10.0)  # fmt: skip
    model = _new_model(cfg, vecnorm)
    if cfg.init_from:
        check_init_from_layout(cfg)
        src = _sb3_class(cfg).load(os.path.join(cfg.init_from, "model.zip"), device="cpu")
        model.policy.load_state_dict(src.policy.state_dict())
        if cfg.reset_log_std:
            with torch.no_grad():
                model.policy.log_std.fill_(cfg.log_std_init)
        src_norm = VecNormalize.load(os.path.join(cfg.init_from, "vecnormalize.pkl"), venv)
        vecnorm.obs_rms = src_norm.obs_rms.copy()
    return model, vecnorm


def _resume(cfg, venv):
    """(model, VecNormalize, wall time so far) from the run's checkpoint, at its step count."""
    ckpt = os.path.join(cfg.out_dir, CHECKPOINT_DIR)
    with open(os.path.join(ckpt, "state.json")) as fh:
        state = json.load(fh)
    vecnorm = VecNormalize.load(os.path.join(ckpt, "vecnormalize.pkl"), venv)
    vecnorm.training = True
    model = _sb3_class(cfg).load(os.path.join(ckpt, "model.zip"), env=vecnorm, device="cpu")
    model.num_timesteps = int(state["num_timesteps"])
    return model, vecnorm, float(state.get("wall_s", 0.0))


def check(cfg, resume: bool) -> None:
    """FileNotFoundError / ValueError (one line) unless the run's SB3 files are there: with ``resume`` a complete,
    readable checkpoint in ``cfg.out_dir``, with ``init_from`` that run's final model and statistics."""
    if resume:
        ckpt = os.path.join(cfg.out_dir, CHECKPOINT_DIR)
        for name in CHECKPOINT_FILES:
            if not os.path.exists(os.path.join(ckpt, name)):
                what = "no checkpoint" if name == "state.json" else f"an incomplete checkpoint ({name} is missing)"
                raise FileNotFoundError(f"--resume: {what} in {ckpt}; start the run without --resume, or give the "
                                        f"--out of an interrupted run")  # fmt: skip
        try:
            with open(os.path.join(ckpt, "state.json")) as fh:
                int(json.load(fh)["num_timesteps"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"--resume: cannot read {os.path.join(ckpt, 'state.json')}: {exc}") from None
    elif cfg.init_from:
        for name in ("model.zip", "vecnormalize.pkl"):
            if not os.path.exists(os.path.join(cfg.init_from, name)):
                raise FileNotFoundError(f"--init-from {cfg.init_from}: {name} is missing (a finished training run "
                                        f"directory is expected)")  # fmt: skip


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


# ----------------------------------------------------------------------------- the training loop


class _Trainer:
    """The run's state between rollouts: checkpoints, held-out evaluations, what the user sees, the stop flag."""

    def __init__(self, cfg, model, vecnorm, wall0: float, step_hook=None):
        self.cfg = cfg
        self.model = model
        self.vecnorm = vecnorm
        self.stop = StopFlag()
        self.interrupted = False
        self.rollout_start_steps = model.num_timesteps
        self.last_ckpt = model.num_timesteps
        self.last_eval = -(10**18)
        self.t0 = time.perf_counter()
        self.wall0 = wall0
        self.step_hook = step_hook
        self.curve_path = os.path.join(cfg.out_dir, "curve.csv")
        self.bar = shows_bar(cfg.progress_bar)
        self.status = None
        if not self.bar and cfg.status_every:
            self.status = StatusLine(cfg.total_timesteps, cfg.status_every, start=model.num_timesteps)
        self.rms = None  # the latest held-out steady RMS, for the status line

    def wall(self):
        return self.wall0 + time.perf_counter() - self.t0

    def checkpoint(self, n):
        _save_checkpoint(self.model, self.vecnorm, self.cfg.out_dir, n, self.wall())
        self.last_ckpt = n

    def brain(self, n):
        """The deterministic policy exactly as it would be exported now: a round trip through a policy file."""
        with tempfile.TemporaryDirectory() as d:
            path = export_policy(self.model, self.vecnorm, policy_meta(self.cfg, n, self.wall()),
                                 os.path.join(d, "policy.npz"), config=self.cfg.network_config())  # fmt: skip
            return NumpyPolicy.load(path, config=self.cfg.env_config())

    def evaluate(self, n):
        self.last_eval = n
        scores = held_out_eval(self.brain(n), self.cfg)
        episodes = self.model.ep_info_buffer  # None before the first learn()
        train_return = float(np.mean([ep["r"] for ep in episodes])) if episodes else float("nan")
        row = curve_row(self.cfg, n, self.wall(), scores, train_return)
        append_curve(self.curve_path, row)
        for name in ("eval_return_mean", "eval_steady_rms_mean", "f1_steady_rms_max"):
            self.model.logger.record(f"eval/{name}", row[name])
        self.rms = row["eval_steady_rms_mean"]
        if self.cfg.verbose:
            print(f"[eval] {row}", flush=True)

    def at_rollout_start(self, n):
        self.rollout_start_steps = n
        cfg = self.cfg
        if cfg.checkpoint_every and n - self.last_ckpt >= cfg.checkpoint_every:
            self.checkpoint(n)
        if cfg.eval_every and n - self.last_eval >= cfg.eval_every:
            self.evaluate(n)
        if self.status is not None:
            self.status.update(n, self.rms)
        if self.step_hook is not None:
            self.step_hook(self)

    def finish(self, n):
        """The end of a complete run: the final evaluation, checkpoint and status line."""
        self.evaluate(n)
        self.checkpoint(n)
        if self.status is not None:
            self.status.finish(n, self.rms)


class _Callback(BaseCallback):
    """Checkpoints, evaluations and status lines at rollout boundaries; stops when the stop flag is set."""

    def __init__(self, trainer: _Trainer):
        super().__init__()
        self.trainer = trainer

    def _on_rollout_start(self):
        self.trainer.at_rollout_start(self.model.num_timesteps)

    def _on_step(self):
        if self.trainer.stop.requested:
            self.trainer.interrupted = True
            return False
        return True


def train(cfg, resume: bool = False, step_hook=None, export: bool = True) -> str:
    """Train (or, with ``resume``, continue) the run of ``cfg``; returns the run directory.

    ``step_hook(trainer)`` is called at every rollout start (tests use it to request a stop).
    Stops cleanly on SIGINT/SIGTERM: the model, VecNormalize stats and the step count of the last
    complete (trained-on) rollout are saved to ``checkpoint/``; ``resume=True`` continues from there
    with ``reset_num_timesteps=False`` so the final step count equals an uninterrupted run's.
    """
    torch.set_num_threads(cfg.torch_threads)
    out = cfg.out_dir
    check(cfg, resume)
    if resume:
        cfg = resumed_config(cfg)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "config.json"), "w") as fh:
        json.dump(cfg.to_json(), fh, indent=2)
    venv = build_env(cfg, monitor_path=os.path.join(out, "monitor.csv"), append_monitor=resume)
    model, vecnorm, wall0 = _resume(cfg, venv) if resume else (*_start(cfg, venv), 0.0)
    trainer = _Trainer(cfg, model, vecnorm, wall0, step_hook)
    # a new run evaluates its initial policy (the curve starts at step 0); a resumed one was evaluated there
    trainer.last_eval = model.num_timesteps if resume else -(10**18)
    with signals_to(trainer.stop):
        remaining = cfg.total_timesteps - model.num_timesteps
        if remaining > 0:
            model.learn(total_timesteps=remaining, callback=_Callback(trainer), reset_num_timesteps=False,
                        tb_log_name="tb", progress_bar=trainer.bar)  # fmt: skip
    if trainer.interrupted:
        # the partial rollout was never trained on: record the last complete one, so nothing is lost or repeated
        trainer.checkpoint(trainer.rollout_start_steps)
        print(f"interrupted at {trainer.rollout_start_steps} steps; checkpoint in {os.path.join(out, CHECKPOINT_DIR)} "
              f"(resume with --resume)", file=sys.stderr, flush=True)  # fmt: skip
        return out
    n = model.num_timesteps
    trainer.finish(n)
    model.save(os.path.join(out, "model.zip"))
    vecnorm.save(os.path.join(out, "vecnormalize.pkl"))
    with open(os.path.join(out, "result.json"), "w") as fh:
        json.dump({"num_timesteps": int(n), "wall_s": trainer.wall()}, fh, indent=2)
    if export:
        export_policy(model, vecnorm, policy_meta(cfg, n, trainer.wall()), os.path.join(out, "policy.npz"),
                      config=cfg.network_config())  # fmt: skip
    return out
