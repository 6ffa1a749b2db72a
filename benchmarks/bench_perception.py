"""Throughput of observation layout 2 and the sensing models, against layout 1 and VMAS, in one run.

Prints:

(a) env-steps/s and agent-steps/s at B = 1024 envs, N = 5 followers (``FormationBatch``, random scenario family,
    uniform random actions, ended envs reset in place, as ``bench_envs.py``) for layout 1 under ideal sensing
    (the 15-float observation of release 0.1), layout 2 ideal with K = 3 neighbours, layout 2 under
    ``scanner+acoustic`` with K = 3, and VMAS ``simple_spread`` with 6 agents at B = 1024 (CPU, torch on one
    thread, as ``bench_envs.py``); the ratios per round (median [min-max]) against layout 1 ideal and against VMAS.
    Targets: sensed / ideal >= 0.70, ours / VMAS >= 3.
(b) K = 3 at N in (5, 16, 64): the cost of the O(N^2) neighbour selection and scan, the same three sides.
(c) where a sensed step's time goes, per kernel (ms per step, the batch's calls timed one by one): the world
    integration, the noise refill (draws for every env whose block runs low, also when a reset's call finds it
    so), the one perception kernel (``sense_and_perceive``: the true errors,
    the sensors and layout 2), rewards and ends (``outcome``), resets of ended envs (``reset_envs``, with their
    own perception calls), the rest (action checks, info copies). It runs at
    least ``--profile-steps`` steps and long enough for two refills of the scanner's noise blocks (3 N^2 normals
    per env and scan, drawn ``batch.noise_block(B, N)`` scans at a time): the windows of (a) and (b) may hold
    fewer steps than one refill cycle and then leave its cost out of the sensed rate; (c) shows its share.

Each comparison is ``--rounds`` rounds after warm-up; in a round each side runs a fixed number of steps (calibrated
once to about ``--seconds``), the sides in turn, so a varying machine load hits every side of a round alike.
numba uses ``NUMBA_NUM_THREADS`` threads (batches of >= 64 envs run on all of them); run it with 1 and 2.
The OpenMP wait policy matters as much as any kernel. libgomp's default (``OMP_WAIT_POLICY`` unset) lets numba's
threads spin a while after each parallel region, so the next region starts at once: measure the figures of the
issue that way, on a quiet machine, as a user runs the env. ``OMP_WAIT_POLICY=passive`` puts them to sleep
instead; every region then pays a wake-up (about 0.1 ms here, 2 regions per step: a sensed step 2.23 -> 2.58 ms,
the scanner+acoustic kernel 0.35 -> 0.48 ms), so passive understates our side. It is the setting for a loaded
machine only: there the spinning threads wait for time slices (~7 ms per region under load average 3 on 2
cores) and starve the VMAS side, which runs in the same process. The header prints the policy in effect.

Usage: ``NUMBA_NUM_THREADS=2 python benchmarks/bench_perception.py [--seconds 0.5] [--rounds 7] [--envs 1024]``
(needs the ``bench`` extra for VMAS: ``pip install vmas``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

import torch  # noqa: E402

torch.set_num_threads(1)

from bench_envs import Comparison, compare, fmt, ours_batch, vmas_batch  # noqa: E402

import auvform_env.batch as batch_mod  # noqa: E402
import auvform_env.sensing as sensing_mod  # noqa: E402
from auvform_env._jit import get_num_threads  # noqa: E402
from auvform_env.config import EnvConfig  # noqa: E402

SIDES = (
    ("layout 1, ideal", {"obs_layout": 1}),
    ("layout 2, ideal, K=3", {"obs_layout": 2, "n_neighbours": 3}),
    ("layout 2, scanner+acoustic, K=3", {"obs_layout": 2, "n_neighbours": 3, "sensing": "scanner+acoustic"}),
)
SENSED = 2  # index of the sensed side in SIDES
VMAS_AGENTS = 6


def ratio_text(cmp, i, j):
    med, lo, hi = cmp.ratio(i, j)
    return f"{med:.2f}x [{lo:.2f}-{hi:.2f}]"


def table_a(B, N, sec, rep):
    builders = [lambda o=o: ours_batch(B, N, **o) for _, o in SIDES] + [lambda: vmas_batch(B, VMAS_AGENTS)]
    cmp = compare(builders, sec, rep)
    v = len(SIDES)
    # per round, env-steps: each side's agent-steps over its agents per env (ours N followers, VMAS its agents)
    env_cmp = Comparison(cmp.rates / np.array([N] * len(SIDES) + [VMAS_AGENTS], dtype=float))
    w = (34, 13, 15, 22, 24, 22)
    line = "  ".join(f"{{:<{x}}}" for x in w)
    print(f"(a) B = {B}, N = {N} followers + the leader (VMAS: {VMAS_AGENTS} agents), median rates, per-round "
          "ratios median [min-max]")
    print(line.format("side", "env-steps/s", "agent-steps/s", "vs layout 1 ideal", "vs VMAS, agent-steps",
                      "vs VMAS, env-steps"))  # fmt: skip
    print(line.format(*("-" * x for x in w)))
    for i, (name, _) in enumerate(SIDES):
        print(line.format(name, fmt(env_cmp[i]), fmt(cmp[i]), ratio_text(cmp, i, 0), ratio_text(cmp, i, v),
                          ratio_text(env_cmp, i, v)))  # fmt: skip
    print(line.format(f"VMAS simple_spread N={VMAS_AGENTS}", fmt(env_cmp[v]), fmt(cmp[v]), "", "", ""))
    sensed_ideal = cmp.ratio(SENSED, 0)[0]
    sensed_l2 = cmp.ratio(SENSED, 1)[0]
    agent = cmp.ratio(SENSED, v)[0]
    env = env_cmp.ratio(SENSED, v)[0]
    ok = lambda r, x: ">=" if r >= x else "<"  # noqa: E731
    print(f"targets (sensed side): sensed / layout 1 ideal {sensed_ideal:.2f} {ok(sensed_ideal, 0.7)} 0.70 (sensed / "
          f"layout 2 ideal {sensed_l2:.2f}); sensed / VMAS {agent:.2f}x {ok(agent, 3)} 3x in agent-steps/s "
          f"({N} followers against {VMAS_AGENTS} agents), {env:.2f}x {ok(env, 3)} 3x in env-steps/s ({N + 1} vehicles "
          f"against {VMAS_AGENTS})")  # fmt: skip


def table_b(B, Ns, sec, rep):
    print()
    print(f"(b) K = 3 against the number of followers, B = {B}: env-steps/s (agent-steps/s), ratio to layout 1 ideal")
    w = (6,) + (30,) * len(SIDES)
    line = "  ".join(f"{{:<{x}}}" for x in w)
    print(line.format("N", *(name for name, _ in SIDES)))
    print(line.format(*("-" * x for x in w)))
    for N in Ns:
        cmp = compare([lambda o=o, N=N: ours_batch(B, N, **o) for _, o in SIDES], sec, rep)
        cells = [f"{fmt(cmp[i] / N)} ({fmt(cmp[i])}) {cmp.ratio(i, 0)[0]:.2f}x" for i in range(len(SIDES))]
        print(line.format(str(N), *cells))
    print("(the windows may hold no refill of the scanner's pre-drawn noise: (c) shows its share of a sensed step)")


class Timed:
    """Wraps a function (a module's or an instance's attribute), accumulating its wall time (s), also per outer
    Timed call it ran inside (:meth:`inside`)."""

    running: list = []

    def __init__(self, owner, name):
        self.module, self.name, self.fn = owner, name, getattr(owner, name)
        self.total = 0.0
        self.within = {}
        setattr(owner, name, self)

    def __call__(self, *args, **kwargs):
        t0 = time.perf_counter()
        Timed.running.append(self)
        try:
            out = self.fn(*args, **kwargs)
        finally:
            Timed.running.pop()
        dt = time.perf_counter() - t0
        self.total += dt
        for outer in Timed.running:
            self.within[id(outer)] = self.within.get(id(outer), 0.0) + dt
        return out

    def inside(self, outer) -> float:
        """Time of this function's calls made while ``outer`` was running."""
        return self.within.get(id(outer), 0.0)

    def restore(self):
        setattr(self.module, self.name, self.fn)


