"""Learning-curve figures: return and held-out steady RMS against env steps, mean and 95 % interval over seeds.

::

    python -m agents.curves --recipe IPPO=runs/ppo_s0,runs/ppo_s1,runs/ppo_s2 \\
                            --recipe MAPPO=runs/mappo_s0,runs/mappo_s1,runs/mappo_s2 --out docs/results/mappo

A recipe is a label and its training runs (one per training seed); each run is a run directory of
:mod:`agents.train` holding ``curve.csv`` (or the path of such a CSV file). Writes ``OUT/curves.png`` (two
panels: ``eval_return_mean`` and ``eval_steady_rms_mean``, the deterministic policy on the run's held-out
evaluation seeds, against ``timesteps``, the SB3 step count = follower decisions, the sample budget of
``--total-timesteps``) and ``OUT/curves.csv`` (the plotted values).

Statistics, per recipe and step count: the mean over the runs and the 95 % Student-t interval of that mean,
``mean +- t(0.975, n - 1) * sd / sqrt(n)`` (``sd`` with ``ddof=1``), n being the runs with a finite value at
that step (a steady RMS is NaN when every held-out episode ended early; a run without a value does not count,
and with n < 2 the interval is NaN and not drawn). Runs evaluated at the same step counts are used as they
are; otherwise every run is linearly interpolated onto the union of the step counts inside the range all of
them cover (an interpolated value is NaN when either neighbouring evaluation is). A step count evaluated
twice in one run (a resumed run) keeps the later row.

Every user error (a missing or unreadable ``curve.csv``, a missing column, a malformed ``--recipe``) is a
``ValueError`` naming the file or the argument; the command line prints it as one line, exit status 2.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys

import numpy as np

METRICS = (("eval_return_mean", "return (held-out random scenarios)"),
           ("eval_steady_rms_mean", "steady RMS position error (m, held-out)"))  # fmt: skip
X_COLUMNS = ("timesteps", "control_periods")


def curve_path(run: str) -> str:
    """``run``'s curve.csv (``run`` is a run directory or the CSV file itself)."""
    return run if run.endswith(".csv") else os.path.join(run, "curve.csv")


def load_curve(run: str, columns=None, x: str = "timesteps") -> dict:
    """``{x: steps (K,), column: values (K,) ...}`` of one run, sorted by step, duplicates keeping the last row.

    ValueError (naming the file) when it is missing, unreadable, empty or lacks a column."""
    path = curve_path(run)
    columns = tuple(columns or (m for m, _ in METRICS))
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file (a run directory of agents.train holds curve.csv)")
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{path}: unreadable ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: no evaluation rows")
    missing = [c for c in (x, *columns) if c not in rows[0]]
    if missing:
        raise ValueError(f"{path}: missing column(s) {', '.join(missing)}")
    by_step = {}
    for k, row in enumerate(rows):
        try:
            step = float(row[x])
            vals = [float(row[c]) if row[c] not in ("", None) else math.nan for c in columns]
        except (TypeError, ValueError):
            raise ValueError(f"{path}: row {k + 2} is not numeric") from None
        by_step[step] = vals
    steps = np.array(sorted(by_step), dtype=float)
    out = {x: steps}
    for i, c in enumerate(columns):
        out[c] = np.array([by_step[s][i] for s in steps], dtype=float)
    return out


def _interp(xq, xp, fp):
    """Linear interpolation of fp(xp) at xq with NaN propagation (exact step counts keep their value)."""
    out = np.full(len(xq), math.nan)
    for k, q in enumerate(xq):
        i = int(np.searchsorted(xp, q))
        if i < len(xp) and xp[i] == q:
            out[k] = fp[i]
        elif 0 < i < len(xp):
            w = (q - xp[i - 1]) / (xp[i] - xp[i - 1])
            out[k] = (1 - w) * fp[i - 1] + w * fp[i]  # NaN if either neighbour is
    return out


def common_grid(curves: list, x: str = "timesteps"):
    """The step counts all runs are compared at: their own when they agree, else the union inside the range all
    of them cover. Returns ``(grid, interpolated)``; ValueError if the ranges do not overlap."""
    steps = [c[x] for c in curves]
    if all(len(s) == len(steps[0]) and np.array_equal(s, steps[0]) for s in steps):
        return steps[0].copy(), False
    lo, hi = max(s[0] for s in steps), min(s[-1] for s in steps)
    if lo > hi:
        raise ValueError(f"the runs' evaluated step ranges do not overlap (latest start {lo:g} > earliest end {hi:g})")
    union = np.unique(np.concatenate(steps))
    return union[(union >= lo) & (union <= hi)], True


