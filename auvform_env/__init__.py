"""auvform_env: the world of the leader-follower AUV formation (Khalaji & Zahedifar).

Vehicles (Eqs. 1-2, Table I), reference paths (Sections 4.1, 6), formation geometry
(Eqs. 18-26), the leader's autopilot (Eqs. 3-10, 16), scenarios (Section 6) and, on top,
the PettingZoo / Gymnasium environments. Importing it registers ``AUVFormation-v0``.
"""

from .params import LIMITS, Gains, Limits, VehicleParams, get_limits
from .references import PATHS, LinePath, Path, RadialPath, get_path
from .scenarios import PAPER_SCENARIOS, SCENARIOS, Disturbance, ParamChange, Scenario, Slot, get_scenario
from .trajectory import Trajectory

__version__ = "0.1.0"

__all__ = [
    "LIMITS",
    "Gains",
    "Limits",
    "VehicleParams",
    "get_limits",
    "PATHS",
    "LinePath",
    "Path",
    "RadialPath",
    "get_path",
    "PAPER_SCENARIOS",
    "SCENARIOS",
    "Disturbance",
    "ParamChange",
    "Scenario",
    "Slot",
    "get_scenario",
    "Trajectory",
]
