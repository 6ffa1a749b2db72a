"""The ``auvform`` command line: list scenarios, simulate one, build the acceptance table, run the demo.

::

    auvform scenarios [--json | --export NAME [--out FILE.toml]]
    auvform simulate NAME | --scenario-file FILE.toml [--out DIR] [--duration S] [--law paper|three-input]
                          [--limits none|realistic] [--rmap robust|exact|printed]
    auvform table [--limits none,realistic] [--law paper,three-input] [--out FILE.md]
    auvform demo [--out DIR]
    auvform evaluate [--controllers ...] [--sensing ideal|scanner|acoustic|scanner+acoustic]
                     [--sensing-option KEY=VALUE ...] [--n-neighbours K] ...   (agents.evaluate)
    auvform train [--obs-layout 1|2] [--n-neighbours K] [--sensing MODE] ...   (agents.train)
    auvform report RUN_DIR                                                       (agents.report)

Heavy imports (numba kernels, matplotlib; torch never at module level) happen inside the
sub-commands, so ``auvform --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time

LAW_CHOICES = ("three-input", "paper")
LIMIT_CHOICES = ("none", "realistic")
RMAP_CHOICES = ("robust", "exact", "printed")


# ----------------------------------------------------------------------------- helpers


def _registry():
    from auvform_env.scenarios import SCENARIOS

    return SCENARIOS


def _fail(parser: argparse.ArgumentParser, message: str):
    """A user error: one line on stderr (``auvform simulate: error: ...``), exit status 2."""
    parser.exit(2, f"{parser.prog}: error: {' '.join(str(message).split())}\n")


def _check_scenario(parser: argparse.ArgumentParser, name: str, hint: str = ""):
    reg = _registry()
    if name not in reg:
        _fail(parser, f"unknown scenario {name!r}; allowed names: {', '.join(reg)}{hint}")
    return reg[name]


def _load_scenario_file(parser: argparse.ArgumentParser, path: str):
    from auvform_env.scenario_io import load_scenario

    try:
        return load_scenario(path)
    except ValueError as exc:
        _fail(parser, str(exc))


def _csv_choices(allowed):
    def parse(text: str):
        items = [s.strip() for s in text.split(",") if s.strip()]
        bad = [s for s in items if s not in allowed]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"choose from {', '.join(allowed)} (comma separated), got {text!r}")
        return items

    return parse


def _fmt(x, spec=".3g", none="-"):
    return none if x is None else format(x, spec)


def _fmt_force(v):
    """Compact F_u/F_v/tau_r triple: 66.8k/19.6k/1.02k."""
    if v is None:
        return "-"

    from auvform_env.rendering import fmt_si

    return "/".join("-" if x is None else fmt_si(x, sep="") for x in v)


def _fmt_diverged(summary):
    if not summary["diverged"]:
        return "no"
    t = summary["diverged_time_s"]
    return "yes" if t is None else f"yes @ {t:.2f} s"


def run_scenario(
    name, out_dir, law="three-input", limits=None, rmap="robust", duration=None, quiet=False, leader_recovery=False
):
    """Simulate ``name`` with the analytic controllers; write metrics.json and the four figures to ``out_dir``.

    ``name``: a registered scenario name, a Scenario object or the path of a ``.toml`` scenario file.
    Returns the metrics dict written (``trajectory_metrics`` plus the run's settings and wall times).
    """
    from auvform_env.metrics import trajectory_metrics
    from auvform_env.rendering import save_paper_figures
    from auvform_env.scenario_io import resolve_scenario
    from baselines.closed_loop import DEFAULT_H, simulate

    def say(msg):
        if not quiet:
            print(msg, flush=True)

    scenario = resolve_scenario(name)
    if isinstance(scenario, str):  # "random" is a family, not one scenario
        raise ValueError("run_scenario needs one scenario (a name, a Scenario or a .toml file), got 'random'")
    name = scenario.name
    limits = limits or scenario.limits
    duration = float(duration if duration is not None else scenario.duration)
    wall = {}
    say(f"[{name}] loading/compiling the closed-loop kernel ...")
    t0 = time.perf_counter()
    simulate(scenario, law=law, rmap=rmap, limits=limits, duration=4 * DEFAULT_H)  # warm-up (numba compile/cache)
    wall["compile_s"] = time.perf_counter() - t0
    say(f"[{name}]   done in {wall['compile_s']:.2f} s; simulating {duration:g} s (law {law}, limits {limits}) ...")
    t0 = time.perf_counter()
    traj = simulate(scenario, law=law, rmap=rmap, limits=limits, duration=duration, leader_recovery=leader_recovery)
    wall["simulate_s"] = time.perf_counter() - t0
    say(f"[{name}]   done in {wall['simulate_s']:.2f} s; scoring and plotting ...")
    t0 = time.perf_counter()
    metrics = trajectory_metrics(traj)
    wall["metrics_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    figures = save_paper_figures(traj, out_dir)
    wall["plot_s"] = time.perf_counter() - t0
    say(f"[{name}]   done in {wall['plot_s']:.2f} s")
    result = {
        "scenario": name,
        "description": scenario.description,
        "figure": scenario.figure,
        "controller": traj.controller,
        "law": law,
        "limits": limits,
        "rmap": rmap,
        "duration_s": duration,
        "integrator": traj.info.get("h"),  # the RK4 step (s), or "adaptive" (the paper law's default)
        "wall_time_s": wall,
        "figures": [os.path.basename(p) for p in figures],
        **metrics,
    }
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "metrics.json"), "w") as fh:
        json.dump(result, fh, indent=2)
    return result


def vehicle_table(metrics: dict) -> str:
    """Plain-text per-vehicle table of a metrics dict."""
    names = [k for k in metrics if k == "leader" or k.startswith("follower_")]
    head = f"{'vehicle':<12}{'settle (s)':>11}{'steady RMS (m)':>16}{'peak |F| Fu/Fv/tau':>24}{'min sep (m)':>13}"
    lines = [head, "-" * len(head)]
    for n in names:
        m = metrics[n]
        lines.append(
            f"{n:<12}{_fmt(m['settling_time_s'], '.3f', 'never'):>11}{_fmt(m['steady_rms_m'], '.2e'):>16}"
            f"{_fmt_force(m['peak_force']):>24}{_fmt(m['min_separation_m'], '.3f'):>13}"
        )
    s = metrics["summary"]
    lines.append(
        f"summary: max settle {_fmt(s['max_settling_time_s'], '.3f', 'never')} s, "
        f"max steady RMS {_fmt(s['max_steady_rms_m'], '.2e')} m, "
        f"min separation {_fmt(s['min_separation_m'], '.3f')} m, diverged {_fmt_diverged(s)}"
    )
    return "\n".join(lines)


TABLE_HEADER = (
    "| scenario | limits | law | settle max (s) | steady RMS max (m) | leader peak F | follower peak F (max) "
    "| leader RMS F | follower RMS F (max) | min sep (m) | diverged |"
)


def table_row(name, limits, law, summary) -> str:
    s = summary
    return (
        f"| {name} | {limits} | {law} | {_fmt(s['max_settling_time_s'], '.2f', 'never')} "
        f"| {_fmt(s['max_steady_rms_m'], '.2e')} | {_fmt_force(s['leader_peak_force'])} "
        f"| {_fmt_force(s['max_follower_peak_force'])} | {_fmt_force(s['leader_rms_force'])} "
        f"| {_fmt_force(s['max_follower_rms_force'])} | {_fmt(s['min_separation_m'], '.2f')} | {_fmt_diverged(s)} |"
    )


def acceptance_table(
    limits=LIMIT_CHOICES, laws=LAW_CHOICES, rmap="robust", progress=None, leader_recovery=False
) -> str:
    """Markdown table over every registered scenario x ``limits`` x ``laws`` (analytic controllers)."""
    from auvform_env.metrics import trajectory_metrics
    from baselines.closed_loop import simulate

    reg = _registry()
    lines = [
        "Forces are F_u/F_v/tau_r (N, N, N m); settle = time after which the position error stays under 0.05 m;",
        "steady RMS over the last third of the run; min sep = closest approach of any two vehicles.",
        f"Leader heading recovery: {'on' if leader_recovery else 'off (the paper law)'}; rmap {rmap}.",
        "",
        TABLE_HEADER,
        "|" + "---|" * TABLE_HEADER.count(" | ") + "---|",
    ]
    for name, scenario in reg.items():
        for lim in limits:
            for law in laws:
                t0 = time.perf_counter()
                traj = simulate(scenario, law=law, rmap=rmap, limits=lim, leader_recovery=leader_recovery)
                lines.append(table_row(name, lim, law, trajectory_metrics(traj)["summary"]))
                if progress:
                    progress(f"{name:<12} limits {lim:<9} law {law:<11} {time.perf_counter() - t0:6.2f} s")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- sub-commands


def cmd_scenarios(args, parser):
    reg = _registry()
    if args.out is not None and args.export is None:
        _fail(parser, "--out needs --export NAME")
    if args.export is not None:
        from auvform_env.scenario_io import save_scenario, to_toml

        scenario = _check_scenario(parser, args.export)
        if args.out is None:
            print(to_toml(scenario), end="")
            return 0
        try:
            save_scenario(scenario, args.out)
        except OSError as exc:
            _fail(parser, f"cannot write {args.out}: {exc.strerror or exc}")
        print(f"wrote {args.out}", file=sys.stderr)
        return 0
    if args.json:
        print(json.dumps([s.summary() for s in reg.values()], indent=2))
        return 0
    w = max(len(n) for n in reg)
    pw = max(len(s.path.name) for s in reg.values())
    print(f"{'name':<{w}}  {'path':<{pw}}  N  {'paper':<17}  what it tests")
    for name, s in reg.items():
        print(f"{name:<{w}}  {s.path.name:<{pw}}  {s.n_followers}  {s.figure or '-':<17}  {s.description}")
    return 0


def cmd_simulate(args, parser):
    if args.name is not None and args.scenario_file is not None:
        _fail(
            parser, f"give a scenario NAME or --scenario-file, not both (got {args.name!r} and {args.scenario_file!r})"
        )
    if args.name is None and args.scenario_file is None:
        _fail(parser, "give a scenario NAME (see `auvform scenarios`) or --scenario-file FILE.toml")
    if args.duration is not None and not (0 < args.duration <= 1e6):  # NaN fails too
        _fail(parser, f"--duration must be a finite number in (0, 1e6] (s), got {args.duration!r}")
    if args.scenario_file is not None:
        scenario = _load_scenario_file(parser, args.scenario_file)
    else:
        scenario = _check_scenario(parser, args.name, " (or --scenario-file FILE.toml)")
    out = args.out or os.path.join("out", re.sub(r"[^\w.-]", "_", scenario.name).lstrip(".") or "scenario")
    _check_out_dir(parser, out)
    t0 = time.perf_counter()
    m = run_scenario(
        scenario,
        out,
        law=args.law,
        limits=args.limits,
        rmap=args.rmap,
        duration=args.duration,
        leader_recovery=args.leader_recovery,
    )
    print()
    print(vehicle_table(m))
    print(f"\nwrote {os.path.join(out, 'metrics.json')} and {', '.join(m['figures'])} in {out}/")
    print(f"total wall time {time.perf_counter() - t0:.2f} s")
    return 0


def cmd_table(args, parser):
    def progress(msg):
        print(msg, file=sys.stderr, flush=True)

    if args.out:
        _check_out_file(parser, args.out)
    text = acceptance_table(args.limits, args.law, args.rmap, progress=progress, leader_recovery=args.leader_recovery)
    print(text)
    if args.out:
        d = os.path.dirname(args.out)
        if d:
            os.makedirs(d, exist_ok=True)
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
        print(f"\nwrote {args.out}", file=sys.stderr)
    return 0


def demo_runs():
    """(scenario, law, limits) triples of the demo's analytic part (paper-style figures)."""
    return [("F1", "three-input", "none"), ("F1", "paper", "none")]


DEMO_COMPARISON = dict(
    controllers=("lyapunov", "lyapunov-3in", "ppo", "residual"),
    scenarios=("F1", "disturbance"),
    seeds=tuple(range(5)),
    limits="realistic",
    init_noise=0.5,
)


def cmd_demo(args, parser):
    """Analytic F1 figures, then the baseline-vs-learned comparison with the shipped policies."""
    import time

    _check_out_dir(parser, args.out)
    for name, law, limits in demo_runs():
        out = os.path.join(args.out, f"{name}-{law}-{limits}")
        m = run_scenario(name, out, law=law, limits=limits)
        print(vehicle_table(m))
        print(f"-> figures and metrics.json in {out}/\n")
    if args.no_compare:
        return 0
    from .evaluate import evaluate
    from .report import write_report

    out = os.path.join(args.out, "comparison")
    c = DEMO_COMPARISON
    print(f"comparison: {', '.join(c['controllers'])} on {', '.join(c['scenarios'])}, seeds {list(c['seeds'])}, "
          f"limits {c['limits']} ...", flush=True)  # fmt: skip
    t0 = time.perf_counter()

    def progress(r):
        end = "collision" if r["collision"] else "formation lost" if r["formation_lost"] else None
        res = f"ended early: {end}" if end else f"steady RMS {r['steady_rms_m']:.3g} m"
        print(f"  {r['scenario']:<12} seed {r['seed']} {r['controller']:<13} {res}", flush=True)

    evaluate(list(c["controllers"]), list(c["scenarios"]), list(c["seeds"]), c["limits"], out,
             init_noise=c["init_noise"], progress=progress)  # fmt: skip
    path = write_report(out)
    print(f"-> report {path} ({time.perf_counter() - t0:.0f} s)")
    return 0


FORWARDED = {
    "train": ("agents.train", "train learned followers (PPO, MAPPO, residual; SB3 or RLlib): auvform train --help"),
    "evaluate": ("agents.evaluate", "run controllers on the same scenarios/seeds: auvform evaluate --help"),
    "report": ("agents.report", "Markdown report of an evaluation: auvform report RUN_DIR"),
}


def _check_out_dir(parser, path: str):
    """An output directory that is not an existing file and can be created: checked before any work."""
    if os.path.exists(path) and not os.path.isdir(path):
        _fail(parser, f"--out {path!r} is an existing file, not a directory")
    probe = path
    while probe and not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not os.access(probe or ".", os.W_OK):
        _fail(parser, f"--out {path!r}: {probe or '.'} is not writable")


def _check_out_file(parser, path: str):
    if os.path.isdir(path):
        _fail(parser, f"--out {path!r} is a directory, not a file")
    _check_out_dir(parser, os.path.dirname(path) or ".")


def build_parser() -> argparse.ArgumentParser:
    from .usage import ArgumentParser  # errors raise UserError: one line on stderr, exit status 2 (main)

    p = ArgumentParser(prog="auvform", description="Leader-follower AUV formation control (Khalaji & Zahedifar)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("scenarios", help="list the registered scenarios")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--json", action="store_true", help="print every scenario's summary as JSON")
    g.add_argument("--export", metavar="NAME", default=None, help="print scenario NAME as a TOML scenario file")
    s.add_argument("--out", metavar="FILE", default=None, help="with --export: write the TOML to FILE instead")
    s.set_defaults(func=cmd_scenarios, subparser=s)

    s = sub.add_parser("simulate", help="simulate one scenario with the analytic controllers")
    s.add_argument("name", metavar="NAME", nargs="?", default=None, help="registered scenario (`auvform scenarios`)")
    s.add_argument("--scenario-file", metavar="FILE", default=None, help="a TOML scenario file instead of NAME")
    s.add_argument("--out", default=None, help="output directory (default out/<scenario name>)")
    s.add_argument("--duration", type=float, default=None, help="simulated seconds (default: the scenario's)")
    s.add_argument("--law", choices=LAW_CHOICES, default="three-input", help="follower law (default three-input)")
    s.add_argument("--limits", choices=LIMIT_CHOICES, default=None, help="actuator limits (default: the scenario's)")
    s.add_argument("--rmap", choices=RMAP_CHOICES, default="robust", help="leader Eq. 10 r map (default robust)")
    s.add_argument("--leader-recovery", action="store_true", help="the envs' leader heading recovery (off: paper)")
    s.set_defaults(func=cmd_simulate, subparser=s)

    s = sub.add_parser("table", help="acceptance table: every scenario x limits x law, as Markdown")
    s.add_argument("--limits", type=_csv_choices(LIMIT_CHOICES), default=list(LIMIT_CHOICES), help="none,realistic")
    s.add_argument("--law", type=_csv_choices(LAW_CHOICES), default=list(LAW_CHOICES), help="three-input,paper")
    s.add_argument("--rmap", choices=RMAP_CHOICES, default="robust")
    s.add_argument("--out", default=None, help="also write the table to this Markdown file")
    s.add_argument("--leader-recovery", action="store_true", help="the envs' leader heading recovery (off: paper)")
    s.set_defaults(func=cmd_table, subparser=s)

    s = sub.add_parser("demo", help="F1 paper figures, then baseline-vs-learned comparison and report")
    s.add_argument("--out", default="demo", help="output directory (default demo/)")
    s.add_argument("--no-compare", action="store_true", help="only the analytic F1 figures")
    s.set_defaults(func=cmd_demo, subparser=s)
    for name, (_, help_text) in FORWARDED.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in FORWARDED:  # learning lives behind the rl extra: import only when asked
        import importlib

        module = importlib.import_module(FORWARDED[argv[0]][0])
        return module.main(argv[1:])
    from .usage import run_cli

    def body(argv):
        args = build_parser().parse_args([a for a in argv if a != "--debug"])
        return args.func(args, args.subparser)

    return run_cli("auvform", argv, body)


if __name__ == "__main__":
    sys.exit(main())
