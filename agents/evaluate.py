"""Score every follower controller on exactly the same episodes, with one metrics function.

::

    auvform evaluate --controllers lyapunov,lyapunov-3in,ppo,residual \\
        --scenarios F1,disturbance@none,random-6 --scenario-file my.toml --seeds 0-9 --out runs/eval
    auvform evaluate --sensing scanner+acoustic --n-neighbours 3 --sensing-option acoustic.latency_s=2 \\
        --controllers lyapunov-3in,ppo,residual --scenarios F1,F4 --seeds 0-4

Each episode runs through the PettingZoo ParallelEnv (:mod:`auvform_env.parallel_env`): the
controller's ``act`` gets the stacked observations of all followers and returns their actions,
deterministically. The episode is recorded from the *true state* only (poses and velocities of
``batch.y``, commands and forces of ``batch.aux``, the Eq. 24 errors of :func:`true_errors`; the
observation is never read back, so a noisy observation cannot bias a score) as a
:class:`~auvform_env.trajectory.Trajectory`, and scored by :func:`score_trajectory`, which calls
:func:`auvform_env.metrics.trajectory_metrics` for every controller (the module-level name
``trajectory_metrics`` is the one swap point). With ``out_dir`` every episode is saved once
(:mod:`agents.results`); :mod:`agents.report` reads those files and runs nothing.

Scenarios (:func:`resolve_spec`): registered names, ``random`` (the training family), ``random-N``
(unseen layouts, N followers), each optionally ``@none`` / ``@realistic``; Scenario objects; paths
to ``.toml`` scenario files. Seeds: a scenario is deterministic; with ``init_noise > 0`` (m) the
seed moves every follower's start uniformly within a disk of that radius (heading +-0.2 rad,
:func:`perturb_start`), the same way for every scenario, so seeds give different, paired
episodes. ``random`` and ``random-N`` also draw the scenario itself from the seed.

Sensing and observation layouts. Every controller runs under the evaluation's ``sensing`` (``--sensing`` ideal |
scanner | acoustic | scanner+acoustic, parameters by ``--sensing-option KEY=VALUE``, :mod:`agents.sensing_options`)
on the same seeded scenarios (the sensors' noise and losses are drawn from the episode's seed, so they are paired
too), each in an env of *its own* observation layout: the Lyapunov brains layout 2 with ``--n-neighbours`` K
(default 3), a policy file its file's layout (every shipped policy is layout 2 since session 11; a file of release
0.1 is layout 1, 15 floats). A policy trained under another sensing than the evaluation's runs anyway (that is the
robustness test) and its rows say what it was trained under. A policy trained under *ideal* sensing, evaluated under
sensing, reads by default (``--policy-input estimated``) what the three-input law acts on: the leader estimate of
:class:`baselines.estimators.LeaderEstimator`, dead-reckoned over the information's age and filtered from the scans,
as layout 1's 15 entries, in a layout-2 env (K = ``--n-neighbours`` for a layout-1 network), and a residual's law
and network read the same estimate (:meth:`agents.policy.NumpyPolicy.estimating`). Its network never saw held poses
and zero leader velocities, and on them the layout-1 residual was 2.5x worse than its own law (F1 under the scanner:
0.41 against 0.16 m; on the estimate 0.16 m). ``--policy-input raw`` feeds the sensed values as they are. A policy
trained under a sensing reads what it was trained on: the observation, or the estimate if it was trained on that
(``auvform train --policy-input estimated``, recorded in its file; e.g. ``ppo-sensed``). Scores come from the true
state, whatever the sensing. Rows record ``sensing``, ``sensing_options`` (non-default parameters), ``obs_layout``,
``n_neighbours``, ``trained_sensing``, ``trained_sensing_options`` and ``policy_input`` ("estimated" or "observed"
for a policy, "" for the Lyapunov brains; :data:`agents.results.ROW_FIELDS`).

User errors (bad seeds, unknown controllers or scenarios, an ``--out`` that is a file or not
writable, a negative ``--init-noise``, a non-positive ``--duration``, an unknown ``--sensing``, a bad
``--sensing-option``, ``--n-neighbours`` or ``--policy-input``) are found before the first episode and
reported on one line, exit status 2 (``--debug``: the traceback).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass

import numpy as np

from auvform_env.metrics import trajectory_metrics

from .results import ROW_FIELDS, read_rows, write_rows  # noqa: F401 - re-exported: the formats live in results
from .usage import ArgumentParser, UserError, run_cli

CONTROLLERS = ("lyapunov", "lyapunov-3in", "ppo", "ppo-f1", "ppo-sensed", "residual", "residual-safe")
POLICY_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "policies")
SHIPPED = {"ppo": "ppo_{mode}.npz", "ppo-f1": "ppo_f1_{mode}.npz", "residual": "residual_{mode}.npz",
           "residual-safe": "residual_safe_{mode}.npz",  # trained under the CBF filter: run it as residual-safe+cbf
           "ppo-sensed": "ppo_sensed_{mode}.npz"}  # trained under scanner+acoustic on the leader estimate
DEFAULT_SCENARIOS = "F1,disturbance,uncertainty"  # evaluate's --scenarios without --scenario-file


def controller_layout(brain, obs_layout: int = 2, n_neighbours: int = 3):
    """The observation layout ``brain`` reads: a policy's ``layout``, a Lyapunov brain's ``config.layout``, else
    ``ObsLayout(obs_layout, n_neighbours)`` (the evaluation's)."""
    from auvform_env.config import EnvConfig
    from auvform_env.perceive import ObsLayout

    lay = getattr(brain, "layout", None)
    if isinstance(lay, ObsLayout):
        return lay
    cfg = getattr(brain, "config", None)
    if isinstance(cfg, EnvConfig):
        return cfg.layout
    return ObsLayout(obs_layout, n_neighbours)


def config_for_layout(config, layout):
    """``config`` (an EnvConfig) with ``layout``'s observation layout (layout 1: no neighbour slots)."""
    import dataclasses

    return dataclasses.replace(config, obs_layout=layout.version, n_neighbours=layout.n_neighbours)


POLICY_INPUTS = ("estimated", "raw")


def load_policy(path: str, config, name: str | None = None, policy_input: str = "estimated"):
    """A policy file in an env of its own layout: ``config`` (the evaluation's) with the file's layout; a policy
    trained under another sensing than ``config``'s is allowed (the robustness test; rows record it).

    ``policy_input``: how a policy trained under ideal sensing reads an evaluation under sensing: "estimated"
    (default) through the three-input law's leader estimator, in a layout-2 env
    (:meth:`~agents.policy.NumpyPolicy.estimating`), or "raw", the sensed values as they are."""
    from .policy import NumpyPolicy

    if policy_input not in POLICY_INPUTS:
        raise ValueError(f"policy_input must be one of {', '.join(POLICY_INPUTS)}, got {policy_input!r}")
    pol = NumpyPolicy.load(path, name=name)
    if policy_input == "estimated" and pol.sensing.mode == "ideal" and config.sensing.mode != "ideal":
        return pol.estimating(config)
    cfg = config_for_layout(config, pol.layout)
    pol.check_compatible(cfg, allow_sensing_mismatch=True)
    return pol.bind(cfg)


FILTER_SUFFIX = "+cbf"


class Filtered:
    """A follower brain run under the env's CBF safety filter (``NAME+cbf``; :mod:`auvform_env.safety`): the
    brain acts as ever, the env filters its velocity commands. Everything else is the brain's."""

    safety_filter = "cbf"

    def __init__(self, brain, name: str):
        self.brain = brain
        self.name = name

    def __getattr__(self, key):
        return getattr(self.brain, key)

    def reset(self, seed=None):
        return self.brain.reset(seed)

    def act(self, obs):
        return self.brain.act(obs)


def make_controller(name: str, config, policy_dir: str | None = None, policy_input: str = "estimated"):
    """A follower brain by name: 'lyapunov' (paper law), 'lyapunov-3in', 'ppo', 'ppo-f1' (agents/recipes/ppo_f1.sh),
    'ppo-sensed' (agents/recipes/ppo_sensed.sh), 'residual', 'residual-safe' or 'NAME=FILE.npz'.

    ``config``: the evaluation's EnvConfig (limits, action mode, sensing, layout); the Lyapunov brains get it
    as it is, a policy file its own layout and ``policy_input`` (:func:`load_policy`).
    """
    from baselines.brains import LyapunovFollower

    label = name.split("=", 1)[0]
    if label.endswith(FILTER_SUFFIX):  # "NAME+cbf" or "NAME+cbf=FILE.npz": the brain NAME under the filter
        base = label[: -len(FILTER_SUFFIX)] + name[len(label) :]
        if config.action_mode != "velocity":
            raise ValueError(f"controller {name!r}: the CBF filter needs action_mode='velocity'")
        return Filtered(make_controller(base, config, policy_dir, policy_input), label)
    if "=" in name:
        label, path = name.split("=", 1)
        return load_policy(path, config, name=label, policy_input=policy_input)
    if name == "lyapunov":
        return LyapunovFollower("paper", config=config)
    if name == "lyapunov-3in":
        return LyapunovFollower("three-input", config=config)
    if name in SHIPPED:
        path = os.path.join(policy_dir or POLICY_DIR, SHIPPED[name].format(mode=config.action_mode))
        if not os.path.exists(path):
            raise FileNotFoundError(f"no shipped policy for {name!r}: {path} (train one with python -m agents.train)")
        return load_policy(path, config, name=name, policy_input=policy_input)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)} or NAME=FILE.npz, "
                     f"each optionally with {FILTER_SUFFIX} (the CBF safety filter)")


