"""TrainConfig.learning_rate_final: the SB3 engine's linear learning-rate schedule (fast)."""

from __future__ import annotations

import os

import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO  # noqa: E402

from agents.engines.sb3 import LinearLR, learning_rate  # noqa: E402
from agents.train import TrainConfig, train  # noqa: E402

BASE = dict(scenario="F1", duration=2.0, num_scenarios=1, action_repeat=1, eval_every=0, eval_f1=False,
            checkpoint_every=0, n_steps=8, batch_size=8, n_epochs=1, progress_bar="lines", status_every=0)  # fmt: skip


@pytest.mark.parametrize("bad", [-1e-4, float("nan"), float("inf"), True, "1e-4"])
def test_bad_final_refused(bad):
    with pytest.raises(ValueError, match="learning_rate_final must be a finite number >= 0 or None"):
        TrainConfig(learning_rate_final=bad, **BASE)


def test_final_needs_sb3():
    with pytest.raises(ValueError, match="learning_rate_final is implemented by the sb3 engine only"):
        TrainConfig(engine="rllib", learning_rate_final=1e-5, **BASE)


def test_default_is_constant():
    cfg = TrainConfig(**BASE)
    assert cfg.learning_rate_final is None
    assert learning_rate(cfg) == cfg.learning_rate


def test_linear_from_start_to_final_and_clamped():
    sched = learning_rate(TrainConfig(learning_rate=3e-4, learning_rate_final=0.0, **BASE))
    assert isinstance(sched, LinearLR)
    assert sched(1.0) == pytest.approx(3e-4)
    assert sched(0.5) == pytest.approx(1.5e-4)
    assert sched(0.0) == 0.0
    assert sched(-0.01) == 0.0  # the last rollout, rounded up past total_timesteps: never negative
    assert sched(1.5) == pytest.approx(3e-4)


def test_a_run_ends_at_the_final_rate_and_the_schedule_survives_save(tmp_path):
    out = str(tmp_path / "run")
    cfg = TrainConfig(total_timesteps=48, learning_rate=3e-4, learning_rate_final=3e-5, out_dir=out, **BASE)
    train(cfg, export=False)
    model = PPO.load(os.path.join(out, "model.zip"), device="cpu")
    assert model.lr_schedule(1.0) == pytest.approx(3e-4)
    assert model.lr_schedule(0.0) == pytest.approx(3e-5)
    lr_used = model.policy.optimizer.param_groups[0]["lr"]
    assert 3e-5 <= lr_used < 3e-4
