"""Cost of the sensing models (auvform_env/sensing.py) against one world step, in one run.

Prints, at B envs and N followers (default 1024, 5, K = 3 neighbours), per control step (ms):

(a) ``FormationBatch.step`` with uniform random actions (random scenario family), ended envs reset in place;
(b) ``Sensing.step`` in mode ``scanner+acoustic`` on the batch's true state: the block refill (draws) plus the
    compiled ``step_sensing``; also the kernel alone and the refill alone (amortised per step);
(c) for comparison, drawing one step's numbers per env in a Python loop (``rng.standard_normal(out=row)`` and
    ``rng.random(out=row)`` for each of B envs, every step), the design the block refill avoids;
and the throughput of world + sensing relative to the world alone (the issue's target: >= 70 %, for the whole
env with the observation built from the sensed values, which this does not include).

Each figure is the median of ``--rounds`` rounds of ``--steps`` steps, interleaved (a, b, c in each round).

Usage: ``python benchmarks/bench_sensing.py [--envs 1024] [--followers 5] [--steps 200] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from auvform_env._jit import get_num_threads  # noqa: E402
from auvform_env.batch import FormationBatch  # noqa: E402
from auvform_env.config import EnvConfig  # noqa: E402
from auvform_env.sensing import Sensing, refill_noise, step_sensing  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=1024)
    ap.add_argument("--followers", type=int, default=5)
    ap.add_argument("--neighbours", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--block", type=int, default=16)
    args = ap.parse_args()
    B, N = args.envs, args.followers

    cfg = EnvConfig.from_options(scenario="random", random={"n_followers": N})
    batch = FormationBatch(cfg, B)
    batch.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1.0, 1.0, size=(16, B, N, 3))
    sens = Sensing({"mode": "scanner+acoustic", "scanner": {"n_neighbours": args.neighbours}}, B, N, cfg.control_dt,
                   block=args.block)  # fmt: skip
    sens.seed(batch._rngs)
    sens.reset(batch.t, batch.y)
    k = [0]

    def world():
        _, _, term, trunc, _ = batch.step(acts[k[0] % 16])
        k[0] += 1
        ended = term | trunc
        if ended.any():
            batch.reset_envs(ended)
            sens.reset(batch.t, batch.y, np.flatnonzero(ended))

    # (b) sensing on a frozen copy of the state with its own clock, so that (a) and (b) time separately
    y = batch.y.copy()
    t = batch.t.copy()
    all_envs = np.arange(B, dtype=np.int64)

    def sensing():
        t[:] += cfg.control_dt
        sens.step(t, y)

    def kernel_only():
        t[:] += cfg.control_dt
        step_sensing(t, y, all_envs, False, sens.rec, sens.state, sens.noise, sens.out)

    def refill_only():
        refill_noise(sens.noise, sens._scan_rngs, sens._msg_rngs)

    rngs = [np.random.default_rng(b) for b in range(B)]
    per_step_n = np.empty((B, 3 * N * N))
    per_step_u = np.empty((B, 2 * N))

    def naive_draws():
        for b in range(B):
            rngs[b].standard_normal(out=per_step_n[b])
            rngs[b].random(out=per_step_u[b])

    for _ in range(20):  # warm-up and compile
        world()
        sensing()
        kernel_only()

    def timed(fn, n):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - t0) / n * 1e3

    res = {"world": [], "sensing": [], "kernel": [], "naive": []}
    for _ in range(args.rounds):
        res["world"].append(timed(world, args.steps))
        res["sensing"].append(timed(sensing, args.steps))
        # the kernel alone (blocks kept from running dry by one refill per block), then the refill's share
        t0 = time.perf_counter()
        n_k = 0
        for _ in range(args.steps // (args.block - 2) + 1):
            refill_only()
            for _ in range(args.block - 2):
                kernel_only()
                n_k += 1
        res["kernel"].append((time.perf_counter() - t0) / n_k * 1e3)
        res["naive"].append(timed(naive_draws, max(args.steps // 10, 5)))
    med = {key: float(np.median(v)) for key, v in res.items()}
    med["refill"] = max(med["sensing"] - med["kernel"], 0.0)
    print(f"B = {B}, N = {N}, K = {args.neighbours}, block = {args.block}, numba threads = {get_num_threads()}, "
          f"median of {args.rounds} rounds x {args.steps} steps (ms per control step)")  # fmt: skip
    print(f"(a) world step (FormationBatch.step, random actions)   {med['world']:8.3f} ms")
    print(f"(b) Sensing.step scanner+acoustic (draws + kernel)     {med['sensing']:8.3f} ms"
          f"  = {100 * med['sensing'] / med['world']:5.1f} % of (a)")  # fmt: skip
    print(f"      step_sensing kernel alone                        {med['kernel']:8.3f} ms")
    print(f"      block refill, amortised (b - kernel)             {med['refill']:8.3f} ms")
    print(f"(c) per-step per-env draws in a Python loop (avoided)  {med['naive']:8.3f} ms"
          f"  = {100 * med['naive'] / med['world']:5.1f} % of (a)")  # fmt: skip
    print(
        f"throughput world + sensing / world alone: {100 * med['world'] / (med['world'] + med['sensing']):5.1f} %"
        " (target >= 70 % for the whole env, observation from sensed values not included)"
    )


if __name__ == "__main__":
    main()