LIMIT_CHOICES = ("none", "realistic")
PERTURB_HEADING = 0.2  # rad: a seed turns every follower's start heading by up to this


def parse_spec(spec: str, default_limits: str):
    """'F1' -> ('F1', default_limits); 'F1@none' -> ('F1', 'none'): a scenario under given limits."""
    name, _, lim = spec.partition("@")
    lim = lim or default_limits
    if lim not in LIMIT_CHOICES:
        raise ValueError(f"limits in scenario spec {spec!r} must be 'none' or 'realistic', got {lim!r}")
    return name, lim


@dataclass(frozen=True)
class ScenarioSpec:
    """One resolved ``--scenarios`` entry: its row label, its limits and what to run.

    ``kind`` is ``"random"`` (the training family, drawn from the seed), ``"random-n"`` (``n``
    followers, unseen layouts) or ``"scenario"`` (``scenario`` holds the Scenario object).
    """

    label: str
    limits: str
    kind: str
    scenario: object = None
    n: int = 0


def _allowed_scenarios() -> str:
    from auvform_env.scenarios import SCENARIOS

    return ", ".join([*SCENARIOS, "random", "random-N"]) + " (optionally NAME@none / NAME@realistic), or a .toml file"


def _is_path(spec: str) -> bool:
    head = spec.rpartition("@")[0] if spec.rpartition("@")[2] in LIMIT_CHOICES else spec
    return head.endswith(".toml") or os.sep in head or os.path.isfile(spec)


