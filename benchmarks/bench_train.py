"""Training throughput: RLlib PPO with 0, 1 and 2 env runners against the SB3 path, in one process.

Every side trains the default :class:`~agents.train.TrainConfig` (random family, 3 followers, 16 scenarios,
``n_steps`` 128: 6144 follower decisions per rollout, minibatch 2048, 10 epochs, action repeat 5) with the
held-out evaluation and checkpoints off, through the real entry point (:func:`agents.train.train`). The rate is
follower decisions per second (the unit of ``total_timesteps``; each is ``action_repeat`` control periods of one
follower) between the start of the second rollout and the end of the last, so Ray's start, the algorithm's build
and the first rollout (compilation, warm-up) are excluded. Sides alternate over ``--repeats`` rounds so the
machine's load hits all of them; the table has the median and the min-max over rounds. For RLlib the split of an
iteration into sampling and learner update is RLlib's own timers (median over rounds).

``--sample-only`` also times sampling alone (``env_runner.sample()``, 0 env runners) with the env RLlib wraps,
``ParallelPettingZooEnv(AUVFormationParallelEnv)``, against a thin MultiAgentEnv over ``FormationBatch`` (the
comparison behind agents.engines.rllib's choice of env).

Needs the rllib venv (SB3 is installed there too). Usage::

    RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0 python benchmarks/bench_train.py [--repeats 3] [--iters 3] [--sample-only]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from agents.train import TrainConfig, train  # noqa: E402

BASE = dict(eval_every=0, eval_f1=False, checkpoint_every=0, seed=0)


def run(side: str, iters: int, tmp: str) -> dict:
    """One training run of ``side`` ('sb3' or 'rllib-K'): decisions/s between the start of the second rollout and
    the start of rollout ``iters + 2``, where the run is stopped (both engines call the hook at every rollout start,
    after the previous update)."""
    engine, _, k = side.partition("-")
    kw = dict(BASE, engine=engine)
    if engine == "rllib":
        kw["num_env_runners"] = int(k)
    rollout = TrainConfig(**kw).n_steps * TrainConfig(**kw).num_scenarios * TrainConfig(**kw).n_followers
    cfg = TrainConfig(**kw, total_timesteps=(iters + 3) * rollout, out_dir=os.path.join(tmp, side))
    marks, timers = [], []

    def hook(trainer):
        n = trainer.model.num_timesteps if engine == "sb3" else trainer.num_timesteps
        marks.append((time.perf_counter(), n))
        res = getattr(trainer, "last_result", None)
        if res is not None and len(marks) > 2:
            timers.append((res["timers"].get("env_runner_sampling_timer"), res["timers"].get("learner_update_timer")))
        if len(marks) == iters + 2:
            trainer.stop.requested = True

    train(cfg, step_hook=hook, export=False)
    (t1, n1), (t2, n2) = marks[1], marks[-1]
    out = {"rate": (n2 - n1) / (t2 - t1)}
    if timers:
        out["sample_s"] = statistics.median(t[0] for t in timers if t[0] is not None)
        out["learn_s"] = statistics.median(t[1] for t in timers if t[1] is not None)
    return out


def sample_only(inner: str, calls: int) -> float:
    """Decisions/s of ``env_runner.sample()`` (0 env runners) with the given inner env."""
    from agents.engines import rllib as R

    cfg = TrainConfig(**BASE, engine="rllib")
    ec = cfg.env_config()
    with R.ray_session(None, 1):
        conf = R.algo_config(cfg, ec)
        conf.env_config["inner"] = inner
        algo = conf.build_algo()
        try:
            algo.env_runner.sample()  # warm-up
            t = time.perf_counter()
            n = sum(sum(e.agent_steps() for e in algo.env_runner.sample()) for _ in range(calls))
            return n / (time.perf_counter() - t)
        finally:
            algo.stop()


def fmt(xs) -> str:
    return f"{statistics.median(xs):,.0f} ({min(xs):,.0f}-{max(xs):,.0f})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--iters", type=int, default=3, help="timed rollouts per run (after one warm-up rollout)")
    p.add_argument("--sides", default="sb3,rllib-0,rllib-1,rllib-2")
    p.add_argument("--sample-only", action="store_true", help="also: sampling alone, PettingZoo env vs thin env")
    args = p.parse_args(argv)
    import ray

    sides = args.sides.split(",")
    res = {s: [] for s in sides}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for s in sides:
                res[s].append(run(s, args.iters, tmp))
                print(f"round {r + 1} {s}: {res[s][-1]['rate']:,.0f} decisions/s", file=sys.stderr, flush=True)
    cfg = TrainConfig()
    rep = cfg.action_repeat
    print(f"\nray {ray.__version__}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the end, "
          f"{time.perf_counter() - t0:.0f} s; default TrainConfig: {cfg.num_scenarios} scenarios x "
          f"{cfg.n_followers} followers x n_steps {cfg.n_steps} = "
          f"{cfg.num_scenarios * cfg.n_followers * cfg.n_steps} decisions per rollout, minibatch {cfg.batch_size}, "
          f"{cfg.n_epochs} epochs, action repeat {rep}\n")  # fmt: skip
    print("| engine | env runners | follower decisions/s, median (min-max) | control periods/s | "
          "sampling s / learner s per iteration |")
    print("|---|---|---|---|---|")
    for s in sides:
        rates = [x["rate"] for x in res[s]]
        split = ""
        if "sample_s" in res[s][0]:
            split = (f"{statistics.median(x['sample_s'] for x in res[s]):.2f} / "
                     f"{statistics.median(x['learn_s'] for x in res[s]):.2f}")  # fmt: skip
        eng, _, k = s.partition("-")
        print(f"| {eng} | {k or '-'} | {fmt(rates)} | {statistics.median(rates) * rep:,.0f} | {split or '-'} |")
    if args.sample_only:
        smp = {"pettingzoo": [], "batch": []}
        for _ in range(args.repeats):
            for inner in smp:
                smp[inner].append(sample_only(inner, 2))
        print("\nsampling alone (env_runner.sample(), 0 env runners), follower decisions/s, median (min-max):")
        print(f"- ParallelPettingZooEnv(AUVFormationParallelEnv): {fmt(smp['pettingzoo'])}")
        print(f"- thin MultiAgentEnv over FormationBatch(config, 1): {fmt(smp['batch'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
