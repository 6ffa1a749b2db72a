"""Degradation curves: steady formation error against scanner noise and acoustic delay (issue 10, item 6).

Two sweeps, every controller on identical seeded scenarios (:func:`agents.evaluate.evaluate`), scores from
the true state:

- **scanner noise**: ``sensing="scanner"`` with range noise ``sigma_range_m`` in {0, 0.01, 0.05, 0.2} m and
  ``sigma_range_frac = 0`` (so the value *is* the range noise); bearing (1 deg) and relative-heading (5 deg)
  noise, range, field of view and the 5 Hz scan rate stay at their defaults (:class:`~auvform_env.sensing.
  ScannerParams`), so the 0 m point still carries the angular noise.
- **acoustic delay**: ``sensing="acoustic"`` at 10 % i.i.d. loss, a message every 2 s, send-to-receive delay
  d in {0, 0.5, 1, 2, 4} s (``packet_s = 0``, ``latency_s = d``; plus range / 1500 m/s).

plus the ideal reference. Output in ``--out``: ``degradation.csv`` (one row per episode), ``degradation.md``
(mean steady RMS over seeds per setting, with collisions / early ends) and ``degradation.png``.

The law "breaks" at the first setting where any seed ends early (collision, formation lost, numerical blow-up)
or the mean steady RMS exceeds ``BREAK_RMS_M`` (a quarter of F1's 2 m slot distance): reported per controller
and scenario.

    python -m agents.degradation --out docs/results/degradation
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import time

import numpy as np

SIGMA_RANGE = (0.0, 0.01, 0.05, 0.2)  # m
DELAY = (0.0, 0.5, 1.0, 2.0, 4.0)  # s
LOSS = 0.1
BREAK_RMS_M = 0.5
CONTROLLERS = "lyapunov-3in,lyapunov-3in+cbf,ppo,residual"
SCENARIOS = "F1,F4"


def settings() -> list[tuple[str, str, float, dict]]:
    """(sweep, label, x, sensing dict) of every point, the ideal reference first."""
    out = [("ideal", "ideal", 0.0, {"mode": "ideal"})]
    for s in SIGMA_RANGE:
        sc = {"sigma_range_m": s, "sigma_range_frac": 0.0}
        out.append(("scanner", f"scanner sigma_range={s:g} m", s, {"mode": "scanner", "scanner": sc}))
    for d in DELAY:
        ac = {"packet_s": 0.0, "latency_s": d, "loss": LOSS}
        out.append(("acoustic", f"acoustic delay={d:g} s", d, {"mode": "acoustic", "acoustic": ac}))
    return out


def run(controllers, scenarios, seeds, limits="realistic", n_neighbours=3, out_dir=None, progress=print):
    """Every setting of :func:`settings` through :func:`agents.evaluate.evaluate`; rows with the setting added."""
    from .evaluate import evaluate

    rows = []
    for sweep, label, x, sensing in settings():
        t0 = time.perf_counter()
        got = evaluate(controllers, scenarios, seeds, limits=limits, sensing=sensing, n_neighbours=n_neighbours)
        for r in got:
            rows.append({"sweep": sweep, "setting": label, "x": x, **r})
        if progress:
            progress(f"{label:32s} {len(got)} episodes, {time.perf_counter() - t0:.0f} s")
    if out_dir:
        os.makedirs(out_dir, exist_ok=True)
        write_csv(rows, os.path.join(out_dir, "degradation.csv"))
    return rows


def write_csv(rows, path):
    keys = ["sweep", "setting", "x", "controller", "scenario", "seed", "steady_rms_m", "min_separation_m",
            "collision", "formation_lost", "numerical_error", "terminated_early"]  # fmt: skip
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def _ended(r) -> bool:
    return any(str(r.get(k)) in ("True", "1", "true") or r.get(k) is True for k in ("terminated_early", "collision"))


def summarise(rows) -> dict:
    """{(sweep, x, controller, scenario): (mean steady RMS, max, n ended early, n)}."""
    groups: dict = {}
    for r in rows:
        key = (r["sweep"], float(r["x"]), r["controller"], r["scenario"])
        groups.setdefault(key, []).append(r)
    out = {}
    for key, rs in groups.items():
        v = np.array([float(r["steady_rms_m"]) for r in rs])
        out[key] = (float(np.nanmean(v)) if np.isfinite(v).any() else math.nan,
                    float(np.nanmax(v)) if np.isfinite(v).any() else math.nan, sum(_ended(r) for r in rs), len(rs))
    return out


def breaks(summary) -> dict:
    """{(controller, scenario, sweep): first x where the law breaks, or None} (module docstring's rule)."""
    out = {}
    ctrls = sorted({k[2] for k in summary})
    scens = sorted({k[3] for k in summary})
    for c in ctrls:
        for s in scens:
            for sweep in ("scanner", "acoustic"):
                xs = sorted(k[1] for k in summary if k[0] == sweep and k[2] == c and k[3] == s)
                first = None
                for x in xs:
                    mean, _, ended, _ = summary[(sweep, x, c, s)]
                    if ended or not math.isfinite(mean) or mean > BREAK_RMS_M:
                        first = x
                        break
                out[(c, s, sweep)] = first
    return out


def _fmt(cell) -> str:
    mean, mx, ended, n = cell
    txt = f"{mean:.3g}" if math.isfinite(mean) else "nan"
    return txt + (f" ({ended}/{n} ended)" if ended else "")


def markdown(summary, seeds, limits) -> str:
    ctrls = sorted({k[2] for k in summary})
    scens = sorted({k[3] for k in summary})
    cols = [(c, s) for s in scens for c in ctrls]
    head = "| setting | " + " | ".join(f"{c} {s}" for c, s in cols) + " |"
    lines = [f"Mean steady RMS (m) over seeds {seeds[0]}-{seeds[-1]}, limits {limits}; `(k/n ended)`: episodes "
             "ended early (collision, formation lost or blow-up).", "", head, "|" + "---|" * (len(cols) + 1)]
    for sweep, label, x, _ in settings():
        cells = [_fmt(summary[(sweep, x, c, s)]) if (sweep, x, c, s) in summary else "-" for c, s in cols]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", f"Where each controller breaks (first setting with an early end, or mean steady RMS above "
              f"{BREAK_RMS_M:g} m):", ""]  # fmt: skip
    for (c, s, sweep), x in sorted(breaks(summary).items()):
        unit = "m" if sweep == "scanner" else "s"
        what = "sigma_range" if sweep == "scanner" else "delay"
        lines.append(f"- {c} on {s}, {sweep}: " + (f"breaks at {what} = {x:g} {unit}" if x is not None
                                                    else "holds over the whole sweep"))  # fmt: skip
    return "\n".join(lines) + "\n"


def figure(summary, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ctrls = sorted({k[2] for k in summary})
    scens = sorted({k[3] for k in summary})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, sweep, xlabel in ((axes[0], "scanner", "scanner range noise sigma_range (m)"),
                              (axes[1], "acoustic", "acoustic delay (s), 10 % loss")):  # fmt: skip
        for c in ctrls:
            for s, ls in zip(scens, ("-", "--", ":", "-.")):
                xs = sorted(k[1] for k in summary if k[0] == sweep and k[2] == c and k[3] == s)
                ys = [summary[(sweep, x, c, s)][0] for x in xs]
                ended = [summary[(sweep, x, c, s)][2] > 0 for x in xs]
                line = ax.plot(xs, ys, ls, marker="o", label=f"{c} {s}")[0]
                bad = [(x, y) for x, y, e in zip(xs, ys, ended) if e and math.isfinite(y)]
                if bad:
                    ax.plot(*zip(*bad), "x", color=line.get_color(), markersize=10, mew=2)
                ideal = summary.get(("ideal", 0.0, c, s))
                if ideal and math.isfinite(ideal[0]):
                    ax.axhline(ideal[0], color=line.get_color(), lw=0.6, alpha=0.5)
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mean steady RMS |e_xy| (m)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title("Scanner (5 Hz, 1 deg bearing, 5 deg heading noise)")
    axes[1].set_title("Acoustic leader broadcast every 2 s")
    axes[1].legend(fontsize=7, ncol=2)
    fig.text(0.5, 0.005, "thin lines: ideal sensing; x: some seed ended early", ha="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    from .evaluate import parse_seeds

    p = argparse.ArgumentParser(prog="python -m agents.degradation", description=__doc__.split("\n")[0])
    p.add_argument("--controllers", default=CONTROLLERS)
    p.add_argument("--scenarios", default=SCENARIOS)
    p.add_argument("--seeds", default="0-4", type=parse_seeds)
    p.add_argument("--limits", default="realistic", choices=("none", "realistic"))
    p.add_argument("--n-neighbours", type=int, default=3)
    p.add_argument("--out", default=os.path.join("docs", "results", "degradation"))
    a = p.parse_args(argv)
    rows = run(a.controllers.split(","), a.scenarios.split(","), a.seeds, a.limits, a.n_neighbours, a.out)
    summ = summarise(rows)
    md = markdown(summ, a.seeds, a.limits)
    with open(os.path.join(a.out, "degradation.md"), "w") as fh:
        fh.write(md)
    figure(summ, os.path.join(a.out, "degradation.png"))
    print(md)
    print(f"wrote {a.out}/degradation.csv, degradation.md, degradation.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
