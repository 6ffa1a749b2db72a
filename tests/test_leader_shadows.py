"""The leader by message predicted under its autopilot (auvform_env/launch.py, LeaderShadows; auvform_env/safety.py,
"Leader by message", msg_model)."""

from __future__ import annotations

import numpy as np
import pytest

from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig


def _acoustic(scenario, limits, n_envs=1, **cbf):
    b = FormationBatch(EnvConfig(scenario=scenario, limits=limits, safety_filter="cbf", sensing="acoustic",
                                 on_collision="continue", lost_bound=1e3, cbf=cbf or None), n_envs)  # fmt: skip
    b.reset(seed=0)
    return b


def _shadow_miss(b):
    """Largest distance (m) between a kept shadow and the true leader now, over the envs."""
    sh = b._shadows
    e = np.hypot(sh.y[..., 0] - b.y[:, None, 0], sh.y[..., 1] - b.y[:, None, 1])
    return e[np.isfinite(sh.sent)].max()


def test_each_shadow_is_the_leader_when_nothing_disturbs_it_and_every_message_read_has_one():
    """F2-3 (corners: the leader turns, where constant-twist reckoning misses by metres): every shadow, flown from
    its message's state under the autopilot on the nominal mission, is the leader itself to rounding at every age;
    after five broadcasts (0, 2, 4, 6, 8 s) the newest and every message a follower holds have a shadow."""
    b = _acoustic("F2-3", "none")
    sh = b._shadows
    assert sh.sent[0, 0] == 0.0 and np.all(np.isinf(sh.sent[0, 1:]))  # the reset's broadcast
    worst = 0.0
    for _ in range(410):
        b.step(np.zeros((1, b.n, 3)))
        worst = max(worst, _shadow_miss(b))
    assert worst < 1e-9, worst
    held = b.sensing.out.msg_sent_t[0]
    assert sh.count[0] == 5 and np.isclose(sh.sent[0], 8.0).any()
    assert all((sh.sent[0] == ts).any() for ts in np.concatenate([held, b.filter_memory.msg_t[0]]))


def test_under_a_current_a_shadow_misses_by_the_leaders_tracking_error_not_by_its_age():
    """The current is not in the nominal mission: a shadow drifts from the leader by the leader's own tracking
    error (its autopilot holds it on the path), bounded over 30 s (0.16 m), where the age grows to 6 s and more."""
    b = _acoustic("current", "realistic")
    worst = 0.0
    for _ in range(1500):
        b.step(np.zeros((1, b.n, 3)))
        worst = max(worst, _shadow_miss(b))
    assert 0.05 < worst < 0.3, worst


def test_a_reset_env_starts_its_shadows_over_and_the_others_keep_theirs():
    b = _acoustic("F1", "none", n_envs=2)
    for _ in range(120):
        b.step(np.zeros((2, b.n, 3)))
    keep = b._shadows.y[1].copy(), b._shadows.sent[1].copy()
    b.reset_envs(np.array([True, False]))
    sh = b._shadows
    assert sh.count[0] == 1 and sh.sent[0, 0] == 0.0 and np.all(np.isinf(sh.sent[0, 1:]))
    assert np.array_equal(sh.y[0, 0], b.y[0, :6])
    assert np.array_equal(sh.y[1], keep[0]) and np.array_equal(sh.sent[1], keep[1])


def test_shadows_exist_only_for_the_leader_by_message_under_the_autopilot_model():
    assert _acoustic("F1", "none")._shadows is not None
    assert _acoustic("F1", "none", msg_model="twist")._shadows is None
    for sensing in ("ideal", "scanner", "scanner+acoustic"):
        b = FormationBatch(EnvConfig(scenario="F1", safety_filter="cbf", sensing=sensing), 1)
        assert b._shadows is None
    assert FormationBatch(EnvConfig(scenario="F1", sensing="acoustic"), 1)._shadows is None  # no filter


def test_the_autopilot_prediction_keeps_the_followers_off_the_turning_leader(filtered_law):
    """F2-3@none seed 0 under acoustic sensing: with the message's constant twist the filtered law is hit at 8.3 s,
    after the leader's corner; flown on under its autopilot the leader's row is where the leader is, and the
    closest approach is 0.80 m."""
    opts = {"on_collision": "continue"}
    hit, _, _ = filtered_law("F2-3@none", 0, "acoustic", {"msg_model": "twist"}, 10.0, **opts)
    assert hit
    hit, _, closest = filtered_law("F2-3@none", 0, "acoustic", {"msg_model": "autopilot"}, 10.0, **opts)
    assert not hit and closest > 0.6, closest


@pytest.mark.parametrize("value", ["kinematic", "", None])
def test_bad_msg_model_names_the_field_and_the_choices(value):
    with pytest.raises(ValueError, match="msg_model.*autopilot.*twist"):
        EnvConfig(cbf={"msg_model": value})


