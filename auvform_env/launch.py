"""The leader's launch plan: what every follower can know of the leader's first seconds before it senses them.

Under the scanner and acoustic sensing modes a follower first learns that the leader has started when a scan
shows it moved (the second scan, 0.2 s in at 5 Hz) or when a message sent after the start arrives (about 3 s
in). The leader's start transient is the fastest motion of an episode (without limits its autopilot takes it
to 10.3 m/s within 0.08 s on F3-2, straight across follower 1's start; docs/results/safety.md), so the safety
filter (:mod:`auvform_env.safety`, "Launch plan") is blind exactly when it most needs to see.

A group of AUVs is launched on a mission that every vehicle carries: the leader's launch pose, its reference
path (the followers' Formation 3 slots already read its heading theta_r) and its autopilot (Eqs. 3-10 with Eq.
16, the paper's). From them a follower can compute where the leader will be, had nothing disturbed it:
:func:`launch_plan` integrates the leader alone under its autopilot from its launch state, with the nominal
plant (Eq. 2, Table I), no external disturbance, no current and no parameter change (what a follower cannot
know in advance), in the same compiled world step as the env (:func:`auvform_env.world.advance`, given no
follower: the leader does not depend on them). Where the scenario has none of those, the plan is the leader's
true trajectory to rounding; where it has, it drifts from it (measured in ``tests/test_launch_plan.py`` and
docs/results/safety.md).

The same holds after the launch. Under acoustic sensing every message carries the leader's whole state (pose and
body twist) at its send time, and the leader's autopilot reads only that state and the path. So from each
message a follower can fly the leader on, under the nominal mission, to the present: :class:`LeaderShadows`
keeps one such *shadow* of the leader per message a follower may still read (up to ``MSG_SHADOWS``), stepped
with the env's world step. Without disturbance, current or parameter change a shadow is the leader to rounding at
every age; with them its error is the leader's own tracking error about the path, bounded by its autopilot, where
the constant-twist dead reckoning of the message drifts without bound as the leader turns (the arc's miss grows
as tau^2; 3-4 m at 4.4 s on F2-3, docs/results/safety.md). The safety filter's leader by message reads it
(:mod:`auvform_env.safety`, ``msg_model``).
"""

from __future__ import annotations

import numpy as np

from ._jit import get_num_threads, kernel
from .observe import PARALLEL_MIN_ENVS
from .pack import WorldPacker, initial_state, pack
from .world import MODE_VELOCITY, N_AUX, advance, advance_parallel

PLAN_WIDTH = 6  # x, y (m), vx, vy (m/s), ax, ay (m/s^2): the leader in the earth frame
MSG_SHADOWS = 4  # shadows per env: the newest broadcast and up to three older messages a follower still reads
COMPACT_MIN_ROWS = 1024  # from this many shadows on, only those still readable are flown (LeaderShadows.step)


def nominal_mission(s):
    """The scenario as the followers know it before the launch: no disturbance, current or parameter change."""
    return s.with_options(disturbances=(), param_changes=(), current=(0.0, 0.0))


@kernel
def _fly(y, t, u_in, world, gains, plant, limits, dt, substeps, aux, ok, pose):
    """pose[:, k] = the leaders' states after k periods of :func:`~auvform_env.world.advance` (one thread)."""
    for k in range(pose.shape[1]):
        pose[:, k] = y
        if k < pose.shape[1] - 1:
            advance(y, t, u_in, world, gains, plant, limits, MODE_VELOCITY, dt / substeps, substeps, aux, ok, 1)
            t += dt


def launch_plan(scenarios, n_steps: int, dt: float, substeps: int, rmap: str, leader_recovery: bool) -> np.ndarray:
    """(len(scenarios), n_steps, 6) the planned leader at the start of each of the first n_steps control periods:
    earth-frame position, velocity and the mean acceleration over the period that follows (module docstring).

    ``scenarios`` must share follower count, limits, gains and vehicle (one batch); ``rmap``/``leader_recovery``
    as the env's (:class:`~auvform_env.config.EnvConfig`)."""
    nominal = [nominal_mission(s) for s in scenarios]
    p = pack(nominal, rmap, None, leader_recovery, t_end=(n_steps + 2) * dt)
    nb = len(nominal)
    # the leader alone: the world step integrates no follower when it is given none (u_in of width 0)
    y = np.ascontiguousarray(np.stack([initial_state(s) for s in nominal])[:, :6])
    t = np.zeros(nb)
    u_in = np.zeros((nb, 0, 3))
    aux = np.zeros((nb, 1, N_AUX))
    ok = np.ones(nb, dtype=bool)
    pose = np.empty((nb, n_steps + 1, 6))
    threads = get_num_threads() if nb >= PARALLEL_MIN_ENVS else 1  # as the env's step (the same result)
    if threads > 1:
        for k in range(n_steps + 1):
            pose[:, k] = y
            if k < n_steps:
                advance_parallel(y, t, u_in, p.world, p.gains, p.plant, p.limits, MODE_VELOCITY, dt / substeps,
                                 substeps, aux, ok, threads)  # fmt: skip
                t += dt
    else:  # a few envs (an auto-reset): the whole loop compiled, no dispatch per period
        _fly(y, t, u_in, p.world, p.gains, p.plant, p.limits, dt, substeps, aux, ok, pose)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    vel = np.stack([c * pose[..., 3] - s * pose[..., 4], s * pose[..., 3] + c * pose[..., 4]], axis=-1)
    out = np.empty((nb, n_steps, PLAN_WIDTH))
    out[..., :2] = pose[:, :n_steps, :2]
    out[..., 2:4] = vel[:, :n_steps]
    out[..., 4:6] = (vel[:, 1:] - vel[:, :-1]) / dt
    return out


