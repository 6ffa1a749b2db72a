"""TrainConfig.error_obs_gain and neighbour_obs_gain: the SB3 engine's gains on the normalised e_x, e_y and on the
neighbour block, folded into the export (fast)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402

from agents.engines.sb3 import GainVecNormalize, _start  # noqa: E402
from agents.policy import NumpyPolicy, export_policy  # noqa: E402
from agents.train import TrainConfig, build_env  # noqa: E402

BASE = dict(scenario="F1", duration=2.0, num_scenarios=2, action_repeat=1, eval_every=0, eval_f1=False,
            checkpoint_every=0, n_steps=8, batch_size=8, n_epochs=1)  # fmt: skip


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True, "2", 2e3])
def test_bad_gain_refused(bad):
    with pytest.raises(ValueError, match=r"error_obs_gain must be a finite number in \(0, 1e3\]"):
        TrainConfig(error_obs_gain=bad, **BASE)


def test_gain_needs_sb3():
    with pytest.raises(ValueError, match="error_obs_gain is implemented by the sb3 engine only"):
        TrainConfig(engine="rllib", error_obs_gain=5.0, **BASE)


def _stepped(cfg, steps=20):
    """(model, vecnorm, raw observations) after ``steps`` random actions (the statistics updated)."""
    model, vecnorm = _start(cfg, build_env(cfg))
    vecnorm.seed(0)
    vecnorm.reset()
    rng = np.random.default_rng(0)
    raws = []
    for _ in range(steps):
        vecnorm.step(rng.uniform(-1, 1, (vecnorm.num_envs, 3)).astype(np.float32))
        raws.append(vecnorm.get_original_obs().copy())
    return model, vecnorm, np.concatenate(raws)


def test_default_is_plain_vecnormalize():
    cfg = TrainConfig(**BASE)
    assert cfg.error_obs_gain == 1.0
    _, vecnorm = _start(cfg, build_env(cfg))
    assert type(vecnorm) is VecNormalize


def test_gain_scales_only_the_error_entries_and_the_export_matches(tmp_path):
    cfg = TrainConfig(error_obs_gain=5.0, **BASE)
    model, vecnorm, raw = _stepped(cfg)
    assert isinstance(vecnorm, GainVecNormalize)
    vecnorm.clip_obs = 1e9  # compare the scaling itself, then the clip
    plain = (raw - vecnorm.obs_rms.mean) / np.sqrt(vecnorm.obs_rms.var + vecnorm.epsilon)
    z = vecnorm.normalize_obs(raw)
    np.testing.assert_allclose(z[:, :2], 5.0 * plain[:, :2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z[:, 2:], plain[:, 2:], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vecnorm.unnormalize_obs(z), raw, rtol=1e-5, atol=1e-5)
    vecnorm.clip_obs = 10.0
    path = export_policy(model, vecnorm, {"train_config": cfg.to_json()}, str(tmp_path / "policy.npz"),
                         config=cfg.env_config())  # fmt: skip
    pol = NumpyPolicy.load(path, config=cfg.env_config())
    np.testing.assert_allclose(pol.normalize(raw), vecnorm.normalize_obs(raw), rtol=1e-5, atol=1e-5)
    with np.load(path) as d:
        np.testing.assert_allclose(d["obs_var"][2:], vecnorm.obs_rms.var[2:])
        assert np.all(d["obs_var"][:2] < vecnorm.obs_rms.var[:2] / 20)


def test_gain_survives_save_and_load(tmp_path):
    cfg = TrainConfig(error_obs_gain=3.0, **BASE)
    _, vecnorm, raw = _stepped(cfg, steps=5)
    vecnorm.save(str(tmp_path / "vn.pkl"))
    loaded = VecNormalize.load(str(tmp_path / "vn.pkl"), build_env(cfg))
    assert isinstance(loaded, GainVecNormalize) and loaded.obs_gain == 3.0
    np.testing.assert_allclose(loaded.normalize_obs(raw), vecnorm.normalize_obs(raw))



# ----------------------------------------------------------------------------- the neighbour block's gain
L2 = dict(BASE, obs_layout=2, n_neighbours=2)


@pytest.mark.parametrize("bad", [0.0, -0.5, float("nan"), True, 5e3])
def test_bad_neighbour_gain_refused(bad):
    with pytest.raises(ValueError, match=r"neighbour_obs_gain must be a finite number in \(0, 1e3\]"):
        TrainConfig(neighbour_obs_gain=bad, **L2)


def test_neighbour_gain_needs_a_neighbour_block_and_sb3():
    with pytest.raises(ValueError, match="neighbour_obs_gain needs obs_layout=2 with n_neighbours >= 1"):
        TrainConfig(neighbour_obs_gain=0.2, **dict(BASE, obs_layout=1))
    with pytest.raises(ValueError, match="got obs_layout=2, n_neighbours=0"):
        TrainConfig(neighbour_obs_gain=0.2, **dict(BASE, obs_layout=2, n_neighbours=0))
    with pytest.raises(ValueError, match="neighbour_obs_gain is implemented by the sb3 engine only"):
        TrainConfig(engine="rllib", neighbour_obs_gain=0.2, **L2)


def test_neighbour_gain_scales_only_the_block_and_the_export_matches(tmp_path):
    cfg = TrainConfig(neighbour_obs_gain=0.2, error_obs_gain=4.0, **L2)
    model, vecnorm, raw = _stepped(cfg)
    assert raw.shape[1] == 19 + 6 * 2
    vecnorm.clip_obs = 1e9
    plain = (raw - vecnorm.obs_rms.mean) / np.sqrt(vecnorm.obs_rms.var + vecnorm.epsilon)
    z = vecnorm.normalize_obs(raw)
    np.testing.assert_allclose(z[:, :2], 4.0 * plain[:, :2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z[:, 2:19], plain[:, 2:19], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(z[:, 19:], 0.2 * plain[:, 19:], rtol=1e-5, atol=1e-6)
    vecnorm.clip_obs = 10.0
    path = export_policy(model, vecnorm, {"train_config": cfg.to_json()}, str(tmp_path / "policy.npz"),
                         config=cfg.env_config())  # fmt: skip
    pol = NumpyPolicy.load(path, config=cfg.env_config())
    np.testing.assert_allclose(pol.normalize(raw), vecnorm.normalize_obs(raw), rtol=1e-5, atol=1e-5)
    vecnorm.save(str(tmp_path / "vn.pkl"))
    loaded = VecNormalize.load(str(tmp_path / "vn.pkl"), build_env(cfg))
    assert loaded.neighbour_gain == 0.2
    np.testing.assert_allclose(loaded.normalize_obs(raw), vecnorm.normalize_obs(raw))


@pytest.mark.parametrize("field, value, base", [("error_obs_gain", 5.0, BASE), ("neighbour_obs_gain", 0.3, L2)])
def test_init_from_needs_the_same_gain(field, value, base, tmp_path):
    from agents.engines.common import check_init_from_layout

    src = tmp_path / "src"
    os.makedirs(src)
    with open(src / "config.json", "w") as fh:
        json.dump(TrainConfig(**{field: value}, **base).to_json(), fh)
    check_init_from_layout(TrainConfig(**{field: value}, init_from=str(src), **base))
    flag = "--" + field.replace("_", "-")
    with pytest.raises(ValueError, match=f"{flag} {value:g}, this run has {flag} 1"):
        check_init_from_layout(TrainConfig(init_from=str(src), **base))
