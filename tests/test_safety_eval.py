"""Safety in evaluation and training: NAME+cbf, the cost columns, training under the filter."""

import math

import numpy as np
import pytest

from agents.evaluate import evaluate, make_controller
from auvform_env.config import EnvConfig


def test_cbf_suffix_removes_the_disturbance_collisions_and_reports_cost():
    rows = evaluate(["lyapunov-3in", "lyapunov-3in+cbf"], ["disturbance"], [0], limits="realistic")
    by = {r["controller"]: r for r in rows}
    plain, filt = by["lyapunov-3in"], by["lyapunov-3in+cbf"]
    assert plain["collision"] and plain["episode_cost"] > 0  # the measured failure the filter is for
    assert not filt["collision"] and not filt["terminated_early"]
    assert filt["min_separation_m"] > 0.3
    assert filt["safety_filter"] == "cbf" and plain["safety_filter"] == "none"
    assert 0 < filt["filter_rate"] < 1 and filt["filter_correction_mps"] > 0
    assert filt["cost_rate"] == pytest.approx(filt["episode_cost"] / (filt["steps"] * 2))
    assert plain["filter_rate"] == 0.0


def test_cbf_suffix_on_a_policy_and_its_errors():
    import os

    cfg = EnvConfig(limits="realistic")
    # the shipped ppo (session 11): layout 2, its env's K = 2 nearest, of which the network reads the one follower
    b = make_controller("ppo+cbf", cfg)
    assert b.safety_filter == "cbf" and (b.layout.version, b.layout.n_neighbours) == (2, 2) and b.name == "ppo+cbf"
    old = os.path.join(os.path.dirname(__file__), "data", "layout1_ppo_velocity.npz")
    b = make_controller("ppo+cbf=" + old, cfg)  # a layout-1 file: the filter perceives every vehicle all the same
    assert b.safety_filter == "cbf" and b.layout.version == 1 and b.name == "ppo+cbf"
    with pytest.raises(ValueError, match="velocity"):
        make_controller("lyapunov-3in+cbf", EnvConfig(action_mode="force"))
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("lyapunov-4in+cbf", cfg)


def test_steady_rms_unchanged_where_the_filter_is_idle():
    rows = evaluate(["lyapunov-3in", "lyapunov-3in+cbf"], ["F4"], [0, 1], limits="realistic")
    for seed in (0, 1):
        a, b = (next(r for r in rows if r["controller"] == c and r["seed"] == seed)
                for c in ("lyapunov-3in", "lyapunov-3in+cbf"))  # fmt: skip
        assert math.isfinite(a["steady_rms_m"])
        assert b["steady_rms_m"] == pytest.approx(a["steady_rms_m"], rel=0.05)


def test_train_under_the_filter_records_it(tmp_path):
    pytest.importorskip("stable_baselines3")
    from agents.policy import NumpyPolicy
    from agents.train import TrainConfig, train

    cfg = TrainConfig(scenario="F2-1", duration=2.0, num_scenarios=2, n_steps=32, batch_size=64, n_epochs=1,
                      eval_every=0, eval_f1=False, checkpoint_every=0, eval_seeds=(7,), total_timesteps=256,
                      safety_filter="cbf", out_dir=str(tmp_path / "run"), seed=0)  # fmt: skip
    assert cfg.env_config().safety_filter == "cbf"
    out = train(cfg)
    pol = NumpyPolicy.load(str(tmp_path / "run" / "policy.npz"))
    assert pol.meta["train_config"]["safety_filter"] == "cbf"
    assert out
    with pytest.raises(ValueError, match="safety_filter"):
        TrainConfig(safety_filter="qp")
    obs = np.zeros((2, pol.layout.dim), np.float32)
    assert pol.act(obs).shape == (2, 3)
