"""auvform_env: the world of the leader-follower AUV formation (Khalaji & Zahedifar).

Vehicles (Eqs. 1-2, Table I), reference paths (Sections 4.1, 6), formation geometry
(Eqs. 18-26), the leader's autopilot (Eqs. 3-10, 16), scenarios (Section 6) and, on top,
the PettingZoo / Gymnasium environments. Importing it registers ``AUVFormation-v0``.
"""

from .params import LIMITS, Gains, Limits, VehicleParams, get_limits
from .references import (
    PATHS,
    LinePath,
    LissajousPath,
    Path,
    RadialPath,
    WaypointPath,
    ellipse,
    fit_path,
    get_path,
    register_path,
)
from .scenario_io import load_scenario, save_scenario, to_toml
from .scenarios import (
    PAPER_SCENARIOS,
    SCENARIOS,
    Disturbance,
    ParamChange,
    Scenario,
    Slot,
    get_scenario,
    perturb_start,
    place_followers,
)
from .trajectory import Trajectory

__version__ = "0.1.0"


def _register():
    # Gymnasium 1.x has no plugin entry points: register at import time.
    import gymnasium

    if "AUVFormation-v0" not in gymnasium.registry:
        gymnasium.register(
            id="AUVFormation-v0",
            entry_point="auvform_env.gym_env:AUVFormationEnv",
            vector_entry_point="auvform_env.gym_env:AUVFormationVectorEnv",
            max_episode_steps=3000,  # 60 s at the default control_dt = 0.02 s (longest paper scenario)
        )


_register()

# Import the submodule now: importing it later would rebind ``auvform_env.parallel_env`` (this
# package attribute) from the function below to the submodule, breaking every later call.
from . import parallel_env as _parallel_env_module  # noqa: E402, F401


def parallel_env(scenario="F1", render_mode=None, **options):
    """PettingZoo ParallelEnv (followers are the agents); see :mod:`auvform_env.parallel_env`."""
    from .parallel_env import parallel_env as _pe

    return _pe(scenario, render_mode=render_mode, **options)


def env(scenario="F1", render_mode=None, **options):
    """PettingZoo AEC env (``parallel_to_aec`` of :func:`parallel_env`)."""
    from .parallel_env import env as _env

    return _env(scenario, render_mode=render_mode, **options)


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
    "LissajousPath",
    "WaypointPath",
    "ellipse",
    "fit_path",
    "register_path",
    "get_path",
    "load_scenario",
    "save_scenario",
    "to_toml",
    "place_followers",
    "perturb_start",
    "PAPER_SCENARIOS",
    "SCENARIOS",
    "Disturbance",
    "ParamChange",
    "Scenario",
    "Slot",
    "get_scenario",
    "Trajectory",
]
