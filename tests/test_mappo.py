"""MAPPO (agents/mappo.py): the critic's agent-specific global state against an independent FormationBatch in
lockstep, the actor blind to it, the export equal to IPPO's in form, a short run that checkpoints and resumes."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents import mappo  # noqa: E402
from agents.policy import NumpyPolicy, export_policy  # noqa: E402
from agents.sb3_vec import FormationVecEnv  # noqa: E402
from agents.train import TrainConfig, build_env, train  # noqa: E402
from auvform_env.batch import FormationBatch  # noqa: E402
from auvform_env.config import EnvConfig  # noqa: E402
from auvform_env.global_state import global_state, state_dim  # noqa: E402
from auvform_env.random_family import RandomSpec  # noqa: E402

torch.set_num_threads(1)

N, B = 3, 2
EC = EnvConfig(scenario="random", random=RandomSpec(n_followers=N, duration=0.3), limits="realistic")


def _split(obs, d):
    s = state_dim(N)
    return obs[:, :d], obs[:, d : d + s], obs[:, d + s :]


def test_appended_state_is_each_followers_global_state_across_resets_and_steps():
    """Wrapper vs. a second FormationBatch stepped in lockstep with the same actions, its state computed by
    auvform_env.global_state from its own arrays; 0.3 s episodes, so every env resets several times and the
    terminal observations carry the state before the reset."""
    venv = mappo.wrap_env(FormationVecEnv(EC, B), EC)
    d = EC.layout.dim
    assert venv.observation_space.shape == (d + state_dim(N) + N,)
    ref = FormationBatch(EC, B)
    venv.seed(5)
    obs = venv.reset()
    ref_obs = ref.reset(seed=5)
    rng = np.random.default_rng(0)
    onehot = np.tile(np.eye(N, dtype=np.float32), (B, 1))
    n_terminal = 0
    for _ in range(40):
        local, st, oh = _split(obs, d)
        np.testing.assert_array_equal(local, ref_obs.reshape(-1, d))
        np.testing.assert_array_equal(st, np.repeat(global_state(ref.y, ref.t, ref.world, ref.errors), N, axis=0))
        np.testing.assert_array_equal(oh, onehot)
        act = rng.uniform(-1, 1, (B * N, 3)).astype(np.float32)
        obs, _, done, infos = venv.step(act)
        ref_obs, _, term, trunc, _ = ref.step(act.reshape(B, N, 3))
        ended = term | trunc
        np.testing.assert_array_equal(done, np.repeat(ended, N))
        if ended.any():
            final_state = global_state(ref.y, ref.t, ref.world, ref.errors)
            for i in np.flatnonzero(done):
                t_local, t_st, t_oh = _split(infos[i]["terminal_observation"][None], d)
                np.testing.assert_array_equal(t_local[0], ref_obs.reshape(-1, d)[i])
                np.testing.assert_array_equal(t_st[0], final_state[i // N])
                np.testing.assert_array_equal(t_oh[0], onehot[i])
                assert "terminal_state" not in infos[i]
                n_terminal += 1
            ref.reset_envs(ended)
            ref_obs = ref.obs.copy()
    assert n_terminal >= 2 * B * N  # several episodes ended and restarted


def test_wrapper_finds_the_batch_through_residual_and_repeat_wrappers():
    cfg = TrainConfig(algorithm="mappo", residual=True, action_repeat=3, num_scenarios=B, n_followers=N,
                      duration=0.3)  # fmt: skip
    venv = build_env(cfg)
    inner = venv
    while not isinstance(inner, mappo.GlobalStateVecEnv):
        inner = inner.venv
    base = mappo.formation_vec_env(venv)
    d = cfg.env_config().layout.dim
    obs = venv.reset()
    for _ in range(8):
        np.testing.assert_array_equal(_split(obs, d)[1], np.repeat(base.batch.state(), N, axis=0))
        obs, _, done, infos = venv.step(np.zeros((B * N, 3), np.float32))
        for i in np.flatnonzero(done):
            assert infos[i]["terminal_observation"].shape == (inner.dim,)
    with pytest.raises(ValueError, match="no FormationVecEnv"):
        mappo.formation_vec_env(object())


def _model(venv, seed=0):
    from stable_baselines3 import PPO

    policy_class, kw = mappo.policy_kwargs(EC.layout.dim, dict(net_arch=dict(pi=[16, 16], vf=[16, 16]),
                                                               log_std_init=-0.5))  # fmt: skip
    return PPO(policy_class, venv, n_steps=8, batch_size=16, n_epochs=1, policy_kwargs=kw, seed=seed, device="cpu")


def test_actor_ignores_the_appended_state_the_critic_does_not():
    venv = mappo.wrap_env(FormationVecEnv(EC, B), EC)
    model = _model(venv)
    pol = model.policy
    assert pol.mlp_extractor.policy_net[0].in_features == EC.layout.dim
    assert pol.mlp_extractor.value_net[0].in_features == venv.observation_space.shape[0]
    rng = np.random.default_rng(3)
    obs = venv.reset()
    obs = np.concatenate([obs, obs + rng.normal(0, 1, obs.shape).astype(np.float32)])
    d = EC.layout.dim
    other = obs.copy()
    other[:, d:] = rng.normal(0, 10, other[:, d:].shape)
    a1, _ = model.predict(obs, deterministic=True)
    a2, _ = model.predict(other, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    with torch.no_grad():
        v1 = pol.predict_values(torch.as_tensor(obs)).numpy()
        v2 = pol.predict_values(torch.as_tensor(other)).numpy()
        local = obs.copy()
        local[:, :d] += 1.0
        a3 = pol.get_distribution(torch.as_tensor(local)).mode().numpy()
    assert np.all(np.abs(v1 - v2) > 1e-6)
    assert not np.allclose(a3, pol.get_distribution(torch.as_tensor(obs)).mode().detach().numpy())
    # padding for evaluation on local observations: the same actions
    np.testing.assert_array_equal(model.predict(mappo.actor_input(model, obs[:, :d]), deterministic=True)[0], a1)


def test_export_is_the_actor_on_local_observations(tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    venv = VecNormalize(mappo.wrap_env(FormationVecEnv(EC, B), EC), norm_obs=True, norm_reward=False, clip_obs=10.0)
    model = _model(venv, seed=1)
    model.learn(64)  # moves the weights and the normalisation statistics
    path = export_policy(model, venv, {"action_repeat": 1}, str(tmp_path / "policy.npz"), config=EC)
    pol = NumpyPolicy.load(path, config=EC)
    assert pol.meta["algorithm"] == "MAPPO" and pol.layout == EC.layout
    assert pol.obs_mean.shape == (EC.layout.dim,)
    np.testing.assert_allclose(pol.obs_mean, venv.obs_rms.mean[: EC.layout.dim])
    rng = np.random.default_rng(2)
    raw = venv.venv.reset()
    raw = np.concatenate([raw, raw + rng.normal(0, 2, raw.shape).astype(np.float32)])
    expected, _ = model.predict(venv.normalize_obs(raw), deterministic=True)
    np.testing.assert_allclose(pol.act(raw[:, : EC.layout.dim]), expected, atol=1e-5)


def test_short_mappo_run_trains_checkpoints_and_resumes(tmp_path):
    kw = dict(algorithm="mappo", scenario="random", n_followers=N, duration=3.0, num_scenarios=2, n_steps=64,
              batch_size=128, n_epochs=2, total_timesteps=20_000, eval_every=10_000, eval_scenarios=1,
              eval_seeds=(7,), eval_f1=False, checkpoint_every=0)  # fmt: skip
    out = str(tmp_path / "cut")
    calls = []

    def hook(trainer):
        calls.append(trainer.model.num_timesteps)
        if len(calls) == 20:
            os.kill(os.getpid(), signal.SIGINT)

    train(TrainConfig(out_dir=out, **kw), step_hook=hook)
    state = json.load(open(os.path.join(out, "checkpoint", "state.json")))
    assert 0 < state["num_timesteps"] < 20_000 and not os.path.exists(os.path.join(out, "result.json"))
    train(TrainConfig(out_dir=out, **kw), resume=True)
    result = json.load(open(os.path.join(out, "result.json")))
    assert result["num_timesteps"] >= 20_000
    from stable_baselines3 import PPO

    model = PPO.load(os.path.join(out, "model.zip"), device="cpu")
    assert isinstance(model.policy, mappo.MAPPOPolicy) and model.policy.local_dim == EC.layout.dim
    pol = NumpyPolicy.load(os.path.join(out, "policy.npz"), config=TrainConfig(**kw).env_config())
    assert pol.meta["train_config"]["algorithm"] == "mappo"
    with open(os.path.join(out, "curve.csv")) as fh:
        rows = fh.read().splitlines()
    assert len(rows) >= 4  # header, step 0, periodic evaluations, the final one
    assert all("nan" not in r.split(",")[3] for r in rows[1:])  # eval_return_mean is finite


def test_unknown_algorithm_is_a_value_error_naming_it():
    with pytest.raises(ValueError, match="algorithm"):
        TrainConfig(algorithm="qmix")


def test_init_from_another_algorithm_refused(tmp_path):
    from agents.engines.common import check_init_from_layout

    src = tmp_path / "ppo_run"
    src.mkdir()
    (src / "config.json").write_text(json.dumps(TrainConfig().to_json()))
    with pytest.raises(ValueError, match="trained with --algorithm ppo, this run has --algorithm mappo"):
        check_init_from_layout(TrainConfig(algorithm="mappo", init_from=str(src)))