def _load_file(path: str):
    """A Scenario from a ``.toml`` file (:func:`auvform_env.scenario_io.load_scenario`); ValueError naming the line."""
    from auvform_env.scenario_io import load_scenario

    return load_scenario(path)


def resolve_spec(spec, default_limits: str = "realistic") -> ScenarioSpec:
    """A scenario spec -> :class:`ScenarioSpec`; ``ValueError`` naming the allowed specs if unknown.

    Specs: registered names (``F1``), ``random``, ``random-N``, each optionally ``@none`` /
    ``@realistic``; Scenario objects (label ``scenario.name``); paths to ``.toml`` scenario
    files (label: the file stem; ``PATH@LIMITS`` allowed). Without ``@LIMITS`` a scenario runs
    under ``default_limits`` (the evaluation's ``limits``), whatever its own.
    """
    from auvform_env.scenarios import SCENARIOS, Scenario

    if isinstance(spec, ScenarioSpec):
        return spec
    if default_limits not in LIMIT_CHOICES:
        raise ValueError(f"limits must be 'none' or 'realistic', got {default_limits!r}")
    if isinstance(spec, Scenario):
        return ScenarioSpec(spec.name, default_limits, "scenario", spec)
    if isinstance(spec, os.PathLike):
        spec = os.fspath(spec)
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"a scenario must be a name, a Scenario or a .toml path, got {spec!r}; "
                         f"allowed: {_allowed_scenarios()}")  # fmt: skip
    if _is_path(spec):
        path, lim = spec, default_limits
        if not os.path.isfile(spec) and spec.rpartition("@")[2] in LIMIT_CHOICES:
            path, _, lim = spec.rpartition("@")
        stem = os.path.splitext(os.path.basename(path))[0]
        label = stem if lim == default_limits and path == spec else f"{stem}@{lim}"
        return ScenarioSpec(label, lim, "scenario", _load_file(path))
    name, lim = parse_spec(spec, default_limits)
    if name == "random":
        return ScenarioSpec(spec, lim, "random")
    if name.startswith("random-"):
        tail = name.split("-", 1)[1]
        if not (tail.isdigit() and int(tail) >= 1):
            raise ValueError(f"unknown scenario {spec!r}: random-N needs a follower count N >= 1")
        return ScenarioSpec(spec, lim, "random-n", n=int(tail))
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {spec!r}; allowed: {_allowed_scenarios()}")
    return ScenarioSpec(spec, lim, "scenario", SCENARIOS[name])


def resolve_specs(specs, default_limits: str = "realistic") -> list[ScenarioSpec]:
    """:func:`resolve_spec` of every entry, all before any episode runs; labels must be distinct."""
    out = [resolve_spec(s, default_limits) for s in specs]
    if not out:
        raise ValueError("no scenarios given")
    seen = set()
    for s in out:
        if s.label in seen:
            raise ValueError(f"scenario label {s.label!r} given twice (rows and episode files would collide)")
        seen.add(s.label)
    return out


def unseen_random_scenario(n_followers: int, seed: int, limits: str, duration: float | None = None):
    """``random-N``: a random-family scenario *unlike training*: N followers on wider slots (2-5 m).

    Training uses 3 followers with slots at 1.5-4 m; this draws layouts and team sizes the policy
    never saw, from the seed (the same concrete scenario for every controller).
    """
    from auvform_env.random_family import RandomSpec, random_scenario

    spec = RandomSpec(n_followers=n_followers, rho_range=(2.0, 5.0), min_slot_gap=1.5,
                      duration=float(duration) if duration is not None else 30.0)  # fmt: skip
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xBEEF, n_followers]))
    return random_scenario(rng, spec, limits).with_options(name=f"random-{n_followers}")


def training_random_scenario(seed: int, limits: str, duration: float | None = None):
    """``random``: the concrete scenario the env draws for ``reset(seed=seed)`` (the training family)."""
    from auvform_env.batch import FormationBatch
    from auvform_env.config import EnvConfig

    batch = FormationBatch(EnvConfig(scenario="random", limits=limits, duration=duration), 1)
    batch.reset(seed=int(seed))
    return batch.scenarios[0]


