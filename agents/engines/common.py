"""What every engine shares: the held-out evaluation behind ``curve.csv``, resuming, the exported policy's record.

Held-out evaluation (:func:`held_out_eval`) runs the policy being trained, wrapped as a follower brain (``act``,
``reset``; e.g. its actor exported to a :class:`~agents.policy.NumpyPolicy`), through the episode runner and
scorer of ``auvform evaluate`` (:func:`agents.evaluate.run_episode`, :func:`agents.evaluate.score_trajectory`):
the same environment, the same true-state trajectory, the same steady RMS definition as an evaluation of the
finished policy file. The episodes (:func:`held_out_episodes`) are, for a run on the random family, for each of
``eval_seeds`` the ``eval_scenarios`` scenarios the training environment draws for ``reset(seed)`` (the training
scenarios come from ``seed``, so these are never trained on); for a registered scenario or a scenario file, one
episode of it from ``eval_seeds[0]``. With ``eval_f1``, Formation 1 under the run's limits is scored too. A run
with the CBF filter is evaluated under it (``NAME+cbf``).

The engines import nothing of :mod:`agents.train` (which imports them): a saved ``config.json`` is read by the
class of the config in hand (``type(cfg).from_json``).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import signal

import numpy as np

CURVE_FIELDS = ("timesteps", "control_periods", "wall_s", "eval_return_mean", "eval_steady_rms_mean",
                "f1_steady_rms_max", "f1_return_mean", "train_ep_return_mean")  # fmt: skip
THIS_INVOCATION = ("total_timesteps", "out_dir", "progress_bar", "status_every", "verbose", "num_env_runners",
                   "address")
"""what a resumed run takes from the command that resumes it; everything else is the run's own config.json"""


# ----------------------------------------------------------------------------- held-out evaluation


def held_out_episodes(cfg) -> list:
    """[(Scenario, episode seed)] of the held-out evaluation (module docstring); the seed drives the sensors."""
    from auvform_env.batch import FormationBatch

    ec = cfg.env_config()
    if cfg.is_random:
        draws = [(s, cfg.eval_scenarios) for s in cfg.eval_seeds]
    else:
        draws = [(cfg.eval_seeds[0] if cfg.eval_seeds else 0, 1)]
    episodes = []
    for seed, n in draws:
        batch = FormationBatch(ec, n)
        batch.reset(seed=int(seed))
        for b, scenario in enumerate(batch.scenarios):
            episodes.append((scenario, int(np.random.SeedSequence([int(seed), b]).generate_state(1)[0])))
    return episodes


def _score(brain, scenario, seed: int, cfg) -> dict:
    from agents.evaluate import run_episode, score_trajectory

    ec = cfg.env_config()
    lay = ec.layout
    traj, ep = run_episode(brain, scenario, seed, cfg.limits, cfg.action_mode, name="held-out",
                           obs_layout=lay.version, n_neighbours=lay.n_neighbours, sensing=ec.sensing)
    return score_trajectory(traj, ep)


def _nanmean(values) -> float:
    v = np.asarray(values, dtype=float)
    return float(np.mean(v[np.isfinite(v)])) if np.isfinite(v).any() else float("nan")


def _under_the_runs_filter(brain, cfg):
    from agents.evaluate import Filtered

    return Filtered(brain, "held-out+cbf") if cfg.safety_filter == "cbf" else brain


def held_out_scores(brain, cfg) -> list:
    """:func:`agents.evaluate.score_trajectory` rows of ``brain`` on :func:`held_out_episodes`, one per episode."""
    brain = _under_the_runs_filter(brain, cfg)
    return [_score(brain, scenario, seed, cfg) for scenario, seed in held_out_episodes(cfg)]


def held_out_eval(brain, cfg) -> dict:
    """The held-out columns of ``curve.csv`` for ``brain`` (deterministic; ``act(obs (N, D)) -> (N, 3)``, ``reset``):

    ``eval_return_mean`` (per follower) and ``eval_steady_rms_mean`` (mean over followers and episodes, episodes
    that ended early left out) over :func:`held_out_episodes`; with ``cfg.eval_f1``, ``f1_steady_rms_max`` (worst
    follower; NaN if the episode ended early) and ``f1_return_mean`` on Formation 1, else NaN.
    """
    from agents.evaluate import episode_scenario

    rows = held_out_scores(brain, cfg)
    out = {"eval_return_mean": _nanmean([r["return_per_follower"] for r in rows]),
           "eval_steady_rms_mean": _nanmean([r["steady_rms_mean_m"] for r in rows]),
           "f1_steady_rms_max": float("nan"), "f1_return_mean": float("nan")}  # fmt: skip
    if cfg.eval_f1:
        f1 = _score(_under_the_runs_filter(brain, cfg), episode_scenario("F1", 0, cfg.limits), 0, cfg)
        out.update(f1_steady_rms_max=f1["steady_rms_m"], f1_return_mean=f1["return_per_follower"])
    return out


