"""Score every follower controller on exactly the same episodes, with one metrics function.

::

    python -m agents.evaluate --controllers lyapunov,lyapunov-3in,ppo,residual \\
        --scenarios F1,disturbance,uncertainty --seeds 0-9 --limits realistic --out runs/eval

Each episode runs through the PettingZoo ParallelEnv (:mod:`auvform_env.parallel_env`): the
controller's ``act`` gets the stacked observations of all followers and returns their actions,
deterministically. The episode is recorded as a :class:`~auvform_env.trajectory.Trajectory` and
scored by :func:`score_trajectory`, which calls :func:`auvform_env.metrics.trajectory_metrics`
for every controller (the module-level name ``trajectory_metrics`` is the one swap point).

Seeds: a registered scenario is deterministic; with ``init_noise > 0`` (m) the seed moves every
follower's start uniformly within a disk of that radius (heading +-0.2 rad), so seeds give
different, paired episodes. The ``random`` scenario draws its whole scenario from the seed.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time

import numpy as np

from auvform_env.metrics import trajectory_metrics

CONTROLLERS = ("lyapunov", "lyapunov-3in", "ppo", "residual")
POLICY_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "policies")
SHIPPED = {"ppo": "ppo_{mode}.npz", "residual": "residual_{mode}.npz"}
ROW_FIELDS = (
    "controller", "scenario", "seed", "limits", "action_mode", "init_noise", "duration_s", "steps",
    "return", "return_per_follower", "settling_time_s", "steady_rms_m", "steady_rms_mean_m",
    "steady_rms_heading_rad", "peak_force_u", "peak_force_v", "peak_force_r", "rms_force_u", "rms_force_v",
    "rms_force_r", "control_effort", "min_separation_m", "collision", "formation_lost", "numerical_error",
    "terminated_early", "wall_s",
)  # fmt: skip


def make_controller(name: str, config, policy_dir: str | None = None):
    """A follower brain by name: 'lyapunov' (paper law), 'lyapunov-3in', 'ppo', 'residual' or 'NAME=FILE.npz'."""
    from baselines.brains import LyapunovFollower

    from .policy import NumpyPolicy

    if "=" in name:
        label, path = name.split("=", 1)
        return NumpyPolicy.load(path, name=label)
    if name == "lyapunov":
        return LyapunovFollower("paper", config=config)
    if name == "lyapunov-3in":
        return LyapunovFollower("three-input", config=config)
    if name in SHIPPED:
        path = os.path.join(policy_dir or POLICY_DIR, SHIPPED[name].format(mode=config.action_mode))
        if not os.path.exists(path):
            raise FileNotFoundError(f"no shipped policy for {name!r}: {path} (train one with python -m agents.train)")
        return NumpyPolicy.load(path, name=name)
    raise ValueError(f"unknown controller {name!r}; choose from {CONTROLLERS} or NAME=FILE.npz")


def parse_spec(spec: str, default_limits: str):
    """'F1' -> ('F1', default_limits); 'F1@none' -> ('F1', 'none'): a scenario under given limits."""
    name, _, lim = spec.partition("@")
    lim = lim or default_limits
    if lim not in ("none", "realistic"):
        raise ValueError(f"limits in scenario spec {spec!r} must be 'none' or 'realistic', got {lim!r}")
    return name, lim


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


def episode_scenario(name: str, seed: int, limits: str, init_noise: float = 0.0, duration: float | None = None):
    """The Scenario object (or 'random') of one episode; see the module docstring for seeds.

    ``name`` may carry its limits as ``NAME@none`` / ``NAME@realistic`` (overriding ``limits``).
    """
    from auvform_env.scenarios import get_scenario

    name, limits = parse_spec(name, limits)
    if name == "random":
        return "random"
    if name.startswith("random-"):
        return unseen_random_scenario(int(name.split("-", 1)[1]), seed, limits, duration)
    s = get_scenario(name)
    if init_noise > 0:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA11F]))
        fol = []
        for f in s.followers0:
            r, a = init_noise * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
            fol.append((f[0] + r * math.cos(a), f[1] + r * math.sin(a), f[2] + rng.uniform(-0.2, 0.2), *f[3:]))
        s = s.with_options(followers0=tuple(fol))
    if duration is not None:
        s = s.with_options(duration=float(duration))
    return s.with_options(limits=limits)


def run_episode(controller, scenario, seed: int, limits: str = "realistic", action_mode: str = "velocity",
                duration: float | None = None, name: str | None = None):  # fmt: skip
    """Run one episode through the ParallelEnv; returns (Trajectory, episode info dict)."""
    from auvform_env.formation import formation_lyapunov
    from auvform_env.parallel_env import parallel_env
    from auvform_env.trajectory import Trajectory

    opts = {"limits": limits, "action_mode": action_mode}
    if duration is not None and scenario == "random":
        opts["duration"] = float(duration)
    env = parallel_env(scenario, **opts)
    obs, _ = env.reset(seed=int(seed))
    controller.reset(seed)
    batch = env.batch
    agents = list(env.possible_agents)
    N = len(agents)
    ts, poses, vels, cmds, forces, errs, lyap, refs = [], [], [], [], [], [], [], []
    ret = np.zeros(N)
    flags = {"collision": False, "formation_lost": False, "numerical_error": False}
    truncated = False
    steps = 0
    path = batch.scenarios[0].path
    while env.agents:
        o = np.stack([obs[a] for a in agents])
        act = np.asarray(controller.act(o), dtype=np.float32).reshape(N, 3)
        y0 = batch.y[0].copy()
        t0 = float(batch.t[0])
        e_f = o[:, :3].astype(float)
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
        ly[1:] = formation_lyapunov(e_f[:, 0], e_f[:, 1], e_f[:, 2], batch.scenarios[0].gains.gamma, batch.gains.a)
        lyap.append(ly)
        refs.append(path.reference(np.array(t0)))
        ret += [rew[a] for a in agents]
        for k in flags:
            flags[k] |= any(info[a][k] for a in agents)
        truncated = all(trunc.values())
        steps += 1
    a_geom = float(batch.gains.a)
    traj = Trajectory(
        scenario=batch.scenarios[0].name if not isinstance(scenario, str) else scenario,
        controller=name or getattr(controller, "name", type(controller).__name__),
        t=np.asarray(ts), poses=np.asarray(poses), velocities=np.asarray(vels), commands=np.asarray(cmds),
        forces=np.asarray(forces), errors=np.asarray(errs), lyapunov=np.asarray(lyap), ref=np.asarray(refs),
        slots=batch.slots[0].copy(), a=a_geom,
        diverged_time=float(batch.t[0]) if flags["numerical_error"] else None,
    )  # fmt: skip
    ep = {"return_per_follower": ret.tolist(), "steps": steps, "truncated": truncated,
          "duration_s": float(batch.scenarios[0].duration), **flags}  # fmt: skip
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
    }
    for k, ax in enumerate("uvr"):
        row[f"peak_force_{ax}"] = fmax("peak_force", k)
        row[f"rms_force_{ax}"] = fmax("rms_force", k)
    return row


def evaluate(controllers, scenarios, seeds, limits: str = "realistic", out_dir: str | None = None,
             action_mode: str = "velocity", init_noise: float = 0.0, duration: float | None = None,
             policy_dir: str | None = None, keep_trajectories: bool = False, progress=None):  # fmt: skip
    """Run every controller on every (scenario, seed); return per-episode rows (and write ``episodes.csv``).

    ``controllers``: names (see :func:`make_controller`) or brain objects with ``name``/``act``/``reset``.
    Returns ``rows`` or, with ``keep_trajectories``, ``(rows, {(controller, scenario, seed): Trajectory})``.
    """
    from auvform_env.config import EnvConfig

    cfg = EnvConfig(limits=limits, action_mode=action_mode)
    brains, specs = [], {}
    for c in controllers:
        if isinstance(c, str):
            brains.append((c.split("=", 1)[0], make_controller(c, cfg, policy_dir)))
            specs[c.split("=", 1)[0]] = c
        else:
            brains.append((getattr(c, "name", type(c).__name__), c))
    rows, trajs = [], {}
    for sc in scenarios:
        for seed in seeds:
            scen = episode_scenario(sc, seed, limits, init_noise, duration)
            lim = parse_spec(sc, limits)[1]
            for label, brain in brains:
                t0 = time.perf_counter()
                traj, ep = run_episode(brain, scen, seed, lim, action_mode, duration, name=label)
                row = {"controller": label, "scenario": sc, "seed": int(seed), "limits": lim,
                       "action_mode": action_mode, "init_noise": float(init_noise),
                       "duration_s": ep["duration_s"], **score_trajectory(traj, ep),
                       "wall_s": round(time.perf_counter() - t0, 3)}  # fmt: skip
                rows.append(row)
                if keep_trajectories:
                    trajs[(label, sc, int(seed))] = traj
                if progress:
                    progress(row)
    if out_dir:
        write_rows(rows, os.path.join(out_dir, "episodes.csv"))
        meta = {"controllers": [b[0] for b in brains], "scenarios": list(scenarios), "seeds": [int(s) for s in seeds],
                "limits": limits, "action_mode": action_mode, "init_noise": init_noise, "duration": duration,
                "versions": versions(), "policies": _policy_meta(brains), "controller_specs": specs,
                "policy_dir": policy_dir}  # fmt: skip
        with open(os.path.join(out_dir, "eval_meta.json"), "w") as fh:
            json.dump(meta, fh, indent=2)
    return (rows, trajs) if keep_trajectories else rows


def _policy_meta(brains):
    out = {}
    for label, b in brains:
        meta = getattr(b, "meta", None)
        if meta:
            tc = meta.get("train_config", {})
            out[label] = {"residual": meta.get("residual"), "residual_scale": meta.get("residual_scale"),
                          "obs_layout_version": meta.get("obs_layout_version"),
                          "package_version": meta.get("package_version"), "num_timesteps": meta.get("num_timesteps"),
                          "train_seed": tc.get("seed"), "wall_s": meta.get("wall_s")}  # fmt: skip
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
    from auvform_env.observe import OBS_LAYOUT_VERSION

    cfg = EnvConfig()
    v["obs_layout_version"] = OBS_LAYOUT_VERSION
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


def write_rows(rows, path):
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=ROW_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def read_rows(path) -> list[dict]:
    num = {"seed", "steps"}
    flags = {"collision", "formation_lost", "numerical_error", "terminated_early"}
    text = {"controller", "scenario", "limits", "action_mode"}
    out = []
    with open(path) as fh:
        for r in csv.DictReader(fh):
            row = {}
            for k, v in r.items():
                if k in text:
                    row[k] = v
                elif k in flags:
                    row[k] = v == "True"
                elif k in num:
                    row[k] = int(v)
                else:
                    row[k] = float(v) if v not in ("", "None") else float("nan")
            out.append(row)
    return out


def _seeds(text: str):
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part.strip():
            out.append(int(part))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m agents.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--controllers", default=",".join(CONTROLLERS))
    p.add_argument(
        "--scenarios",
        default="F1,disturbance,uncertainty",
        help="comma list; NAME@none / NAME@realistic overrides --limits for that scenario",
    )
    p.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,1,5")
    p.add_argument("--limits", default="realistic", choices=("none", "realistic"))
    p.add_argument("--action-mode", default="velocity", choices=("velocity", "force"))
    p.add_argument("--init-noise", type=float, default=0.5, help="seeded start perturbation (m)")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--out", default="runs/eval")
    p.add_argument("--report", action="store_true", help="also write report.md and figures")
    args = p.parse_args(argv)
    t0 = time.perf_counter()

    def progress(r):
        print(f"{r['scenario']:<12} seed {r['seed']:>3} {r['controller']:<13} steady RMS {r['steady_rms_m']:.3g} m "
              f"return {r['return']:.4g} lost {r['formation_lost']} coll {r['collision']} ({r['wall_s']:.2f} s)",
              flush=True)  # fmt: skip

    evaluate(args.controllers.split(","), args.scenarios.split(","), _seeds(args.seeds), args.limits, args.out,
             args.action_mode, args.init_noise, args.duration, progress=progress)  # fmt: skip
    print(f"wrote {os.path.join(args.out, 'episodes.csv')} in {time.perf_counter() - t0:.1f} s")
    if args.report:
        from .report import write_report

        print(f"wrote {write_report(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