def profile(B, N, min_steps):
    """Per-kernel time of a sensed step (ms per step), each kernel's calls timed inside one run of at least
    ``min_steps`` steps that holds two refills of the scanner's noise blocks."""
    cfg = EnvConfig.from_options(scenario="random", random={"n_followers": N}, **SIDES[SENSED][1])
    batch = batch_mod.FormationBatch(cfg, B)
    batch.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1.0, 1.0, size=(16, B, N, 3))
    k = [0]

    def step():
        _, _, term, trunc, _ = batch.step(acts[k[0] % 16])
        k[0] += 1
        if (term | trunc).any():
            batch.reset_envs(term | trunc)

    for _ in range(20):
        step()
    per_scan = round(1.0 / (cfg.sensing.scanner.rate_hz * cfg.control_dt))
    refill_every = batch.sensing.noise.normal.shape[1] - sensing_mod.RESERVE + 1  # scans
    steps = max(min_steps, 2 * refill_every * per_scan + per_scan)
    names = [(batch_mod, "advance"), (batch_mod, "advance_parallel"), (sensing_mod, "refill_noise"),
             (batch_mod, "sense_and_perceive"), (batch_mod, "outcome"), (batch, "reset_envs")]  # fmt: skip
    timers = [Timed(m, n) for m, n in names]
    try:
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        total = time.perf_counter() - t0
    finally:
        for tm in timers:
            tm.restore()
    # the perception kernel runs inside reset_envs too: a reset's share is its own, the kernel's the steps'. The
    # refill is not a reset's: whichever call finds the blocks low tops up every env's, so all of it is its own line
    perception = timers[3].total - timers[3].inside(timers[5])
    refill, refill_in_resets = timers[2].total, timers[2].inside(timers[5])
    parts = {"world (advance)": timers[0].total + timers[1].total, "noise refill (draws, all envs)": refill,
             "perception (true errors, sensors, layout 2; one kernel)": perception - (refill - refill_in_resets),
             "outcome": timers[4].total,
             "resets (reset_envs, without refills)": timers[5].total - refill_in_resets}  # fmt: skip
    parts["rest (checks, info)"] = total - sum(parts.values())
    ms = 1e3 / steps
    block = batch.sensing.noise.normal.shape[1]
    print(f"    N = {N} ({steps} steps, noise block {block} scans): {total * ms:.2f} ms per step = " + ", ".join(
        f"{k} {v * ms:.2f} ({100 * v / total:.0f} %)" for k, v in parts.items()))  # fmt: skip


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=0.5, help="one side's timed window in a round (s)")
    p.add_argument("--rounds", type=int, default=7, help="rounds per comparison (median and range reported)")
    p.add_argument("--envs", type=int, default=1024, help="batch size B")
    p.add_argument("--followers", type=int, default=5, help="N of table (a)")
    p.add_argument("--scaling", default="5,16,64", help="N of table (b), comma separated ('' to skip)")
    p.add_argument("--profile-steps", type=int, default=200, help="least steps of the per-kernel profile (0 skips)")
    args = p.parse_args(argv)
    if not (args.seconds > 0 and args.rounds >= 1 and args.envs >= 1 and args.followers >= 1):
        p.error("--seconds must be > 0, --rounds, --envs and --followers >= 1")
    Ns = [int(x) for x in args.scaling.split(",") if x.strip()]
    import vmas

    print(f"python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__} "
          f"({torch.get_num_threads()} thread), vmas {getattr(vmas, '__version__', '?')}, numba threads "
          f"{get_num_threads()} (OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}), {os.cpu_count()} "
          f"cores; {args.rounds} interleaved rounds of ~{args.seconds:g} s per side")  # fmt: skip
    table_a(args.envs, args.followers, args.seconds, args.rounds)
    if Ns:
        table_b(args.envs, Ns, args.seconds, args.rounds)
    if args.profile_steps:
        print()
        print(f"(c) where a sensed step goes ({SIDES[SENSED][0]}, B = {args.envs}), ms per step and share")
        for N in sorted({args.followers, *Ns}):
            profile(args.envs, N, args.profile_steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
