"""Test configuration: property tests are derandomized under CI so a run is reproducible."""

import os

import numpy as np
import pytest
from hypothesis import settings

settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")


@pytest.fixture
def filtered_law():
    """run(cell, seed, sensing, cbf, duration, **env options): the three-input law under the CBF filter on the
    evaluation episode of ``cell`` (e.g. "F3-2@none"), start perturbed by 0.5 m, through the ParallelEnv; returns
    (collided, closest follower-leader distance, closest approach of any two vehicles) in metres."""

    def run(cell, seed, sensing, cbf, duration, **options):
        from agents.evaluate import episode_scenario, make_controller, resolve_spec
        from auvform_env.config import EnvConfig
        from auvform_env.parallel_env import parallel_env

        limits = cell.split("@")[1]
        scen = episode_scenario(resolve_spec(cell), seed, limits, 0.5)
        ctrl = make_controller("lyapunov-3in+cbf", EnvConfig(limits=limits, sensing=sensing))
        env = parallel_env(scen, limits=limits, safety_filter="cbf", sensing=sensing, n_neighbours=3, cbf=cbf,
                           duration=duration, **options)  # fmt: skip
        obs, _ = env.reset(seed=seed)
        ctrl.reset(seed)
        agents = list(env.possible_agents)
        hit, to_leader, closest = False, np.inf, np.inf
        while env.agents:
            act = np.asarray(ctrl.act(np.stack([obs[a] for a in agents])), dtype=np.float32)
            obs, _, _, _, info = env.step({a: act[i] for i, a in enumerate(agents)})
            y = env.batch.y[0]
            fol = y[6:].reshape(-1, 6)[:, :2]
            to_leader = min(to_leader, np.hypot(*(fol - y[:2]).T).min())
            closest = min(closest, *(info[a]["min_separation"] for a in agents))
            hit = hit or any(info[a]["collision"] for a in agents)
        return hit, to_leader, closest

    return run
