"""Learned followers: training, interruption/resume, export/load, evaluation and report (fast)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents import evaluate as ev  # noqa: E402
from agents.engines.common import held_out_scores  # noqa: E402
from agents.policy import NumpyPolicy, export_policy  # noqa: E402
from agents.train import TrainConfig, build_env, residual_action, train  # noqa: E402
from auvform_env.config import EnvConfig  # noqa: E402
from auvform_env.perceive import ObsLayout  # noqa: E402
from baselines.brains import LyapunovFollower  # noqa: E402

torch.set_num_threads(1)

TINY = dict(scenario="F1", single=True, duration=2.0, num_scenarios=2, n_steps=32, batch_size=64, n_epochs=2,
            eval_every=0, eval_f1=False, checkpoint_every=0, eval_seeds=(7,))  # fmt: skip


def _load(run):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    cfg = TrainConfig.from_json(json.load(open(os.path.join(run, "config.json"))))
    model = PPO.load(os.path.join(run, "model.zip"), device="cpu")
    vn = VecNormalize.load(os.path.join(run, "vecnormalize.pkl"), build_env(cfg))
    return cfg, model, vn


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tiny") / "run")
    train(TrainConfig(total_timesteps=200, out_dir=out, **TINY))
    return out


@pytest.fixture(scope="module")
def tiny_residual(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("tinyres") / "run")
    train(TrainConfig(total_timesteps=200, out_dir=out, residual=True, residual_scale=0.3, **TINY))
    return out


EASY = {"offset_range": [0.3, 1.0], "leader_offset_range": [0.0, 0.3], "disturbance_prob": 0.0,
        "mass_change_prob": 0.0, "time_varying_prob": 0.0, "current_max": 0.0}  # fmt: skip


class _ZeroAction:
    def reset(self, seed=None):
        pass

    def act(self, obs):
        return np.zeros((len(obs), 3), dtype=np.float32)


def test_short_ppo_holds_the_formation(tmp_path):
    """A ~15 s PPO run on one follower starting 0.3-1 m from its slot (random paths and slots, no disturbances,
    6 s episodes) holds the slot: steady RMS |e_xy| over the last third, on 16 held-out scenarios.

    Measured with the default observation (layout 2, 37 floats), 100 k decisions, seed 0: mean 0.48 m, worst
    1.25 m, scored like ``auvform evaluate`` (the held-out path of agents.engines.common); before that, with the
    RMS of the per-step errors: seed 0 0.49 / 1.33 m, seed 1 0.52 / 1.24 m, on the random family with feasible
    slot speeds; 60 k decisions, as with layout 1 before, are not enough on that family (0.94 / 2.04 m). Zero or
    random actions drift to 6.7 m (some lose the formation), the three-input law 0.04 m.
    """
    cfg = TrainConfig(scenario="random", n_followers=1, random_options=EASY, duration=6.0, num_scenarios=16,
                      total_timesteps=100_000, n_steps=40, batch_size=640, n_epochs=10, gamma=0.95, action_repeat=5,
                      reward_scale=0.01, log_std_init=-1.0, learning_rate=1e-3, eval_every=0, eval_f1=False,
                      checkpoint_every=0, seed=0, out_dir=str(tmp_path / "ppo"), eval_seeds=(3,))  # fmt: skip
    run = train(cfg)
    pol = NumpyPolicy.load(os.path.join(run, "policy.npz"), config=cfg.env_config())
    held_out = dataclasses.replace(cfg, eval_seeds=(123,), eval_scenarios=16)  # one follower: per-follower rows
    e_pol = np.array([r["steady_rms_m"] for r in held_out_scores(pol, held_out)])
    e_zero = np.array([r["steady_rms_m"] for r in held_out_scores(_ZeroAction(), held_out)])
    print("steady RMS |e_xy|: trained mean", np.mean(e_pol), "max", np.max(e_pol), "zero action", np.nanmean(e_zero))
    assert np.all(np.isfinite(e_pol))  # no episode ended early
    assert np.mean(e_pol) < 1.0 and np.max(e_pol) < 2.0, (np.mean(e_pol), np.max(e_pol))
    assert np.mean(e_pol) < 0.25 * np.nanmean(e_zero)  # NaN: zero-action episodes that lost the formation


def test_interrupt_and_resume_reach_same_step_count(tmp_path):
    handler_before = signal.getsignal(signal.SIGINT)  # SIG_IGN when the suite runs as a background job
    full = train(TrainConfig(total_timesteps=500, out_dir=str(tmp_path / "full"), **TINY), export=False)
    n_full = json.load(open(os.path.join(full, "result.json")))["num_timesteps"]

    out = str(tmp_path / "cut")
    calls = []

    def hook(trainer):  # at the second rollout start: a real SIGINT, caught by train's handler
        calls.append(trainer.model.num_timesteps)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGINT)

    train(TrainConfig(total_timesteps=500, out_dir=out, **TINY), step_hook=hook, export=False)
    state = json.load(open(os.path.join(out, "checkpoint", "state.json")))
    assert not os.path.exists(os.path.join(out, "result.json"))
    assert 0 < state["num_timesteps"] < n_full
    assert os.path.exists(os.path.join(out, "checkpoint", "vecnormalize.pkl"))
    train(TrainConfig(total_timesteps=500, out_dir=out, **TINY), resume=True, export=False)
    n_cut = json.load(open(os.path.join(out, "result.json")))["num_timesteps"]
    assert n_cut == n_full
    assert signal.getsignal(signal.SIGINT) is handler_before  # train restored whatever was there


def _meta(path):
    with np.load(path, allow_pickle=False) as z:
        return json.loads(z["meta"].tobytes().decode())


def _matches_sb3(run):
    cfg, model, vn = _load(run)
    pol = NumpyPolicy.load(os.path.join(run, "policy.npz"), config=cfg.env_config())
    rng = np.random.default_rng(1)
    first = vn.venv.reset()
    d = first.shape[1]
    assert d == cfg.env_config().layout.dim == pol.layout.dim
    obs = first + rng.normal(0, 2, first.shape).astype(np.float32)
    obs = np.concatenate([obs, rng.normal(0, 3, (64, d)).astype(np.float32)])
    expected, _ = model.predict(vn.normalize_obs(obs), deterministic=True)
    np.testing.assert_allclose(pol.act(obs), expected, atol=1e-5)
    np.testing.assert_allclose(pol.policy_action(vn.normalize_obs(obs)), expected, atol=1e-5)
    return cfg, pol


def test_numpy_policy_matches_sb3(tiny_run):
    cfg, pol = _matches_sb3(tiny_run)
    meta = _meta(os.path.join(tiny_run, "policy.npz"))
    assert (meta["obs_layout_version"], meta["n_neighbours"], meta["obs_dim"]) == (2, 3, 37)  # the default layout
    assert meta["obs_names"] == list(ObsLayout(2, 3).names) and meta["sensing"]["mode"] == "ideal"
    assert meta["action_mode"] == "velocity" and meta["train_config"]["total_timesteps"] == 200


def test_layout_2_policy_with_sensing_round_trips(tmp_path):
    """Trained on layout 2 with one neighbour slot under acoustic sensing: the file records both, the numpy
    policy equals SB3's, and it is refused on another layout and (unless allowed) under another sensing."""
    out = str(tmp_path / "run")
    train(TrainConfig(total_timesteps=128, out_dir=out, n_neighbours=1, sensing="acoustic", **TINY))
    cfg, pol = _matches_sb3(out)
    meta = _meta(os.path.join(out, "policy.npz"))
    assert (meta["obs_layout_version"], meta["n_neighbours"], meta["obs_dim"]) == (2, 1, 25)
    assert meta["sensing"]["mode"] == "acoustic" and meta["sensing"]["acoustic"]["loss"] == 0.1
    assert pol.layout == ObsLayout(2, 1) and pol.sensing == cfg.env_config().sensing
    path = os.path.join(out, "policy.npz")
    with pytest.raises(ValueError, match="layout 2 with 1 neighbours .* but the env's is layout 2 with 3"):
        NumpyPolicy.load(path, config=EnvConfig(sensing="acoustic"))
    with pytest.raises(ValueError, match="trained under sensing acoustic but the env's sensing is ideal"):
        NumpyPolicy.load(path, config=EnvConfig(n_neighbours=1))
    NumpyPolicy.load(path, config=EnvConfig(n_neighbours=1), allow_sensing_mismatch=True)


