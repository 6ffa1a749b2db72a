"""Policies trained under ideal sensing, evaluated under sensing, read the three-input law's leader estimate
(``NumpyPolicy.estimating``; ``auvform evaluate --policy-input estimated``, the default): the reconstruction is
layout 1's observation of the estimate, a residual's law and network read one estimator, ideal sensing is
untouched, and on F1 under the scanner the estimate gives the shipped residual the law's precision."""

from __future__ import annotations

import os

import numpy as np
import pytest

from agents.evaluate import evaluate, load_policy, make_controller
from agents.policy import NumpyPolicy, outside_envelope, residual_action
from auvform_env import parallel_env
from auvform_env.config import EnvConfig
from auvform_env.observe import OBS_HIGH, OBS_LOW
from auvform_env.perceive import ObsLayout
from baselines.brains import LyapunovFollower
from baselines.estimators import Estimate, estimated_observation

# layout-1 policies trained under ideal sensing (the ppo and residual shipped until session 10)
DATA = os.path.join(os.path.dirname(__file__), "data")
RESIDUAL = os.path.join(DATA, "layout1_residual_velocity.npz")
PPO = os.path.join(DATA, "layout1_ppo_velocity.npz")


def _rollout_obs(sensing, steps=60, seed=3):
    """Layout-2 (K = 3) observations of F1's followers over ``steps`` steps of the three-input law."""
    cfg = EnvConfig(sensing=sensing)
    env = parallel_env("F1", sensing=sensing)
    law = LyapunovFollower("three-input", config=cfg)
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        o = np.stack([obs[a] for a in env.agents])
        out.append(o)
        act = law.act(o)
        obs, *_ = env.step({a: act[i] for i, a in enumerate(env.agents)})
    return out


def test_estimated_observation_of_an_exact_estimate_is_the_observation():
    rng = np.random.default_rng(0)
    obs = rng.uniform(-3, 3, (64, 19)).astype(np.float32)
    psi, phi_d = rng.uniform(-np.pi, np.pi, (2, 64))
    obs[:, 3], obs[:, 4], obs[:, 12], obs[:, 13] = np.sin(psi), np.cos(psi), np.sin(phi_d), np.cos(phi_d)
    obs[:, 11] = np.abs(obs[:, 11])
    o = obs.astype(float)
    est = Estimate(o[:, 0], o[:, 1], o[:, 2], np.arctan2(o[:, 3], o[:, 4]), np.arctan2(o[:, 12], o[:, 13]), o[:, 8],
                   o[:, 9], o[:, 10], o[:, 14], o[:, 11], np.zeros(64, bool))  # fmt: skip
    x = estimated_observation(obs, est)
    assert x.dtype == np.float32 and x.shape == (64, 15)
    np.testing.assert_allclose(x, obs[:, :15], rtol=0, atol=2e-7)
    far = est._replace(ex=np.full(64, 1e3), u=np.full(64, -1e3))  # clipped to layout 1's bounds
    x = estimated_observation(obs, far)
    assert np.all(x[:, 0] == OBS_HIGH[0]) and np.all(x[:, 8] == OBS_LOW[8])


def test_ideal_sensing_is_untouched():
    cfg = EnvConfig(obs_layout=1)
    pol = load_policy(RESIDUAL, cfg)
    assert not pol.estimated and pol.layout == ObsLayout(1, 0) and pol._estimator is None
    raw = load_policy(RESIDUAL, cfg, policy_input="raw")
    obs = np.random.default_rng(1).uniform(-1, 1, (5, 15)).astype(np.float32)
    np.testing.assert_array_equal(pol.act(obs), raw.act(obs))


