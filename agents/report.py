"""Markdown report of an evaluation run (``episodes.csv`` from :mod:`agents.evaluate`).

``write_report(run_dir)`` writes ``run_dir/report.md`` with, per scenario x controller, the mean,
the interquartile mean (``scipy.stats.trim_mean(x, 0.25)``) and a 95 % bootstrap CI of the
mean (``scipy.stats.bootstrap``) of the steady RMS error, settling time, return, peak/RMS force
and control effort; the fraction of paired seeds on which each learned controller's steady RMS
is lower than the baseline's ("P(beats baseline)"); and figures (``run_dir/figures``): overlaid
trajectories (Fig. 4 style), follower position error vs time for every controller (Fig. 5 style)
and follower forces (Fig. 7 style) of one seed per scenario, re-simulated deterministically.
"""

from __future__ import annotations

import json
import math
import os
import sys

import numpy as np

from .evaluate import read_rows

LEARNED = ("ppo", "residual")
METRICS = (
    ("steady_rms_m", "steady RMS (m)", ".3g"),
    ("settling_time_s", "settle (s)", ".3g"),
    ("return", "return", ".4g"),
    ("peak_force_u", "peak F_u (N)", ".4g"),
    ("rms_force_u", "RMS F_u (N)", ".4g"),
    ("control_effort", "effort (N^2 s)", ".3g"),
    ("min_separation_m", "min sep (m)", ".3g"),
)


def summarize(x, n_resamples: int = 2000, seed: int = 0) -> dict:
    """n, mean, interquartile mean and 95 % bootstrap CI of the mean of the finite values of ``x``."""
    from scipy import stats

    x = np.asarray([v for v in x if v is not None and math.isfinite(v)], dtype=float)
    out = {"n": int(x.size), "mean": float("nan"), "iqm": float("nan"), "ci_low": float("nan"),
           "ci_high": float("nan")}  # fmt: skip
    if x.size == 0:
        return out
    out["mean"] = float(np.mean(x))
    out["iqm"] = float(stats.trim_mean(x, 0.25))
    if x.size < 2 or np.ptp(x) == 0:
        out["ci_low"] = out["ci_high"] = out["mean"]
        return out
    res = stats.bootstrap((x,), np.mean, n_resamples=n_resamples, confidence_level=0.95, method="percentile",
                          random_state=np.random.default_rng(seed))  # fmt: skip
    out["ci_low"], out["ci_high"] = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return out


def prob_beats(rows, learned: str, baseline: str, scenario: str, key: str = "steady_rms_m"):
    """Fraction of paired seeds where ``learned``'s ``key`` is lower than ``baseline``'s (NaN = failed run)."""
    a = {r["seed"]: r[key] for r in rows if r["controller"] == learned and r["scenario"] == scenario}
    b = {r["seed"]: r[key] for r in rows if r["controller"] == baseline and r["scenario"] == scenario}
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return float("nan"), 0
    wins = 0.0
    for s in seeds:
        x, y = a[s], b[s]
        fx, fy = math.isfinite(x), math.isfinite(y)
        if fx and (not fy or x < y):
            wins += 1
        elif fx == fy and (not fx or x == y):
            wins += 0.5  # ties (both failed, or equal) count half
    return wins / len(seeds), len(seeds)


def _fmt(v, spec):
    return "-" if v is None or not math.isfinite(v) else format(v, spec)


def _cell(s, spec):
    if s["n"] == 0:
        return "-"
    return f"{_fmt(s['mean'], spec)} / {_fmt(s['iqm'], spec)} [{_fmt(s['ci_low'], spec)}, {_fmt(s['ci_high'], spec)}]"


