"""Batched throughput on a user path against a built-in path, in the same run.

The issue's setting: ``gym.make_vec("AUVFormation-v0", num_envs=256, vectorization_mode="vector_entry_point",
scenario=...)`` with random actions, F1's slots and starts on

- ``builtin``: F1 as registered (the paper's three-corner path, a RadialPath in closed form);
- ``user``: a user ``Path`` subclass that only implements ``derivatives(t)`` (an ellipse), fitted once at
  reset to a piecewise quintic (``references.fit_path``) and evaluated in the compiled step;
- ``waypoint``: a ``WaypointPath.lawnmower`` survey (a piecewise quintic by construction);
- ``lissajous``: the built-in ellipse family in closed form.

Each side runs ``--steps`` env-steps per round after warm-up; the sides alternate over ``--rounds`` rounds so
machine load hits all of them, and the printed figure is the median env-steps/s with the min-max over rounds,
then the median of the per-round ratios to ``builtin``.

Usage: ``python benchmarks/bench_paths.py [--rounds 7] [--steps 300] [--envs 256]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import gymnasium as gym  # noqa: E402

import auvform_env  # noqa: E402, F401  (registers AUVFormation-v0)
from auvform_env.references import Path, WaypointPath, ellipse  # noqa: E402
from auvform_env.scenarios import get_scenario, place_followers  # noqa: E402


class UserEllipse(Path):
    """What a user writes: only derivatives(t). x = 10 cos(0.1 t), y = 6 sin(0.1 t)."""

    name = "user-ellipse"

    def derivatives(self, t):
        w, a, b = 0.1, 10.0, 6.0
        e, s = np.cos(w * t), np.sin(w * t)
        return (a * e + 1j * b * s, w * (-a * s + 1j * b * e), -(w**2) * (a * e + 1j * b * s),
                w**3 * (a * s - 1j * b * e))  # fmt: skip


def on_path(path):
    """F1's slots with the leader 1 m off the path start and the followers 1.5 m off their slots."""
    s = get_scenario("F1")
    x, y, phi = path.reference(np.array(0.0))[:3]
    lead = (x - 1.0, y, phi, 0.0, 0.0, 0.0)
    return s.with_options(name=f"F1-{path.name}", path=path, leader0=lead,
                          followers0=place_followers(lead, s.slots, ((1.5, 0.0), (0.0, -1.5))))  # fmt: skip


def make(scenario, envs):
    env = gym.make_vec("AUVFormation-v0", num_envs=envs, vectorization_mode="vector_entry_point", scenario=scenario)
    env.reset(seed=0)
    return env


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--envs", type=int, default=256)
    args = p.parse_args(argv)
    sides = {"builtin": "F1", "user": on_path(UserEllipse()), "waypoint": on_path(WaypointPath.lawnmower()),
             "lissajous": on_path(ellipse())}  # fmt: skip
    envs = {k: make(s, args.envs) for k, s in sides.items()}
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (args.steps, args.envs, 3)).astype(np.float32)
    for env in envs.values():  # warm-up (compilation, first fit)
        for a in acts[:20]:
            env.step(a)
    rates = {k: [] for k in envs}
    for _ in range(args.rounds):
        for k, env in envs.items():
            t0 = time.perf_counter()
            for a in acts:
                env.step(a)
            rates[k].append(args.steps * args.envs / (time.perf_counter() - t0))
    print(f"B = {args.envs}, {args.steps} steps x {args.rounds} interleaved rounds; env-steps/s median [min, max]")
    base = np.array(rates["builtin"])
    for k, r in rates.items():
        r = np.array(r)
        ratio = r / base
        print(f"  {k:<10} {np.median(r) / 1e3:8.1f}k [{r.min() / 1e3:.1f}k, {r.max() / 1e3:.1f}k]   "
              f"ratio to builtin: median {np.median(ratio):.3f} [{ratio.min():.3f}, {ratio.max():.3f}]")  # fmt: skip
    fit = envs["user"].unwrapped.batch.packer
    cp = next(c for c, _ in fit._rows.values())
    print(f"user path fit: {cp.n_pieces} quintic pieces on [0, {cp.t_end:g}] s, errors {cp.fit_error}")


if __name__ == "__main__":
    main()