def test_residual_policy_adds_to_lyapunov(tiny_residual):
    cfg, model, vn = _load(tiny_residual)
    pol = NumpyPolicy.load(os.path.join(tiny_residual, "policy.npz"))
    assert pol.residual and pol.residual_scale == pytest.approx(0.3)
    obs = vn.venv.reset()
    pa, _ = model.predict(vn.normalize_obs(obs), deterministic=True)
    base = LyapunovFollower("three-input", config=EnvConfig()).act(obs)
    np.testing.assert_allclose(pol.act(obs), residual_action(base, pa, 0.3), atol=1e-5)
    assert np.all(np.abs(pol.act(obs) - base) <= 0.3 + 1e-6)


def test_mismatched_layout_refused(tiny_run, tmp_path):
    path = os.path.join(tiny_run, "policy.npz")
    with pytest.raises(ValueError, match="observation layout"):
        NumpyPolicy.load(path, expected_layout=1)
    cfg, model, vn = _load(tiny_run)
    other = str(tmp_path / "p.npz")
    # meta keys cannot override the layout or the sensing
    export_policy(model, vn, {"obs_layout_version": 99, "n_neighbours": 5, "sensing": "scanner"}, other,
                  config=cfg.env_config())  # fmt: skip
    back = NumpyPolicy.load(other)
    assert back.layout == ObsLayout(2, 3) and back.sensing.mode == "ideal"
    export_policy(model, vn, None, other)  # without the env: the layout of the network's input, ideal sensing
    assert NumpyPolicy.load(other).layout == ObsLayout(2, 3)
    with pytest.raises(ValueError, match="has 15 entries, but the network takes 37"):
        export_policy(model, vn, None, other, config=EnvConfig(obs_layout=1))