def _figures(run_dir, meta, rows, scenarios, controllers):
    """Re-simulate the first seed of each scenario for every controller; Fig. 4/5/7-style comparisons."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from auvform_env.config import EnvConfig

    from .evaluate import episode_scenario, make_controller, parse_spec, run_episode

    fig_dir = os.path.join(run_dir, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    mode = meta.get("action_mode", "velocity")
    files = []
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for sc in scenarios:
        seed = min(r["seed"] for r in rows if r["scenario"] == sc)
        limits = parse_spec(sc, meta.get("limits", "realistic"))[1]
        cfg = EnvConfig(limits=limits, action_mode=mode)
        scen = episode_scenario(sc, seed, limits, meta.get("init_noise", 0.0), meta.get("duration"))
        trajs = {}
        for c in controllers:
            try:
                brain = make_controller(meta.get("controller_specs", {}).get(c, c), cfg, meta.get("policy_dir"))
            except (FileNotFoundError, ValueError):
                continue
            trajs[c], _ = run_episode(brain, scen, seed, limits, mode, meta.get("duration"), name=c)
        if not trajs:
            continue
        # Fig. 4 style: x-y paths of every vehicle, one colour per controller, reference path dashed
        fig, ax = plt.subplots(figsize=(6.5, 6))
        first = next(iter(trajs.values()))
        ax.plot(first.ref[:, 0], first.ref[:, 1], "k--", lw=0.8, label="reference")
        for k, (c, tr) in enumerate(trajs.items()):
            col = colours[k % len(colours)]
            ax.plot(tr.poses[:, 0, 0], tr.poses[:, 0, 1], color="0.4", lw=0.8)
            for v in range(1, tr.poses.shape[1]):
                ax.plot(tr.poses[:, v, 0], tr.poses[:, v, 1], color=col, lw=1.1, label=c if v == 1 else None)
            ax.plot(tr.poses[-1, 1:, 0], tr.poses[-1, 1:, 1], "o", color=col, ms=4)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=8)
        ax.set_title(f"{sc} seed {seed}: paths (leader grey)")
        files.append(_save(fig, fig_dir, f"{sc}_trajectories.png"))
        # Fig. 5 style: follower position error |e_xy| vs time, per controller
        fig, ax = plt.subplots(figsize=(7, 4))
        for k, (c, tr) in enumerate(trajs.items()):
            col = colours[k % len(colours)]
            pe = tr.position_error()
            for v in range(1, pe.shape[1]):
                ax.semilogy(tr.t, np.maximum(pe[:, v], 1e-6), color=col, lw=1, label=c if v == 1 else None)
        ax.set_xlabel("t (s)")
        ax.set_ylabel("|e_xy| (m)")
        ax.axhline(0.05, color="k", lw=0.6, ls=":")
        ax.legend(fontsize=8)
        ax.set_title(f"{sc} seed {seed}: follower position errors")
        files.append(_save(fig, fig_dir, f"{sc}_errors.png"))
        # Fig. 7 style: follower forces per component
        fig, axes = plt.subplots(3, 1, figsize=(7, 6.5), sharex=True)
        for k, (c, tr) in enumerate(trajs.items()):
            col = colours[k % len(colours)]
            for j, (axj, lab) in enumerate(zip(axes, ("F_u (N)", "F_v (N)", "tau_r (N m)"))):
                for v in range(1, tr.forces.shape[1]):
                    axj.plot(tr.t, tr.forces[:, v, j], color=col, lw=0.8, label=c if (v == 1 and j == 0) else None)
                axj.set_ylabel(lab)
        axes[0].legend(fontsize=8)
        axes[-1].set_xlabel("t (s)")
        axes[0].set_title(f"{sc} seed {seed}: follower forces")
        files.append(_save(fig, fig_dir, f"{sc}_forces.png"))
    return files


def _save(fig, d, name):
    import matplotlib.pyplot as plt

    path = os.path.join(d, name)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_report(run_dir: str, baseline: str = "lyapunov-3in", figures: bool = True, figure_scenarios=None) -> str:
    """Write ``run_dir/report.md`` from ``run_dir/episodes.csv`` (+ ``eval_meta.json``); returns its path.

    ``figure_scenarios``: the scenarios to draw (default: every scenario of the run).
    """
    rows = read_rows(os.path.join(run_dir, "episodes.csv"))
    meta_path = os.path.join(run_dir, "eval_meta.json")
    meta = json.load(open(meta_path)) if os.path.exists(meta_path) else {}
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    seeds = sorted({r["seed"] for r in rows})
    lines = [
        "# Learned vs Lyapunov followers",
        "",
        f"Limits `{meta.get('limits', rows[0]['limits'])}` (a section `NAME@LIMITS` states its own), "
        f"action mode `{meta.get('action_mode', rows[0]['action_mode'])}`,"
        f" seeds {seeds[0]}-{seeds[-1]} ({len(seeds)}) per scenario, start perturbation {meta.get('init_noise', 0)} m.",
        "",
        "Each cell: mean / interquartile mean [95 % bootstrap CI of the mean] over the seeds whose episode ran to the "
        "end (n). Steady RMS = max over followers of the RMS |e_xy| over the last third of the episode; settle = "
        "time after which every follower's |e_xy| stays < 0.05 m. All controllers are scored by one function "
        "(`agents.evaluate.score_trajectory` -> `auvform_env.metrics.trajectory_metrics`). "
        "P(A beats B) = fraction of paired seeds where A's steady RMS is lower; a run that ended early "
        "(collision / formation lost) loses to one that finished, and two early-ended runs tie (count 1/2).",
        "",
    ]  # fmt: skip
    for sc in scenarios:
        lines += [f"## {sc}", ""]
        head = "| controller | n ok | lost | coll | " + " | ".join(lab for _, lab, _ in METRICS) + " |"
        lines += [head, "|" + "---|" * (4 + len(METRICS))]
        for c in controllers:
            rs = [r for r in rows if r["scenario"] == sc and r["controller"] == c]
            ok = [r for r in rs if not r["terminated_early"]]
            cells = [_cell(summarize([r[k] for r in ok]), spec) for k, _, spec in METRICS]
            lost = sum(r["formation_lost"] for r in rs)
            coll = sum(r["collision"] for r in rs)
            lines.append(f"| {c} | {len(ok)}/{len(rs)} | {lost} | {coll} | " + " | ".join(cells) + " |")
        lines.append("")
        for c in controllers:
            if c in LEARNED or c.startswith(LEARNED):
                for base in (baseline, "lyapunov"):
                    if base in controllers and base != c:
                        p, n = prob_beats(rows, c, base, sc)
                        lines.append(f"- P({c} steady RMS < {base}) = {_fmt(p, '.2f')} over {n} paired seeds")
        lines.append("")
    if figures:
        drawn = [sc for sc in scenarios if figure_scenarios is None or sc in figure_scenarios]
        files = _figures(run_dir, meta, rows, drawn, controllers)
        if files:
            lines += ["## Figures", ""]
            for f in files:
                rel = os.path.relpath(f, run_dir)
                lines.append(f"![{os.path.basename(f)}]({rel})")
            lines.append("")
    lines += ["## Versions and seeds", "", f"- seeds: {seeds}"]
    for k, v in (meta.get("versions") or {}).items():
        lines.append(f"- {k}: {v}")
    for k, v in (meta.get("policies") or {}).items():
        lines.append(f"- policy {k}: {json.dumps(v)}")
    path = os.path.join(run_dir, "report.md")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m agents.report RUN_DIR", file=sys.stderr)
        return 2
    print(write_report(argv[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
