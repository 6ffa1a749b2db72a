"""Markdown report of an evaluation run (``episodes.csv`` from :mod:`agents.evaluate`).

``write_report(run_dir)`` writes ``run_dir/report.md`` with, per scenario x controller, the mean,
the interquartile mean (``scipy.stats.trim_mean(x, 0.25)``) and a 95 % bootstrap CI of the
mean (``scipy.stats.bootstrap``) of the steady RMS error, settling time, return, peak/RMS force
and control effort; the fraction of paired seeds on which each learned controller's steady RMS
is lower than the baseline's ("P(beats baseline)"); and figures (``run_dir/figures``): overlaid
trajectories (Fig. 4 style), follower position error vs time for every controller (Fig. 5 style)
and follower forces (Fig. 7 style) of one seed per scenario, drawn from the episode files
(``run_dir/episodes/*.npz``, :mod:`agents.results`). The report only reads files: it runs no
environment and no controller.

Sensing and layouts: a line under the title states the run's sensing (mode and non-default parameters) and, per
controller, the observation layout it ran on and the sensing a policy was trained under. When the rows differ in
sensing (e.g. the CSVs of two runs joined), every table shows it: a controller's label becomes
``NAME [SENSING]`` and it is compared with the baseline under the same sensing.

::

    auvform report RUN_DIR [--baseline lyapunov-3in] [--no-figures] [--debug]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys

import numpy as np

from .results import ResultsError, episode_path, load_episode, read_meta, read_rows, safe_label
from .usage import ArgumentParser, UserError, run_cli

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
SAFETY_METRICS = (
    ("episode_cost", "episode cost", ".3g"),
    ("cost_rate", "cost rate", ".2g"),
    ("filter_rate", "filtered", ".2g"),
)
"""issue 11's safety columns, over every episode (those that ended early too: a collision is where they matter)"""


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
    """Fig. 4/5/7-style comparisons of the first seed of each scenario, from the saved episode files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir = os.path.join(run_dir, "figures")
    files = []
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for sc in scenarios:
        seed = min(r["seed"] for r in rows if r["scenario"] == sc)
        trajs = {}
        for c in controllers:
            path = episode_path(run_dir, c, sc, seed)
            if os.path.exists(path):
                trajs[c] = load_episode(path)
        if not trajs:
            continue
        os.makedirs(fig_dir, exist_ok=True)
        stem = safe_label(sc)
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
        files.append(_save(fig, fig_dir, f"{stem}_trajectories.png"))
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
        files.append(_save(fig, fig_dir, f"{stem}_errors.png"))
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
        files.append(_save(fig, fig_dir, f"{stem}_forces.png"))
    return files


def _save(fig, d, name):
    import matplotlib.pyplot as plt

    path = os.path.join(d, name)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def sensing_label(row) -> str:
    """A row's sensing: ``mode`` or ``mode (KEY=VALUE;...)`` (old rows without the column: ideal)."""
    opts = row.get("sensing_options", "")
    return row.get("sensing", "ideal") + (f" ({opts})" if opts else "")


def by_sensing(rows) -> tuple[list, dict]:
    """``(rows, {label: (controller, sensing)})``: when the rows differ in sensing, each controller label becomes
    ``NAME [SENSING]`` (the tables then show the sensing); else the rows as they are."""
    varies = len({sensing_label(r) for r in rows}) > 1
    if not varies:
        return rows, {r["controller"]: (r["controller"], sensing_label(r)) for r in rows}
    out, names = [], {}
    for r in rows:
        label = f"{r['controller']} [{sensing_label(r)}]"
        names[label] = (r["controller"], sensing_label(r))
        out.append({**r, "controller": label})
    return out, names


def setting_lines(rows) -> list:
    """Lines stating the sensing of the rows and each controller's observation layout (and, for a policy, the
    sensing it was trained under)."""
    senses = list(dict.fromkeys(sensing_label(r) for r in rows))
    lines = [
        f"Sensing: {', '.join(f'`{x}`' for x in senses)}"
        + (" (the rows differ: controllers are labelled NAME [SENSING])" if len(senses) > 1 else "")
        + "."
    ]
    parts = []
    for c in dict.fromkeys(r["controller"] for r in rows):
        kinds = []
        for r in rows:
            if r["controller"] != c:
                continue
            lay = r.get("obs_layout", 1)
            txt = f"layout {lay}" + (f", K={r.get('n_neighbours', 0)}" if lay == 2 else "")
            trained = r.get("trained_sensing", "")
            if trained:
                opts = r.get("trained_sensing_options", "")
                txt += f", trained under {trained}" + (f" ({opts})" if opts else "")
            if r.get("policy_input", "") == "estimated":
                txt += ", reading the leader estimate"
            if txt not in kinds:
                kinds.append(txt)
        parts.append(f"{c} ({'; '.join(kinds)})")
    lines.append("Observation layouts: " + ", ".join(parts) + ".")
    return lines


