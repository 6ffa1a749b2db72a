"""Natively batched formation world: B scenarios x N followers, one step code for every env.

The PettingZoo ParallelEnv (B = 1), the Gymnasium vector env and the SB3 adapter are thin
views over :class:`FormationBatch`; none of them integrates anything itself.

Observation of follower i (float32, ``OBS_DIM`` = 15), shared by the Lyapunov baseline and
learned policies:

=====  ============  =====  ========================================================
index  name          unit   meaning
=====  ============  =====  ========================================================
0      e_x           m      Eq. 24 formation error, follower frame, surge axis
1      e_y           m      Eq. 24 formation error, follower frame, sway axis
2      e_phi         rad    phi - phi_i: leader heading minus own heading (Eq. 19)
3      sin_psi       -      sin(psi), psi = phi - phi_i
4      cos_psi       -      cos(psi)
5      u_i           m/s    own surge velocity
6      v_i           m/s    own sway velocity
7      r_i           rad/s  own yaw rate
8      u             m/s    leader surge velocity
9      v             m/s    leader sway velocity
10     r             rad/s  leader yaw rate
11     rho_d         m      slot distance
12     sin_phi_d     -      sin of slot bearing phi_d (leader frame)
13     cos_phi_d     -      cos of slot bearing phi_d
14     phi_d_rate    rad/s  d(phi_d)/dt (non-zero for time-varying slots, Formation 3)
=====  ============  =====  ========================================================

Values are clipped to ``OBS_LOW``/``OBS_HIGH`` (errors +-50 m, velocities +-20); in every
Section 6 scenario they are O(1) after the first second.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, fields

import numpy as np

from ._jit import get_num_threads, kernel, parallel_kernel, prange, renamed
from .formation import formation_error_cs, slot
from .params import Gains, VehicleParams, get_limits
from .references import RadialPath
from .scenarios import SCENARIOS, Disturbance, ParamChange, Scenario, Slot, get_scenario
from .world import MODE_FORCE, MODE_VELOCITY, N_AUX, advance, advance_parallel, gains_vector

OBS_LAYOUT_VERSION = 1
PARALLEL_MIN_ENVS = 64  # below this, thread start-up costs more than it saves
OBS_NAMES = (
    "e_x", "e_y", "e_phi", "sin_psi", "cos_psi", "u_i", "v_i", "r_i", "u", "v", "r",
    "rho_d", "sin_phi_d", "cos_phi_d", "phi_d_rate",
)  # fmt: skip
OBS_DIM = len(OBS_NAMES)
OBS_HIGH = np.array([50, 50, math.pi, 1, 1, 20, 20, 20, 20, 20, 20, 50, 1, 1, 20], dtype=np.float32)
OBS_LOW = -OBS_HIGH
OBS_LOW[11] = 0.0
ACTION_MODES = ("velocity", "force")
PATH_CHOICES = ("three-corner", "four-corner", "circle", "sine")


@dataclass(frozen=True)
class RandomSpec:
    """The ``random`` scenario family: every field is drawn from the generator seeded at reset."""

    n_followers: int = 3  # followers per scenario
    rho_range: tuple = (1.5, 4.0)  # slot distance (m)
    min_slot_gap: float = 1.2  # minimum distance between slots and from the leader (m)
    offset_range: tuple = (0.5, 4.0)  # initial distance of C_i from its slot (m)
    leader_offset_range: tuple = (0.0, 2.0)  # initial distance of the leader from the path start (m)
    paths: tuple = PATH_CHOICES
    time_varying_prob: float = 0.1  # probability that the slots are earth-fixed (Formation 3 style)
    disturbance_prob: float = 0.2  # probability of a force window
    disturbance_max: float = 1500.0  # N / N m per axis
    current_max: float = 0.2  # m/s
    mass_change_prob: float = 0.2  # probability of a plant mass window
    mass_factor_range: tuple = (0.5, 4.0)
    duration: float = 30.0  # s

    def __post_init__(self):
        if not (isinstance(self.n_followers, int) and 1 <= self.n_followers <= 64):
            raise ValueError(f"RandomSpec.n_followers must be an int in [1, 64], got {self.n_followers!r}")
        for p in self.paths:
            if p not in PATH_CHOICES:
                raise ValueError(f"RandomSpec.paths entries must be in {PATH_CHOICES}, got {p!r}")
        if not (0 < self.rho_range[0] <= self.rho_range[1]):
            raise ValueError(f"RandomSpec.rho_range must satisfy 0 < lo <= hi, got {self.rho_range!r}")


@dataclass(frozen=True)
class EnvConfig:
    """Options of every auvform environment (unknown options raise ``ValueError``).

    scenario: a registered name (``auvform scenarios``), ``"random"`` or a Scenario object.
    control_dt: policy period (s), zero-order hold. With Table II's gains the three-input baseline
        keeps its steady error under 1e-3 m up to 0.02 s and degrades beyond (0.03 s: 1.3e-2 m;
        0.04 s: no settling), as a sampled gain of 70 1/s predicts; 0.02 s is the default.
    substeps: RK4 steps per period. The default 2 (h = 10 ms) is within 8e-5 m of a 40x finer step
        on the fastest transient (F2-2's far start, no limits; 5e-6 m on F1), converging as h^4;
        under saturation the clipping kinks make every step size first order (~1e-3 m).
    action_mode: ``"velocity"`` (u, v, r commands into Eq. 16) or ``"force"`` (F_u, F_v, tau_r).
    action_scale: physical value of action +-1, per axis; default from the realistic limits.
    limits: ``"none"`` or ``"realistic"``; None keeps the scenario's own.
    c_phi, c_u: reward weights of e_phi^2 and |action|^2.
    lost_bound: formation lost when a follower's |e_xy| exceeds it (m).
    safety_radius: collision when two vehicles' reference points come closer (m).
    duration: episode length (s); None keeps the scenario's.
    random: the RandomSpec of the random family. rmap: the leader's Eq. 10 map.
    leader_recovery: stop-and-turn heading recovery of the leader when |e3| nears pi/2 (on by
        default: without it a leader pushed past pi/2 tracks the path backwards).
    """

    scenario: object = "F1"
    control_dt: float = 0.02  # largest period at which the baseline stays accurate (README)
    substeps: int = 2  # RK4 step 10 ms (README: accuracy against finer steps)
    action_mode: str = "velocity"
    action_scale: tuple | None = None
    limits: str | None = None
    c_phi: float = 0.1
    c_u: float = 0.01
    lost_bound: float = 20.0
    safety_radius: float = 0.3
    duration: float | None = None
    random: RandomSpec = field(default_factory=RandomSpec)
    rmap: str = "robust"
    single: bool = False  # one follower's view: one slot per episode, the other followers absent
    leader_recovery: bool = True  # the leader's heading recovery (control.leader_recovery_law)

    def __post_init__(self):
        if isinstance(self.scenario, str) and self.scenario != "random" and self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be 'random' or one of {sorted(SCENARIOS)}, got {self.scenario!r}")
        if not isinstance(self.scenario, (str, Scenario)):
            raise ValueError(f"scenario must be a name or a Scenario, got {type(self.scenario).__name__}")
        if self.action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {self.action_mode!r}")
        if not (isinstance(self.control_dt, (int, float)) and math.isfinite(self.control_dt) and self.control_dt > 0):
            raise ValueError(f"control_dt must be > 0 (s), got {self.control_dt!r}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an int >= 1, got {self.substeps!r}")
        if self.limits is not None:
            get_limits(self.limits)
        from .control import RMAPS

        if self.rmap not in RMAPS:
            raise ValueError(f"rmap must be one of {sorted(RMAPS)}, got {self.rmap!r}")
        for name in ("c_phi", "c_u", "lost_bound", "safety_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.action_scale is not None:
            sc = tuple(float(x) for x in self.action_scale)
            if len(sc) != 3 or not all(math.isfinite(x) and x > 0 for x in sc):
                raise ValueError(f"action_scale must be three numbers > 0, got {self.action_scale!r}")
        if self.duration is not None and not (
            isinstance(self.duration, (int, float)) and math.isfinite(self.duration) and self.duration > 0
        ):
            raise ValueError(f"duration must be > 0 (s), got {self.duration!r}")
        if not isinstance(self.leader_recovery, bool):
            raise ValueError(f"leader_recovery must be True or False, got {self.leader_recovery!r}")
        if not isinstance(self.single, bool):
            raise ValueError(f"single must be True or False, got {self.single!r}")
        if not isinstance(self.random, RandomSpec):
            raise ValueError(f"random must be a RandomSpec or a dict of its fields, got {type(self.random).__name__}")

    @classmethod
    def from_options(cls, **options) -> EnvConfig:
        allowed = [f.name for f in fields(cls)]
        for key in options:
            if key not in allowed:
                raise ValueError(f"unknown option {key!r}; allowed options: {allowed}")
        if isinstance(options.get("random"), dict):
            rallowed = [f.name for f in fields(RandomSpec)]
            for key in options["random"]:
                if key not in rallowed:
                    raise ValueError(f"unknown random option {key!r}; allowed: {rallowed}")
            options["random"] = RandomSpec(**options["random"])
        return cls(**options)

    @property
    def n_followers(self) -> int:
        if self.single:
            return 1
        if self.scenario == "random":
            return self.random.n_followers
        s = self.scenario if isinstance(self.scenario, Scenario) else SCENARIOS[self.scenario]
        return s.n_followers

    def scale(self) -> np.ndarray:
        if self.action_scale is not None:
            return np.asarray(self.action_scale, dtype=float)
        lim = get_limits("realistic")
        return np.asarray(lim.speed_max if self.action_mode == "velocity" else lim.force_max, dtype=float)


def _ring_slots(rng, n, r0, gap):
    """n slots on concentric rings from radius r0, neighbours at least ``gap`` apart (random rotation).

    The fallback when rejection sampling finds no layout inside rho_range (many followers).
    """
    rho, bear = [], []
    r = r0
    while len(rho) < n:
        m = max(1, int(math.pi / math.asin(min(1.0, gap / (2.0 * r)))))
        k = min(m, n - len(rho))
        rot = rng.uniform(-math.pi, math.pi)
        rho += [r] * k
        bear += list(rot + 2.0 * math.pi * np.arange(k) / m)
        r += gap
    return np.array(rho), np.array(bear)


def _on_grid(t, grid=0.01):
    """t rounded to the 10 ms grid of the default RK4 step: a window edge between stage times is
    integrated to first order only (a step input seen by some stages of a step and not others)."""
    return round(t / grid) * grid


SLOT_TRIES, PLACE_TRIES = 30, 100  # candidate slot layouts; candidate start poses per follower


@kernel
def _first_layout(rho, bear, gap):
    """Index of the first candidate layout (rows of rho, bear) whose slots keep ``gap`` from each other
    and from the leader, or -1."""
    g2 = gap * gap
    n = rho.shape[1]
    x, y = np.empty(n), np.empty(n)
    for k in range(rho.shape[0]):
        ok = True
        for i in range(n):
            x[i], y[i] = rho[k, i] * np.cos(bear[k, i]), rho[k, i] * np.sin(bear[k, i])
            ok = ok and rho[k, i] >= gap
            for j in range(i):
                ok = ok and (x[i] - x[j]) ** 2 + (y[i] - y[j]) ** 2 >= g2
            if not ok:
                break
        if ok:
            return k
    return -1


@kernel
def _place_followers(lead, slot_x, slot_y, tries, gap, out):
    """Start poses out[j] = (x, y, phi): follower j's control point at its slot plus the offset of its
    first candidate (distance, direction, heading) whose reference point keeps ``gap`` from the leader
    and the followers placed before it (the last candidate if none does)."""
    for j in range(tries.shape[0]):
        for t in range(tries.shape[1]):
            d, a, hd = tries[j, t, 0], tries[j, t, 1], tries[j, t, 2]
            px = slot_x[j] + d * np.cos(a) - 0.5 * np.cos(hd)
            py = slot_y[j] + d * np.sin(a) - 0.5 * np.sin(hd)
            ok = np.hypot(px - lead[0], py - lead[1]) > gap
            for i in range(j):
                ok = ok and np.hypot(px - out[i, 0], py - out[i, 1]) > gap
            if ok or t == tries.shape[1] - 1:
                out[j, 0], out[j, 1], out[j, 2] = px, py, hd
                break


def random_scenario(rng: np.random.Generator, spec: RandomSpec, limits: str = "none") -> Scenario:
    """Draw one scenario of the random family (slots, offsets, path, disturbances, current, mass).

    Slots: the first of SLOT_TRIES uniform layouts (rho in rho_range, any bearing) that keeps
    min_slot_gap, else rings (_ring_slots). Followers start a uniform offset_range distance from
    their slots (first of PLACE_TRIES candidates clear of the vehicles already placed), headed
    within 0.5 rad of the leader. Candidates are drawn in bulk: a reset costs tens of microseconds.
    """
    path, start = _path_and_start(spec.paths[rng.integers(len(spec.paths))])
    n = spec.n_followers
    rho = rng.uniform(*spec.rho_range, size=(SLOT_TRIES, n))
    bear = rng.uniform(-math.pi, math.pi, size=(SLOT_TRIES, n))
    k = _first_layout(rho, bear, float(spec.min_slot_gap))
    if k >= 0:
        rho, bear = rho[k], bear[k]
    else:
        rho, bear = _ring_slots(rng, n, max(spec.rho_range[0], spec.min_slot_gap), spec.min_slot_gap)
    kappa = 1.0 if rng.random() < spec.time_varying_prob else 0.0
    slots = tuple(Slot(float(r), float(b), kappa) for r, b in zip(rho, bear))
    x0, y0, p0 = start
    d, a = rng.uniform(*spec.leader_offset_range), rng.uniform(-math.pi, math.pi)
    lead = (x0 + d * math.cos(a), y0 + d * math.sin(a), p0 + rng.uniform(-0.3, 0.3), 0.0, 0.0, 0.0)
    ang = bear + (1.0 - kappa) * lead[2]
    lo, hi = spec.offset_range
    u = rng.random((n, PLACE_TRIES, 3))
    tries = np.stack([lo + (hi - lo) * u[..., 0], math.pi * (2.0 * u[..., 1] - 1.0), lead[2] + u[..., 2] - 0.5], -1)
    poses = np.empty((n, 3))
    _place_followers(np.array(lead[:2]), lead[0] + rho * np.cos(ang), lead[1] + rho * np.sin(ang), tries,
                     float(spec.min_slot_gap), poses)  # fmt: skip
    fol = [(float(p[0]), float(p[1]), float(p[2]), 0.0, 0.0, 0.0) for p in poses]
    dist = ()
    if rng.random() < spec.disturbance_prob:
        t0 = _on_grid(rng.uniform(0.2, 0.8) * spec.duration)
        t1 = _on_grid(t0 + rng.uniform(1.0, 5.0))
        dist = (Disturbance(t0, t1, tuple(rng.uniform(-1, 1, 3) * spec.disturbance_max)),)
    pch = ()
    if rng.random() < spec.mass_change_prob:
        t0 = _on_grid(rng.uniform(0.2, 0.8) * spec.duration)
        f = rng.uniform(*spec.mass_factor_range)
        pch = (ParamChange(t0, _on_grid(t0 + rng.uniform(2.0, 10.0)), (("m11", f), ("m22", f), ("m33", f))),)
    cur_a = rng.uniform(-math.pi, math.pi)
    cur = rng.uniform(0, spec.current_max)
    return Scenario(
        "random", "random formation", path, slots, lead, tuple(fol), duration=spec.duration, disturbances=dist,
        param_changes=pch, current=(cur * math.cos(cur_a), cur * math.sin(cur_a)), limits=limits,
        vehicle=_VEHICLE, gains=_GAINS,
    )  # fmt: skip


_VEHICLE, _GAINS = VehicleParams(), Gains()  # shared by every random scenario (a reset builds no new ones)


@functools.cache
def _path_and_start(name):
    """The named path and its reference pose (x_d, y_d, phi_d) at t = 0."""
    from .references import get_path

    path = get_path(name)
    return path, tuple(float(v) for v in path.reference(np.array(0.0))[:3])


def _observe(y, t, slots, a, obs, pos_err, min_sep, lo, hi, finite, envs):
    """Observation table of the module docstring (e_i of Eq. 24, corrected) for B x N followers, clipped to [lo, hi].

    Only the envs listed in ``envs`` are computed. Also |e_xy| per follower and the minimum
    separation of any two vehicles per env; finite[b] is False when env b's state produced a
    non-finite value (obs[b] is then left as it was, so an observation never holds NaN).
    """
    n = slots.shape[1]
    for i in prange(envs.shape[0]):
        b = envs[i]
        x, yl, phi, u, v, r = y[b, 0], y[b, 1], y[b, 2], y[b, 3], y[b, 4], y[b, 5]
        sep2 = 1e18
        ok = np.isfinite(x) & np.isfinite(yl) & np.isfinite(phi) & np.isfinite(u) & np.isfinite(v) & np.isfinite(r)
        for j in range(n):
            o = 6 + 6 * j
            ok &= np.isfinite(y[b, o]) & np.isfinite(y[b, o + 1]) & np.isfinite(y[b, o + 2])
            ok &= np.isfinite(y[b, o + 3]) & np.isfinite(y[b, o + 4]) & np.isfinite(y[b, o + 5])
        if ok:
            cphi, sphi = np.cos(phi), np.sin(phi)
            for j in range(n):
                o = 6 + 6 * j
                xi, yi, phii = y[b, o], y[b, o + 1], y[b, o + 2]
                phi_d, dphi_d = slot(slots[b, j, 1], slots[b, j, 2], slots[b, j, 3], t[b], phi, r)
                # four trigonometric calls per follower: the rest are angle-sum products
                cd, sd, ci, si = np.cos(phi_d), np.sin(phi_d), np.cos(phii), np.sin(phii)
                ex, ey, ephi = formation_error_cs(x, yl, xi, yi, phii, cd * cphi - sd * sphi, sd * cphi + cd * sphi,
                                                  ci, si, phi, slots[b, j, 0], a)  # fmt: skip
                ob = obs[b, j]
                ob[0], ob[1], ob[2], ob[3], ob[4] = ex, ey, ephi, sphi * ci - cphi * si, cphi * ci + sphi * si
                ob[5], ob[6], ob[7], ob[8], ob[9], ob[10] = y[b, o + 3], y[b, o + 4], y[b, o + 5], u, v, r
                ob[11], ob[12], ob[13], ob[14] = slots[b, j, 0], sd, cd, dphi_d
                for k in range(OBS_DIM):
                    ob[k] = min(max(ob[k], lo[k]), hi[k])
                pos_err[b, j] = np.sqrt(ex * ex + ey * ey)
                sep2 = min(sep2, (xi - x) ** 2 + (yi - yl) ** 2)
                for k in range(j + 1, n):
                    q = 6 + 6 * k
                    sep2 = min(sep2, (xi - y[b, q]) ** 2 + (yi - y[b, q + 1]) ** 2)
        finite[b] = ok
        min_sep[b] = np.sqrt(sep2) if ok else 0.0


_observe_serial = kernel(_observe)
_observe_parallel = parallel_kernel(renamed(_observe, "_observe_parallel"))


def observe(y, t, slots, a, obs, pos_err, min_sep, lo, hi, finite, envs=None):
    """:func:`_observe` for every env (``envs=None``) or the listed ones; large batches on every numba thread."""
    if envs is None:
        envs = np.arange(y.shape[0])
    fn = _observe_parallel if len(envs) >= PARALLEL_MIN_ENVS and get_num_threads() > 1 else _observe_serial
    fn(y, t, slots, a, obs, pos_err, min_sep, lo, hi, finite, envs)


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


@kernel
def outcome(obs, act, pos_err, min_sep, ok, finite, steps, max_steps, c_phi, c_u, w_phi, lost_bound, safety_radius,
            r_pos, r_phi, r_act, u2, reward, numerical, lost, collision, terminated, truncated, done):  # fmt: skip
    """Reward terms and episode ends of one step, per env and follower.

    Reward: -(e_x^2 + e_y^2) - c_phi e_phi^2 - c_u |a|^2 (each term returned), -lost_bound^2 on
    numerical blow-up; U2 = (e_x^2 + e_y^2)/2 + w_phi e_phi^2 (Eq. 30, w_phi = a gamma_3 / (2 gamma_2)).
    Ends: numerical (blow-up or non-finite state), lost (a follower's |e_xy| > lost_bound),
    collision (two vehicles closer than safety_radius), truncated at max_steps otherwise.
    """
    for b in range(obs.shape[0]):
        num = not (ok[b] and finite[b])
        far = False
        for j in range(obs.shape[1]):
            ex, ey, ephi = float(obs[b, j, 0]), float(obs[b, j, 1]), float(obs[b, j, 2])
            r_pos[b, j] = -(ex * ex + ey * ey)
            r_phi[b, j] = -c_phi * ephi * ephi
            r_act[b, j] = -c_u * (act[b, j, 0] ** 2 + act[b, j, 1] ** 2 + act[b, j, 2] ** 2)
            u2[b, j] = 0.5 * (ex * ex + ey * ey) + w_phi * ephi * ephi
            reward[b, j] = -(lost_bound * lost_bound) if num else r_pos[b, j] + r_phi[b, j] + r_act[b, j]
            far = far or pos_err[b, j] > lost_bound
        numerical[b] = num
        lost[b] = far and not num
        collision[b] = min_sep[b] < safety_radius and not num
        terminated[b] = num or lost[b] or collision[b]
        truncated[b] = steps[b] >= max_steps[b] and not terminated[b]
        done[b] = done[b] or terminated[b] or truncated[b]


class FormationBatch:
    """B independent environments of one configuration, stepped together.

    ``reset(seed)`` seeds every environment (env b draws from ``SeedSequence(seed).spawn``),
    ``step(actions)`` takes actions of shape (B, N, 3) in [-1, 1] and returns
    ``obs (B, N, OBS_DIM), reward (B, N), terminated (B,), truncated (B,), info`` where info
    holds per-env/per-follower arrays. Environments that end stay ended until
    ``reset_envs(mask)``; the wrappers choose when (auto-reset policy).
    """

    def __init__(self, config: EnvConfig, num_envs: int = 1):
        if not (isinstance(num_envs, (int, np.integer)) and num_envs >= 1):
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.config = config
        self.num_envs = int(num_envs)
        self.n = config.n_followers
        self.mode = MODE_VELOCITY if config.action_mode == "velocity" else MODE_FORCE
        self._scale = config.scale()
        self.h = config.control_dt / config.substeps
        from .control import RMAPS

        self._rmap = RMAPS[config.rmap]
        B, N = self.num_envs, self.n
        self.y = np.zeros((B, 6 + 6 * N))
        self.t = np.zeros(B)
        self.steps = np.zeros(B, dtype=np.int64)
        self.max_steps = np.zeros(B, dtype=np.int64)
        self.slots = np.zeros((B, N, 4))
        self.path_params = np.zeros((B, 6))
        self.pwin = np.ones((B, 1, 11))
        self.pwin[:, :, :2] = 0.0
        self.dwin = np.zeros((B, 1, 5))
        self.cur = np.zeros((B, 2))
        self.obs = np.zeros((B, N, OBS_DIM), dtype=np.float32)
        self.pos_err = np.zeros((B, N))
        self.min_sep = np.zeros(B)
        self.aux = np.zeros((B, N + 1, N_AUX))
        self.done = np.ones(B, dtype=bool)
        self.scenarios: list = [None] * B
        self._rngs = [np.random.default_rng() for _ in range(B)]
        self._ok = np.ones(B, dtype=bool)
        self._paths: list = [None] * B
        self._started = False
        self._stub_table = np.zeros((1, 1, 7))
        self.step_limit = None  # optional cap on steps per episode (Gymnasium's max_episode_steps)

    # ------------------------------------------------------------------ set-up
    def seed(self, seed=None):
        ss = np.random.SeedSequence(seed)
        self._rngs = [np.random.default_rng(s) for s in ss.spawn(self.num_envs)]

    def _scenario_for(self, b) -> Scenario:
        cfg = self.config
        if cfg.scenario == "random":
            s = random_scenario(self._rngs[b], cfg.random, cfg.limits or "none")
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
        self._grow_windows(max((len(s.param_changes) for s in new.values()), default=1),
                           max((len(s.disturbances) for s in new.values()), default=1))  # fmt: skip
        shared = next((s for s in self.scenarios if s is not None), next(iter(new.values()), None))
        for b, s in new.items():
            if s.n_followers != self.n:
                raise ValueError(f"scenario {s.name!r} has {s.n_followers} followers, the env was built for {self.n}")
            # one set of limits, gains and vehicle parameters per batch (the kernels take them once)
            for f in ("limits", "gains", "vehicle"):
                if getattr(s, f) != getattr(shared, f):
                    raise ValueError(f"scenario {s.name!r}: {f} must be the same for every env of a batch")
            self.scenarios[b] = s
            self.y[b, :6] = s.leader0
            self.y[b, 6:] = np.concatenate([np.asarray(f, float) for f in s.followers0])
            self.t[b] = 0.0
            self.steps[b] = 0
            self.max_steps[b] = int(round(s.duration / self.config.control_dt))
            if self.step_limit is not None:
                self.max_steps[b] = min(self.max_steps[b], int(self.step_limit))
            self.slots[b] = [[sl.rho_d, sl.phibar, sl.kappa, sl.omega_s] for sl in s.slots]
            self._paths[b] = s.path
            self.path_params[b] = s.path.params if isinstance(s.path, RadialPath) else np.nan
            self.pwin[b] = 1.0
            self.pwin[b, :, :2] = 0.0  # inactive rows: empty window [0, 0)
            for w, pc in enumerate(s.param_changes):
                self.pwin[b, w] = pc.row()
            self.dwin[b] = 0.0
            for w, d in enumerate(s.disturbances):
                self.dwin[b, w] = d.row()
            self.cur[b] = s.current
        self.done[idx] = False
        s0 = self.scenarios[0]
        self._fmax, self._vmax = (x.astype(float) for x in (get_limits(s0.limits).force_array(),
                                                             get_limits(s0.limits).speed_array()))  # fmt: skip
        g = s0.gains
        self._gains = gains_vector(g, self.config.leader_recovery)
        self._c_nom = s0.vehicle.coefficients()
        observe(self.y, self.t, self.slots, g.a, self.obs, self.pos_err, self.min_sep, OBS_LOW, OBS_HIGH,
                np.empty(self.num_envs, dtype=bool), idx)  # fmt: skip

    def _grow_windows(self, n_p, n_d):
        B = self.num_envs
        if n_p > self.pwin.shape[1]:
            extra = np.ones((B, n_p - self.pwin.shape[1], 11))
            extra[:, :, :2] = 0.0
            self.pwin = np.concatenate([self.pwin, extra], 1)
        if n_d > self.dwin.shape[1]:
            self.dwin = np.concatenate([self.dwin, np.zeros((B, n_d - self.dwin.shape[1], 5))], 1)

    # ------------------------------------------------------------------ stepping
    def _reference_table(self):
        """Reference every h/2 over the period, for envs whose path is not radial (else a stub)."""
        if not np.isnan(self.path_params[:, 0]).any():
            return self._stub_table
        k = np.arange(2 * self.config.substeps + 1) * (0.5 * self.h)
        tt = self.t[:, None] + k[None, :]
        return np.stack([self._paths[b].reference(tt[b]) for b in range(self.num_envs)])

    def step(self, actions):
        if not self._started:
            raise RuntimeError("step() called before reset()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs, self.n, 3):
            raise ValueError(f"actions must have shape {(self.num_envs, self.n, 3)}, got {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise ValueError(f"actions must be real numbers, got dtype {a.dtype}")
        if np.any(self.done):
            raise RuntimeError("step() on an environment whose episode has ended: reset it first")
        B, N = self.num_envs, self.n
        a = a.astype(float)  # a copy: clipped in place below
        u_in, clipped = np.empty((B, N, 3)), np.empty((B, N), dtype=bool)
        if not prepare_actions(a, self._scale, u_in, clipped):
            raise ValueError("actions must be finite (got NaN or inf)")
        # Environments are independent: large batches use every numba thread (identical results).
        threads = get_num_threads() if B >= PARALLEL_MIN_ENVS else 1
        (advance_parallel if threads > 1 else advance)(
            self.y, self.t, self.path_params, self._reference_table(), u_in, self.mode, self._gains,
            self._rmap, self._c_nom, self.pwin, self.dwin, self.cur, self._fmax, self._vmax, self.h,
            self.config.substeps, self.aux, self._ok, threads,
        )  # fmt: skip
        self.t += self.config.control_dt
        self.steps += 1
        finite = np.empty(B, dtype=bool)
        observe(self.y, self.t, self.slots, self._gains[9], self.obs, self.pos_err, self.min_sep, OBS_LOW, OBS_HIGH,
                finite)  # fmt: skip
        c, g = self.config, self._gains
        r_pos, r_phi, r_u, u2, reward = (np.empty((B, N)) for _ in range(5))
        numerical, lost, collision, terminated, truncated = (np.empty(B, dtype=bool) for _ in range(5))
        outcome(self.obs, a, self.pos_err, self.min_sep, self._ok, finite, self.steps, self.max_steps, c.c_phi, c.c_u,
                g[9] * g[8] / (2.0 * g[7]), c.lost_bound, c.safety_radius, r_pos, r_phi, r_u, u2, reward, numerical,
                lost, collision, terminated, truncated, self.done)  # fmt: skip
        info = {
            "reward_position": r_pos, "reward_heading": r_phi, "reward_action": r_u, "U2": u2,
            "U1_leader": self.aux[:, 0, 9].copy(), "forces": self.aux[:, 1:, 3:6].copy(),
            "action_clipped": clipped, "numerical_error": numerical, "formation_lost": lost,
            "collision": collision, "position_error": self.pos_err.copy(), "min_separation": self.min_sep.copy(),
            "t": self.t.copy(),
        }  # fmt: skip
        return self.obs.copy(), reward, terminated, truncated, info

    # ------------------------------------------------------------------ snapshots
    def snapshot(self, b: int = 0) -> dict:
        """What a renderer needs of env b: poses, slot points, reference path."""
        n = self.n
        poses = np.concatenate([self.y[b, None, :3], self.y[b, 6:].reshape(n, 6)[:, :3]])
        x, yl, phi = self.y[b, :3]
        rho, bar, kap, om = self.slots[b].T
        ang = bar + om * self.t[b] - kap * phi + phi
        slots = np.stack([x + rho * np.cos(ang), yl + rho * np.sin(ang)], -1)
        tp = np.linspace(0, self.scenarios[b].duration, 600)
        path = self._paths[b].reference(tp)[:, :2]
        return {"t": float(self.t[b]), "poses": poses, "slots": slots, "path": path, "a": float(self._gains[9])}