def test_a_new_message_reveals_the_distance_between_the_two_shadows():
    """Under the autopilot model a new message (sent at 6 s) is compared with the last one (4 s) by their shadows,
    both flown to the present: 1 m apart over T = 2 s reveals a = 2 e / T^2 = 0.5 m/s^2; when the last one's
    shadow is no longer kept nothing is set (the caller reckons the twist instead)."""
    from auvform_env.safety import _reveal_shadow

    sh_y = np.zeros((1, 4, 6))
    sh_y[0, 1, :2] = (3.0, 4.0)
    sh_y[0, 2, :2] = (3.6, 4.8)
    sh_sent = np.array([[0.0, 4.0, 6.0, -np.inf]])
    s_msg_t, s_msg_a = np.full((1, 1), 4.0), np.zeros((1, 1))
    assert _reveal_shadow(sh_y, sh_sent, 6.0, s_msg_t, s_msg_a, 0, 0)
    assert s_msg_a[0, 0] == pytest.approx(0.5, rel=1e-12)
    s_msg_t[0, 0], s_msg_a[0, 0] = 2.0, 0.0  # the shadow of the message sent at 2 s is gone
    assert not _reveal_shadow(sh_y, sh_sent, 6.0, s_msg_t, s_msg_a, 0, 0) and s_msg_a[0, 0] == 0.0


def test_flying_only_the_readable_shadows_changes_nothing(monkeypatch):
    """From COMPACT_MIN_ROWS shadows on only those of messages a follower still holds or last used are flown: the
    run (every state, and every shadow still readable) is the one that flies them all, bit for bit."""
    import auvform_env.launch as launch

    def run(min_rows):
        monkeypatch.setattr(launch, "COMPACT_MIN_ROWS", min_rows)
        b = FormationBatch(EnvConfig(scenario="F2-3", limits="realistic", safety_filter="cbf", sensing="acoustic",
                                     on_collision="continue", lost_bound=1e3), 256)  # fmt: skip
        b.reset(seed=5)
        rng = np.random.default_rng(2)
        for _ in range(300):  # 6 s: three broadcasts after the one at reset, some lost
            b.step(rng.uniform(-1, 1, (256, b.n, 3)))
        out, mem = b.sensing.out, b.filter_memory
        floor = np.minimum(np.where(out.have_msg, out.msg_sent_t, -np.inf), mem.msg_t).min(axis=1)
        return b.y.copy(), b._shadows.y.copy(), b._shadows.sent >= floor[:, None]

    y_all, sh_all, readable = run(1 << 30)
    y_some, sh_some, _ = run(1024)
    assert np.array_equal(y_all, y_some)
    assert np.array_equal(sh_all[readable], sh_some[readable])
    assert 0 < readable.sum() < readable.size  # some shadows were left behind, so the rule was exercised


def test_a_new_broadcast_takes_a_shadow_nobody_reads_else_the_oldest():
    """Shadows hold the messages sent at 12, 14, 16 and 18 s; the followers read 12 (held after four losses), 16
    and 18: the broadcast at 20 s takes 14's shadow, and 12's survives. With every one read it takes the oldest."""
    from auvform_env.launch import LeaderShadows

    sh = LeaderShadows(1, 2)
    sh.sent[0] = (12.0, 14.0, 16.0, 18.0)
    sh.count[0] = 4
    y = np.arange(18.0).reshape(1, 18)
    sh.record(np.array([5]), y, np.array([20.0]), read=np.array([[12.0, 16.0, 18.0, -np.inf]]))
    assert np.array_equal(sh.sent[0], [12.0, 20.0, 16.0, 18.0]) and np.array_equal(sh.y[0, 1], y[0, :6])
    sh.record(np.array([6]), y, np.array([22.0]), read=np.array([[12.0, 16.0, 18.0, 20.0]]))
    assert np.array_equal(sh.sent[0], [22.0, 20.0, 16.0, 18.0]) and sh.count[0] == 6


def test_under_bursty_loss_a_follower_many_messages_behind_keeps_its_shadow(filtered_law):
    """F2-3@none seed 7 under a Gilbert-Elliott channel (mean loss 10 %): follower 4 holds a message 8.6 s old after
    four losses in a row while the others read two newer ones. When the newest four broadcasts took the shadows its
    row fell back to the twist and the leader hit it at 20.6 s; its shadow is kept now and it passes 0.76 m off."""
    bursty = {"mode": "acoustic", "acoustic": {"burst": True}}
    hit, _, closest = filtered_law("F2-3@none", 7, bursty, None, 21.0, on_collision="continue")
    assert not hit and closest > 0.6, closest
