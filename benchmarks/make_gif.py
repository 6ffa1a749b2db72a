"""Animated GIF of Formation 4 (pentagon of 5 followers) under the three-input Lyapunov baseline.

Runs ``parallel_env('F4', render_mode='rgb_array')`` with every follower driven by
:class:`baselines.brains.LyapunovFollower`, renders a frame every ``--every`` seconds and writes
``docs/f4_baseline.gif`` with :func:`auvform_env.rendering_env.save_gif`. ``--png`` also saves
chosen frames as PNG for inspection.

Usage: ``python benchmarks/make_gif.py [--scenario F4] [--seconds 20] [--every 0.5] [--out docs/f4_baseline.gif]``
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)

import auvform_env  # noqa: E402
from auvform_env.rendering_env import save_gif  # noqa: E402
from baselines.brains import LyapunovFollower  # noqa: E402


def make_gif(scenario="F4", seconds=20.0, every=0.5, out=None, png_times=(), law="three-input", fps=4, **options):
    """Run the baseline, render every ``every`` s, save the GIF; returns (path, frames, frame times)."""
    out = out or os.path.join(ROOT, "docs", "f4_baseline.gif")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    env = auvform_env.parallel_env(scenario, render_mode="rgb_array", duration=seconds, **options)
    brain = LyapunovFollower(law, config=env.config)
    agents = env.possible_agents
    obs, _ = env.reset(seed=0)
    stride = max(1, int(round(every / env.config.control_dt)))
    frames, times = [env.render()], [0.0]
    k = 0
    while env.agents:
        act = brain.act(np.stack([obs[a] for a in agents]))
        obs, _, term, _, info = env.step({a: act[i] for i, a in enumerate(agents)})
        k += 1
        if k % stride == 0 or not env.agents:
            frames.append(env.render())
            times.append(info[agents[0]]["t"])
        if any(term.values()):
            print(f"episode terminated at t = {info[agents[0]]['t']:.2f} s: {info[agents[0]]}")
    env.close()
    save_gif(frames, out, fps=fps)
    if png_times:
        from PIL import Image

        for t in png_times:
            i = int(np.argmin(np.abs(np.array(times) - t)))
            Image.fromarray(frames[i]).save(os.path.splitext(out)[0] + f"_t{times[i]:05.1f}.png")
    return out, frames, times


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="F4")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--every", type=float, default=0.5, help="simulated seconds between frames")
    p.add_argument("--fps", type=int, default=4)
    p.add_argument("--out", default=None)
    p.add_argument("--png", type=float, nargs="*", default=(), help="also save the frames nearest these times")
    args = p.parse_args(argv)
    out, frames, times = make_gif(args.scenario, args.seconds, args.every, args.out, args.png, fps=args.fps)
    print(f"wrote {out}: {len(frames)} frames of {frames[0].shape[1]}x{frames[0].shape[0]}, t = 0 .. {times[-1]:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