def grid_table(rows, cell) -> list:
    """Markdown lines of a scenario x controller table whose cells are ``cell(episodes of that pair)``."""
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    out = ["| scenario | " + " | ".join(controllers) + " |", "|---|" + "---|" * len(controllers)]
    for sc in scenarios:
        cells = [cell([r for r in rows if r["scenario"] == sc and r["controller"] == c]) for c in controllers]
        out.append(f"| {sc} | " + " | ".join(cells) + " |")
    return out


def _rms_cell(rs) -> str:
    ok = [r["steady_rms_m"] for r in rs if not r["terminated_early"] and math.isfinite(r["steady_rms_m"])]
    ends = "".join(f"{n}{k}" for k, n in (("c", sum(r["collision"] for r in rs)),
                                          ("l", sum(r["formation_lost"] for r in rs)),
                                          ("n", sum(r["numerical_error"] for r in rs))) if n)  # fmt: skip
    mean = format(float(np.mean(ok)), ".3g") if ok else "-"
    return f"{mean} [{len(ok)}/{len(rs)}]" + (f" ({ends})" if ends else "")


def _safety_cell(rs) -> str:
    rate = [r["cost_rate"] for r in rs if math.isfinite(r["cost_rate"])]
    sep = [r["min_separation_m"] for r in rs if math.isfinite(r["min_separation_m"])]
    filt = [r["filter_rate"] for r in rs if math.isfinite(r["filter_rate"])]
    return " / ".join([format(float(np.mean(rate)), ".2g") if rate else "-", format(min(sep), ".2f") if sep else "-",
                       f"{100 * float(np.mean(filt)):.0f} %" if filt else "-"])  # fmt: skip


def overview_table(rows) -> list:
    """Markdown lines: scenario x controller, each cell the mean steady RMS (m) over the episodes that ran to
    the end, ``[ended / run]`` and the early ends (c: collisions, l: formation lost, n: numerical)."""
    return grid_table(rows, _rms_cell)


def safety_table(rows) -> list:
    """Markdown lines: scenario x controller, each cell the mean cost rate over every episode / the closest
    approach of any episode (m) / the share of follower-steps the safety filter acted (issue 11)."""
    return grid_table(rows, _safety_cell)


def scenario_section(rows, names, sc: str, controllers: list, baseline: str) -> list:
    """Markdown lines of scenario ``sc``: each controller's metrics (:data:`METRICS`), then P(learned beats
    ``baseline`` and the paper law) over paired seeds; ``names`` maps a row label to (controller, sensing tag)."""
    lines = [f"## {sc}", ""]
    labels = [lab for _, lab, _ in METRICS] + [f"{lab} (all runs)" for _, lab, _ in SAFETY_METRICS]
    head = "| controller | n ok | lost | coll | " + " | ".join(labels) + " |"
    lines += [head, "|" + "---|" * (4 + len(labels))]
    for c in controllers:
        rs = [r for r in rows if r["scenario"] == sc and r["controller"] == c]
        ok = [r for r in rs if not r["terminated_early"]]
        cells = [_cell(summarize([r[k] for r in ok]), spec) for k, _, spec in METRICS]
        cells += [_cell(summarize([r[k] for r in rs]), spec) for k, _, spec in SAFETY_METRICS]
        lost = sum(r["formation_lost"] for r in rs)
        coll = sum(r["collision"] for r in rs)
        lines.append(f"| {c} | {len(ok)}/{len(rs)} | {lost} | {coll} | " + " | ".join(cells) + " |")
    lines.append("")
    for c in controllers:
        own, tag = names[c]
        if own in LEARNED or own.startswith(LEARNED):
            for base in (baseline, "lyapunov"):
                base = base if c == own else f"{base} [{tag}]"
                if base in controllers and base != c:
                    p, n = prob_beats(rows, c, base, sc)
                    lines.append(f"- P({c} steady RMS < {base}) = {_fmt(p, '.2f')} over {n} paired seeds")
    return lines + [""]


def curves_section(run_dir: str, recipes: dict) -> list:
    """Markdown lines of the learning curves of ``recipes`` (label -> training run directories, one per training
    seed): ``run_dir/learning_curves.png`` and ``.csv`` by :func:`agents.curves.make_curves` (return and held-out
    steady RMS against env steps, mean and Student-t 95 % interval over the seeds), then each recipe's last
    evaluation. ResultsError when a run's ``curve.csv`` is missing or malformed."""
    from .curves import make_curves

    try:
        png, csv_path = make_curves(recipes, run_dir, name="learning_curves")
        final = {}
        with open(csv_path) as fh:
            for row in csv.DictReader(fh):
                final[row["recipe"]] = row  # the rows of a recipe come in step order: the last one stays
    except (ValueError, OSError) as exc:
        raise ResultsError(f"learning curves: {exc}") from exc

    def ci(row, m):
        lo, hi = float(row[f"{m}_lo"]), float(row[f"{m}_hi"])
        return f"{float(row[m]):.3g} [{lo:.3g}, {hi:.3g}]" if math.isfinite(lo) else f"{float(row[m]):.3g}"

    lines = ["## Learning curves", "",
             "Return and held-out steady RMS against env steps (follower decisions), mean and 95 % interval over "
             "the training seeds of each recipe (each run's `curve.csv`).", "",
             f"![learning curves]({os.path.relpath(png, run_dir)})", "",
             "| recipe | runs | last step | held-out steady RMS (m) | return |", "|---|---|---|---|---|"]  # fmt: skip
    for label, row in final.items():
        lines.append(f"| {label} | {row['runs']} | {row['timesteps']} | {ci(row, 'eval_steady_rms_mean')} | "
                     f"{ci(row, 'eval_return_mean')} |")  # fmt: skip
    return lines + [""]