def _controllers(run):
    return ["lyapunov", "lyapunov-3in", f"ppo={os.path.join(run, 'policy.npz')}"]


def test_evaluation_is_deterministic(tiny_run, tmp_path):
    kw = dict(scenarios=["F1", "random"], seeds=[0, 1], limits="realistic", duration=1.0, init_noise=0.5)
    a = ev.evaluate(_controllers(tiny_run), out_dir=str(tmp_path / "a"), **kw)
    b = ev.evaluate(_controllers(tiny_run), out_dir=str(tmp_path / "b"), **kw)

    def strip(rows):  # NaN-aware, wall time aside
        return [{k: ("nan" if isinstance(v, float) and v != v else v) for k, v in r.items() if k != "wall_s"}
                for r in rows]  # fmt: skip

    assert strip(a) == strip(b)
    f1 = [r for r in a if r["scenario"] == "F1" and r["controller"] == "lyapunov-3in"]
    assert f1[0]["return"] != f1[1]["return"]  # init_noise: seeds give different episodes
    assert open(tmp_path / "a" / "episodes.csv").read().count("\n") == 1 + len(a)


def test_one_metrics_function_for_every_controller(tiny_run, monkeypatch):
    calls = []
    real = ev.trajectory_metrics

    def spy(traj):
        calls.append(traj.controller)
        return real(traj)

    monkeypatch.setattr(ev, "trajectory_metrics", spy)
    rows = ev.evaluate(_controllers(tiny_run), ["F1"], [0, 1, 2], duration=0.5)
    assert len(rows) == 9
    assert sorted(calls) == sorted(["lyapunov", "lyapunov-3in", "ppo"] * 3)


def test_report_from_tiny_run(tiny_run, tmp_path):
    from agents.report import write_report

    out = str(tmp_path / "eval")
    ev.evaluate(_controllers(tiny_run), ["F1"], [0, 1, 2], duration=1.0, init_noise=0.5, out_dir=out)
    assert len(os.listdir(os.path.join(out, "episodes"))) == 9  # one file per episode: the report's only input
    path = write_report(out)
    text = open(path).read()
    assert "| controller |" in text and "| lyapunov-3in |" in text and "| ppo |" in text
    assert "P(ppo steady RMS < lyapunov-3in)" in text
    for name in ("F1_trajectories.png", "F1_errors.png", "F1_forces.png"):
        assert os.path.getsize(os.path.join(out, "figures", name)) > 1000
        assert f"figures/{name}" in text


def test_action_repeat_holds_policy_action(tiny_run):
    pol = NumpyPolicy.load(os.path.join(tiny_run, "policy.npz"))
    pol.action_repeat = 3
    rng = np.random.default_rng(2)
    obs = [rng.normal(0, 2, (4, pol.layout.dim)).astype(np.float32) for _ in range(6)]
    pol.reset()
    acts = [pol.act(o) for o in obs]
    np.testing.assert_array_equal(acts[0], acts[2])
    np.testing.assert_array_equal(acts[3], acts[5])
    np.testing.assert_allclose(acts[3], pol.policy_action(pol.normalize(obs[3])), atol=1e-6)
    pol.reset()
    np.testing.assert_array_equal(pol.act(obs[1]), pol.policy_action(pol.normalize(obs[1])).astype(np.float32))


def test_cli_forwards_evaluate_and_report(tmp_path):
    """`auvform evaluate ... --report` writes the CSV, the report and its figures; NAME@limits works."""
    from agents.cli import main

    out = tmp_path / "ev"
    rc = main(["evaluate", "--controllers", "lyapunov-3in,ppo", "--scenarios", "F1@none,F1", "--seeds", "0",
               "--duration", "3", "--init-noise", "0", "--out", str(out), "--report"])  # fmt: skip
    assert rc == 0
    rows = (out / "episodes.csv").read_text().splitlines()
    assert len(rows) == 1 + 4  # header + 2 scenarios x 2 controllers
    assert {r.split(",")[rows[0].split(",").index("limits")] for r in rows[1:]} == {"none", "realistic"}
    report = (out / "report.md").read_text()
    assert "## F1@none" in report and "## F1" in report
    assert any(p.suffix == ".png" and p.stat().st_size > 0 for p in (out / "figures").iterdir())


def test_gated_residual_vanishes_on_the_formation():
    """With a gate, zero formation error gives exactly the Lyapunov action; large errors the full correction."""
    from agents.policy import residual_action

    base = np.array([[0.2, -0.1, 0.05], [0.2, -0.1, 0.05]], dtype=np.float32)
    corr = np.ones((2, 3))
    obs = np.zeros((2, 15), dtype=np.float32)
    obs[1, 0] = 10.0  # 10 m error
    out = residual_action(base, corr, 0.3, obs, gate_m=0.3)
    np.testing.assert_array_equal(out[0], base[0])
    np.testing.assert_allclose(out[1], base[1] + 0.3, atol=1e-6)
    np.testing.assert_allclose(residual_action(base, corr, 0.3), np.clip(base + 0.3, -1, 1), atol=1e-7)
