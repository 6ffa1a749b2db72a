"""Environment throughput against MPE2 and VMAS, one thread each side, and both cores each side.

Prints in one run:

(a) single-env PettingZoo parallel API, env-steps/s: ours (``F2-1``, 4 followers, a
    LyapunovFollower command computed from the observations every step, i.e. policy cost
    included) vs MPE2 ``simple_spread`` (``simple_spread_v4`` in mpe2 >= 1.2, else ``_v3``) with N = 6 agents
    and random actions
    (``action_space(agent).sample()``). Target ratio >= 5x.
(b) batched agent-steps/s at B = 1024: ours (``FormationBatch``, random scenario family,
    5 followers, uniform random actions, ended envs reset in place) vs VMAS ``simple_spread``
    (6 agents, 1024 envs, CPU, continuous random actions). Target ratio >= 3x.
(c) scaling table of our batched throughput for B in (1, 16, 256, 1024, 4096, 16384) and
    N in (1, 4, 16).

agent-steps = envs x agents x steps; an env-step advances one environment by one control
period (ours: 0.02 s = 2 RK4 substeps of every vehicle; MPE/VMAS: one physics step of 0.1 s).
Each comparison is ``--rounds`` rounds after warm-up; a round times each side for a fixed number of
steps (calibrated once to about ``--seconds``), A then B, so a varying machine load hits both sides
of a round alike. Printed: each side's median rate, and the median of the per-round ratios with
their range (min-max), the spread that shows how much the load moved the figure.
(b) is printed three ways: one thread each side (numba.set_num_threads(1), torch.set_num_threads(1));
the issue's setting, torch limited to one thread and ours as shipped (batches of >= 64 envs run on
every numba thread); and every core each side (VMAS on CPU does not gain from a second thread).

Usage: ``python benchmarks/bench_envs.py [--seconds 0.5] [--rounds 7] [--quick]``
(needs the ``bench`` extra: ``pip install mpe2 vmas``).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402

TORCH_THREADS = [1]
"""the torch threads a VMAS side is asked to run on (set_torch_threads)"""


def set_torch_threads(n: int) -> None:
    TORCH_THREADS[0] = int(n)
    torch.set_num_threads(int(n))


set_torch_threads(1)

import auvform_env  # noqa: E402
from auvform_env.batch import FormationBatch  # noqa: E402
from auvform_env.config import EnvConfig  # noqa: E402
from baselines.brains import LyapunovFollower  # noqa: E402


def calibrate(step, seconds):
    """Number of ``step()`` calls (a multiple of 8) that takes about ``seconds``."""
    n, t0 = 0, time.perf_counter()
    while True:
        for _ in range(8):
            step()
        n += 8
        t = time.perf_counter()
        if t - t0 >= min(seconds, 0.25):
            break
    return max(8, int(round(n * seconds / (t - t0) / 8)) * 8)


def timed_steps(step, n):
    """Rate (calls/s) of ``n`` calls of ``step()``."""
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t0)


class Comparison:
    """Per-round rates of several sides timed in alternation; ``ratio()`` is the median per-round ratio."""

    def __init__(self, rates):
        self.rates = np.asarray(rates, dtype=float)  # (rounds, sides)

    def __getitem__(self, i):
        return float(np.median(self.rates[:, i]))

    def ratio(self, i=0, j=1):
        r = self.rates[:, i] / self.rates[:, j]
        return float(np.median(r)), float(r.min()), float(r.max())


# ---------------------------------------------------------------------------- (a) single env
def ours_parallel():
    env = auvform_env.parallel_env("F2-1")
    brain = LyapunovFollower("three-input", config=env.config)
    agents = env.possible_agents
    state = {"obs": env.reset(seed=0)[0]}

    def step():
        if not env.agents:
            state["obs"] = env.reset()[0]
        obs = state["obs"]
        act = brain.act(np.stack([obs[a] for a in agents]))
        state["obs"] = env.step({a: act[i] for i, a in enumerate(agents)})[0]

    for _ in range(200):
        step()
    return step, 1


def mpe_spread_module():
    """(module, name): mpe2 1.2 renamed ``simple_spread_v3`` to ``simple_spread_v4``; take whichever exists."""
    import importlib

    for name in ("simple_spread_v4", "simple_spread_v3"):
        try:
            return importlib.import_module(f"mpe2.{name}"), name
        except ImportError:
            continue
    raise ImportError("mpe2 has neither simple_spread_v4 nor simple_spread_v3")


def mpe_parallel():
    module, _ = mpe_spread_module()
    env = module.parallel_env(N=6, max_cycles=500, continuous_actions=False)
    env.reset(seed=0)
    for a in env.possible_agents:
        env.action_space(a).seed(0)

    def step():
        if not env.agents:
            env.reset()
        env.step({a: env.action_space(a).sample() for a in env.agents})

    for _ in range(200):
        step()
    return step, 1


# ---------------------------------------------------------------------------- (b, c) batched
def ours_batch(num_envs, n_followers, **options):
    cfg = EnvConfig.from_options(scenario="random", random={"n_followers": n_followers}, **options)
    batch = FormationBatch(cfg, num_envs)
    batch.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1.0, 1.0, size=(16, num_envs, n_followers, 3))
    k = [0]

    def step():
        _, _, term, trunc, _ = batch.step(acts[k[0] % 16])
        k[0] += 1
        ended = term | trunc
        if ended.any():
            batch.reset_envs(ended)

    for _ in range(20):
        step()
    return step, num_envs * n_followers


def vmas_batch(num_envs, n_agents):
    import vmas

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = vmas.make_env(
            "simple_spread", num_envs=num_envs, device="cpu", continuous_actions=True, n_agents=n_agents, seed=0
        )
    env.reset()
    gen = torch.Generator().manual_seed(0)
    acts = [
        [torch.rand(num_envs, 2, generator=gen) * 2.0 - 1.0 for _ in range(n_agents)] for _ in range(16)
    ]  # in [-1, 1]: simple_spread's u_range
    k = [0]
    threads = TORCH_THREADS[0]

    def step():
        # torch's thread count is the process's OpenMP one, which numba's OpenMP pool (our side, in the same process)
        # raises to its own when it starts: VMAS then ran on 2 threads where 1 was asked, 30 % slower here
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        _, _, dones, _ = env.step(acts[k[0] % 16])
        k[0] += 1
        if dones.any():
            for i in torch.nonzero(dones).flatten().tolist():
                env.reset_at(i)

    torch.set_grad_enabled(False)
    for _ in range(20):
        step()
    return step, num_envs * n_agents


def compare(builders, seconds, rounds):
    """Rates of several (step, scale) builders: ``rounds`` rounds, each side a fixed number of steps per round
    (about ``seconds``), the sides in turn within a round (fair under a varying machine load)."""
    made = [b() for b in builders]
    counts = [calibrate(step, seconds) for step, _ in made]
    rates = [[timed_steps(step, n) * scale for (step, scale), n in zip(made, counts)] for _ in range(rounds)]
    return Comparison(rates)


def fmt(x):
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if x >= div:
            return f"{x / div:.2f}{unit}"
    return f"{x:.0f}"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=0.5, help="length of one side's timed window in a round (s)")
    p.add_argument("--rounds", type=int, default=7, help="rounds per comparison (median and range reported)")
    p.add_argument("--quick", action="store_true", help="shorter windows, 3 rounds and a smaller scaling table")
    args = p.parse_args(argv)
    if not (args.seconds > 0 and args.rounds >= 1):
        p.error("--seconds must be > 0 and --rounds >= 1")
    sec, rep = (0.2, 3) if args.quick else (args.seconds, args.rounds)

    import mpe2
    import vmas

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__} "
        f"({torch.get_num_threads()} thread), mpe2 {getattr(mpe2, '__version__', '?')}, "
        f"vmas {getattr(vmas, '__version__', '?')}, CPU {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores; {rep} interleaved rounds of ~{sec:g} s per side, median ratio [min-max]"
    )
    _, mpe_name = mpe_spread_module()
    rows = []

    a = compare([ours_parallel, mpe_parallel], sec, rep)
    rows.append(("(a) single env, parallel API", "env-steps/s", "F2-1, N=4, Lyapunov", a, f"MPE2 {mpe_name} N=6"))

    import numba

    B = 1024
    cores = os.cpu_count() or 1
    numba.set_num_threads(1)
    b1 = compare([lambda: ours_batch(B, 5), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append((f"(b) batched B={B}, 1 thread each", "agent-steps/s", "random family, N=5", b1,
                 "VMAS simple_spread N=6"))  # fmt: skip
    # the setting: torch limited to one thread, ours as shipped (numba threads for B >= 64)
    numba.set_num_threads(cores)
    bt = compare([lambda: ours_batch(B, 5), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append((f"    ours {cores} threads, torch 1", "agent-steps/s", "random family, N=5", bt,
                 "VMAS simple_spread N=6"))  # fmt: skip
    set_torch_threads(cores)
    b2 = compare([lambda: ours_batch(B, 5), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append((f"    {cores} threads each", "agent-steps/s", "random family, N=5", b2, "VMAS simple_spread N=6"))
    set_torch_threads(1)
    numba.set_num_threads(1)
    # context, not a target: twice the integration work per step (the previous default, h = 5 ms)
    b4 = compare([lambda: ours_batch(B, 5, substeps=4), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append(("    (info) substeps=4, 1 thread", "agent-steps/s", "N=5, 4 RK4 steps/0.02 s", b4,
                 "VMAS simple_spread N=6"))  # fmt: skip
    # (c) on every core
    numba.set_num_threads(cores)
    set_torch_threads(cores)

    w = (30, 14, 22, 10, 26, 10, 22)
    line = "  ".join(f"{{:<{x}}}" for x in w)
    print()
    print(line.format("benchmark", "unit", "ours", "median", "reference", "median", "ratio median [min-max]"))
    print(line.format(*("-" * x for x in w)))
    for name, unit, what, cmp, ref_name in rows:
        med, lo, hi = cmp.ratio()
        print(line.format(name, unit, what, fmt(cmp[0]), ref_name, fmt(cmp[1]), f"{med:.1f}x [{lo:.1f}-{hi:.1f}]"))
    print(
        "ours per env-step: 2 RK4 substeps (8 RHS evaluations) of every vehicle, leader autopilot and Eq. 16 "
        "loops included; MPE2/VMAS: one integration step of point masses."
    )
    targets = ((a.ratio()[0], 5.0, "(a) vs MPE2"), (bt.ratio()[0], 3.0, "(b) vs VMAS, torch 1 thread"),
               (b2.ratio()[0], 3.0, "(b) all cores each"), (b1.ratio()[0], 3.0, "(b) 1 thread each"))  # fmt: skip
    print("targets (median ratios): " + "; ".join(f"{n} {r:.1f}x {'>=' if r >= t else '<'} {t:g}x"
                                                  for r, t, n in targets))  # fmt: skip

    Bs = (1, 16, 256, 1024, 4096) if args.quick else (1, 16, 256, 1024, 4096, 16384)
    Ns = (1, 4, 16)
    print()
    print(f"(c) our batched throughput, agent-steps/s (env-steps/s = agent-steps/s / N); {cores} threads, B >= 64")
    head = "  ".join([f"{'B':>6}"] + [f"{'N=' + str(n):>10}" for n in Ns] + [f"{'env-steps/s N=4':>16}"])
    print(head)
    print("-" * len(head))
    for b in Bs:
        c = compare([lambda n=n, b=b: ours_batch(b, n) for n in Ns], sec, rep)
        r = [c[i] for i in range(len(Ns))]
        print("  ".join([f"{b:>6}"] + [f"{fmt(x):>10}" for x in r] + [f"{fmt(r[1] / 4):>16}"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
