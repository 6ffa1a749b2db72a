"""Every Section 6 case as a frozen :class:`Scenario`, in one registry.

A scenario fixes everything a follower cannot choose: the reference path, the slots, the
initial conditions (explicit numbers, all from rest unless stated), disturbances, parameter
changes, current, actuator limits and duration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from . import validate as V
from .params import LIMITS, Gains, VehicleParams
from .references import Path, RadialPath, circle, four_corner, sine, three_corner

PI = math.pi
COEFF_NAMES = ("m11", "m22", "m33", "X_u", "Y_v", "N_r", "X_uu", "Y_vv", "N_rr")
T_MAX = 1e6  # s: the longest duration and the latest window edge
POS_MAX = 1e6  # m (and m/s, rad, rad/s): bound of every start state component


@dataclass(frozen=True)
class Slot:
    """A follower's desired place: distance rho_d (m) and bearing phi_d = phibar + omega_s t - kappa phi.

    kappa = 0: fixed in the leader frame; kappa = 1: Formation 3's phibar - theta_r (fixed in
    the earth frame). omega_s (rad/s) spins the slot.
    """

    rho_d: float
    phibar: float
    kappa: float = 0.0
    omega_s: float = 0.0

    def __post_init__(self):
        V.number(self, "rho_d", lo=0.0, lo_open=True, hi=1e4, unit="m")
        V.number(self, "phibar", mag=1e6, unit="rad")
        V.number(self, "kappa", mag=1e3)
        V.number(self, "omega_s", mag=1e3, unit="rad/s")


def _check_window(obj, cls):
    V.number(obj, "t0", lo=0.0, hi=T_MAX, unit="s")
    V.number(obj, "t1", lo=0.0, hi=T_MAX, unit="s")
    if not obj.t1 > obj.t0:
        raise ValueError(f"{cls}.t0, {cls}.t1 must be finite with 0 <= t0 < t1 (s), got t0={obj.t0!r}, t1={obj.t1!r}")


@dataclass(frozen=True)
class Disturbance:
    """Additive force on every vehicle, (F_u, F_v, tau_r) in N, N, N m, for t0 <= t < t1."""

    t0: float
    t1: float
    force: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        _check_window(self, "Disturbance")
        V.vector(self, "force", 3, lo=-1e7, hi=1e7, meaning="N, N, N m")

    def row(self):
        return [self.t0, self.t1, *self.force]


@dataclass(frozen=True)
class ParamChange:
    """Plant-only multiplicative change of Eq. 2 coefficients for t0 <= t < t1.

    factors: mapping name -> factor, names from :data:`COEFF_NAMES`. Controllers keep the
    nominal values (the Section 6 case: m11, m22, m33 times 16 for 15 <= t < 30 s).
    """

    t0: float
    t1: float
    factors: tuple = ()  # ((name, factor), ...)

    def __post_init__(self):
        _check_window(self, "ParamChange")
        factors = self.factors
        if isinstance(factors, dict):
            factors = tuple(factors.items())
        if not isinstance(factors, (tuple, list)) or not all(
            isinstance(p, (tuple, list)) and len(p) == 2 for p in factors
        ):
            V.fail("ParamChange.factors", f"(name, factor) pairs, names in {COEFF_NAMES}", self.factors)
        out = []
        for name, fac in factors:
            if not isinstance(name, str) or name not in COEFF_NAMES:
                raise ValueError(f"ParamChange factor name must be one of {COEFF_NAMES}, got {name!r} "
                                 "(ParamChange.factors)")  # fmt: skip
            out.append((name, V.check_number(f"ParamChange factor for {name}", fac, lo=0.0, lo_open=True, hi=1e3)))
        if type(self.factors) is not tuple or any(type(f) is not float for _, f in self.factors):
            object.__setattr__(self, "factors", tuple(out))

    def row(self):
        f = dict(self.factors)
        return [self.t0, self.t1, *(f.get(n, 1.0) for n in COEFF_NAMES)]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    path: Path
    slots: tuple
    leader0: tuple  # (x, y, phi, u, v, r) at t = 0
    followers0: tuple  # one (x, y, phi, u, v, r) per slot
    duration: float = 60.0  # s
    disturbances: tuple = ()
    param_changes: tuple = ()
    current: tuple = (0.0, 0.0)  # earth-frame water velocity (m/s)
    limits: str = "none"
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    gains: Gains = field(default_factory=Gains)
    figure: str = ""  # the paper figure it reproduces

    def __post_init__(self):
        for name in ("name", "description", "figure"):
            V.text(self, name)
        V.instance(self, "path", Path, "a Path (auvform_env.references)")
        if isinstance(self.slots, (tuple, list)) and not self.slots:
            raise ValueError("Scenario.slots must hold at least one Slot, got ()")
        V.records(self, "slots", Slot, min_len=1)
        seq = isinstance(self.followers0, (tuple, list)) or (
            isinstance(self.followers0, np.ndarray) and self.followers0.ndim >= 1
        )
        if not seq or len(self.followers0) != len(self.slots):
            n = len(self.followers0) if seq else self.followers0
            raise ValueError(f"Scenario.followers0 must hold one state per slot ({len(self.slots)}), got {n!r}")
        state = dict(lo=-POS_MAX, hi=POS_MAX, meaning="x, y, phi, u, v, r")
        lead = V.check_vector("Scenario.leader0 entries", self.leader0, 6, **state)
        fol = tuple(V.check_vector("Scenario.followers0 entries", f, 6, **state) for f in self.followers0)
        if lead is not self.leader0:
            object.__setattr__(self, "leader0", lead)
        if type(self.followers0) is not tuple or any(a is not b for a, b in zip(fol, self.followers0)):
            object.__setattr__(self, "followers0", fol)
        V.number(self, "duration", lo=0.0, lo_open=True, hi=T_MAX, unit="s")
        V.records(self, "disturbances", Disturbance)
        V.records(self, "param_changes", ParamChange)
        V.vector(self, "current", 2, lo=-10.0, hi=10.0, meaning="m/s")
        V.choice(self, "limits", LIMITS)
        V.instance(self, "vehicle", VehicleParams)
        V.instance(self, "gains", Gains)

    @property
    def n_followers(self) -> int:
        return len(self.slots)

    def with_options(self, **changes) -> Scenario:
        allowed = sorted(f for f in self.__dataclass_fields__)
        for key in changes:
            if key not in allowed:
                raise ValueError(f"unknown scenario option {key!r}; allowed: {allowed}")
        return replace(self, **changes)

    def summary(self) -> dict:
        return {
            "name": self.name,
            "path": self.path.name,
            "n_followers": self.n_followers,
            "description": self.description,
            "figure": self.figure,
            "duration_s": self.duration,
            "slots": [[s.rho_d, s.phibar, s.kappa, s.omega_s] for s in self.slots],
            "leader0": list(self.leader0),
            "followers0": [list(f) for f in self.followers0],
            "disturbances": [d.row() for d in self.disturbances],
            "param_changes": [p.row() for p in self.param_changes],
            "current": list(self.current),
            "limits": self.limits,
        }


def trusted(cls, **values):
    """An instance of the frozen record ``cls`` from ``values`` (every field, already in canonical form) without
    running its ``__post_init__`` checks.

    For builders whose values are valid by construction: the random family draws from ranges its own validated
    :class:`~auvform_env.random_family.RandomSpec` sets, once per episode reset, and the checks of one
    five-follower scenario cost more than drawing it (about 40 of 80 us). ``tests/test_scenarios.py`` checks
    that checked construction of the same values succeeds and gives an equal record.
    """
    if values.keys() != cls.__dataclass_fields__.keys():
        missing = [f for f in cls.__dataclass_fields__ if f not in values]
        extra = [f for f in values if f not in cls.__dataclass_fields__]
        raise ValueError(f"trusted({cls.__name__}): every field and no other is needed, missing {missing}, "
                         f"unknown {extra}")  # fmt: skip
    obj = object.__new__(cls)
    obj.__dict__.update(values)  # what the frozen __init__ does through object.__setattr__, field by field
    return obj


def _start(path: Path):
    x, y, phi = path.reference(np.array(0.0))[:3]
    return float(x), float(y), float(phi)


def place_followers(leader0, slots, offsets, headings=None, a: float = 0.5, decimals: int | None = None) -> tuple:
    """Start states of followers at rest whose control points C_i sit ``offsets`` (m, earth frame) off their
    slots at t = 0, for a leader starting at ``leader0`` (x, y, phi, ...).

    ``slots``: Slot records; ``offsets``: one (dx, dy) per slot; ``headings``: one phi_i per slot (rad;
    default the leader's heading); ``a``: the P-C distance of Gains (m). The reference point is placed
    a behind C_i. ``decimals`` rounds positions (the registry's scenarios are written to 0.1 mm).
    Returns a tuple of (x, y, phi, 0, 0, 0), ready for ``Scenario.followers0``.
    """
    from .formation import slot_points

    slots = tuple(slots)
    offsets = np.asarray(offsets, dtype=float)
    if offsets.shape != (len(slots), 2) or not np.isfinite(offsets).all():
        raise ValueError(f"place_followers: offsets must be one finite (dx, dy) per slot ({len(slots)}), "
                         f"got shape {offsets.shape}")  # fmt: skip
    x, y, phi = (float(v) for v in leader0[:3])
    headings = [phi] * len(slots) if headings is None else [float(h) for h in headings]
    if len(headings) != len(slots) or not all(math.isfinite(h) for h in headings):
        raise ValueError(f"place_followers: headings must be one finite angle per slot ({len(slots)}), got {headings}")
    pts = slot_points(x, y, phi, [[sl.rho_d, sl.phibar, sl.kappa, sl.omega_s] for sl in slots], 0.0)
    out = []
    for (sx, sy), (ox, oy), hd in zip(pts, offsets, headings):
        px, py = float(sx) + ox - a * math.cos(hd), float(sy) + oy - a * math.sin(hd)
        if decimals is not None:
            px, py = round(px, decimals), round(py, decimals)
        out.append((px, py, hd, 0.0, 0.0, 0.0))
    return tuple(out)


def perturb_start(scenario: Scenario, seed: int, radius: float, heading: float = 0.2) -> Scenario:
    """The scenario with every follower's start moved uniformly within a disk of ``radius`` (m) and its
    heading by up to +-``heading`` (rad), drawn from ``seed``: seeds give different, paired episodes of any
    scenario (registered, from a file or built in Python). ``radius`` = 0 returns the scenario unchanged."""
    if isinstance(radius, bool) or not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius >= 0):
        raise ValueError(f"perturb_start: radius must be a finite number >= 0 (m), got {radius!r}")
    if radius == 0:
        return scenario
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xA11F]))
    fol = []
    for f in scenario.followers0:
        r, ang = radius * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
        fol.append((f[0] + r * math.cos(ang), f[1] + r * math.sin(ang), f[2] + rng.uniform(-heading, heading), *f[3:]))
    return scenario.with_options(followers0=tuple(fol))


def _follower_at(leader, slot: Slot, offset, heading, a=0.5):
    """A follower at rest whose control point C_i sits ``offset`` (m, earth frame) off its slot."""
    return place_followers(leader, (slot,), (offset,), (heading,), a, decimals=4)[0]


def _rest(x, y, phi):
    return (float(x), float(y), float(phi), 0.0, 0.0, 0.0)


F1_SLOTS = (Slot(2.0, PI / 2), Slot(2.0, -PI / 2))
F2_SLOTS5 = (Slot(3.0, PI / 2), Slot(2.0, 3 * PI / 4), Slot(3.0, -PI / 2), Slot(2.0, -3 * PI / 4), Slot(2.0, PI))
F2_SLOTS = F2_SLOTS5[:4]


def _f1(path, name, description, figure, **kw):
    x0, y0, p0 = _start(path)
    leader = _rest(x0 - 1.4, y0 - 1.4, p0)  # about 2 m off the path start
    followers = (
        _follower_at(leader, F1_SLOTS[0], (-2.1, 2.1), p0),  # about 3 m off its slot
        _follower_at(leader, F1_SLOTS[1], (2.8, -2.8), p0),  # about 4 m off its slot
    )
    return Scenario(name, description, path, F1_SLOTS, leader, followers, figure=figure, **kw)


def _build_registry() -> dict:
    reg = {}

    def add(s: Scenario):
        reg[s.name] = s

    tc, fc = three_corner(), four_corner()
    add(
        _f1(
            tc,
            "F1",
            "triangle (2 followers) on the three-corner path; leader 2 m, followers 3 m and 4 m off",
            "Figs. 4-7",
        )
    )
    # Formation 2: pentagon, leader + 4 followers (the text); Table II lists a fifth pair.
    lead = _rest(10.0, -18.0, PI / 2)
    add(
        Scenario(
            "F2-1",
            "pentagon (4 followers), three-corner path, every vehicle starts on y = -18 m",
            tc,
            F2_SLOTS,
            lead,
            tuple(_rest(x, -18.0, PI / 2) for x in (4.0, 7.0, 13.0, 16.0)),
            figure="Fig. 8",
        )
    )
    lead = _rest(24.0, -22.0, PI / 2)
    add(
        Scenario(
            "F2-2",
            "pentagon (4 followers), three-corner path, starts far (about 20 m) from the path",
            tc,
            F2_SLOTS,
            lead,
            (_rest(20.0, -26.0, 0.0), _rest(27.0, -27.0, PI / 4), _rest(29.0, -20.0, PI), _rest(22.0, -17.0, -PI / 2)),
            figure="Fig. 9",
        )
    )
    lead = _rest(9.0, -3.0, PI / 2)
    add(
        Scenario(
            "F2-3",
            "pentagon (4 followers), four-corner path, scattered starts",
            fc,
            F2_SLOTS,
            lead,
            (_rest(2.0, 4.0, 0.0), _rest(15.0, 6.0, PI), _rest(16.0, -6.0, PI / 2), _rest(4.0, -8.0, -PI / 4)),
            figure="Fig. 10",
        )
    )
    lead = _rest(10.0, -18.0, PI / 2)
    add(
        Scenario(
            "F2-five",
            "Table II's five-follower reading of Formation 2 (fifth slot 2 m, pi), three-corner path",
            tc,
            F2_SLOTS5,
            lead,
            tuple(_rest(x, -18.0, PI / 2) for x in (2.0, 5.0, 8.0, 13.0, 16.0)),
            figure="Fig. 8 (Table II)",
        )
    )
    # Formation 3: time-varying slots phi_d = phibar - theta_r (earth-fixed offsets), four-corner path.
    x0, y0, p0 = _start(fc)
    for name, bars, fig in (("F3-1", (0.0, PI), "Fig. 11"), ("F3-2", (PI / 2, 3 * PI / 2), "Fig. 12")):
        slots = tuple(Slot(4.0, b, kappa=1.0) for b in bars)
        lead = _rest(x0 - 1.5, y0 - 1.5, p0)
        fol = (_follower_at(lead, slots[0], (1.5, -2.0), p0), _follower_at(lead, slots[1], (-2.0, 2.0), p0))
        add(
            Scenario(
                name,
                f"time-varying triangle, phi_d = {bars[0] / PI:g}pi - theta_r and {bars[1] / PI:g}pi - theta_r, "
                "four-corner path",
                fc,
                slots,
                lead,
                fol,
                figure=fig,
            )
        )
    # Formation 4: pentagon around the leader; Formation 5: crescent ahead of it.
    lead = _rest(x0 - 1.5, y0 - 1.5, p0)
    s4 = tuple(Slot(3.0, 2 * PI * k / 5) for k in range(1, 6))
    offs = ((1.0, 1.5), (-1.5, 1.0), (-1.0, -1.5), (1.5, -1.0), (2.0, 0.5))
    add(
        Scenario(
            "F4",
            "pentagon of 5 followers around the leader, four-corner path",
            fc,
            s4,
            lead,
            tuple(_follower_at(lead, s, o, p0) for s, o in zip(s4, offs)),
            figure="Fig. 13",
        )
    )
    x1, y1, p1 = _start(tc)
    lead = _rest(x1 - 1.4, y1 - 1.4, p1)
    s5 = tuple(Slot(3.0, a) for a in (5 * PI / 3, 11 * PI / 6, 13 * PI / 6, 7 * PI / 3, 2 * PI))
    offs5 = ((-1.5, -1.0), (-1.0, -1.5), (-2.0, 0.5), (-1.0, 1.5), (-2.5, 0.0))
    add(
        Scenario(
            "F5",
            "crescent of 5 followers ahead of the leader, three-corner path",
            tc,
            s5,
            lead,
            tuple(_follower_at(lead, s, o, p1) for s, o in zip(s5, offs5)),
            figure="Fig. 14",
        )
    )
    add(
        _f1(
            tc,
            "disturbance",
            "F1 with F_d = 2500 (1, 1, 1) on every vehicle for 20 <= t < 25 s",
            "Fig. 15",
            disturbances=(Disturbance(20.0, 25.0, (2500.0, 2500.0, 2500.0)),),
        )
    )
    add(
        _f1(
            tc,
            "uncertainty",
            "F1 with plant m11, m22, m33 times 16 for 15 <= t < 30 s (controllers nominal)",
            "Fig. 16",
            param_changes=(ParamChange(15.0, 30.0, (("m11", 16.0), ("m22", 16.0), ("m33", 16.0))),),
        )
    )
    add(_f1(circle(), "circle", "F1 triangle on a 10 m circle", "Fig. 17"))
    add(_f1(sine(), "sine", "F1 triangle on the circle modulated by a sinusoid, R = 10 + 0.5 sin(1.2 t)", "Fig. 18"))
    add(_f1(tc, "current", "F1 in a steady 0.3 m/s current along +x (not in the paper)", "", current=(0.3, 0.0)))
    return reg


SCENARIOS = _build_registry()
PAPER_SCENARIOS = tuple(n for n in SCENARIOS if n != "current")


def get_scenario(name: str, **options) -> Scenario:
    """A registered scenario by name, optionally with fields replaced (``limits="realistic"``)."""
    if name not in SCENARIOS:
        raise ValueError(f"scenario must be one of {sorted(SCENARIOS)}, got {name!r}")
    s = SCENARIOS[name]
    return s.with_options(**options) if options else s


__all__ = [
    "Slot",
    "Disturbance",
    "ParamChange",
    "Scenario",
    "SCENARIOS",
    "PAPER_SCENARIOS",
    "get_scenario",
    "place_followers",
    "perturb_start",
    "COEFF_NAMES",
    "RadialPath",
]
