"""auvform_env.metrics: known answers on synthetic trajectories, NaN safety, determinism."""

from __future__ import annotations

import copy
import json
import math
import warnings

import numpy as np
import pytest

from auvform_env.metrics import settling_time, trajectory_metrics
from auvform_env.trajectory import Trajectory

VEHICLE_KEYS = {
    "settling_time_s",
    "steady_rms_m",
    "peak_force",
    "rms_force",
    "control_effort",
    "min_separation_m",
    "diverged",
    "diverged_time_s",
}
SUMMARY_KEYS = {"max_settling_time_s", "max_steady_rms_m", "min_separation_m", "diverged"}


def synthetic(diverge_at=None, flag=True):
    """Leader + 2 followers over t = 0..10 s (dt 0.1 s) with hand-computable metrics.

    leader: position error 1 m until t = 1.9 s, then 0.03 m  -> settles at 1.9 + 0.1 (1 - 0.05)/(1 - 0.03) s, RMS 0.03
    follower_0: e_y alternating +-0.02 m throughout          -> settles at 0, steady RMS 0.02
    follower_1: 0.1 m throughout                             -> never settles, steady RMS 0.1
    positions: leader (t, 0), f0 (t, 2), f1 (t, -3) except (t, -0.5) at t = 5 s  -> min separations 0.5 / 2 / 0.5
    forces: leader constant (100, -200, 3); followers zero.
    """
    t = np.round(np.arange(101) * 0.1, 10)
    T = t.size
    errors = np.zeros((T, 3, 3))
    errors[:, 0, 0] = np.where(t < 1.95, 1.0, 0.03)
    errors[:, 1, 1] = 0.02 * np.where(np.arange(T) % 2 == 0, 1.0, -1.0)
    errors[:, 2, 0] = 0.1
    poses = np.zeros((T, 3, 3))
    poses[:, :, 0] = t[:, None]
    poses[:, 1, 1] = 2.0
    poses[:, 2, 1] = -3.0
    poses[50, 2, 1] = -0.5
    forces = np.zeros((T, 3, 3))
    forces[:, 0] = (100.0, -200.0, 3.0)
    div_time = None
    if diverge_at is not None:
        k = int(np.searchsorted(t, diverge_at))
        for arr in (errors, poses, forces):
            arr[k:] = np.nan
        div_time = float(t[k]) if flag else None
    return Trajectory(
        scenario="synthetic",
        controller="test",
        t=t,
        poses=poses,
        velocities=np.zeros((T, 3, 3)),
        commands=np.zeros((T, 3, 3)),
        forces=forces,
        errors=errors,
        lyapunov=np.zeros((T, 3)),
        ref=np.zeros((T, 7)),
        slots=np.array([[2.0, np.pi / 2, 0.0, 0.0], [3.0, -np.pi / 2, 0.0, 0.0]]),
        diverged_time=div_time,
    )


def test_keys_and_json():
    m = trajectory_metrics(synthetic())
    assert set(m) == {"leader", "follower_0", "follower_1", "summary"}
    for v in ("leader", "follower_0", "follower_1"):
        assert VEHICLE_KEYS <= set(m[v])
        assert len(m[v]["peak_force"]) == 3 and len(m[v]["rms_force"]) == 3
    assert SUMMARY_KEYS <= set(m["summary"])
    back = json.loads(json.dumps(m, allow_nan=False))
    assert back == m