@pytest.mark.parametrize("path", [RESIDUAL, PPO], ids=["residual", "ppo"])
def test_under_sensing_the_network_reads_the_estimate(path):
    cfg = EnvConfig(sensing="scanner")
    pol = load_policy(path, cfg)
    assert pol.estimated and pol.layout == ObsLayout(2, 3) and pol.net_layout == ObsLayout(1, 0)
    assert pol.config.sensing.mode == "scanner" and pol.config.layout == ObsLayout(2, 3)
    # an independent law on the same observations: its estimate, fed to the bare network, gives the same actions
    law = LyapunovFollower("three-input", config=pol.config)
    net = NumpyPolicy.load(path)  # the file as it is: no estimator of its own
    pol.reset(0)
    n_outside = 0
    for t, obs in enumerate(_rollout_obs("scanner")):
        base, est = law.act_and_estimate(obs)
        a = pol.act(obs)
        x = estimated_observation(obs, est)
        if net.action_repeat == 1 or t % net.action_repeat == 0:
            held = net.policy_action(net.normalize(x))
        want = held
        if net.residual:
            out = outside_envelope(x, net.obs_mean, net.obs_var, net.obs_eps, net.obs_clip)
            n_outside += int(out.sum())
            want = residual_action(base, np.where(out[:, None], 0.0, held), net.residual_scale, x, net.residual_gate,
                                   margin_m=net.residual_gate)  # fmt: skip
        want = np.where(est.hold[:, None], 0.0, want).astype(np.float32)
        np.testing.assert_array_equal(a, want)
    if net.residual:  # the start transient leaves the envelope: both branches of the rule were compared
        assert 0 < n_outside < 0.5 * 60 * 5, n_outside


def _far_rows(pol, n=4):
    """Layout-2 rows for ``pol``: the normaliser's mean (inside the envelope), and the same with e_x 10.5
    training standard deviations out (outside), alternating."""
    x = np.tile(pol.obs_mean[: pol.net_layout.dim], (n, 1))
    x[1::2, 0] += 10.5 * np.sqrt(pol.obs_var[0] + pol.obs_eps)
    return x


def test_outside_envelope_is_the_normaliser_clip_on_the_own_state():
    net = NumpyPolicy.load(RESIDUAL)
    x = _far_rows(net)
    np.testing.assert_array_equal(outside_envelope(x, net.obs_mean, net.obs_var, net.obs_eps, net.obs_clip),
                                  [False, True, False, True])  # fmt: skip
    sd = np.sqrt(net.obs_var[2] + net.obs_eps)
    x[:, 2] = net.obs_mean[2] + np.array([-10.01, -9.99, 9.99, 10.01]) * sd
    x[:, 0] = net.obs_mean[0]
    np.testing.assert_array_equal(outside_envelope(x, net.obs_mean, net.obs_var, net.obs_eps, net.obs_clip),
                                  [True, False, False, True])  # fmt: skip
    wide = np.hstack([np.tile(net.obs_mean, (2, 1)), np.full((2, 4), 1e6)])  # beyond entry 15: not read
    assert not outside_envelope(wide, np.r_[net.obs_mean, np.zeros(4)], np.r_[net.obs_var, np.ones(4)],
                                net.obs_eps, net.obs_clip).any()  # fmt: skip


def test_under_sensing_a_residual_outside_its_envelope_is_the_law_and_under_ideal_it_is_not():
    """The rule of ``NumpyPolicy.estimating``: with the leader estimate put far from the follower (rows 1, 3:
    e_x 30 standard deviations out), the residual's action is the law's exactly; inside it (rows 0, 2, 1 m out)
    the correction is added. Under ideal sensing the same policy keeps its correction everywhere."""
    pol = load_policy(RESIDUAL, EnvConfig(sensing="acoustic"))
    assert pol.estimated and pol.residual
    obs = np.repeat(_rollout_obs("acoustic", steps=150)[-1][:1], 4, axis=0)  # 3 s in: a message was received
    law = LyapunovFollower("three-input", config=pol.config)
    base, est = law.act_and_estimate(obs)
    assert not est.hold.any()
    sd = np.sqrt(pol.obs_var[0])
    assert 1.0 < 10 * sd  # rows 0, 2: 1 m out, beyond the gate's margin, within the envelope
    far = est._replace(ex=est.ex + np.array([1.0, 30.0 * sd, 1.0, 30.0 * sd]))
    x = estimated_observation(obs, far)
    out = outside_envelope(x, pol.obs_mean, pol.obs_var, pol.obs_eps, pol.obs_clip)
    np.testing.assert_array_equal(out, [False, True, False, True])
    base = np.array([[0.2, -0.1, 0.3], [1.0, 1.0, 1.0], [-0.4, 0.5, 0.0], [-1.0, 0.2, -1.0]])
    pol._baseline.act_and_estimate = lambda o: (base, far)  # the law's part, fixed: the rule is what is tested
    pol.reset(0)
    a = pol.act(obs)
    net = NumpyPolicy.load(RESIDUAL)
    learned = net.policy_action(net.normalize(x))
    np.testing.assert_array_equal(a[1::2], base[1::2].astype(np.float32))
    want = residual_action(base, learned, net.residual_scale, x, net.residual_gate, margin_m=net.residual_gate)
    np.testing.assert_array_equal(a[::2], want[::2])
    assert np.abs(a[::2] - base[::2]).max() > 1e-3  # inside, the correction is there
    # ideal sensing: the same far rows keep the learned correction
    ideal = load_policy(RESIDUAL, EnvConfig(obs_layout=1))
    assert not ideal.estimated
    ideal.reset(0)
    a = ideal.act(x)
    law1 = LyapunovFollower("three-input", config=EnvConfig(obs_layout=1)).act(x)
    np.testing.assert_array_equal(a, residual_action(law1, net.policy_action(net.normalize(x)), net.residual_scale,
                                                     x, net.residual_gate))  # fmt: skip
    assert np.abs(a[1::2] - law1[1::2]).max() > 1e-3


