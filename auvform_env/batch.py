"""Natively batched formation world: B scenarios x N followers, one step code for every env.

The PettingZoo ParallelEnv (B = 1), the Gymnasium vector env and the SB3 adapter are thin
views over :class:`FormationBatch`; none of them integrates anything itself. A step is:
actions checked and scaled (:func:`prepare_actions`), one compiled integration of every
vehicle (:func:`auvform_env.world.advance`), the observation and the true errors
(:mod:`auvform_env.observe`), reward and episode ends (:mod:`auvform_env.outcome`). Scenarios
reach the kernels through one packing (:mod:`auvform_env.pack`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ._jit import get_num_threads, kernel
from .actions import check_actions
from .config import EnvConfig
from .global_state import global_state
from .launch import PLAN_WIDTH, LeaderShadows, launch_plan
from .observe import OBS_DIM, OBS_HIGH, OBS_LOW, PARALLEL_MIN_ENVS, observed_buffers
from .outcome import RewardRec, outcome, outcome_buffers
from .pack import WorldPacker, check_uniform, gains_rec, initial_state, limits_rec, plant_rec
from .perceive import ObsLayout, perception_buffers, sense_and_perceive
from .random_family import random_scenario
from .safety import BACKUP_MAX_S, filter_commands, filter_state, reset_filter_state, safety_rec
from .scenarios import Scenario, get_scenario
from .sensing import RESERVE, Sensing
from .world import MODE_FORCE, MODE_VELOCITY, N_AUX, advance, advance_parallel

MAX_ENVS = 1 << 20  # environments per batch (a state row each: 1M envs of 5 followers hold 0.3 GB)
NOISE_BUDGET = 64 << 20  # bytes of the scanner's pre-drawn noise per batch (3 N^2 normals per env and scan)


def noise_block(num_envs: int, n_followers: int) -> int:
    """Scans per env per pre-drawn noise block (:class:`~auvform_env.sensing.Sensing`): 64 when small (fewer
    refills, each a Python loop over the envs), fewer within :data:`NOISE_BUDGET` when B N^2 is large (the fixed
    16 held 1.6 GB at B = 1024, N = 64). The numbers drawn, and so every result, do not depend on it."""
    per_scan = 3 * n_followers * n_followers * 8 * num_envs
    return int(min(64, max(RESERVE, NOISE_BUDGET // per_scan)))

__all__ = ["FormationBatch", "EnvConfig", "OBS_DIM", "OBS_LOW", "OBS_HIGH", "prepare_actions"]


@kernel
def prepare_actions(a, scale, u_in, clipped):
    """Actions (B, N, 3) -> physical held inputs u_in = clip(a, -1, 1) * scale, in one pass.

    a is clipped in place; clipped[b, j] is True when any component of a[b, j] was outside
    [-1, 1]. Returns False (and stops) at the first non-finite component.
    """
    for b in range(a.shape[0]):
        for j in range(a.shape[1]):
            c = False
            for k in range(3):
                x = a[b, j, k]
                if not np.isfinite(x):
                    return False
                if x > 1.0 or x < -1.0:
                    c = True
                    x = min(max(x, -1.0), 1.0)
                    a[b, j, k] = x
                u_in[b, j, k] = x * scale[k]
            clipped[b, j] = c
    return True


class FormationBatch:
    """B independent environments of one configuration, stepped together.

    ``reset(seed)`` seeds every environment (env b draws from ``SeedSequence(seed).spawn``),
    ``step(actions)`` takes actions of shape (B, N, 3) in [-1, 1] and returns
    ``obs (B, N, D), reward (B, N), terminated (B,), truncated (B,), info`` (D = ``layout.dim``) where info
    holds per-env/per-follower arrays. Environments that end stay ended until
    ``reset_envs(mask)``; the wrappers choose when (auto-reset policy).

    The true state is public for recording and scoring: ``y`` (B, 6 + 6N) poses and velocities
    (leader first), ``t`` (B,), ``aux`` (B, N + 1, 10) commands/forces of the last period, and
    ``errors`` (B, N, 3) the true Eq. 24 errors at the current state (never the observation).

    Perception (:mod:`auvform_env.perceive`): after every world step the sensors step
    (:attr:`sensing`, seeded from each env's generator by spawned children, so sensing never changes the
    scenarios drawn), then the observation of ``config.layout`` is built; layout 1 under ideal sensing is
    the original kernel alone. :meth:`state` is the global state of every env (:mod:`auvform_env.global_state`).
    """

    def __init__(self, config: EnvConfig, num_envs: int = 1):
        if isinstance(num_envs, bool) or not (isinstance(num_envs, (int, np.integer)) and 1 <= num_envs <= MAX_ENVS):
            raise ValueError(f"num_envs must be an int in [1, {MAX_ENVS}], got {num_envs!r}")
        self.config = config
        self.num_envs = int(num_envs)
        self.n = config.n_followers
        self.mode = MODE_VELOCITY if config.action_mode == "velocity" else MODE_FORCE
        self._scale = config.scale()
        self.h = config.control_dt / config.substeps
        B, N = self.num_envs, self.n
        self.y = np.zeros((B, 6 + 6 * N))
        self.t = np.zeros(B)
        self.steps = np.zeros(B, dtype=np.int64)
        self.max_steps = np.zeros(B, dtype=np.int64)
        self.packer = WorldPacker(B, N)
        self.seen = observed_buffers(B, N)  # observation + true errors of the current state
        self.layout = config.layout
        self._filter_on = config.safety_filter == "cbf"
        k_obs = config.n_neighbours if self.layout.version == 2 else 0
        # the filter perceives every other vehicle (the observation's K nearest are the first K of them): a
        # vehicle closing in fast from beyond the K nearest must be seen before it is among them
        k_p = max(k_obs, N) if self._filter_on else k_obs
        spec = config.sensing
        if spec.scanner.n_neighbours != k_p:
            spec = dataclasses.replace(spec, scanner=dataclasses.replace(spec.scanner, n_neighbours=k_p))
        self.sensing = Sensing(spec, B, N, config.control_dt, block=noise_block(B, N))
        # layout 1 under ideal sensing without the filter is observe_envs' table itself; everything else goes
        # through the perception kernel, whose buffer is layout 2 with the neighbours the observation or the
        # filter needs
        self._perceived = self.layout.version == 2 or self.sensing.active or self._filter_on
        self.perceived = perception_buffers(B, N, k_p)
        sc = config.sensing.scanner
        self._nb_geom = (float(sc.max_range_m), 0.5 * float(sc.fov_rad))
        full = ObsLayout(2, k_p)
        self._obs_lo, self._obs_hi = full.low, full.high
        self.safety = None  # the filter's SafetyRec, set at the first reset
        self.filter_active = np.zeros((B, N), dtype=bool)
        self.filter_correction = np.zeros((B, N))
        self.filter_infeasible = np.zeros((B, N), dtype=bool)
        self.filter_memory = filter_state(B if self._filter_on else 0, N)
        # neighbour accelerations are estimated from consecutive perceived velocities when those are current
        # (exact neighbours: ideal and acoustic modes); the scanner's held, differenced ones are too coarse
        self._estimate_acc = not config.sensing.scanner_on
        # under "acoustic" alone the leader is known only by its messages: the filter adds it, dead-reckoned
        # (safety.py, "Leader by message"); under the scanner modes it is perceived like any other vehicle
        sn = config.sensing
        msg_row = sn.acoustic_on and not sn.scanner_on and config.cbf.leader_messages != "never"
        out = self.sensing.out
        use = self._filter_on and msg_row
        self._leader_messages = (out.msg, out.msg_sent_t, out.msg_age, out.have_msg) if use else None
        # and predicted from each message under its autopilot (launch.py, LeaderShadows), or by its constant twist
        self._shadows = LeaderShadows(B, N) if use and config.cbf.msg_model == "autopilot" else None
        # under the scanner and acoustic modes the leader's row is its launch plan for the first seconds
        # (safety.py, "Launch plan"); ideal sensing perceives it exactly and has no plan
        self._plan_on = self._filter_on and self.sensing.active and config.cbf.launch_plan_s > 0
        # the plan reaches the backup's longest horizon past its last period of use (twice launch_plan_s with the
        # leader by message, waiting for a message from after the start)
        self._plan_use = int(round(config.cbf.launch_plan_s / config.control_dt)) if self._plan_on else 0
        span = self._plan_use * (2 if self._leader_messages is not None else 1)
        n_plan = span + int(np.ceil(BACKUP_MAX_S / config.control_dt)) if self._plan_on else 0
        self._plan = np.zeros((B if self._plan_on else 0, n_plan, PLAN_WIDTH))
        mode = config.cbf.adapt_authority
        self._adapt = mode == "always" or (mode == "scanner" and config.sensing.scanner_on)
        # the random family keeps its slots this far apart at least (random_family.random_scenario)
        self._safety_gap = config.safety_radius + (config.cbf.margin_m if self._filter_on else 0.0)
        self.aux = np.zeros((B, N + 1, N_AUX))
        self.done = np.ones(B, dtype=bool)
        self.scenarios: list = [None] * B
        self._rngs = [np.random.default_rng() for _ in range(B)]
        self._ok = np.ones(B, dtype=bool)
        self._all = np.arange(B, dtype=np.int64)
        self._started = False
        self.gains = self.plant = self.limits = self.reward_rec = None  # kernel records, set at the first reset
        self.step_limit = None  # optional cap on steps per episode (Gymnasium's max_episode_steps)

    # views of the current state (arrays shared with the kernels)
    @property
    def world(self):
        return self.packer.world

    @property
    def obs(self):
        """(B, N, D) the current observation of ``layout`` (a view of the kernels' buffer)."""
        if not self._perceived:
            return self.seen.obs
        return self.perceived.obs[:, :, : self.layout.dim]

    @property
    def errors(self):
        return self.seen.errors

    @property
    def pos_err(self):
        return self.seen.pos_err

    @property
    def min_sep(self):
        return self.seen.min_sep

    @property
    def slots(self):
        return self.packer.world.slots

    # ------------------------------------------------------------------ set-up
    def seed(self, seed=None):
        ss = np.random.SeedSequence(seed)
        self._rngs = [np.random.default_rng(s) for s in ss.spawn(self.num_envs)]
        if self.sensing.active:
            self.sensing.seed(self._rngs)

    def _observe(self, envs, reset):
        """The true state's errors and separations, then (when perceived) the sensors and the observation."""
        sense_and_perceive(self.y, self.t, self.world.slots, self.gains.a, self.seen, self.sensing, self.perceived,
                           self._perceived, reset, envs, self._obs_lo, self._obs_hi, *self._nb_geom)  # fmt: skip

    def state(self) -> np.ndarray:
        """(B, 12 + 11 N) float32 global state of every env (:mod:`auvform_env.global_state`)."""
        if not self._started:
            raise RuntimeError("state() called before reset()")
        return global_state(self.y, self.t, self.world, self.errors)

    def _scenario_for(self, b) -> Scenario:
        cfg = self.config
        if cfg.scenario == "random":
            s = random_scenario(self._rngs[b], cfg.random, cfg.limits or "none", self._safety_gap)
        else:
            s = cfg.scenario if isinstance(cfg.scenario, Scenario) else get_scenario(cfg.scenario)
        if cfg.single and s.n_followers > 1:
            k = int(self._rngs[b].integers(s.n_followers))
            s = s.with_options(slots=(s.slots[k],), followers0=(s.followers0[k],))
        if cfg.limits is not None and s.limits != cfg.limits:
            s = s.with_options(limits=cfg.limits)
        if cfg.duration is not None:
            s = s.with_options(duration=cfg.duration)
        return s

    def reset(self, seed=None, scenarios=None):
        if seed is not None or not self._started:
            self.seed(seed)
        self._started = True
        self.reset_envs(np.ones(self.num_envs, dtype=bool), scenarios)
        return self.obs.copy()

    def reset_envs(self, mask, scenarios=None):
        """Start a new episode in every env where ``mask`` is True (draws from that env's RNG).

        ``scenarios`` optionally maps env index -> Scenario to use instead of the configured one.
        """
        idx = np.flatnonzero(mask)
        scenarios = scenarios or {}
        new = {b: scenarios[b] if b in scenarios else self._scenario_for(b) for b in idx}
        shared = next((s for s in self.scenarios if s is not None), None)
        for s in new.values():
            if s.n_followers != self.n:
                raise ValueError(f"scenario {s.name!r} has {s.n_followers} followers, the env was built for {self.n}")
        check_uniform(([shared] if shared is not None else []) + list(new.values()))
        # a path is compiled for the whole episode plus one period (the last step's RK4 stages)
        margin = 2.0 * self.config.control_dt
        dt, cap = self.config.control_dt, self.step_limit
        for b, s in new.items():
            self.scenarios[b] = s
            self.y[b] = initial_state(s)
            n_steps = int(round(s.duration / dt))
            self.max_steps[b] = n_steps if cap is None else min(n_steps, int(cap))
            self.packer.pack_env(b, s, s.duration + margin)
        self.t[idx] = 0.0
        self.steps[idx] = 0
        self.done[idx] = False
        if self._filter_on:
            reset_filter_state(self.filter_memory, idx)
        if self._shadows is not None:
            self._shadows.reset_envs(idx, [new[b] for b in idx], self.y, margin)
        if self._plan_on:
            c = self.config
            self._plan[idx] = launch_plan([new[b] for b in idx], self._plan.shape[1], dt, c.substeps, c.rmap,
                                          c.leader_recovery)  # fmt: skip
        if self.gains is None:
            s0 = self.scenarios[0]
            self.gains = gains_rec(s0.gains, self.config.rmap, self.config.leader_recovery)
            self.plant = plant_rec(s0.vehicle)
            self.limits = limits_rec(s0.limits)
            c = self.config
            self.reward_rec = RewardRec(c.c_phi, c.c_u, self.gains.w_phi, c.lost_bound, c.safety_radius,
                                        OBS_LOW[:3].copy(), OBS_HIGH[:3].copy(), c.on_collision == "terminate",
                                        c.near_miss_radius, c.near_miss_cost)  # fmt: skip
            if self._filter_on:
                self.safety = safety_rec(c.cbf, c.safety_radius, self.gains, self._scale, self.limits)
        self._observe(idx, True)
        if self._shadows is not None:
            self._shadows.record(self.sensing.state.n_sends, self.y, self.t)

    # ------------------------------------------------------------------ stepping
    def step(self, actions):
        """One control period of every env for actions (B, N, 3) (checked by :func:`check_actions`)."""
        if not self._started:
            raise RuntimeError("step() called before reset()")
        return self.step_checked(check_actions(actions, (self.num_envs, self.n, 3)))

    def step_checked(self, a):
        """:meth:`step` for actions a view has already passed through :func:`check_actions`: a float64 array of
        shape (B, N, 3) owned by the batch (it is clipped in place)."""
        if not self._started:
            raise RuntimeError("step() called before reset()")
        if np.any(self.done):
            raise RuntimeError("step() on an environment whose episode has ended: reset it first")
        B, N = self.num_envs, self.n
        u_in, clipped = np.empty((B, N, 3)), np.empty((B, N), dtype=bool)
        if not prepare_actions(a, self._scale, u_in, clipped):
            raise ValueError("actions must be finite (got NaN or inf)")
        if self._filter_on:
            plan = (self._plan, self.steps, self._plan_use) if self._plan_on else None
            shadow = (self._shadows.y, self._shadows.sent) if self._shadows is not None else None
            filter_commands(u_in, self.y, self.t, self.perceived.obs, self.perceived.nb_id, self.filter_memory,
                            self._estimate_acc, self.config.control_dt, self.safety, self.plant, self.filter_active,
                            self.filter_correction, self.filter_infeasible, self._adapt, self.aux,
                            self._leader_messages, plan, shadow)  # fmt: skip
        # Environments are independent: large batches use every numba thread (identical results).
        threads = get_num_threads() if B >= PARALLEL_MIN_ENVS else 1
        # a new aux every period: info hands out views of it (forces, U1), which a strided copy took 3 % of a step
        self.aux = np.zeros((B, N + 1, N_AUX))
        (advance_parallel if threads > 1 else advance)(
            self.y, self.t, u_in, self.world, self.gains, self.plant, self.limits, self.mode, self.h,
            self.config.substeps, self.aux, self._ok, threads,
        )  # fmt: skip
        self.t += self.config.control_dt
        self.steps += 1
        self._observe(self._all, False)
        if self._shadows is not None:  # flown to the new time, then the broadcasts of this step start theirs
            out, mem = self.sensing.out, self.filter_memory
            # the oldest message a follower holds or last used (its next new one is compared with it)
            floor = np.minimum(np.where(out.have_msg, out.msg_sent_t, -np.inf), mem.msg_t).min(axis=1)
            self._shadows.step(self.gains, self.plant, self.limits, self.config.control_dt, self.config.substeps,
                               floor)  # fmt: skip
            st = self.sensing.state
            if (st.n_sends > self._shadows.count).any():  # some env broadcast (each every 100 periods)
                # the messages still in flight to a follower can be read when they arrive
                flying = np.where(np.isfinite(st.fl_arr), st.fl_sent, -np.inf).reshape(B, -1)
                read = np.concatenate([np.where(out.have_msg, out.msg_sent_t, -np.inf), mem.msg_t, flying], axis=1)
                self._shadows.record(st.n_sends, self.y, self.t, read)
        out = outcome_buffers(B, N)
        outcome(self.errors, a, self.pos_err, self.min_sep, self.seen.nearest, self._ok, self.seen.finite, self.steps,
                self.max_steps, self.reward_rec, out, self.done)  # fmt: skip
        info = {
            "reward_position": out.r_pos, "reward_heading": out.r_phi, "reward_action": out.r_act, "U2": out.u2,
            "U1_leader": self.aux[:, 0, 9], "forces": self.aux[:, 1:, 3:6],
            "action_clipped": clipped, "numerical_error": out.numerical, "formation_lost": out.lost,
            "collision": out.collision, "position_error": self.pos_err.copy(),
            "min_separation": self.seen.nearest.copy(), "cost": out.cost,
            "filter_active": self.filter_active.copy(), "filter_correction": self.filter_correction.copy(),
            "filter_infeasible": self.filter_infeasible.copy(),
            "t": self.t.copy(),
        }  # fmt: skip
        return self.obs.copy(), out.reward, out.terminated, out.truncated, info

    # ------------------------------------------------------------------ snapshots
    def snapshot(self, b: int = 0) -> dict:
        """What a renderer needs of env b: poses, slot points, reference path."""
        from .formation import slot_points

        n = self.n
        poses = np.concatenate([self.y[b, None, :3], self.y[b, 6:].reshape(n, 6)[:, :3]])
        slots = slot_points(*self.y[b, :3], self.slots[b], self.t[b])
        tp = np.linspace(0, self.scenarios[b].duration, 600)
        path = self.packer.paths[b].reference(tp)[:, :2]
        return {"t": float(self.t[b]), "poses": poses, "slots": slots, "path": path, "a": float(self.gains.a)}