def test_known_answers():
    m = trajectory_metrics(synthetic())
    L, F0, F1, S = m["leader"], m["follower_0"], m["follower_1"], m["summary"]
    assert L["settling_time_s"] == pytest.approx(1.9 + 0.1 * 0.95 / 0.97)  # linear interpolation of the crossing
    assert F0["settling_time_s"] == 0.0
    assert F1["settling_time_s"] is None
    assert L["steady_rms_m"] == pytest.approx(0.03)
    assert F0["steady_rms_m"] == pytest.approx(0.02)
    assert F1["steady_rms_m"] == pytest.approx(0.1)
    assert L["min_separation_m"] == pytest.approx(0.5)
    assert F0["min_separation_m"] == pytest.approx(2.0)
    assert F1["min_separation_m"] == pytest.approx(0.5)
    assert L["peak_force"] == pytest.approx([100.0, 200.0, 3.0])
    assert L["rms_force"] == pytest.approx([100.0, 200.0, 3.0])
    assert L["control_effort"] == pytest.approx((100.0**2 + 200.0**2 + 9.0) * 10.0)
    assert F0["peak_force"] == [0.0, 0.0, 0.0] and F0["control_effort"] == 0.0
    assert not any(m[v]["diverged"] for v in ("leader", "follower_0", "follower_1"))
    assert S["max_settling_time_s"] is None  # follower_1 never settles
    assert S["max_steady_rms_m"] == pytest.approx(0.1)
    assert S["min_separation_m"] == pytest.approx(0.5)
    assert S["diverged"] is False and S["diverged_time_s"] is None
    assert S["leader_peak_force"] == pytest.approx([100.0, 200.0, 3.0])
    assert S["max_follower_peak_force"] == [0.0, 0.0, 0.0]


def test_settling_time_interpolates_and_tolerance():
    t = np.linspace(0.0, 2.0, 21)
    err = np.maximum(0.0, 1.0 - t)  # crosses 0.05 at t = 0.95
    assert settling_time(t, err, 0.05) == pytest.approx(0.95)
    assert settling_time(t, err, 0.25) == pytest.approx(0.75)
    m_loose = trajectory_metrics(synthetic(), settle_tol=0.2)
    assert m_loose["follower_1"]["settling_time_s"] == 0.0
    assert m_loose["summary"]["max_settling_time_s"] == pytest.approx(1.9 + 0.1 * 0.8 / 0.97)
    with pytest.raises(ValueError, match="settle_tol"):
        trajectory_metrics(synthetic(), settle_tol=0.0)


@pytest.mark.parametrize("flag", [True, False])
def test_divergence_is_nan_safe(flag):
    traj = synthetic(diverge_at=8.0, flag=flag)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "mean of empty slice" and the like
        m = trajectory_metrics(traj)
    json.dumps(m, allow_nan=False)  # no NaN / inf leaks into the report
    for v in ("leader", "follower_0", "follower_1"):
        assert m[v]["diverged"] is True
        assert m[v]["diverged_time_s"] == pytest.approx(8.0)
        assert m[v]["settling_time_s"] is None  # the tail is NaN: never "stays below"
    # metrics over the finite part are still the synthetic values
    assert m["leader"]["peak_force"] == pytest.approx([100.0, 200.0, 3.0])
    # NaN from t = 8 s: the finite samples span 0..7.9 s
    assert m["leader"]["control_effort"] == pytest.approx((100.0**2 + 200.0**2 + 9.0) * 7.9)
    assert m["leader"]["steady_rms_m"] == pytest.approx(0.03)
    assert m["summary"]["diverged"] is True
    assert m["summary"]["diverged_time_s"] == pytest.approx(8.0)
    assert m["summary"]["max_settling_time_s"] is None
    assert m["summary"]["min_separation_m"] == pytest.approx(0.5)


def test_all_nan_window_gives_none():
    traj = synthetic(diverge_at=0.0)
    m = trajectory_metrics(traj)
    json.dumps(m, allow_nan=False)
    assert m["leader"]["steady_rms_m"] is None
    assert m["leader"]["peak_force"] is None
    assert m["leader"]["min_separation_m"] is None
    assert m["summary"]["min_separation_m"] is None
    assert m["summary"]["diverged"] is True


def test_deterministic_on_same_input():
    traj = synthetic()
    a = trajectory_metrics(traj)
    b = trajectory_metrics(copy.deepcopy(traj))
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_real_run_deterministic_and_settles():
    from baselines.closed_loop import simulate

    a = trajectory_metrics(simulate("F1", duration=3.0))
    b = trajectory_metrics(simulate("F1", duration=3.0))
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    s = a["summary"]
    assert s["diverged"] is False
    assert s["max_settling_time_s"] is not None and s["max_settling_time_s"] < 2.0
    assert s["max_steady_rms_m"] < 0.05
    assert math.isfinite(s["min_separation_m"]) and s["min_separation_m"] > 0.5