def perturb_start(scenario, seed: int, radius: float, heading: float = PERTURB_HEADING):
    """Every follower's start moved uniformly within a disk of ``radius`` (m), heading +-``heading`` (rad).

    :func:`auvform_env.scenarios.perturb_start`: ``SeedSequence([seed, 0xA11F])``, per follower
    r = radius sqrt(U), angle U(-pi, pi), heading U(-h, h); the same draws for every scenario.
    """
    from auvform_env.scenarios import perturb_start as world_perturb_start

    return world_perturb_start(scenario, seed, radius, heading=heading)


def episode_scenario(spec, seed: int, limits: str, init_noise: float = 0.0, duration: float | None = None):
    """The concrete Scenario of one episode (see the module docstring for seeds).

    ``spec``: anything :func:`resolve_spec` takes (``NAME@none`` / ``NAME@realistic`` overrides ``limits``).
    """
    sp = resolve_spec(spec, limits)
    if sp.kind == "random":
        s = training_random_scenario(seed, sp.limits, duration)
    elif sp.kind == "random-n":
        s = unseen_random_scenario(sp.n, seed, sp.limits, duration)
    else:
        s = sp.scenario
    if init_noise > 0:
        s = perturb_start(s, seed, init_noise)
    if duration is not None:
        s = s.with_options(duration=float(duration))
    return s.with_options(limits=sp.limits)


def true_errors(batch, b: int = 0) -> np.ndarray:
    """(N, 3) float64 Eq. 24 errors (e_x, e_y, e_phi) of env ``b``'s followers at the current true state.

    ``batch.errors``: computed by the world from ``batch.y`` (unclipped), never the observation.
    """
    return np.array(batch.errors[b], dtype=float)


def _episode_env(controller, scenario, limits, action_mode, duration, name, obs_layout, n_neighbours, sensing):
    """(ParallelEnv, safety filter name) of :func:`run_episode`: the controller's layout unless one is given (a
    controller that declares another is refused), its safety filter, the evaluation's limits, action mode and
    sensing."""
    from auvform_env.parallel_env import parallel_env
    from auvform_env.perceive import ObsLayout

    own = controller_layout(controller)
    layout = ObsLayout(own.version if obs_layout is None else obs_layout,
                       own.n_neighbours if n_neighbours is None else n_neighbours)  # fmt: skip
    declared = getattr(controller, "layout", None) or getattr(getattr(controller, "config", None), "layout", None)
    if declared is not None and (declared.version, declared.n_neighbours) != (layout.version, layout.n_neighbours):
        raise ValueError(f"controller {name or getattr(controller, 'name', '?')!r} reads observation layout "
                         f"{declared.version} with {declared.n_neighbours} neighbours, but the env was asked for "
                         f"layout {layout.version} with {layout.n_neighbours}")  # fmt: skip
    opts = {"limits": limits, "action_mode": action_mode, "obs_layout": layout.version,
            "n_neighbours": layout.n_neighbours, "sensing": sensing}  # fmt: skip
    filt = getattr(controller, "safety_filter", "none")
    if filt != "none":
        opts["safety_filter"] = filt
    if duration is not None and scenario == "random":
        opts["duration"] = float(duration)
    return parallel_env(scenario, **opts), filt


