"""Options of every auvform environment, validated once: :class:`EnvConfig`."""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields, replace

import numpy as np

from . import validate as V
from .params import LIMITS
from .perceive import LAYOUTS, MAX_NEIGHBOURS, ObsLayout
from .random_family import RandomSpec
from .safety import SAFETY_FILTERS, CBFParams
from .scenarios import SCENARIOS, Scenario
from .sensing import MODES, SensingSpec

ACTION_MODES = ("velocity", "force")
ON_COLLISION = ("terminate", "continue")


def resolve_scenario_option(spec):
    """A registered name or ``"random"`` as is; a Scenario as is; a ``.toml`` path loaded (scenario files)."""
    if isinstance(spec, os.PathLike) or (isinstance(spec, str) and spec.endswith(".toml")):
        from .scenario_io import load_scenario

        return load_scenario(spec)
    return spec


def _known(options: dict, cls, what: str) -> dict:
    """``options`` if every key is a field of ``cls``, else a ValueError naming the unknown key."""
    allowed = [f.name for f in fields(cls)]
    for key in options:
        if key not in allowed:
            raise ValueError(f"unknown {what} {key!r}; allowed: {allowed}")
    return options


@dataclass(frozen=True)
class EnvConfig:
    """Options of every auvform environment (unknown options raise ``ValueError``).

    scenario: a registered name (``auvform scenarios``), ``"random"``, a Scenario object or a ``.toml``
        scenario file (loaded once, here).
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
    on_collision: ``"terminate"`` (default: a collision ends the episode) or ``"continue"`` (it is only
        costed, ``info["cost"]``, so constrained-RL methods can learn from it).
    near_miss_radius, near_miss_cost: the cost's near-miss ramp (:mod:`auvform_env.outcome`): from
        near_miss_cost at safety_radius down to 0 at near_miss_radius (m); near_miss_cost=0, or a
        near_miss_radius not above safety_radius, disables it.
    duration: episode length (s); None keeps the scenario's.
    random: the RandomSpec of the random family. rmap: the leader's Eq. 10 map.
    leader_recovery: stop-and-turn heading recovery of the leader when |e3| nears pi/2 (on by
        default: without it a leader pushed past pi/2 tracks the path backwards).
    obs_layout: 2 (default: the layout 1 entries, the age and validity of the leader information and the
        neighbour block, :mod:`auvform_env.perceive`) or 1 (the 15 floats of release 0.1, which policies
        trained on it expect; under sensing its entries come from the sensed leader estimate too).
    n_neighbours: K, the neighbour slots of layout 2 (0-64; default 3). Layout 1 has none.
    sensing: ``"ideal"`` (default, the paper's exact values), ``"scanner"``, ``"acoustic"``,
        ``"scanner+acoustic"``, a dict ``{"mode": ..., "scanner": {...}, "acoustic": {...}}`` or a
        :class:`~auvform_env.sensing.SensingSpec` (:mod:`auvform_env.sensing`); stored as a SensingSpec.
        Its scanner's ``n_neighbours`` is set to this config's.
    safety_filter: ``"none"`` (default) or ``"cbf"``: every follower's velocity command passes through the
        control-barrier-function filter of :mod:`auvform_env.safety` (velocity mode; either layout and any
        n_neighbours, 0 included: the filter perceives every other vehicle itself, whatever the observation holds).
    cbf: the filter's :class:`~auvform_env.safety.CBFParams` (or a dict of its fields).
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
    on_collision: str = "terminate"
    near_miss_radius: float = 1.0
    near_miss_cost: float = 0.1
    duration: float | None = None
    random: RandomSpec = field(default_factory=RandomSpec)
    rmap: str = "robust"
    single: bool = False  # one follower's view: one slot per episode, the other followers absent
    leader_recovery: bool = True  # the leader's heading recovery (control.leader_recovery_law)
    obs_layout: int = 2
    n_neighbours: int = 3
    sensing: object = "ideal"
    safety_filter: str = "none"
    cbf: object = None

    _label_prefix = ""  # options are named as passed: "control_dt must be ...", not "EnvConfig.control_dt"

    def __post_init__(self):
        try:
            object.__setattr__(self, "scenario", resolve_scenario_option(self.scenario))
        except OSError as exc:
            raise ValueError(f"scenario: cannot read the scenario file {self.scenario!r}: {exc}") from None
        if isinstance(self.scenario, str) and self.scenario != "random" and self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be 'random', a .toml scenario file or one of {sorted(SCENARIOS)}, "
                             f"got {self.scenario!r}")
        if not isinstance(self.scenario, (str, Scenario)):
            raise ValueError(f"scenario must be a name or a Scenario, got {type(self.scenario).__name__}")
        V.choice(self, "action_mode", ACTION_MODES, what=list(ACTION_MODES))
        V.number(self, "control_dt", lo=1e-4, hi=1.0, unit="s")
        V.number(self, "substeps", lo=1, hi=1000, integer=True)
        V.choice(self, "limits", LIMITS, allow_none=True)
        from .control import RMAPS

        V.choice(self, "rmap", RMAPS)
        V.number(self, "c_phi", lo=0.0, hi=1e6)
        V.number(self, "c_u", lo=0.0, hi=1e6)
        V.number(self, "lost_bound", lo=0.0, hi=1e6, unit="m")
        V.number(self, "safety_radius", lo=0.0, hi=1e3, unit="m")
        V.choice(self, "on_collision", ON_COLLISION, what=list(ON_COLLISION))
        V.number(self, "near_miss_radius", lo=0.0, hi=1e3, unit="m")
        V.number(self, "near_miss_cost", lo=0.0, hi=1.0)
        V.vector(self, "action_scale", 3, lo=0.0, lo_open=True, hi=1e6, allow_none=True)
        V.number(self, "duration", lo=0.0, lo_open=True, hi=1e6, unit="s", allow_none=True)
        V.flag(self, "leader_recovery")
        V.flag(self, "single")
        V.number(self, "obs_layout", lo=min(LAYOUTS), hi=max(LAYOUTS), integer=True)
        V.number(self, "n_neighbours", lo=0, hi=MAX_NEIGHBOURS, integer=True)
        try:
            spec = SensingSpec.from_options(self.sensing)
        except ValueError as exc:
            raise ValueError(f"sensing: {exc} (sensing is one of {list(MODES)}, a dict or a SensingSpec)") from None
        if spec.scanner.n_neighbours != self.n_neighbours:
            spec = replace(spec, scanner=replace(spec.scanner, n_neighbours=int(self.n_neighbours)))
        object.__setattr__(self, "sensing", spec)
        V.choice(self, "safety_filter", SAFETY_FILTERS, what=list(SAFETY_FILTERS))
        try:
            object.__setattr__(self, "cbf", CBFParams.from_options(self.cbf))
        except ValueError as exc:
            raise ValueError(f"cbf: {exc}") from None
        if self.safety_filter == "cbf" and self.action_mode != "velocity":
            raise ValueError("safety_filter='cbf' filters velocity commands: it needs action_mode='velocity', "
                             f"got {self.action_mode!r}")  # fmt: skip
        if isinstance(self.random, dict):
            object.__setattr__(self, "random", RandomSpec(**_known(self.random, RandomSpec, "random option")))
        if not isinstance(self.random, RandomSpec):
            raise ValueError(f"random must be a RandomSpec or a dict of its fields, got {type(self.random).__name__}")

    @classmethod
    def from_options(cls, **options) -> EnvConfig:
        allowed = [f.name for f in fields(cls)]
        for key in options:
            if key not in allowed:
                raise ValueError(f"unknown option {key!r}; allowed options: {allowed}")
        return cls(**options)

    @property
    def n_followers(self) -> int:
        if self.single:
            return 1
        if self.scenario == "random":
            return self.random.n_followers
        s = self.scenario if isinstance(self.scenario, Scenario) else SCENARIOS[self.scenario]
        return s.n_followers

    @property
    def layout(self) -> ObsLayout:
        """The observation layout of this config (version and neighbour slots)."""
        return ObsLayout(self.obs_layout, self.n_neighbours)

    def scale(self) -> np.ndarray:
        if self.action_scale is not None:
            return np.asarray(self.action_scale, dtype=float)
        lim = LIMITS["realistic"]
        return np.asarray(lim.speed_max if self.action_mode == "velocity" else lim.force_max, dtype=float)


