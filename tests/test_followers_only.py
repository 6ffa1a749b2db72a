"""A followers-only neighbour block for learners (``neighbours="followers"``): the block without the leader's
entry (:func:`auvform_env.perceive.followers_only`), the SB3 stack that trains on it, the policy file that
records it and the evaluation that runs it in an env of one slot more."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.perceive import NB0, NBW, ObsLayout, followers_only


def _reference(obs, n_out):
    """followers_only by a plain loop over rows and slots."""
    out = np.zeros((obs.shape[0], NB0 + NBW * n_out), dtype=obs.dtype)
    k = (obs.shape[1] - NB0) // NBW
    for i, row in enumerate(obs):
        out[i, :NB0] = row[:NB0]
        kept = [row[NB0 + NBW * s : NB0 + NBW * (s + 1)] for s in range(k)]
        kept = [e for e in kept if e[5] != 0 and e[4] == 0]
        for s, e in enumerate(kept[:n_out]):
            out[i, NB0 + NBW * s : NB0 + NBW * (s + 1)] = e
    return out


@pytest.mark.parametrize("k, n_out", [(4, 3), (3, 3), (2, 4), (5, 0)])
def test_followers_only_against_a_loop(k, n_out):
    rng = np.random.default_rng(k * 10 + n_out)
    obs = rng.normal(size=(200, NB0 + NBW * k)).astype(np.float32)
    blocks = obs[:, NB0:].reshape(200, k, NBW)
    blocks[..., 5] = rng.random((200, k)) < 0.8  # mask
    blocks[..., 4] = 0.0
    lead = rng.integers(-1, k, size=200)  # the leader's slot, or none
    for i, s in enumerate(lead):
        if s >= 0:
            blocks[i, s, 4] = 1.0
    blocks[blocks[..., 5] == 0] = 0.0  # an empty slot is all zeros
    got = followers_only(obs, n_out)
    assert got.shape == (200, NB0 + NBW * n_out) and got.dtype == np.float32
    np.testing.assert_array_equal(got, _reference(obs, n_out))
    if n_out:
        assert np.all(got[:, NB0 + 4 :: NBW] == 0.0)  # no leader left


@pytest.mark.parametrize("obs, n_out, match", [
    (np.zeros((2, 20)), 1, "layout-2 observations"),
    (np.zeros(25), 1, "layout-2 observations"),
    (np.zeros((2, 25)), -1, "n_out must be an int"),
    (np.zeros((2, 25)), 1.5, "n_out must be an int"),
    (np.zeros((2, 25)), True, "n_out must be an int"),
])  # fmt: skip
def test_followers_only_bad_input(obs, n_out, match):
    with pytest.raises(ValueError, match=match):
        followers_only(obs, n_out)


def test_on_the_env_the_block_is_the_nearest_followers_from_true_poses():
    """F2-five (5 followers) with K + 1 = 4 slots: the reduced block holds, for every follower, the 3 nearest
    other followers in its body frame, nearest first, computed here from the true poses."""
    b = FormationBatch(EnvConfig(scenario="F2-five", n_neighbours=4), 3)
    obs = b.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(40):
        obs, *_ = b.step(rng.uniform(-1, 1, size=(3, b.n, 3)))
    red = followers_only(obs.reshape(-1, obs.shape[-1]), 3).reshape(3, b.n, -1)
    y = b.y.reshape(3, b.n + 1, 6)
    for e in range(3):
        for j in range(b.n):
            x, yy, phi = y[e, j + 1, :3]
            others = [m for m in range(b.n) if m != j]
            d = [np.hypot(*(y[e, m + 1, :2] - (x, yy))) for m in others]
            order = [others[i] for i in np.argsort(d, kind="stable")]
            for s, m in enumerate(order[:3]):  # K + 1 slots leave 3 followers, the leader among them or not
                dx, dy = y[e, m + 1, :2] - (x, yy)
                c, sn = np.cos(phi), np.sin(phi)
                q = NB0 + NBW * s
                np.testing.assert_allclose(red[e, j, q : q + 2], (c * dx + sn * dy, -sn * dx + c * dy), atol=1e-4)
                assert red[e, j, q + 4] == 0.0 and red[e, j, q + 5] == 1.0


torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents.evaluate import evaluate, load_policy  # noqa: E402
from agents.policy import NumpyPolicy, validate_meta  # noqa: E402
from agents.train import TrainConfig, build_env, train  # noqa: E402

TINY = dict(scenario="F2-five", duration=2.0, num_scenarios=2, n_steps=32, batch_size=64, n_epochs=1, eval_every=0,
            eval_f1=False, checkpoint_every=0, eval_seeds=(7,), action_repeat=1, obs_layout=2, n_neighbours=2,
            neighbours="followers")  # fmt: skip


@pytest.mark.parametrize("bad, pattern", [
    (dict(neighbours="leader"), "neighbours must be one of all, followers, got 'leader'"),
    (dict(obs_layout=1), "neighbours='followers' needs obs_layout=2 .*obs_layout=1"),
    (dict(n_neighbours=0), "neighbours='followers' needs .*n_neighbours=0"),
    (dict(engine="rllib"), "neighbours='followers' needs .*engine='rllib'"),
    (dict(algorithm="mappo"), "neighbours='followers' needs .*algorithm='mappo'"),
])  # fmt: skip
def test_bad_neighbours_option_refused(bad, pattern):
    with pytest.raises(ValueError, match=pattern):
        TrainConfig(**{**TINY, **bad})


def test_env_and_network_layouts():
    cfg = TrainConfig(**TINY)
    assert cfg.env_config().layout == ObsLayout(2, 3)
    assert cfg.network_config().layout == ObsLayout(2, 2)
    assert TrainConfig(**{**TINY, "neighbours": "all"}).env_config().layout == ObsLayout(2, 2)
    venv = build_env(cfg)
    assert venv.observation_space.shape == (NB0 + 2 * NBW,)
    x = venv.reset()
    assert x.shape == (venv.num_envs, NB0 + 2 * NBW) and np.all(x[:, NB0 + 4 :: NBW] == 0.0)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    out = str(tmp_path_factory.mktemp("followers") / "run")
    train(TrainConfig(**TINY, total_timesteps=256, out_dir=out))
    return os.path.join(out, "policy.npz")


def test_the_file_records_it_and_runs_in_an_env_of_one_slot_more(trained):
    pol = NumpyPolicy.load(trained)
    assert pol.meta["neighbours"] == "followers" and pol.followers_only
    assert pol.net_layout == ObsLayout(2, 2) and pol.layout == ObsLayout(2, 3)
    assert pol.weights[0][0].shape[1] == NB0 + 2 * NBW
    cfg = EnvConfig(scenario="F2-five", n_neighbours=3)
    pol.check_compatible(cfg)
    with pytest.raises(ValueError, match="n_neighbours=3"):
        pol.check_compatible(EnvConfig(scenario="F2-five", n_neighbours=2))
    b = FormationBatch(cfg, 2)
    obs = b.reset(seed=1).reshape(-1, pol.layout.dim)
    want = pol.policy_action(pol.normalize(followers_only(obs, 2)))
    np.testing.assert_array_equal(pol.act(obs), want.astype(np.float32))
    bad = dict(pol.meta, obs_layout_version=1, n_neighbours=0, obs_dim=15)
    bad.pop("obs_names")
    with pytest.raises(ValueError, match="meta neighbours 'followers' needs obs_layout_version 2"):
        validate_meta(bad)
    with pytest.raises(ValueError, match="meta neighbours must be one of"):
        validate_meta(dict(pol.meta, neighbours="some"))


@pytest.mark.parametrize("sensing", ["ideal", "scanner+acoustic"])
def test_evaluate_runs_it_on_its_own_layout(trained, sensing):
    rows = evaluate([f"fo={trained}", "lyapunov-3in"], ["F2-five"], [0], duration=1.0, sensing=sensing)
    fo = [r for r in rows if r["controller"] == "fo"]
    assert len(fo) == 1 and fo[0]["obs_layout"] == 2 and fo[0]["n_neighbours"] == 3
    assert np.isfinite(fo[0]["return"])
    pol = load_policy(trained, EnvConfig(sensing=sensing), policy_input="estimated")
    assert pol.layout == ObsLayout(2, 3)
    with open(trained.replace("policy.npz", "config.json")) as fh:
        assert json.load(fh)["neighbours"] == "followers"
