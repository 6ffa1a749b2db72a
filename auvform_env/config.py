"""Options of every auvform environment, validated once: :class:`EnvConfig`."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields

import numpy as np

from .params import get_limits
from .random_family import RandomSpec
from .scenarios import SCENARIOS, Scenario

ACTION_MODES = ("velocity", "force")


def resolve_scenario_option(spec):
    """A registered name or ``"random"`` as is; a Scenario as is; a ``.toml`` path loaded (scenario files)."""
    if isinstance(spec, os.PathLike) or (isinstance(spec, str) and spec.endswith(".toml")):
        from .scenario_io import load_scenario

        return load_scenario(spec)
    return spec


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
        object.__setattr__(self, "scenario", resolve_scenario_option(self.scenario))
        if isinstance(self.scenario, str) and self.scenario != "random" and self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be 'random', a .toml scenario file or one of {sorted(SCENARIOS)}, "
                             f"got {self.scenario!r}")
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


