"""The world leader's heading recovery (not in the paper; control.leader_recovery_law)."""

import numpy as np

import auvform_env
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from baselines.brains import LyapunovFollower
from baselines.closed_loop import simulate


def test_without_recovery_the_disturbed_leader_tracks_the_path_backwards():
    """Documented failure of Eqs. 9-10 under the realistic limits: the 2.5 kN m yaw disturbance
    (limit 0.5 kN m) pushes e3 past pi/2, after which tan(e3) ~ 0 and U1 ~ 0 at e3 = pi."""
    tr = simulate("disturbance", limits="realistic", leader_recovery=False)
    e3 = tr.errors[:, 0, 2]
    assert abs(abs(e3[-1]) - np.pi) < 1e-3
    assert tr.velocities[-1, 0, 0] < 0  # surging backwards
    assert tr.position_error()[-1, 0] < 1e-6  # position "converged", which is why it went unnoticed


def test_with_recovery_the_leader_faces_forward_again():
    tr = simulate("disturbance", limits="realistic", leader_recovery=True)
    e3 = tr.errors[:, 0, 2]
    assert np.abs(e3).max() > np.pi / 2  # it was pushed past the singular heading ...
    assert abs(e3[-1]) < 1e-3  # ... and recovered
    assert tr.velocities[-1, 0, 0] > 0.9
    assert tr.position_error()[-1].max() < 1e-6


def test_recovery_never_engages_in_the_paper_runs():
    """Section 6 without limits peaks at |e3| = 1.25 rad, below the 1.37 rad threshold: identical runs."""
    for name in ("F1", "disturbance", "F2-2"):
        a = simulate(name, leader_recovery=False, duration=30.0)
        b = simulate(name, leader_recovery=True, duration=30.0)
        np.testing.assert_array_equal(a.poses, b.poses)


def test_env_leader_recovers_by_default():
    cfg = EnvConfig(scenario="disturbance", limits="realistic", duration=45.0, lost_bound=1e3, safety_radius=0.0)
    b = FormationBatch(cfg, 1)
    obs = b.reset(seed=0)
    brain = LyapunovFollower("three-input", config=cfg)
    while True:
        obs, _, te, tr, _ = b.step(brain.act(obs.reshape(-1, b.layout.dim)).reshape(1, -1, 3))
        if te[0] or tr[0]:
            break
    assert b.y[0, 3] > 0.9  # leader surging forward at the end
    env = auvform_env.parallel_env("F1")
    assert env.config.leader_recovery is True