def run_episode(controller, scenario, seed: int, limits: str = "realistic", action_mode: str = "velocity",
                duration: float | None = None, name: str | None = None, obs_layout: int | None = None,
                n_neighbours: int | None = None, sensing="ideal"):  # fmt: skip
    """Run one episode through the ParallelEnv; returns (Trajectory, episode info dict).

    The env: ``limits``, ``action_mode``, ``sensing`` and the observation layout ``obs_layout`` /
    ``n_neighbours`` (None: the controller's own, :func:`controller_layout`); a controller that declares
    another layout than the env's is refused (ValueError), rather than fed the wrong floats.
    The Trajectory holds the true state only: poses and velocities from ``batch.y``, commands and
    forces from ``batch.aux``, follower errors from :func:`true_errors`; the observations go to the
    controller and are never read back. A controller with ``safety_filter = "cbf"`` (:class:`Filtered`) runs in
    an env with the CBF filter on, which perceives every other vehicle whatever the controller's layout holds.
    """
    from auvform_env.formation import formation_lyapunov
    from auvform_env.trajectory import Trajectory

    env, filt = _episode_env(controller, scenario, limits, action_mode, duration, name, obs_layout, n_neighbours,
                             sensing)  # fmt: skip
    obs, _ = env.reset(seed=int(seed))
    controller.reset(seed)
    batch = env.batch
    agents = list(env.possible_agents)
    N = len(agents)
    gains = batch.scenarios[0].gains
    a_geom = float(gains.a)
    ts, poses, vels, cmds, forces, errs, lyap, refs = [], [], [], [], [], [], [], []
    ret = np.zeros(N)
    flags = {"collision": False, "formation_lost": False, "numerical_error": False}
    cost = n_filtered = corr = 0.0
    truncated = False
    steps = 0
    path = batch.scenarios[0].path
    while env.agents:
        act = np.asarray(controller.act(np.stack([obs[a] for a in agents])), dtype=np.float32).reshape(N, 3)
        y0 = batch.y[0].copy()
        t0 = float(batch.t[0])
        e_f = true_errors(batch, 0)
        obs, rew, term, trunc, info = env.step({a: act[i] for i, a in enumerate(agents)})
        aux = batch.aux[0]
        ts.append(t0)
        st = y0.reshape(N + 1, 6)
        poses.append(st[:, :3])
        vels.append(st[:, 3:])
        cmds.append(aux[:, 0:3].copy())
        forces.append(aux[:, 3:6].copy())
        err = np.empty((N + 1, 3))
        err[0] = aux[0, 6:9]
        err[1:] = e_f
        errs.append(err)
        ly = np.empty(N + 1)
        ly[0] = aux[0, 9]
        ly[1:] = formation_lyapunov(e_f[:, 0], e_f[:, 1], e_f[:, 2], gains.gamma, a_geom)
        lyap.append(ly)
        refs.append(path.reference(np.array(t0)))
        ret += [rew[a] for a in agents]
        for k in flags:
            flags[k] |= any(info[a][k] for a in agents)
        for a in agents:
            cost += info[a]["cost"]
            n_filtered += info[a]["filter_active"]
            corr += info[a]["filter_correction"]
        truncated = all(trunc.values())
        steps += 1
    traj = Trajectory(
        scenario=batch.scenarios[0].name if not isinstance(scenario, str) else scenario,
        controller=name or getattr(controller, "name", type(controller).__name__),
        t=np.asarray(ts), poses=np.asarray(poses), velocities=np.asarray(vels), commands=np.asarray(cmds),
        forces=np.asarray(forces), errors=np.asarray(errs), lyapunov=np.asarray(lyap), ref=np.asarray(refs),
        slots=batch.slots[0].copy(), a=a_geom,
        diverged_time=float(batch.t[0]) if flags["numerical_error"] else None,
    )  # fmt: skip
    ep = {"return_per_follower": ret.tolist(), "steps": steps, "truncated": truncated,
          "duration_s": float(batch.scenarios[0].duration), "safety_filter": filt, "episode_cost": float(cost),
          "filter_steps": int(n_filtered), "filter_correction_sum": float(corr), "n_followers": N, **flags}  # fmt: skip
    env.close()
    return traj, ep


def score_trajectory(traj, episode: dict) -> dict:
    """The one scoring path of every controller: trajectory_metrics + the episode's env flags."""
    m = trajectory_metrics(traj)
    fol = [k for k in m if k.startswith("follower_")]

    def fmax(key, k=None):
        vals = [m[f][key] if k is None else (m[f][key][k] if m[f][key] is not None else None) for f in fol]
        vals = [v for v in vals if v is not None]
        return float(max(vals)) if vals else float("nan")

    settle = [m[f]["settling_time_s"] for f in fol]
    rms = [m[f]["steady_rms_m"] for f in fol]
    seps = [m[f]["min_separation_m"] for f in fol if m[f]["min_separation_m"] is not None]
    full = episode["truncated"]
    row = {
        "steps": episode["steps"],
        "return": float(np.sum(episode["return_per_follower"])),
        "return_per_follower": float(np.mean(episode["return_per_follower"])),
        "settling_time_s": float(max(settle)) if full and all(s is not None for s in settle) else float("nan"),
        "steady_rms_m": float(max(rms)) if full and all(r is not None for r in rms) else float("nan"),
        "steady_rms_mean_m": float(np.mean(rms)) if full and all(r is not None for r in rms) else float("nan"),
        "steady_rms_heading_rad": fmax("steady_rms_heading_rad"),
        "control_effort": float(sum(m[f]["control_effort"] for f in fol)),
        "min_separation_m": float(min(seps)) if seps else float("nan"),
        "collision": bool(episode["collision"]),
        "formation_lost": bool(episode["formation_lost"]),
        "numerical_error": bool(episode["numerical_error"]),
        "terminated_early": not full,
        "safety_filter": episode.get("safety_filter", "none"),
        "episode_cost": episode.get("episode_cost", math.nan),
        "cost_rate": episode.get("episode_cost", math.nan) / max(1, episode["steps"] * episode.get("n_followers", 1)),
        "filter_rate": episode.get("filter_steps", 0) / max(1, episode["steps"] * episode.get("n_followers", 1)),
        "filter_correction_mps": episode.get("filter_correction_sum", 0.0) / max(1, episode.get("filter_steps", 0)),
    }
    for k, ax in enumerate("uvr"):
        row[f"peak_force_{ax}"] = fmax("peak_force", k)
        row[f"rms_force_{ax}"] = fmax("rms_force", k)
    return row


def build_controllers(controllers, config, policy_dir: str | None = None, policy_input: str = "estimated"):
    """[(label, brain)] and {label: spec} for names / ``NAME=FILE.npz`` / brain objects; all loaded up front
    (policies with ``policy_input``, :func:`load_policy`)."""
    brains, specs = [], {}
    for c in controllers:
        if isinstance(c, str):
            label = c.split("=", 1)[0]
            if not label:
                raise ValueError(f"controller {c!r} needs a name: NAME=FILE.npz")
            if "=" in c and not os.path.isfile(c.split("=", 1)[1]):
                raise ValueError(f"controller {c!r}: no such policy file {c.split('=', 1)[1]!r}")
            brains.append((label, make_controller(c, config, policy_dir, policy_input)))
            specs[label] = c
        else:
            brains.append((getattr(c, "name", type(c).__name__), c))
    if not brains:
        raise ValueError(f"no controllers given; choose from {', '.join(CONTROLLERS)} or NAME=FILE.npz")
    labels = [b[0] for b in brains]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ValueError(f"controller label(s) {', '.join(dup)} given twice")
    return brains, specs