def curve_row(cfg, timesteps: int, wall_s: float, scores: dict, train_ep_return_mean: float) -> dict:
    """One ``curve.csv`` row: the step count, wall time, :func:`held_out_eval`'s ``scores`` and the mean return of
    the recent training episodes."""
    return {"timesteps": int(timesteps), "control_periods": int(timesteps) * cfg.action_repeat,
            "wall_s": round(wall_s, 2), **scores, "train_ep_return_mean": float(train_ep_return_mean)}  # fmt: skip


def append_curve(path: str, row: dict) -> None:
    """Append ``row`` to ``curve.csv`` at ``path`` (header first when the file is new)."""
    new = not os.path.exists(path)
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CURVE_FIELDS)
        if new:
            w.writeheader()
        w.writerow(row)


# ----------------------------------------------------------------------------- resuming and fine-tuning


def resumed_config(cfg):
    """The config of the run in ``cfg.out_dir`` (its ``config.json``) with :data:`THIS_INVOCATION` from ``cfg``.

    FileNotFoundError / ValueError (one line) when the run directory has no readable ``config.json``.
    """
    path = os.path.join(cfg.out_dir, "config.json")
    if not os.path.exists(path):
        raise FileNotFoundError(f"--resume: no checkpoint in {cfg.out_dir} ({path} does not exist); start the run "
                                f"without --resume, or give the --out of an interrupted run")  # fmt: skip
    try:
        with open(path) as fh:
            saved = type(cfg).from_json(json.load(fh))
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"--resume: cannot read the run's config.json in {cfg.out_dir}: {exc}") from None
    return dataclasses.replace(saved, **{k: getattr(cfg, k) for k in THIS_INVOCATION})


def _layout_text(obs_layout: int, n_neighbours: int) -> str:
    return "--obs-layout 1" if obs_layout == 1 else f"--obs-layout 2 --n-neighbours {n_neighbours}"


def check_init_from_layout(cfg) -> None:
    """ValueError unless ``cfg.init_from``'s run was trained with ``cfg``'s algorithm, observation layout,
    error_obs_gain and neighbour_obs_gain (the networks' input sizes and the VecNormalize statistics are theirs).
    A run without config.json is not checked."""
    path = os.path.join(cfg.init_from, "config.json")
    if not os.path.exists(path):
        return
    try:
        with open(path) as fh:
            src = type(cfg).from_json(json.load(fh))
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"--init-from {cfg.init_from}: cannot read its config.json: {exc}") from None
    if src.algorithm != cfg.algorithm:  # mappo's critic reads more than the observation: not ppo's networks
        raise ValueError(f"--init-from {cfg.init_from} was trained with --algorithm {src.algorithm}, this run has "
                         f"--algorithm {cfg.algorithm}; give the same algorithm")  # fmt: skip
    for name in ("error_obs_gain", "neighbour_obs_gain"):
        gains = (getattr(src, name, 1.0), getattr(cfg, name, 1.0))
        flag = "--" + name.replace("_", "-")
        if gains[0] != gains[1]:  # the policy's first layer was trained on inputs of the source run's gain
            raise ValueError(f"--init-from {cfg.init_from} was trained with {flag} {gains[0]:g}, this run has "
                             f"{flag} {gains[1]:g}; give the same gain")  # fmt: skip
    mine = (cfg.obs_layout, cfg.n_neighbours if cfg.obs_layout == 2 else 0)
    theirs = (src.obs_layout, src.n_neighbours if src.obs_layout == 2 else 0)
    if mine != theirs:
        raise ValueError(f"--init-from {cfg.init_from} was trained with {_layout_text(*theirs)}, this run has "
                         f"{_layout_text(*mine)}; give the same observation layout")  # fmt: skip


# ----------------------------------------------------------------------------- the exported policy


def policy_meta(cfg, num_timesteps: int, wall_s: float) -> dict:
    """The training record of an exported policy (:func:`agents.policy.export_policy`'s ``meta``)."""
    ec = cfg.env_config()
    return {"train_config": cfg.to_json(), "num_timesteps": int(num_timesteps), "wall_s": float(wall_s),
            "action_mode": cfg.action_mode, "control_dt": ec.control_dt, "env_substeps": ec.substeps,
            "residual": cfg.residual, "residual_scale": cfg.residual_scale if cfg.residual else 0.0,
            "residual_gate_m": cfg.residual_gate_m if cfg.residual else 0.0,
            "policy_input": getattr(cfg, "policy_input", "observed"),
            "neighbours": getattr(cfg, "neighbours", "all")}  # fmt: skip


# ----------------------------------------------------------------------------- interruption


class StopFlag:
    """Set by the SIGINT/SIGTERM handler (and by tests): the engine stops at its next safe point, checkpoints and
    returns; a second Ctrl-C stops at once, without the checkpoint."""

    def __init__(self):
        self.requested = False
        self.signum = None

    def __call__(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum


@contextlib.contextmanager
def signals_to(handler):
    """SIGINT and SIGTERM call ``handler`` inside the block (the previous handlers are restored after it)."""
    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread: signals stay where they are
            pass
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
