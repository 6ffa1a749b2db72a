"""Environment throughput against MPE2 and VMAS, one thread each side, and both cores each side.

Prints in one run:

(a) single-env PettingZoo parallel API, env-steps/s: ours (``F2-1``, 4 followers, a
    LyapunovFollower command computed from the observations every step, i.e. policy cost
    included) vs MPE2 ``simple_spread_v3`` with N = 6 agents and random actions
    (``action_space(agent).sample()``). Target ratio >= 5x.
(b) batched agent-steps/s at B = 1024: ours (``FormationBatch``, random scenario family,
    5 followers, uniform random actions, ended envs reset in place) vs VMAS ``simple_spread``
    (6 agents, 1024 envs, CPU, continuous random actions). Target ratio >= 3x.
(c) scaling table of our batched throughput for B in (1, 16, 256, 1024, 4096, 16384) and
    N in (1, 4, 16).

agent-steps = envs x agents x steps; an env-step advances one environment by one control
period (ours: 0.02 s = 2 RK4 substeps of every vehicle; MPE/VMAS: one physics step of 0.1 s).
Every number is the best of ``--repeats`` timed windows of ``--seconds`` each, after warm-up; the
two sides of a comparison are timed in alternation, so a varying machine load hits both.
(b) is printed three ways: one thread each side (numba.set_num_threads(1), torch.set_num_threads(1));
the issue's setting, torch limited to one thread and ours as shipped (batches of >= 64 envs run on
every numba thread); and every core each side (VMAS on CPU does not gain from a second thread).

Usage: ``python benchmarks/bench_envs.py [--seconds 1.5] [--repeats 2] [--quick]``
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

torch.set_num_threads(1)

import auvform_env  # noqa: E402
from auvform_env.batch import FormationBatch  # noqa: E402
from auvform_env.config import EnvConfig  # noqa: E402
from baselines.brains import LyapunovFollower  # noqa: E402


def timed(step, seconds, repeats):
    """Best rate (calls/s) of ``step()`` over ``repeats`` windows of about ``seconds`` each."""
    best = 0.0
    for _ in range(repeats):
        n, t0 = 0, time.perf_counter()
        deadline = t0 + seconds
        while True:
            for _ in range(8):
                step()
            n += 8
            t = time.perf_counter()
            if t >= deadline:
                break
        best = max(best, n / (t - t0))
    return best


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


def mpe_parallel():
    from mpe2 import simple_spread_v3

    env = simple_spread_v3.parallel_env(N=6, max_cycles=500, continuous_actions=False)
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

    def step():
        _, _, dones, _ = env.step(acts[k[0] % 16])
        k[0] += 1
        if dones.any():
            for i in torch.nonzero(dones).flatten().tolist():
                env.reset_at(i)

    torch.set_grad_enabled(False)
    for _ in range(20):
        step()
    return step, num_envs * n_agents


def compare(builders, seconds, repeats):
    """Rates of several (step, scale) builders, timed in alternation (fair under a varying machine load)."""
    made = [b() for b in builders]
    best = [0.0] * len(made)
    for _ in range(repeats):
        for i, (step, scale) in enumerate(made):
            best[i] = max(best[i], timed(step, seconds, 1) * scale)
    return best


def fmt(x):
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if x >= div:
            return f"{x / div:.2f}{unit}"
    return f"{x:.0f}"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=1.5, help="length of one timed window (s)")
    p.add_argument("--repeats", type=int, default=2, help="timed windows per measurement (best is kept)")
    p.add_argument("--quick", action="store_true", help="shorter windows and a smaller scaling table")
    args = p.parse_args(argv)
    sec, rep = (0.5, 1) if args.quick else (args.seconds, args.repeats)

    import mpe2
    import vmas

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__} "
        f"({torch.get_num_threads()} thread), mpe2 {getattr(mpe2, '__version__', '?')}, "
        f"vmas {getattr(vmas, '__version__', '?')}, CPU {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores; best of {rep} x {sec:g} s"
    )
    rows = []

    a_ours, a_mpe = compare([ours_parallel, mpe_parallel], sec, rep)
    rows.append(("(a) single env, parallel API", "env-steps/s", "F2-1, N=4, Lyapunov", a_ours,
                 "MPE2 simple_spread_v3 N=6", a_mpe))  # fmt: skip

    import numba

    B = 1024
    cores = os.cpu_count() or 1
    numba.set_num_threads(1)
    b_ours, b_vmas = compare([lambda: ours_batch(B, 5), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append((f"(b) batched B={B}, 1 thread each", "agent-steps/s", "random family, N=5", b_ours,
                 "VMAS simple_spread N=6", b_vmas))  # fmt: skip
    # the setting: torch limited to one thread, ours as shipped (numba threads for B >= 64)
    numba.set_num_threads(cores)
    bt_ours, bt_vmas = compare([lambda: ours_batch(B, 5), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append((f"    ours {cores} threads, torch 1", "agent-steps/s", "random family, N=5", bt_ours,
                 "VMAS simple_spread N=6", bt_vmas))  # fmt: skip
    torch.set_num_threads(cores)
    b2_ours, b2_vmas = compare([lambda: ours_batch(B, 5), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append((f"    {cores} threads each", "agent-steps/s", "random family, N=5", b2_ours,
                 "VMAS simple_spread N=6", b2_vmas))  # fmt: skip
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    # context, not a target: twice the integration work per step (the previous default, h = 5 ms)
    b4_ours, b4_vmas = compare([lambda: ours_batch(B, 5, substeps=4), lambda: vmas_batch(B, 6)], sec, rep)
    rows.append(("    (info) substeps=4, 1 thread", "agent-steps/s", "N=5, 4 RK4 steps/0.02 s", b4_ours,
                 "VMAS simple_spread N=6", b4_vmas))  # fmt: skip
    # (c) on every core
    numba.set_num_threads(cores)
    torch.set_num_threads(cores)

    w = (30, 14, 22, 10, 26, 10, 8)
    line = "  ".join(f"{{:<{x}}}" for x in w)
    print()
    print(line.format("benchmark", "unit", "ours", "rate", "reference", "rate", "ratio"))
    print(line.format(*("-" * x for x in w)))
    for name, unit, what, ours, ref_name, ref in rows:
        print(line.format(name, unit, what, fmt(ours), ref_name, fmt(ref), f"{ours / ref:.1f}x"))
    print(
        "ours per env-step: 2 RK4 substeps (8 RHS evaluations) of every vehicle, leader autopilot and Eq. 16 "
        "loops included; MPE2/VMAS: one integration step of point masses."
    )
    targets = ((a_ours / a_mpe, 5.0, "(a) vs MPE2"), (bt_ours / bt_vmas, 3.0, "(b) vs VMAS, torch 1 thread"),
               (b2_ours / b2_vmas, 3.0, "(b) all cores each"), (b_ours / b_vmas, 3.0, "(b) 1 thread each"))  # fmt: skip
    print("targets: " + "; ".join(f"{n} {r:.1f}x {'>=' if r >= t else '<'} {t:g}x" for r, t, n in targets))

    Bs = (1, 16, 256, 1024, 4096) if args.quick else (1, 16, 256, 1024, 4096, 16384)
    Ns = (1, 4, 16)
    print()
    print(f"(c) our batched throughput, agent-steps/s (env-steps/s = agent-steps/s / N); {cores} threads, B >= 64")
    head = "  ".join([f"{'B':>6}"] + [f"{'N=' + str(n):>10}" for n in Ns] + [f"{'env-steps/s N=4':>16}"])
    print(head)
    print("-" * len(head))
    for b in Bs:
        s = min(sec, 1.0) if b >= 4096 else sec
        r = compare([lambda n=n, b=b: ours_batch(b, n) for n in Ns], s, rep)
        print("  ".join([f"{b:>6}"] + [f"{fmt(x):>10}" for x in r] + [f"{fmt(r[1] / 4):>16}"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
