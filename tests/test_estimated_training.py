"""Training on the leader estimate (``TrainConfig.policy_input="estimated"``): the SB3 stack's network reads
what :class:`agents.policy.NumpyPolicy` feeds it at evaluation, terminal observations included, the file records
it, and a trained policy reads the estimate again wherever it runs under sensing."""

from __future__ import annotations

import copy
import json
import os

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents.engines.sb3 import LawVecEnv  # noqa: E402
from agents.evaluate import evaluate, load_policy  # noqa: E402
from agents.policy import NumpyPolicy, estimated_input, residual_action, validate_meta  # noqa: E402
from agents.train import TrainConfig, build_env, train  # noqa: E402
from auvform_env.config import EnvConfig  # noqa: E402
from baselines.brains import LyapunovFollower  # noqa: E402

SENSED = dict(scenario="F1", duration=2.0, num_scenarios=2, n_steps=32, batch_size=64, n_epochs=1, eval_every=0,
              eval_f1=False, checkpoint_every=0, eval_seeds=(7,), action_repeat=1, sensing="scanner+acoustic",
              obs_layout=2, n_neighbours=1, policy_input="estimated")  # fmt: skip


@pytest.mark.parametrize("bad, pattern", [
    (dict(policy_input="filtered"), "policy_input must be one of observed, estimated, got 'filtered'"),
    (dict(sensing="ideal"), "needs sensing other than ideal, .*got sensing 'ideal'"),
    (dict(obs_layout=1), "obs_layout=2 and the sb3 engine, .*obs_layout=1"),
    (dict(engine="rllib"), "engine='rllib'"),
])  # fmt: skip
def test_bad_policy_input_refused(bad, pattern):
    with pytest.raises(ValueError, match=pattern):
        TrainConfig(**{**SENSED, **bad})


def _wrapper(cfg):
    venv = build_env(cfg)
    while not isinstance(venv, LawVecEnv):
        venv = venv.venv
    return venv


@pytest.mark.parametrize("residual", [False, True], ids=["ppo", "residual"])
def test_the_network_reads_the_estimate_of_an_independent_law(residual):
    kw = dict(residual=True, residual_scale=0.3, residual_gate_m=0.2) if residual else {}
    cfg = TrainConfig(**SENSED, **kw)
    top = _wrapper(cfg)
    inner = top.venv
    law = LyapunovFollower("three-input", config=cfg.env_config())  # the reference, on the same raw observations
    sent = {}
    step_async = inner.step_async

    def capture(act):
        sent["a"] = np.array(act)
        step_async(act)

    inner.step_async = capture
    raws = []
    reset = inner.reset
    inner.reset = lambda: raws.append(reset()) or raws[-1]
    x = top.reset()
    rng = np.random.default_rng(0)
    for _ in range(60):
        base, est = law.act_and_estimate(raws[-1])
        np.testing.assert_array_equal(x, estimated_input(raws[-1], est, cfg.env_config().layout))
        assert x.dtype == np.float32 and np.all(x[:, 15:19] == (0.0, 0.0, 1.0, 1.0))
        a = rng.uniform(-1, 1, (top.num_envs, 3)).astype(np.float32)
        want = residual_action(base, a, 0.3, x, 0.2) if residual else a
        top.step_async(a)
        np.testing.assert_allclose(sent["a"], np.where(est.hold[:, None], 0.0, want), rtol=0, atol=1e-7)
        raw, _, _, _ = inner.step_wait()
        raws.append(raw)
        x = top._read(raw)


def test_terminal_observations_are_estimated_without_moving_the_estimator():
    cfg = TrainConfig(**SENSED)
    top = _wrapper(cfg)
    top.reset()
    zero = np.zeros((top.num_envs, 3), np.float32)
    for _ in range(99):  # 2 s at 50 Hz: the 100th step ends every episode
        top.step_async(zero)
        top.step_wait()
    before = copy.deepcopy(top.law._estimator)
    top.step_async(zero)
    x, _, done, infos = top.step_wait()
    assert done.all()
    final = np.stack([np.asarray(i["terminal_observation"]) for i in infos])
    assert final.shape == x.shape and np.all(final[:, 15:19] == (0.0, 0.0, 1.0, 1.0))
    assert not np.array_equal(final, x)  # the last observation of the episode, not the new episode's first
    assert top.law._estimator.t == pytest.approx(before.t + cfg.env_config().control_dt)  # advanced once


def test_trained_policy_records_and_reads_the_estimate(tmp_path):
    out = str(tmp_path / "run")
    train(TrainConfig(total_timesteps=64, out_dir=out, **SENSED))
    path = os.path.join(out, "policy.npz")
    with np.load(path) as z:
        meta = json.loads(z["meta"].tobytes().decode())
    assert meta["policy_input"] == "estimated" and meta["sensing"]["mode"] == "scanner+acoustic"
    cfg = TrainConfig(**SENSED).env_config()
    pol = NumpyPolicy.load(path, config=cfg)
    assert pol.estimated and pol.trained_input == "estimated"
    ideal = NumpyPolicy.load(path, config=EnvConfig(n_neighbours=1), allow_sensing_mismatch=True)
    assert not ideal.estimated  # under ideal sensing the estimate is the observation
    via_eval = load_policy(path, cfg)
    assert via_eval.estimated
    rows = evaluate([f"p={path}"], ["F1"], [0], sensing="scanner+acoustic", duration=1.0)
    assert rows[0]["policy_input"] == "estimated" and rows[0]["obs_layout"] == 2


@pytest.mark.parametrize("meta_patch, pattern", [
    ({"policy_input": "smoothed"}, "meta policy_input must be one of"),
    ({"policy_input": "estimated", "obs_layout_version": 1}, "needs obs_layout_version 2"),
])  # fmt: skip
def test_bad_policy_input_in_a_file_refused(meta_patch, pattern):
    from auvform_env.perceive import ObsLayout

    meta = {"format": "auvform-numpy-policy/1", **ObsLayout(2, 1).describe(), "activations": ["Tanh"], **meta_patch}
    if meta_patch.get("obs_layout_version") == 1:
        meta.update(ObsLayout(1, 0).describe())
    with pytest.raises(ValueError, match=pattern):
        validate_meta(meta, "p.npz")