def evaluate(controllers, scenarios, seeds, limits: str = "realistic", out_dir: str | None = None,
             action_mode: str = "velocity", init_noise: float = 0.0, duration: float | None = None,
             policy_dir: str | None = None, keep_trajectories: bool = False, progress=None, sensing="ideal",
             n_neighbours: int = 3, obs_layout: int = 2, policy_input: str = "estimated"):  # fmt: skip
    """Run every controller on every (scenario, seed); return per-episode rows.

    ``controllers``: names (see :func:`make_controller`) or brain objects with ``name``/``act``/``reset``.
    ``scenarios``: specs of :func:`resolve_spec` (names, ``NAME@LIMITS``, ``random``, ``random-N``,
    Scenario objects, ``.toml`` paths); every one is resolved, and every controller loaded, before
    the first episode runs. ``sensing``: a mode, a dict of SensingSpec options (e.g. from
    :func:`agents.sensing_options.parse_options`) or a SensingSpec; every controller runs under it.
    ``obs_layout`` / ``n_neighbours``: the layout of the brains that have none of their own (the Lyapunov
    brains built here, plain objects); a policy runs on its file's layout (module docstring), or under sensing,
    trained under ideal sensing, on the leader estimate with ``policy_input="estimated"`` (:func:`load_policy`). With
    ``out_dir``: ``episodes.csv``, ``eval_meta.json`` and one ``episodes/*.npz`` per episode
    (:mod:`agents.results`), all :mod:`agents.report` reads.
    Returns ``rows`` or, with ``keep_trajectories``, ``(rows, {(controller, scenario, seed): Trajectory})``.
    """
    from auvform_env.config import EnvConfig

    from .results import episode_path, save_episode
    from .sensing_options import options_text

    if not (isinstance(init_noise, (int, float)) and math.isfinite(init_noise) and init_noise >= 0):
        raise ValueError(f"init_noise must be a finite number >= 0 (m), got {init_noise!r}")
    if duration is not None and not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a finite number > 0 (s), got {duration!r}")
    seeds = [int(s) for s in seeds]
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct integers >= 0, got {seeds}")
    specs_ = resolve_specs(scenarios, limits)
    ver = versions()  # the code that runs: taken before the episodes, not after (a commit during a run)
    cfg = EnvConfig(limits=limits, action_mode=action_mode, sensing=sensing, n_neighbours=n_neighbours,
                    obs_layout=obs_layout)  # fmt: skip
    spec = cfg.sensing
    brains, specs = build_controllers(controllers, cfg, policy_dir, policy_input)
    env_of = {label: _reads(brain, cfg) for label, brain in brains}  # label -> (layout, its row fields)
    sensed = {"sensing": spec.mode, "sensing_options": options_text(spec)}
    rows, trajs = [], {}
    for sp in specs_:
        for seed in seeds:
            scen = episode_scenario(sp, seed, limits, init_noise, duration)
            for label, brain in brains:
                lay, reads = env_of[label]
                t0 = time.perf_counter()
                traj, ep = run_episode(brain, scen, seed, sp.limits, action_mode, duration, name=label,
                                       obs_layout=lay.version, n_neighbours=lay.n_neighbours,
                                       sensing=spec)  # fmt: skip
                row = {"controller": label, "scenario": sp.label, "seed": seed, "limits": sp.limits,
                       "action_mode": action_mode, **sensed, **reads,
                       "init_noise": float(init_noise), "duration_s": ep["duration_s"],
                       **score_trajectory(traj, ep), "wall_s": round(time.perf_counter() - t0, 3)}  # fmt: skip
                rows.append(row)
                if out_dir:
                    meta = {"row": row, "episode": ep, "scenario_name": scen.name}
                    save_episode(traj, episode_path(out_dir, label, sp.label, seed), meta)
                if keep_trajectories:
                    trajs[(label, sp.label, seed)] = traj
                if progress:
                    progress(row)
    if out_dir:
        write_rows(rows, os.path.join(out_dir, "episodes.csv"))
        meta = {"controllers": [b[0] for b in brains], "scenarios": [s.label for s in specs_], "seeds": seeds,
                "limits": limits, "action_mode": action_mode, "init_noise": init_noise, "duration": duration,
                **_sensing_meta(spec), "n_neighbours": cfg.n_neighbours, "obs_layout": cfg.obs_layout,
                "controller_layouts": {k: v[0].describe() for k, v in env_of.items()},
                "versions": ver, "policies": _policy_meta(brains, spec), "controller_specs": specs,
                "policy_input": policy_input,
                "policy_dir": policy_dir, "episode_files": "episodes/{controller}__{scenario}__s{seed}.npz",
                }  # fmt: skip
        with open(os.path.join(out_dir, "eval_meta.json"), "w") as fh:
            json.dump(meta, fh, indent=2)
    return (rows, trajs) if keep_trajectories else rows