def write_report(run_dir: str, baseline: str = "lyapunov-3in", figures: bool = True, figure_scenarios=None,
                 curves: dict | None = None) -> str:  # fmt: skip
    """Write ``run_dir/report.md`` from ``run_dir/episodes.csv``, ``eval_meta.json`` and ``episodes/*.npz``.

    Returns its path. ``figure_scenarios``: the scenarios to draw (default: every scenario of the
    run). ``curves``: recipe label -> its training runs, for a learning-curve section (:func:`curves_section`).
    :class:`~agents.results.ResultsError` when the directory or its CSV is missing, empty or malformed.
    """
    if not os.path.isdir(run_dir):
        what = "is a file, not a run directory" if os.path.exists(run_dir) else "no such directory"
        raise ResultsError(f"{run_dir}: {what}")
    raw = read_rows(os.path.join(run_dir, "episodes.csv"))
    meta = read_meta(run_dir)
    rows, names = by_sensing(raw)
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
        *setting_lines(raw),
        "",
        "Each cell: mean / interquartile mean [95 % bootstrap CI of the mean] over the seeds whose episode ran to the "
        "end (n). Steady RMS = max over followers of the RMS |e_xy| over the last third of the episode; settle = "
        "time after which every follower's |e_xy| stays < 0.05 m. All controllers are scored by one function "
        "(`agents.evaluate.score_trajectory` -> `auvform_env.metrics.trajectory_metrics`). "
        "P(A beats B) = fraction of paired seeds where A's steady RMS is lower; a run that ended early "
        "(collision / formation lost) loses to one that finished, and two early-ended runs tie (count 1/2).",
        "",
    ]  # fmt: skip
    lines += ["## Overview: mean steady RMS (m) [ended / run] (early ends)", "", *overview_table(rows), ""]
    lines += ["## Safety: mean cost rate / closest approach (m) / share of follower-steps filtered", "",
              "Over every episode, including those that ended early (`outcome.py`: cost 1 inside the safety radius, "
              "a near-miss ramp below 1 m).", "", *safety_table(rows), ""]  # fmt: skip
    for sc in scenarios:
        lines += scenario_section(rows, names, sc, controllers, baseline)
    if figures:
        drawn = [sc for sc in scenarios if figure_scenarios is None or sc in figure_scenarios]
        files = _figures(run_dir, meta, raw, drawn, list(dict.fromkeys(r["controller"] for r in raw)))
        if not files and drawn:
            lines += [
                "No figures: this run has no episode files (`episodes/*.npz`); evaluate it again to draw them.",
                "",
            ]
        if files:
            lines += ["## Figures", ""]
            for f in files:
                rel = os.path.relpath(f, run_dir)
                lines.append(f"![{os.path.basename(f)}]({rel})")
            lines.append("")
    if curves:
        lines += curves_section(run_dir, curves)
    lines += ["## Versions and seeds", "", f"- seeds: {seeds}"]
    for k, v in (meta.get("versions") or {}).items():
        lines.append(f"- {k}: {v}")
    for k, v in (meta.get("policies") or {}).items():
        lines.append(f"- policy {k}: {json.dumps(v)}")
    path = os.path.join(run_dir, "report.md")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="auvform report", description="Markdown report (tables and figures) of an evaluation run")
    p.add_argument("run_dir", metavar="RUN_DIR", help="the --out directory of `auvform evaluate`")
    p.add_argument("--baseline", default="lyapunov-3in", help="controller the learned ones are compared with")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument("--curves", action="append", default=[], metavar="LABEL=RUN,RUN,...",
                   help="a training recipe and its runs over training seeds: a learning-curve section (repeatable)")
    p.add_argument("--debug", action="store_true", help="tracebacks instead of one-line errors")
    return p


def _main(argv) -> int:
    from .curves import parse_recipe

    args = build_parser().parse_args(argv)
    curves = {}
    for text in args.curves:
        try:
            label, runs = parse_recipe(text)
        except ValueError as exc:
            raise UserError(str(exc).replace("--recipe", "--curves")) from exc
        if label in curves:
            raise UserError(f"--curves {label!r} given twice")
        curves[label] = runs
    try:
        path = write_report(args.run_dir, baseline=args.baseline, figures=not args.no_figures, curves=curves)
    except ResultsError as exc:
        raise UserError(str(exc)) from exc
    print(path)
    return 0


def main(argv=None) -> int:
    return run_cli("auvform report", argv, _main)


if __name__ == "__main__":
    sys.exit(main())