class LeaderShadows:
    """The leader flown on from each of its last R broadcasts under its autopilot, on the nominal mission
    (module docstring), for B envs: ``y`` (B, R, 6) the shadows' states (x, y, phi, u, v, r) now, ``sent`` (B, R)
    the send time of each shadow's message (-inf: none). :meth:`step` advances every shadow by one control period
    with the env's world step; :meth:`record` starts a shadow at each new broadcast, from the state the message
    carries, in a shadow no follower can still read (the oldest if every one can)."""

    def __init__(self, num_envs: int, n_followers: int, shadows: int = MSG_SHADOWS):
        B, R = num_envs, shadows
        self.R = R
        self.packer = WorldPacker(B * R, n_followers)  # one world row per shadow: its env's nominal mission
        self._y = np.zeros((B * R, 6))
        self.y = self._y.reshape(B, R, 6)  # a view: the kernels read the shadows by env
        self._t = np.zeros(B * R)
        self.sent = np.full((B, R), -np.inf)
        self.count = np.zeros(B, dtype=np.int64)  # broadcasts recorded since the env's reset
        self._u = np.zeros((B * R, 0, 3))  # no follower: the world step flies the leader alone
        self._aux = np.zeros((B * R, 1, N_AUX))
        self._ok = np.ones(B * R, dtype=bool)

    def reset_envs(self, idx, scenarios, y, margin: float) -> None:
        """New episodes in the envs idx (scenarios[i] that of idx[i], y (B, 6 + 6N) their start states): every
        shadow at the leader's start (a valid state to fly until its first message), none holding a message. The
        paths are compiled for the episode plus ``margin`` (s), as the env's own."""
        R = self.R
        for b, s in zip(idx, scenarios):
            nominal = nominal_mission(s)
            for r in range(R):
                self.packer.pack_env(b * R + r, nominal, s.duration + margin)
        self.y[idx] = y[idx, None, :6]
        self._t.reshape(-1, R)[idx] = 0.0
        self.sent[idx] = -np.inf
        self.count[idx] = 0

    def step(self, gains, plant, limits, dt: float, substeps: int, floor=None) -> None:
        """Every shadow one control period on (as the env's world step; the same result on any thread count).

        ``floor`` (B,): the oldest send time env b can still read (its followers only move on to newer
        messages); a shadow of an older message is not flown any more, nor one holding none. Each shadow that
        is flown is flown exactly as with no floor (rows are independent), so nothing that is read changes."""
        # below COMPACT_MIN_ROWS shadows gathering the live ones costs more than flying them all (measured)
        compact = floor is not None and self._y.shape[0] >= COMPACT_MIN_ROWS
        live = (self.sent >= floor[:, None]).ravel() if compact else None
        if live is None or live.all():
            self._fly(self._y, self._t, self.packer.world, gains, plant, limits, dt, substeps)
        elif live.any():
            idx = np.flatnonzero(live)
            w = self.packer.world
            sub = w._replace(path_kind=w.path_kind[idx], path_params=w.path_params[idx], path_row=w.path_row[idx],
                             slots=w.slots[idx], pwin=w.pwin[idx], dwin=w.dwin[idx], cur=w.cur[idx])  # fmt: skip
            y = self._y[idx]
            self._fly(y, self._t[idx], sub, gains, plant, limits, dt, substeps)
            self._y[idx] = y
        self._t += dt

    def _fly(self, y, t, world, gains, plant, limits, dt, substeps):
        nb = y.shape[0]
        threads = get_num_threads() if nb >= PARALLEL_MIN_ENVS else 1
        (advance_parallel if threads > 1 else advance)(y, t, self._u[:nb], world, gains, plant, limits, MODE_VELOCITY,
                                                       dt / substeps, substeps, self._aux[:nb], self._ok[:nb],
                                                       threads)  # fmt: skip

    def record(self, n_sends, y, t, read=None) -> None:
        """Start the shadow of every broadcast made since the last call: an env whose sensor count n_sends (B,)
        is ahead of its recorded count broadcast the leader's y[b, :6] at t[b] (one per control period). It takes
        a shadow that holds no message or one of no send time in ``read`` (B, M: the messages a follower holds,
        last used or has in flight, -inf for none), else the oldest: under bursty loss a follower may hold a
        message many broadcasts old (F2-3@none seed 7: 8.6 s, four losses in a row), and its shadow must outlive
        newer ones that nobody reads."""
        new = np.flatnonzero(n_sends > self.count)
        if not len(new):
            return
        sent = self.sent[new]
        readable = np.isfinite(sent)
        if read is not None:
            readable &= (sent[:, :, None] == read[new, None, :]).any(axis=2)
        r = np.argmin(np.where(readable, sent, -np.inf), axis=1)  # the first unreadable, else the oldest
        self.y[new, r] = y[new, :6]
        self._t.reshape(-1, self.R)[new, r] = t[new]
        self.sent[new, r] = t[new]
        self.count[new] = n_sends[new]


__all__ = ["PLAN_WIDTH", "MSG_SHADOWS", "LeaderShadows", "launch_plan", "nominal_mission"]