def test_estimating_refuses_what_it_cannot_do(tmp_path):
    pol = NumpyPolicy.load(RESIDUAL)
    with pytest.raises(ValueError, match="trained under ideal sensing in an env with sensing"):
        pol.estimating(EnvConfig())  # ideal env: nothing to estimate
    with pytest.raises(ValueError, match="policy_input must be one of estimated, raw"):
        load_policy(RESIDUAL, EnvConfig(sensing="scanner"), policy_input="filtered")
    with pytest.raises(ValueError, match="policy_input must be one of"):
        make_controller("residual", EnvConfig(sensing="scanner"), policy_input="")


def test_bound_again_after_estimating_it_reads_its_own_layout():
    pol = load_policy(RESIDUAL, EnvConfig(sensing="scanner"))
    assert pol.estimated and pol.layout == ObsLayout(2, 3)
    ideal = EnvConfig(obs_layout=1)
    pol.bind(ideal)
    assert not pol.estimated and pol.layout == ObsLayout(1, 0) and pol._estimator is None
    fresh = load_policy(RESIDUAL, ideal)
    obs = np.random.default_rng(2).uniform(-1, 1, (4, 15)).astype(np.float32)
    pol.reset(0)
    fresh.reset(0)
    np.testing.assert_array_equal(pol.act(obs), fresh.act(obs))


def test_raw_input_keeps_the_file_layout():
    pol = load_policy(RESIDUAL, EnvConfig(sensing="scanner"), policy_input="raw")
    assert not pol.estimated and pol.layout == ObsLayout(1, 0)


def test_the_estimate_gives_the_residual_the_law_precision_under_the_scanner():
    """F1@realistic under the scanner, 20 s, seeds 0-1: on the raw sensed values (zero leader velocities, held
    poses) the layout-1 residual is far worse than the law (0.41 against 0.16 m on full episodes); on the estimate
    it is within 15 % of the law."""
    kw = dict(scenarios=["F1"], seeds=[0, 1], sensing="scanner", duration=20.0, init_noise=0.5)
    rows = evaluate(["lyapunov-3in", "residual=" + RESIDUAL], **kw)
    raw = evaluate(["residual=" + RESIDUAL], policy_input="raw", **kw)

    def mean(rs, c):
        return float(np.mean([r["steady_rms_m"] for r in rs if r["controller"] == c]))

    law, est, unest = mean(rows, "lyapunov-3in"), mean(rows, "residual"), mean(raw, "residual")
    assert all(r["obs_layout"] == 2 for r in rows) and all(r["obs_layout"] == 1 for r in raw)
    assert est <= 1.15 * law, (est, law)
    assert unest > 1.5 * est, (unest, est)


