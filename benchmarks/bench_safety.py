"""Throughput of the CBF safety filter (issue 11): filtered vs unfiltered env steps, and the QP solvers.

(a) FormationBatch at B envs x N followers (random family, realistic limits), stepped with the three-input law's
    actions (the brain's time is excluded: only ``batch.step`` is timed) and with uniform random actions (many
    followers filtered), safety_filter "none" vs "cbf", interleaved over rounds; medians and the ratio.
(b) One 2-D QP with K + 4 rows: the compiled enumeration (auvform_env.safety.solve_qp2) vs quadprog.

    NUMBA_NUM_THREADS=2 python benchmarks/bench_safety.py [--envs 1024] [--followers 5] [--rounds 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np


def _batch(filt, B, N):
    from auvform_env.batch import FormationBatch
    from auvform_env.config import EnvConfig

    cfg = EnvConfig(scenario="random", random={"n_followers": N}, limits="realistic", safety_filter=filt)
    b = FormationBatch(cfg, B)
    b.reset(seed=0)
    return b


def _run(b, steps, policy):
    """env-steps/s of batch.step alone over ``steps`` steps (auto-reset of ended envs, outside the timing)."""
    from baselines.brains import LyapunovFollower

    brain = LyapunovFollower("three-input", config=b.config) if policy == "law" else None
    rng = np.random.default_rng(0)
    B, N = b.num_envs, b.n
    spent = 0.0
    active = 0
    for _ in range(steps):
        if policy == "law":
            a = brain.act(b.obs.reshape(B * N, -1)).reshape(B, N, 3).astype(np.float64)
        else:
            a = rng.uniform(-1, 1, (B, N, 3))
        t0 = time.perf_counter()
        b.step(a)
        spent += time.perf_counter() - t0
        active += int(b.filter_active.sum())
        if b.done.any():
            b.reset_envs(b.done)
    return B * steps / spent, active / (B * N * steps)


def bench_env(B, N, rounds, steps):
    out = {}
    batches = {f: _batch(f, B, N) for f in ("none", "cbf")}
    for policy in ("law", "random"):
        rates = {f: [] for f in batches}
        act = []
        for _ in range(rounds):
            for f, b in batches.items():
                r, a = _run(b, steps, policy)
                rates[f].append(r)
                if f == "cbf":
                    act.append(a)
        med = {f: statistics.median(v) for f, v in rates.items()}
        ratios = [c / n for c, n in zip(rates["cbf"], rates["none"])]
        out[policy] = (med, statistics.median(ratios), min(ratios), max(ratios), statistics.median(act))
        print(f"(a) {policy:6s} B={B} N={N}: unfiltered {med['none']:,.0f} env-steps/s, filtered {med['cbf']:,.0f}"
              f" -> ratio {out[policy][1]:.2f} [{out[policy][2]:.2f}-{out[policy][3]:.2f}], followers filtered "
              f"{100 * out[policy][4]:.1f} % of steps")  # fmt: skip
    return out


def bench_qp(K=3, n=20000):
    from auvform_env.safety import solve_qp2

    rng = np.random.default_rng(0)
    probs = []
    for _ in range(n):
        A = rng.normal(size=(K, 2))
        b = A @ rng.uniform(-0.5, 0.5, 2) + rng.exponential(0.3, K)
        probs.append((rng.uniform(-2, 2, 2), A, b))
    lo, hi = -np.ones(2), np.ones(2)
    solve_qp2(*probs[0], lo, hi)
    t0 = time.perf_counter()
    for x, A, b in probs:
        solve_qp2(x, A, b, lo, hi)
    ours = (time.perf_counter() - t0) / n
    try:
        import quadprog
    except ImportError:
        print(f"(b) compiled 2-D QP, K={K}: {ours * 1e6:.2f} us per call from Python (quadprog not installed)")
        return
    C0 = np.vstack([np.eye(2), -np.eye(2)])
    t0 = time.perf_counter()
    for x, A, b in probs:
        C = np.vstack([-A, C0]).T
        d = np.concatenate([-b, lo, -hi])
        quadprog.solve_qp(np.eye(2), x, C, d)
    theirs = (time.perf_counter() - t0) / n
    print(f"(b) one QP, K={K} rows + box, per call from Python: compiled enumeration {ours * 1e6:.2f} us "
          f"(inside the kernel far less), quadprog {theirs * 1e6:.2f} us")  # fmt: skip


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--followers", type=int, default=5)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=100)
    a = p.parse_args(argv)
    bench_env(a.envs, a.followers, a.rounds, a.steps)
    bench_qp()


if __name__ == "__main__":
    main()
