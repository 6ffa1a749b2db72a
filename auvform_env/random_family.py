"""The ``random`` scenario family, beside the registered scenarios: every draw from the generator seeded at reset.

A draw fixes a whole :class:`~auvform_env.scenarios.Scenario`: a path from the :data:`~auvform_env.references.PATHS`
registry (``RandomSpec.paths``, the paper's four by default), the slots, the start poses, and optionally a
disturbance window, a plant mass window and a steady current.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from . import validate as V
from ._jit import kernel
from .params import Gains, VehicleParams
from .references import PAPER_PATHS, PATHS
from .scenarios import Disturbance, ParamChange, Scenario, Slot, trusted


@dataclass(frozen=True)
class RandomSpec:
    """The ``random`` scenario family: every field is drawn from the generator seeded at reset."""

    n_followers: int = 3  # followers per scenario
    rho_range: tuple = (1.5, 4.0)  # slot distance (m)
    min_slot_gap: float = 1.2  # minimum distance between slots and from the leader (m)
    offset_range: tuple = (0.5, 4.0)  # initial distance of C_i from its slot (m)
    leader_offset_range: tuple = (0.0, 2.0)  # initial distance of the leader from the path start (m)
    paths: tuple = PAPER_PATHS  # names in references.PATHS
    time_varying_prob: float = 0.1  # probability that the slots are earth-fixed (Formation 3 style)
    disturbance_prob: float = 0.2  # probability of a force window
    disturbance_max: float = 1500.0  # N / N m per axis
    current_max: float = 0.2  # m/s
    mass_change_prob: float = 0.2  # probability of a plant mass window
    mass_factor_range: tuple = (0.5, 4.0)
    duration: float = 30.0  # s

    def __post_init__(self):
        V.number(self, "n_followers", lo=1, hi=64, integer=True)
        V.value_range(self, "rho_range", lo=0.0, lo_open=True, hi=1e3, unit="m")
        V.number(self, "min_slot_gap", lo=0.0, hi=100.0, unit="m")
        V.value_range(self, "offset_range", lo=0.0, hi=1e3, unit="m")
        V.value_range(self, "leader_offset_range", lo=0.0, hi=1e3, unit="m")
        paths = self.paths
        if not isinstance(paths, (tuple, list)) or not paths:
            V.fail("RandomSpec.paths", f"a non-empty tuple of names in {sorted(PATHS)}", paths)
        for p in paths:
            if not isinstance(p, str) or p not in PATHS:
                raise ValueError(f"RandomSpec.paths entries must be in {sorted(PATHS)}, got {p!r}")
        if type(paths) is not tuple:
            object.__setattr__(self, "paths", tuple(paths))
        for name in ("time_varying_prob", "disturbance_prob", "mass_change_prob"):
            V.number(self, name, lo=0.0, hi=1.0)
        V.number(self, "disturbance_max", lo=0.0, hi=1e7, unit="N")
        V.number(self, "current_max", lo=0.0, hi=10.0, unit="m/s")
        V.value_range(self, "mass_factor_range", lo=0.0, lo_open=True, hi=1e3)
        V.number(self, "duration", lo=0.0, lo_open=True, hi=1e6, unit="s")




def _ring_slots(rng, n, r0, gap):
    """n slots on concentric rings from radius r0, neighbours at least ``gap`` apart (random rotation).

    The fallback when rejection sampling finds no layout inside rho_range (many followers).
    """
    rho, bear = [], []
    r = r0
    while len(rho) < n:
        # how many fit on this ring at chord >= gap (all that are left when no gap is asked)
        m = n - len(rho) if gap <= 0.0 else max(1, int(math.pi / math.asin(min(1.0, gap / (2.0 * r)))))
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


FEASIBLE_SPEED_FRACTION = 0.9  # a slot may need at most this fraction of the surge limit (room to correct)
SPEED_GRID_S = 0.1  # s: the path's u_d, r_d are sampled this often to bound a slot's speed
# A disturbance may take at most this fraction of each axis's force limit: the formation itself needs up to
# about half of them (params.LIMITS, "realistic": 1.0 of 2 kN surge, 0.5 of 1 kN sway, 0.24 of 0.5 kN m yaw)
FEASIBLE_FORCE_FRACTION = 0.5


@functools.cache
def _speed_terms(name: str, duration: float) -> np.ndarray:
    """(3, T): u_d^2, u_d r_d, r_d^2 of the named path on a SPEED_GRID_S grid over [0, duration]."""
    path, _ = _path_and_start(name)
    ref = path.reference(np.arange(0.0, duration + SPEED_GRID_S, SPEED_GRID_S))
    u, r = ref[:, 3], ref[:, 4]
    return np.stack([u * u, u * r, r * r])


def slot_speed_max(name: str, duration: float, rho, bear) -> np.ndarray:
    """Peak earth-frame speed (m/s) of slots (rho, bearing) carried by a leader on the named path.

    A slot fixed in the leader frame at (rho, phi_d) moves, for a leader on its path (v = 0, u = u_d,
    r = r_d), with velocity (u_d - rho r_d sin phi_d, rho r_d cos phi_d) in the leader frame, so its speed
    squared is u_d^2 - 2 rho sin(phi_d) u_d r_d + rho^2 r_d^2 (Eq. 19 differentiated); the peak is taken on a
    SPEED_GRID_S grid. Earth-fixed slots (Formation 3 style) move with the leader, so this bounds them too.
    """
    rho, bear = np.asarray(rho, dtype=float), np.asarray(bear, dtype=float)
    coef = np.stack([np.ones_like(rho), -2.0 * rho * np.sin(bear), rho * rho], axis=-1)
    # one 2-D product (BLAS) rather than a stack of small ones: a third of a reset's time otherwise
    peak = (coef.reshape(-1, 3) @ _speed_terms(name, float(duration))).max(axis=-1)
    return np.sqrt(np.maximum(peak, 0.0)).reshape(rho.shape)


@kernel
def _first_layout(rho, bear, gap, terms, speed_max):
    """Index of the first candidate layout (rows of rho, bear) whose slots keep ``gap`` from each other and from
    the leader and are flyable, or -1.

    Flyable: every slot's peak speed on the path, :func:`slot_speed_max` on the path's ``terms``
    (:func:`_speed_terms`), is at most ``speed_max`` (m/s; inf: every layout is). It is computed only for the
    candidates that keep the gap, in order, which is the same first index as testing every candidate (both
    tests must hold): about one candidate in the usual case instead of SLOT_TRIES.
    """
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
        if ok and speed_max < np.inf:
            for i in range(n):
                c1, c2 = -2.0 * rho[k, i] * np.sin(bear[k, i]), rho[k, i] * rho[k, i]
                peak = -np.inf
                for g in range(terms.shape[1]):
                    peak = max(peak, terms[0, g] + c1 * terms[1, g] + c2 * terms[2, g])
                if not (np.sqrt(max(peak, 0.0)) <= speed_max):
                    ok = False
                    break
        if ok:
            return k
    return -1


@kernel
def _place_followers(lead, slot_x, slot_y, u, lo, hi, gap, out):
    """Start poses out[j] = (x, y, phi): follower j's control point at its slot plus the offset of its
    first candidate whose reference point keeps ``gap`` from the leader (x, y, phi = ``lead``) and the followers
    placed before it (the last candidate if none does). Candidate t of follower j is drawn from the uniforms
    u[j, t]: distance lo + (hi - lo) u0, direction pi (2 u1 - 1), heading the leader's + u2 - 0.5 (computed
    here, not as numpy arrays first: a third of a reset otherwise)."""
    for j in range(u.shape[0]):
        for t in range(u.shape[1]):
            d, a, hd = lo + (hi - lo) * u[j, t, 0], math.pi * (2.0 * u[j, t, 1] - 1.0), lead[2] + u[j, t, 2] - 0.5
            px = slot_x[j] + d * np.cos(a) - 0.5 * np.cos(hd)
            py = slot_y[j] + d * np.sin(a) - 0.5 * np.sin(hd)
            ok = np.hypot(px - lead[0], py - lead[1]) > gap
            for i in range(j):
                ok = ok and np.hypot(px - out[i, 0], py - out[i, 1]) > gap
            if ok or t == u.shape[1] - 1:
                out[j, 0], out[j, 1], out[j, 2] = px, py, hd
                break


def random_scenario(rng: np.random.Generator, spec: RandomSpec, limits: str = "none",
                    safety_gap: float = 0.0) -> Scenario:  # fmt: skip
    """Draw one scenario of the random family (slots, offsets, path, disturbances, current, mass).

    Slots: the first of SLOT_TRIES uniform layouts (rho in rho_range, any bearing) that keeps
    min_slot_gap and, under speed limits, is flyable, else rings (_ring_slots). Flyable (the feasibility
    rule): every slot's peak speed on the drawn path (:func:`slot_speed_max`) is at most
    FEASIBLE_SPEED_FRACTION of the surge limit of ``limits``; with ``limits="none"`` every layout is. A
    disturbance window's force is drawn per axis within +-disturbance_max and, under force limits, within
    +-FEASIBLE_FORCE_FRACTION of that axis's limit: a larger one cannot be rejected (it acts on the leader too,
    which it spins or pushes off its path, slots and all). Slots
    keep max(min_slot_gap, ``safety_gap``) apart (the env passes its safety radius, plus the CBF margin when
    the filter is on): a layout whose slots are closer than the safety radius is a collision by design.
    Followers start a uniform offset_range distance from
    their slots (first of PLACE_TRIES candidates clear of the vehicles already placed), headed
    within 0.5 rad of the leader. Candidates are drawn in bulk: a reset costs tens of microseconds.
    """
    name = spec.paths[rng.integers(len(spec.paths))]
    path, start = _path_and_start(name)
    n = spec.n_followers
    rho = rng.uniform(*spec.rho_range, size=(SLOT_TRIES, n))
    bear = rng.uniform(-math.pi, math.pi, size=(SLOT_TRIES, n))
    u_max = _surge_limit(limits)
    gap = max(float(spec.min_slot_gap), float(safety_gap))
    k = _first_layout(rho, bear, gap, _speed_terms(name, float(spec.duration)), FEASIBLE_SPEED_FRACTION * u_max)
    if k >= 0:
        rho, bear = rho[k], bear[k]
    else:
        rho, bear = _ring_slots(rng, n, max(spec.rho_range[0], gap), gap)
    kappa = 1.0 if rng.random() < spec.time_varying_prob else 0.0
    slots = tuple(
        trusted(Slot, rho_d=r, phibar=b, kappa=kappa, omega_s=0.0) for r, b in zip(rho.tolist(), bear.tolist())
    )
    x0, y0, p0 = start
    d, a = rng.uniform(*spec.leader_offset_range), rng.uniform(-math.pi, math.pi)
    lead = (x0 + d * math.cos(a), y0 + d * math.sin(a), p0 + rng.uniform(-0.3, 0.3), 0.0, 0.0, 0.0)
    ang = bear + (1.0 - kappa) * lead[2]
    lo, hi = spec.offset_range
    u = rng.random((n, PLACE_TRIES, 3))
    poses = np.empty((n, 3))
    _place_followers(np.array(lead[:3]), lead[0] + rho * np.cos(ang), lead[1] + rho * np.sin(ang), u, lo, hi,
                     gap, poses)  # fmt: skip
    fol = tuple((px, py, ph, 0.0, 0.0, 0.0) for px, py, ph in poses.tolist())
    dist = ()
    if rng.random() < spec.disturbance_prob:
        t0 = _on_grid(rng.uniform(0.2, 0.8) * spec.duration)
        t1 = _on_grid(t0 + rng.uniform(1.0, 5.0))
        force = rng.uniform(-1, 1, 3) * _disturbance_bound(float(spec.disturbance_max), limits)
        dist = (Disturbance(t0, t1, tuple(force.tolist())),)
    pch = ()
    if rng.random() < spec.mass_change_prob:
        t0 = _on_grid(rng.uniform(0.2, 0.8) * spec.duration)
        f = rng.uniform(*spec.mass_factor_range)
        pch = (ParamChange(t0, _on_grid(t0 + rng.uniform(2.0, 10.0)), (("m11", f), ("m22", f), ("m33", f))),)
    cur_a = rng.uniform(-math.pi, math.pi)
    cur = rng.uniform(0, spec.current_max)
    # every value is drawn within the validated spec's ranges: the record's checks are skipped (scenarios.trusted)
    return trusted(
        Scenario, name="random", description="random formation", path=path, slots=slots, leader0=lead,
        followers0=fol, duration=float(spec.duration), disturbances=dist, param_changes=pch,
        current=(cur * math.cos(cur_a), cur * math.sin(cur_a)), limits=limits, vehicle=_VEHICLE, gains=_GAINS,
        figure="",
    )  # fmt: skip


_VEHICLE, _GAINS = VehicleParams(), Gains()  # shared by every random scenario (a reset builds no new ones)


@functools.cache
def _surge_limit(limits: str) -> float:
    from .params import get_limits

    return float(get_limits(limits).speed_array()[0]) if limits else math.inf


@functools.cache
def _disturbance_bound(disturbance_max: float, limits: str) -> np.ndarray:
    """Per-axis bound (N, N, N m) of a drawn disturbance: ``disturbance_max``, and under force limits at most
    FEASIBLE_FORCE_FRACTION of each (the feasibility rule, :func:`random_scenario`)."""
    from .params import get_limits

    force_max = get_limits(limits).force_array() if limits else np.full(3, np.inf)
    return np.minimum(disturbance_max, FEASIBLE_FORCE_FRACTION * force_max)


@functools.cache
def _path_and_start(name):
    """The named path and its reference pose (x_d, y_d, phi_d) at t = 0."""
    from .references import get_path

    path = get_path(name)
    return path, tuple(float(v) for v in path.reference(np.array(0.0))[:3])