def test_evaluation_cli_takes_policy_input(tmp_path, capsys):
    from agents.evaluate import main

    out = tmp_path / "ev"
    assert main(["--controllers", "residual=" + RESIDUAL, "--scenarios", "F1", "--seeds", "0", "--duration", "1",
                 "--sensing", "acoustic", "--policy-input", "raw", "--out", str(out)]) == 0  # fmt: skip
    import json

    meta = json.loads((out / "eval_meta.json").read_text())
    assert meta["policy_input"] == "raw" and meta["policies"]["residual"]["input"] == "observed"
    assert main(["--policy-input", "bogus"]) == 2
    err = capsys.readouterr().err
    assert "argument --policy-input: invalid choice: 'bogus' (choose from 'estimated', 'raw')" in err



def test_under_acoustic_the_shipped_residual_follows_the_law_after_a_message_jump():
    """F3-1@none seed 4 under "acoustic": a message at 51.1 s moves the leader estimate by 4.7 m. Without the
    envelope rule the shipped residual then cancelled the law's yaw rate, `residual+cbf` ended at 6.1 m steady
    RMS and the unfiltered residual collided; with it both stay within 10 % of `lyapunov-3in+cbf` (2.07 m)."""
    rows = evaluate(["lyapunov-3in+cbf", "residual+cbf", "residual"], ["F3-1@none"], [4], init_noise=0.5,
                    sensing="acoustic")  # fmt: skip
    got = {r["controller"]: r for r in rows}
    assert not any(r["collision"] or r["terminated_early"] for r in rows), rows
    law = got["lyapunov-3in+cbf"]["steady_rms_m"]
    assert 1.0 < law < 3.0, law  # the law itself is metres off: the leader is known by modem only
    for c in ("residual+cbf", "residual"):
        assert got[c]["steady_rms_m"] <= 1.1 * law, (c, got[c]["steady_rms_m"], law)


def test_residual_gate_margin_keeps_the_law_within_it_and_is_the_training_gate_at_zero():
    """residual_action's margin_m: the law's action exactly while |e_xy| <= margin, tanh((|e| - margin) / gate)
    of the correction beyond it; margin 0 is the training's tanh(|e| / gate) bit for bit."""
    rng = np.random.default_rng(4)
    base = rng.uniform(-0.5, 0.5, (6, 3))
    learned = rng.uniform(-1, 1, (6, 3))
    obs = np.zeros((6, 15))
    obs[:, 0] = [0.0, 0.1, 0.29, 0.31, 0.8, 3.0]
    obs[:, 1] = [0.0, -0.1, 0.05, 0.0, 0.2, 0.0]
    e = np.hypot(obs[:, 0], obs[:, 1])
    a = residual_action(base, learned, 0.7, obs, gate_m=0.3, margin_m=0.3)
    inside = e <= 0.3
    np.testing.assert_array_equal(a[inside], base[inside].astype(np.float32))
    g = np.tanh((e[~inside] - 0.3) / 0.3)[:, None]
    np.testing.assert_allclose(a[~inside], np.clip(base[~inside] + g * 0.7 * learned[~inside], -1, 1), atol=1e-6)
    assert np.abs(a[~inside] - base[~inside]).max() > 0.1
    old = np.clip(base + 0.7 * learned * np.tanh(e / 0.3)[:, None], -1, 1).astype(np.float32)
    np.testing.assert_array_equal(residual_action(base, learned, 0.7, obs, gate_m=0.3), old)
    np.testing.assert_array_equal(residual_action(base, learned, 0.7, obs, gate_m=0.3, margin_m=0.0), old)


def test_the_gate_margin_is_set_under_sensing_alone():
    """estimating() moves an ideal-trained residual's gate out by its width; ideal sensing, and bind() again,
    keep the training's gate."""
    pol = load_policy(RESIDUAL, EnvConfig(sensing="scanner+acoustic"))
    assert pol.estimated and pol.residual_gate > 0 and pol.gate_margin == pol.residual_gate
    assert load_policy(RESIDUAL, EnvConfig(obs_layout=1)).gate_margin == 0.0
    assert load_policy(RESIDUAL, EnvConfig(sensing="scanner"), policy_input="raw").gate_margin == 0.0
    assert pol.bind(EnvConfig(obs_layout=1)).gate_margin == 0.0