def _reads(brain, cfg):
    """(layout, row fields) of what ``brain`` reads in the evaluation ``cfg``: its observation layout, the sensing
    a policy was trained under and its input (:func:`_input_of`), the same for every episode."""
    from auvform_env.sensing import SensingSpec

    from .sensing_options import options_text

    lay = controller_layout(brain, cfg.obs_layout, cfg.n_neighbours)
    trained = getattr(brain, "sensing", None)
    trained = trained if isinstance(trained, SensingSpec) else None
    return lay, {"obs_layout": lay.version, "n_neighbours": lay.n_neighbours,
                 "trained_sensing": trained.mode if trained else "",
                 "trained_sensing_options": options_text(trained) if trained else "",
                 "policy_input": _input_of(brain)}  # fmt: skip


def _input_of(brain) -> str:
    """A policy's input: "estimated" (the leader estimate, :meth:`~agents.policy.NumpyPolicy.estimating`) or
    "observed" (the env's observation); "" for the other brains (the Lyapunov brains run their own estimator)."""
    if getattr(brain, "meta", None) is None:
        return ""
    return "estimated" if getattr(brain, "estimated", False) else "observed"


def _sensing_meta(spec, prefix: str = "") -> dict:
    """``sensing`` (the full record), ``sensing_mode`` and ``sensing_options`` (non-default parameters)."""
    from .sensing_options import options_text, to_json

    return {f"{prefix}sensing": to_json(spec), f"{prefix}sensing_mode": spec.mode,
            f"{prefix}sensing_options": options_text(spec)}  # fmt: skip


def _policy_meta(brains, spec=None):
    from .sensing_options import same

    out = {}
    for label, b in brains:
        meta = getattr(b, "meta", None)
        if meta:
            tc = meta.get("train_config", {})
            out[label] = {"residual": meta.get("residual"), "residual_scale": meta.get("residual_scale"),
                          "obs_layout_version": meta.get("obs_layout_version"),
                          "n_neighbours": meta.get("n_neighbours", 0), "obs_dim": meta.get("obs_dim"),
                          "package_version": meta.get("package_version"), "num_timesteps": meta.get("num_timesteps"),
                          "train_seed": tc.get("seed"), "wall_s": meta.get("wall_s"),
                          "input": _input_of(b)}  # fmt: skip
            trained = getattr(b, "sensing", None)
            if trained is not None:
                out[label].update(_sensing_meta(trained, "trained_"))
                if spec is not None:
                    out[label]["sensing_mismatch"] = not same(trained, spec)
    return out


def versions() -> dict:
    import platform

    import auvform_env

    v = {"python": platform.python_version(), "auvform_env": auvform_env.__version__, "numpy": np.__version__}
    for mod in ("scipy", "stable_baselines3", "torch", "gymnasium", "pettingzoo", "numba"):
        try:
            v[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - optional
            v[mod] = None
    from auvform_env.config import EnvConfig

    cfg = EnvConfig()
    v["default_obs_layout"] = cfg.obs_layout
    v["env_control_dt"] = cfg.control_dt
    v["env_substeps"] = cfg.substeps
    try:
        import subprocess

        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5)  # fmt: skip
        if head.returncode == 0:
            v["git_commit"] = head.stdout.strip() + (" (+ uncommitted changes)" if dirty.stdout.strip() else "")
    except Exception:  # noqa: BLE001 - no git: leave it out
        pass
    return v