def mean_ci(values: np.ndarray, level: float = 0.95):
    """Per column of ``values`` (runs x steps): ``(mean, lo, hi, n)`` over the finite entries, the Student-t
    interval of the mean (NaN bounds with fewer than 2 finite values; NaN mean with none)."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    fin = np.isfinite(v)
    n = fin.sum(axis=0)
    mean = np.full(v.shape[1], math.nan)
    lo = np.full(v.shape[1], math.nan)
    hi = np.full(v.shape[1], math.nan)
    for k in range(v.shape[1]):
        col = v[fin[:, k], k]
        if len(col) == 0:
            continue
        mean[k] = col.mean()
        if len(col) >= 2:
            half = stats.t.ppf(0.5 + level / 2, len(col) - 1) * col.std(ddof=1) / math.sqrt(len(col))
            lo[k], hi[k] = mean[k] - half, mean[k] + half
    return mean, lo, hi, n


def aggregate(recipes: dict, x: str = "timesteps", metrics=None, level: float = 0.95) -> list:
    """Rows (one per recipe and step count) of the mean and interval of every metric over the recipe's runs.

    ``recipes``: label -> list of run directories (or curve.csv paths)."""
    metrics = tuple(metrics or (m for m, _ in METRICS))
    rows = []
    for label, runs in recipes.items():
        if not runs:
            raise ValueError(f"recipe {label!r} has no runs")
        curves = [load_curve(r, metrics, x) for r in runs]
        grid, interpolated = common_grid(curves, x)
        stats_ = {}
        for m in metrics:
            vals = np.stack([_interp(grid, c[x], c[m]) for c in curves])
            stats_[m] = mean_ci(vals, level)
        for k, step in enumerate(grid):
            row = {"recipe": label, x: int(step) if float(step).is_integer() else float(step), "runs": len(runs),
                   "interpolated": interpolated}  # fmt: skip
            for m in metrics:
                mean, lo, hi, n = stats_[m]
                row.update({f"{m}": mean[k], f"{m}_lo": lo[k], f"{m}_hi": hi[k], f"{m}_n": int(n[k])})
            rows.append(row)
    return rows


def write_csv(rows: list, path: str) -> str:
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def plot(rows: list, path: str, x: str = "timesteps", metrics=None, log_rms: bool = True, title: str | None = None):
    """One PNG, one panel per metric: each recipe's mean line and shaded 95 % interval.

    ``log_rms``: log axes: the steady RMS and minus the return (every reward is <= 0) on log scales, a band cut
    at the bottom edge (half the smallest mean) where its lower bound is <= 0. Otherwise linear, the return
    as it is."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = list(metrics or METRICS)
    log = log_rms
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.5 * len(metrics), 4.0), squeeze=False)
    labels = list(dict.fromkeys(r["recipe"] for r in rows))
    for ax, (m, ylabel) in zip(axes[0], metrics):
        # log axes: the steady RMS, and the return negated (every reward is <= 0; it spans orders of magnitude)
        sign = -1.0 if log and m.endswith("return_mean") else 1.0
        means = sign * np.array([r[m] for r in rows], dtype=float)
        means = means[np.isfinite(means)]
        floor = 0.5 * np.min(means[means > 0]) if log and np.any(means > 0) else None
        for i, label in enumerate(labels):
            rr = [r for r in rows if r["recipe"] == label]
            xs = np.array([r[x] for r in rr], dtype=float)
            mean = sign * np.array([r[m] for r in rr], dtype=float)
            lo = sign * np.array([r[f"{m}_lo"] for r in rr], dtype=float)
            hi = sign * np.array([r[f"{m}_hi"] for r in rr], dtype=float)
            if sign < 0:
                lo, hi = hi, lo
            n = max(r["runs"] for r in rr)
            color = f"C{i}"
            ax.plot(xs, mean, color=color, lw=1.8, label=f"{label} (n = {n})")
            ok = np.isfinite(lo) & np.isfinite(hi)
            if floor is not None:
                lo = np.maximum(lo, floor)  # a band down to the bottom edge: its lower bound is <= 0 there
            ax.fill_between(xs, lo, hi, where=ok, color=color, alpha=0.2, lw=0)
        if floor is not None:
            ax.set_yscale("log")
            ax.set_ylim(bottom=floor)
            if sign < 0:
                ylabel = "-" + ylabel

        ax.set_xlabel("SB3 timesteps (follower decisions)" if x == "timesteps" else "control periods per follower")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title or "mean over training seeds; shaded: 95 % Student-t interval of the mean", fontsize=10)
    fig.tight_layout()
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def parse_recipe(text: str):
    """``LABEL=run_a,run_b`` -> (label, [runs]); ValueError naming the argument when malformed."""
    label, sep, runs = text.partition("=")
    runs = [r for r in runs.split(",") if r]
    if not sep or not label.strip() or not runs:
        raise ValueError(f"--recipe {text!r}: expected LABEL=run_a,run_b,...")
    return label.strip(), runs


def make_curves(recipes: dict, out_dir: str, x: str = "timesteps", name: str = "curves", log_rms: bool = True,
                title: str | None = None):  # fmt: skip
    """Write ``out_dir/{name}.png`` and ``out_dir/{name}.csv``; returns their paths."""
    if x not in X_COLUMNS:
        raise ValueError(f"x must be one of {', '.join(X_COLUMNS)}, got {x!r}")
    rows = aggregate(recipes, x)
    csv_path = write_csv(rows, os.path.join(out_dir, f"{name}.csv"))
    png = plot(rows, os.path.join(out_dir, f"{name}.png"), x, log_rms=log_rms, title=title)
    return png, csv_path


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise ValueError(f"{message} (see --help)")


def main(argv=None) -> int:
    p = _Parser(prog="python -m agents.curves", description=__doc__.split("\n\n")[0])
    p.add_argument("--recipe", action="append", required=True, metavar="LABEL=RUN,RUN,...",
                   help="a recipe and its runs over training seeds (repeatable)")  # fmt: skip
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--x", default="timesteps", choices=X_COLUMNS, help="the step axis (curve.csv column)")
    p.add_argument("--name", default="curves", help="file stem of the PNG and CSV")
    p.add_argument("--linear", action="store_true", help="linear axes (default: log RMS, symmetric-log return)")
    p.add_argument("--title", default=None)
    try:
        args = p.parse_args(argv)
        recipes = {}
        for text in args.recipe:
            label, runs = parse_recipe(text)
            if label in recipes:
                raise ValueError(f"--recipe {label!r} given twice")
            recipes[label] = runs
        png, csv_path = make_curves(recipes, args.out, args.x, args.name, not args.linear, args.title)
    except ValueError as exc:
        print(f"python -m agents.curves: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(f"wrote {png} and {csv_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
