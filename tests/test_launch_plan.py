"""The leader's launch plan in the CBF filter under the scanner and acoustic modes (auvform_env/launch.py;
auvform_env/safety.py, "Launch plan")."""

from __future__ import annotations

import numpy as np
import pytest

from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.launch import launch_plan, nominal_mission
from auvform_env.safety import BACKUP_DT, CBFParams, _backup
from auvform_env.scenarios import get_scenario


def _leader_earth(y):
    c, s = np.cos(y[:, 2]), np.sin(y[:, 2])
    return np.stack([y[:, 0], y[:, 1], c * y[:, 3] - s * y[:, 4], s * y[:, 3] + c * y[:, 4]], axis=1)


def _plan_against_truth(scenario, limits, steps):
    b = FormationBatch(EnvConfig(scenario=scenario, limits=limits, safety_filter="cbf", sensing="scanner",
                                 on_collision="continue", lost_bound=1e3), 1)  # fmt: skip
    b.reset(seed=0)
    miss = []  # position (m), velocity (m/s)
    for k in range(steps):
        e = b._plan[0, k, :4] - _leader_earth(b.y)[0]
        miss.append((np.hypot(e[0], e[1]), np.hypot(e[2], e[3])))
        b.step(np.zeros((1, b.n, 3)))
    return b, np.array(miss)


@pytest.mark.parametrize("scenario,limits", [("F3-2", "none"), ("sine", "realistic"), ("F2-3", "realistic")])
def test_the_plan_is_the_leaders_trajectory_when_nothing_disturbs_it(scenario, limits):
    """The followers' launch plan (the leader alone under its autopilot from its launch state, nominal plant) is the
    leader's true trajectory, position and velocity, to rounding, over the window and the backup's horizon after it;
    its acceleration column is the velocity's forward difference over a period."""
    b, miss = _plan_against_truth(scenario, limits, 300)
    assert b._plan_use == 150 and b._plan.shape == (1, 150 + 150, 6)  # scanner: the window and the horizon
    assert miss.max() < 1e-9, miss.max()
    p = b._plan[0]
    assert np.allclose(p[:-1, 4:6], (p[1:, 2:4] - p[:-1, 2:4]) / 0.02, rtol=0, atol=1e-9)


def test_the_plan_knows_no_current_and_drifts_less_than_the_margin_within_its_window():
    """What the followers cannot know in advance is left out (nominal_mission): under a current the plan drifts
    from the leader, here 0.16 m within 3.6 s, less than the filter's margin (0.3 m)."""
    s = get_scenario("current")
    assert s.current != (0.0, 0.0) and nominal_mission(s).current == (0.0, 0.0)
    _, miss = _plan_against_truth("current", "realistic", 180)
    assert 0.05 < miss[:, 0].max() < CBFParams().margin_m, miss[:, 0].max()
    assert miss[:, 1].max() > 0.29


def test_launch_plan_is_batched_like_one_env_at_a_time():
    """Envs of one batch get the plan of their own scenario: F1 and F3-2 together equal each alone."""
    s1, s2 = get_scenario("F1"), get_scenario("F3-1")
    both = launch_plan([s1, s2], 40, 0.02, 2, "robust", True)
    assert np.array_equal(both[0], launch_plan([s1], 40, 0.02, 2, "robust", True)[0])
    assert np.array_equal(both[1], launch_plan([s2], 40, 0.02, 2, "robust", True)[0])


def test_under_ideal_sensing_there_is_no_plan_and_the_option_changes_nothing():
    """Ideal sensing perceives the leader exactly: no plan is computed, and launch_plan_s changes no bit."""
    ys = []
    for plan_s in (0.0, 3.0):
        b = FormationBatch(EnvConfig(scenario="F3-2", limits="none", safety_filter="cbf",
                                     cbf={"launch_plan_s": plan_s}), 2)  # fmt: skip
        assert not b._plan_on
        b.reset(seed=4)
        rng = np.random.default_rng(0)
        for _ in range(60):
            b.step(rng.uniform(-1, 1, (2, 2, 3)))
        ys.append(b.y.copy())
    assert np.array_equal(ys[0], ys[1])


@pytest.mark.parametrize("sensing", ["scanner", "acoustic"])
def test_the_launch_plan_keeps_follower_1_off_the_leaders_start_transient(sensing, filtered_law):
    """F3-2@none seed 4: the leader reaches 10 m/s within 0.08 s across follower 1's start. Under the scanner its
    second scan comes at 0.2 s, under acoustic sensing its first message at about 1 s: without the plan the
    follower is hit at 0.18 s; with it the filter sees the leader from the start and it passes 0.51 m away."""
    hit, _, _ = filtered_law("F3-2@none", 4, sensing, {"launch_plan_s": 0.0}, 1.0)
    assert hit
    hit, closest, _ = filtered_law("F3-2@none", 4, sensing, {"launch_plan_s": 3.0}, 1.0)
    assert not hit and closest > 0.45, closest


def test_the_backup_predicts_a_planned_row_by_its_plan():
    """A vehicle 2 m ahead closing at 5 m/s: by its velocity it hits a follower at rest within 0.4 s and the backup
    reverses; if its plan says it turns away (passing 1.5 m to port), the nominal command is kept."""
    b = FormationBatch(EnvConfig(scenario="F1", limits="none", safety_filter="cbf"), 1)
    b.reset(seed=0)
    rec = b.safety
    nbr = np.zeros((2, 6))
    nbr[0, :4] = (2.0, 0.0, -5.0, 0.0)
    box = (-1.0, 1.0, -1.0, 1.0)
    x0, x1, rc, d = _backup(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, nbr, 1, *box, rec, 1.0, np.empty((0, 2)), -1, rec.r_safe)
    assert (x0, x1) != (0.0, 0.0) and d > rec.r_safe  # by its velocity: the follower goes
    n = int(0.6 / BACKUP_DT + 0.5)
    tt = BACKUP_DT * np.arange(1, n + 1)
    fut = np.stack([2.0 - 2.5 * tt, 1.5 * np.minimum(tt / 0.3, 1.0)], axis=1)  # turning off to port
    x0, x1, rc, d = _backup(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, nbr, 1, *box, rec, 1.0, fut, 0, rec.dist)
    assert (x0, x1, rc) == (0.0, 0.0, 0.0) and d > rec.dist


@pytest.mark.parametrize("value", [-1.0, float("nan"), 61.0])
def test_bad_launch_plan_s_names_the_field(value):
    with pytest.raises(ValueError, match="launch_plan_s"):
        EnvConfig(cbf={"launch_plan_s": value})
