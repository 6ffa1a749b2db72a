"""TrainConfig.abs_error_weight: the training-only |e_xy| term of the SB3 engine's reward (fast)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents.engines.sb3 import AbsErrorReward  # noqa: E402
from agents.train import TrainConfig, build_env  # noqa: E402

BASE = dict(scenario="F1", duration=2.0, num_scenarios=2, action_repeat=1, eval_every=0, eval_f1=False,
            checkpoint_every=0)  # fmt: skip


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), True, "1", 2e6])
def test_bad_weight_refused(bad):
    with pytest.raises(ValueError, match="abs_error_weight must be a finite number in"):
        TrainConfig(abs_error_weight=bad, **BASE)


def test_weight_needs_sb3():
    with pytest.raises(ValueError, match="abs_error_weight is implemented by the sb3 engine only"):
        TrainConfig(engine="rllib", abs_error_weight=1.0, **BASE)


def _chain(venv):
    out = [type(venv).__name__]
    while hasattr(venv, "venv"):
        venv = venv.venv
        out.append(type(venv).__name__)
    return out


def _rollout(cfg, steps=30):
    venv = build_env(cfg)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(1)
    rews, errs = [], []
    for _ in range(steps):
        obs, rew, done, infos = venv.step(rng.uniform(-1, 1, (venv.num_envs, 3)).astype(np.float32))
        inner = venv
        while hasattr(inner, "venv"):
            inner = inner.venv
        rews.append(rew.copy())
        errs.append(inner.last_position_error.copy())
    return np.array(rews), np.array(errs), venv


def test_default_leaves_training_reward_unchanged():
    cfg = TrainConfig(**BASE)
    assert cfg.abs_error_weight == 0.0
    r0, _, venv = _rollout(cfg)
    assert "AbsErrorReward" not in _chain(venv)
    r_explicit, _, _ = _rollout(TrainConfig(abs_error_weight=0.0, **BASE))
    np.testing.assert_array_equal(r0, r_explicit)


def test_weight_subtracts_scaled_position_error():
    r0, e0, _ = _rollout(TrainConfig(**BASE))
    r1, e1, venv = _rollout(TrainConfig(abs_error_weight=2.0, **BASE))
    assert "AbsErrorReward" in _chain(venv)
    np.testing.assert_array_equal(e0, e1)  # same trajectories: the term only changes what PPO sees
    assert np.all(e1 > 0)
    np.testing.assert_allclose(r1, r0 - 0.01 * 2.0 * e1, rtol=1e-5, atol=1e-7)


def test_abs_error_reward_sums_over_action_repeat():
    cfg = TrainConfig(**{**BASE, "action_repeat": 3}, abs_error_weight=1.0)
    assert _chain(build_env(cfg)).index("RepeatVecEnv") < _chain(build_env(cfg)).index(AbsErrorReward.__name__)