_SEED_PART = re.compile(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?")


def parse_seeds(text: str) -> list[int]:
    """``0-4`` -> [0..4], ``0,2,5`` -> [0, 2, 5]; else (``a``, ``5-``, ``3-1``, ``1.5``, repeats) ValueError."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"--seeds: expected N, A-B or a comma list of them (e.g. 0-9 or 0,2,5), got {text!r}")
    out = []
    for part in text.split(","):
        m = _SEED_PART.fullmatch(part)
        if not m:
            raise ValueError(f"--seeds: {part.strip()!r} in {text!r} is not a seed N or a range A-B "
                             "(non-negative integers, e.g. 0-9 or 0,2,5)")  # fmt: skip
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        if b < a:
            raise ValueError(f"--seeds: range {part.strip()!r} is empty (A-B needs A <= B)")
        out.extend(range(a, b + 1))
    dup = sorted({s for s in out if out.count(s) > 1})
    if dup:
        raise ValueError(f"--seeds: seed(s) {', '.join(map(str, dup))} given twice in {text!r}")
    return out


def check_out_dir(path: str) -> str:
    """``path`` as a writable directory (created if absent); ValueError if it is a file or not writable."""
    import tempfile

    if not path or not path.strip():
        raise ValueError("--out: empty path")
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"--out {path!r} is an existing file, not a directory")
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise ValueError(f"--out {path!r} is not a writable directory ({exc.strerror or exc})") from exc
    return path


def _finite(name, cond):
    def parse(text):
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not (math.isfinite(x) and cond(x)):
            raise argparse.ArgumentTypeError(f"{name} must be a finite number {cond.__doc__}, got {text!r}")
        return x

    return parse


def _nonneg(x):
    """>= 0"""
    return x >= 0


def _positive(x):
    """> 0"""
    return x > 0


def _int_in(name, lo, hi):
    def parse(text):
        try:
            x = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer in [{lo}, {hi}], got {text!r}") from None
        if not lo <= x <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be an integer in [{lo}, {hi}], got {text!r}")
        return x

    return parse


def build_parser() -> argparse.ArgumentParser:
    from auvform_env.perceive import MAX_NEIGHBOURS
    from auvform_env.sensing import MODES

    p = ArgumentParser(prog="auvform evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma list of names or NAME=FILE.npz")
    p.add_argument("--scenarios", default=None,
                   help="comma list (default F1,disturbance,uncertainty, or none when --scenario-file is given); "
                        "NAME@none / NAME@realistic overrides --limits for that one; random, random-N")  # fmt: skip
    p.add_argument("--scenario-file", action="append", default=[], metavar="PATH",
                   help="a .toml scenario file (repeatable), run after --scenarios; label: the file stem")  # fmt: skip
    p.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,1,5")
    p.add_argument("--limits", default="realistic", choices=LIMIT_CHOICES)
    p.add_argument("--action-mode", default="velocity", choices=("velocity", "force"))
    p.add_argument("--init-noise", type=_finite("--init-noise", _nonneg), default=0.5,
                   help="seeded start perturbation (m), >= 0")  # fmt: skip
    p.add_argument("--duration", type=_finite("--duration", _positive), default=None, help="episode length (s), > 0")
    p.add_argument("--sensing", default="ideal", choices=MODES,
                   help="what the followers sense of the leader and each other (auvform_env.sensing), for "
                        "every controller; a policy trained under other sensing runs anyway (rows say so)")  # fmt: skip
    p.add_argument("--sensing-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a sensor parameter (repeatable), e.g. scanner.sigma_range_m=0.2, acoustic.latency_s=2, "
                        "acoustic.loss=0.1, acoustic.burst=true, acoustic.burst.p_bad_to_good=0.3 (SI)")  # fmt: skip
    p.add_argument("--n-neighbours", type=_int_in("--n-neighbours", 0, MAX_NEIGHBOURS), default=3,
                   help="neighbour slots K of the layout-2 observation of the Lyapunov brains (policies: their "
                        "file's layout)")  # fmt: skip
    p.add_argument("--policy-input", default="estimated", choices=POLICY_INPUTS,
                   help="under --sensing, a policy trained under ideal sensing reads the leader estimate of the "
                        "three-input law's estimator (estimated) or the sensed values as they are (raw)")  # fmt: skip
    p.add_argument("--out", default="runs/eval")
    p.add_argument("--report", action="store_true", help="also write report.md and figures")
    p.add_argument("--debug", action="store_true", help="tracebacks instead of one-line errors")
    return p


def _main(argv) -> int:
    from auvform_env.config import EnvConfig

    from .sensing_options import parse_options

    args = build_parser().parse_args(argv)
    # every user error is found here, before the first episode
    try:
        seeds = parse_seeds(args.seeds)
        sensing = parse_options(args.sensing, args.sensing_option)
        cfg = EnvConfig(limits=args.limits, action_mode=args.action_mode, sensing=sensing,
                        n_neighbours=args.n_neighbours)  # fmt: skip
        names = [c.strip() for c in args.controllers.split(",") if c.strip()]
        brains, _ = build_controllers(names, cfg, policy_input=args.policy_input)
        listed = args.scenarios if args.scenarios is not None else ("" if args.scenario_file else DEFAULT_SCENARIOS)
        scen = [s.strip() for s in listed.split(",") if s.strip()] + list(args.scenario_file)
        resolve_specs(scen, args.limits)
        check_out_dir(args.out)
    except (ValueError, FileNotFoundError) as exc:
        raise UserError(str(exc)) from exc
    t0 = time.perf_counter()

    def progress(r):
        print(f"{r['scenario']:<12} seed {r['seed']:>3} {r['controller']:<13} steady RMS {r['steady_rms_m']:.3g} m "
              f"return {r['return']:.4g} lost {r['formation_lost']} coll {r['collision']} ({r['wall_s']:.2f} s)",
              flush=True)  # fmt: skip

    rows = evaluate(names, scen, seeds, args.limits, args.out, args.action_mode, args.init_noise, args.duration,
                    progress=progress, sensing=sensing, n_neighbours=args.n_neighbours,
                    policy_input=args.policy_input)  # fmt: skip
    from .report import overview_table, setting_lines

    print("\n" + "\n".join([*setting_lines(rows), "", *overview_table(rows)]) + "\n")
    print(f"wrote {os.path.join(args.out, 'episodes.csv')} in {time.perf_counter() - t0:.1f} s")
    if args.report:
        from .report import write_report

        print(f"wrote {write_report(args.out)}")
    return 0


def main(argv=None) -> int:
    return run_cli("auvform evaluate", argv, _main)


if __name__ == "__main__":
    sys.exit(main())
