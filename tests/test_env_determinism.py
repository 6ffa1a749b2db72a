"""Bit-identical trajectories: repeated runs, pickling, subprocesses, and every view of FormationBatch."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import auvform_env
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from baselines.brains import LyapunovFollower

STEPS = 1000


def _obs_array(env, obs):
    return np.stack([obs[a] for a in env.possible_agents])


def _policy(config, seed):
    """Baseline plus noise: stays in formation for long runs, exercises clipping (|action| up to ~1.4)."""
    brain = LyapunovFollower("three-input", config=config)
    rng = np.random.default_rng(seed)

    def act(obs):  # obs (M, 15) -> (M, 3)
        return brain.act(obs) + rng.uniform(-0.4, 0.4, size=(obs.shape[0], 3))

    return act


def _run_parallel(name, seed, steps, policy_seed=0, **options):
    """Records obs/reward/info of a ParallelEnv run (auto-resets with reset() when an episode ends)."""
    env = auvform_env.parallel_env(name, **options)
    act = _policy(env.config, policy_seed)
    obs, _ = env.reset(seed=seed)
    rec = [_obs_array(env, obs)]
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
            rec.append(_obs_array(env, obs))
            continue
        a = act(_obs_array(env, obs))
        obs, rew, term, trunc, info = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
        rec.append(_obs_array(env, obs))
        rec.append(np.array([rew[ag] for ag in env.possible_agents]))
        rec.append(np.array([[v for v in info[ag].values()] for ag in env.possible_agents], dtype=float))
    return rec


def _assert_same(r1, r2):
    assert len(r1) == len(r2)
    for k, (x, y) in enumerate(zip(r1, r2)):
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), f"first difference at record {k}"


@pytest.mark.parametrize("name", ["random", "F4"])
def test_parallel_env_repeatable(name):
    r1 = _run_parallel(name, 11, STEPS)
    r2 = _run_parallel(name, 11, STEPS)
    _assert_same(r1, r2)
    assert len(r1) >= 3 * STEPS


def test_parallel_env_seeds_differ():
    r1 = _run_parallel("random", 1, 5)
    r2 = _run_parallel("random", 2, 5)
    assert r1[0].tobytes() != r2[0].tobytes()


def test_reset_with_same_seed_repeats_on_one_env():
    env = auvform_env.parallel_env("random")
    o1 = _obs_array(env, env.reset(seed=7)[0])
    o_next = _obs_array(env, env.reset()[0])  # continues the generator: a new scenario
    o2 = _obs_array(env, env.reset(seed=7)[0])
    assert o1.tobytes() == o2.tobytes()
    assert o1.tobytes() != o_next.tobytes()


def _run_batch(batch, steps, seed, policy_seed=0):
    act = _policy(batch.config, policy_seed)
    B, N = batch.num_envs, batch.n
    obs = batch.reset(seed=seed)
    rec = [obs]
    ends = 0
    for _ in range(steps):
        obs, rew, term, trunc, info = batch.step(act(obs.reshape(-1, batch.layout.dim)).reshape(B, N, 3))
        rec += [obs, rew, term, trunc, info["U2"], info["position_error"]]
        ended = term | trunc
        if ended.any():
            ends += int(ended.sum())
            batch.reset_envs(ended)
            obs = batch.obs.copy()
            rec.append(obs)
    return rec, ends


def test_batch_repeatable_with_auto_reset():
    cfg = EnvConfig.from_options(scenario="random", duration=4.0)  # 200 steps: several episodes per env
    r1, ends = _run_batch(FormationBatch(cfg, 8), STEPS, seed=5)
    r2, _ = _run_batch(FormationBatch(cfg, 8), STEPS, seed=5)
    _assert_same(r1, r2)
    assert ends >= 8 * 4


def _continue(env, steps, policy_seed):
    act = _policy(env.config, policy_seed)
    rec = []
    obs = {a: env.batch.obs[0, i] for i, a in enumerate(env.possible_agents)}
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
        a = act(_obs_array(env, obs))
        obs, rew, term, trunc, info = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
        rec += [_obs_array(env, obs), np.array(list(rew.values()))]
    return rec


@pytest.mark.parametrize("name", ["random", "disturbance"])
def test_pickle_round_trip_mid_episode(name):
    # duration 6 s: the continuation crosses an episode end, so the pickled RNG state is exercised too
    env = auvform_env.parallel_env(name, duration=6.0)
    env.reset(seed=21)
    _continue(env, 150, policy_seed=1)
    clone = pickle.loads(pickle.dumps(env))
    assert clone is not env and clone.batch is not env.batch
    a = _continue(env, 600, policy_seed=2)
    b = _continue(clone, 600, policy_seed=2)
    _assert_same(a, b)


def test_pickle_round_trip_batch():
    cfg = EnvConfig.from_options(scenario="random", random={"n_followers": 4})
    batch = FormationBatch(cfg, 6)
    batch.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(50):
        _, _, te, tr, _ = batch.step(rng.uniform(-1, 1, (6, 4, 3)))
        batch.reset_envs(te | tr)
    clone = pickle.loads(pickle.dumps(batch))
    acts = rng.uniform(-1, 1, (300, 6, 4, 3))
    for k in range(300):
        o1, r1, t1, u1, _ = batch.step(acts[k])
        o2, r2, t2, u2, _ = clone.step(acts[k])
        assert o1.tobytes() == o2.tobytes() and r1.tobytes() == r2.tobytes(), k
        assert np.array_equal(t1, t2) and np.array_equal(u1, u2)
        if (t1 | u1).any():
            batch.reset_envs(t1 | u1)
            clone.reset_envs(t1 | u1)


_SCRIPT = textwrap.dedent(
    """
    import hashlib, sys
    import numpy as np
    import auvform_env

    def run(name, seed, steps):
        env = auvform_env.parallel_env(name)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(seed + 1)
        h = hashlib.sha256()
        for _ in range(steps):
            if not env.agents:
                obs, _ = env.reset()
            x = np.stack([obs[a] for a in env.possible_agents])
            h.update(x.tobytes())
            a = rng.uniform(-1.5, 1.5, size=x.shape[:1] + (3,))
            obs, rew, term, trunc, info = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
            h.update(np.array([rew[ag] for ag in env.possible_agents]).tobytes())
        return h.hexdigest()

    if __name__ == "__main__":
        print(run(sys.argv[1], int(sys.argv[2]), int(sys.argv[3])))
    """
)


@pytest.mark.parametrize("name", ["random", "F2-1"])
def test_subprocess_same_hash(name, tmp_path):
    script = tmp_path / "run_hash.py"
    script.write_text(_SCRIPT)
    ns = {}
    exec(compile(_SCRIPT.replace('if __name__ == "__main__":', "if False:"), str(script), "exec"), ns)
    here = ns["run"](name, 42, 400)
    envvars = dict(os.environ, PYTHONHASHSEED="12345")
    out = subprocess.run(
        [sys.executable, str(script), name, "42", "400"], capture_output=True, text=True, env=envvars, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == here
    other = ns["run"](name, 43, 400)
    assert other != here


@pytest.mark.parametrize("name", ["F4", "sine"])
def test_parallel_env_equals_batch_named(name):
    """Every env of a B = 3 batch of a named scenario equals a ParallelEnv fed the same actions."""
    B = 3
    batch = FormationBatch(EnvConfig.from_options(scenario=name), B)
    envs = [auvform_env.parallel_env(name) for _ in range(B)]
    bo = batch.reset(seed=0)
    po = [_obs_array(e, e.reset(seed=b)[0]) for b, e in enumerate(envs)]
    acts = [_policy(batch.config, b) for b in range(B)]
    for k in range(STEPS):
        a = np.stack([acts[b](po[b]) for b in range(B)])
        bo, br, bt, bu, binfo = batch.step(a)
        for b, e in enumerate(envs):
            obs, rew, term, trunc, info = e.step({ag: a[b, i] for i, ag in enumerate(e.possible_agents)})
            po[b] = _obs_array(e, obs)
            assert po[b].tobytes() == bo[b].tobytes(), (k, b)
            assert np.array([rew[ag] for ag in e.possible_agents]).tobytes() == br[b].tobytes()
            assert term["follower_0"] == bt[b] and trunc["follower_0"] == bu[b]
            assert [info[ag]["U2"] for ag in e.possible_agents] == binfo["U2"][b].tolist()
        assert not (bt | bu).any()


def test_parallel_env_equals_env0_of_batch_random():
    """FormationBatch seeds env b from SeedSequence(seed).spawn(B)[b]; child 0 is the same for every B."""
    batch = FormationBatch(EnvConfig.from_options(scenario="random"), 5)
    env = auvform_env.parallel_env("random")
    for seed in (0, 9):
        bo = batch.reset(seed=seed)
        po = _obs_array(env, env.reset(seed=seed)[0])
        assert bo[0].tobytes() == po.tobytes()
        assert batch.scenarios[0] == env.batch.scenarios[0]
        rng = np.random.default_rng(seed)
        for k in range(STEPS):
            a = rng.uniform(-1.2, 1.2, size=(5, batch.n, 3))
            a[0] = LyapunovFollower(config=batch.config).act(bo[0]) + 0.2 * a[0]
            bo, br, bt, bu, _ = batch.step(a)
            obs, rew, term, trunc, _ = env.step({ag: a[0, i] for i, ag in enumerate(env.possible_agents)})
            assert _obs_array(env, obs).tobytes() == bo[0].tobytes(), k
            assert np.array(list(rew.values())).tobytes() == br[0].tobytes()
            if not env.agents:
                assert bt[0] or bu[0]
                break
            if (bt | bu).any():
                ended = bt | bu
                assert not ended[0]
                batch.reset_envs(ended)
                bo = batch.obs.copy()


# ---------------------------------------------------------------------------- SB3 adapter
sb3_vec = pytest.importorskip("agents.sb3_vec")


def test_sb3_adapter_equals_parallel_env():
    name, B = "F2-1", 3
    cfg = EnvConfig.from_options(scenario=name)
    venv = sb3_vec.FormationVecEnv(cfg, B)
    N = venv.n
    envs = [auvform_env.parallel_env(name) for _ in range(B)]
    venv.seed(4)
    vo = venv.reset()
    po = [_obs_array(e, e.reset(seed=b)[0]) for b, e in enumerate(envs)]
    assert vo.shape == (B * N, cfg.layout.dim) and venv.observation_space == cfg.layout.space()
    assert vo.tobytes() == np.concatenate(po).tobytes()
    act = _policy(cfg, 0)
    ends = 0
    for k in range(STEPS):
        a = act(vo)
        vo, vr, vd, vinfo = venv.step(a)
        for b, e in enumerate(envs):
            obs, rew, term, trunc, _ = e.step({ag: a[b * N + i] for i, ag in enumerate(e.possible_agents)})
            mine = vo[b * N : (b + 1) * N]
            assert np.array(list(rew.values()), dtype=np.float32).tobytes() == vr[b * N : (b + 1) * N].tobytes()
            ended = term["follower_0"] or trunc["follower_0"]
            assert vd[b * N : (b + 1) * N].tolist() == [ended] * N
            if ended:  # the adapter reset this scenario in the same step (F2-1's baseline collides now and then)
                ends += 1
                final = _obs_array(e, obs)
                for j in range(N):
                    assert vinfo[b * N + j]["terminal_observation"].tobytes() == final[j].tobytes()
                    assert vinfo[b * N + j]["TimeLimit.truncated"] == (trunc["follower_0"] and not term["follower_0"])
                obs, _ = e.reset()
            assert _obs_array(e, obs).tobytes() == mine.tobytes(), (k, b)
    assert ends <= B * 20


def test_sb3_terminal_observation_on_truncation():
    name, B = "F1", 2
    cfg = EnvConfig.from_options(scenario=name, duration=0.5)  # 25 steps
    venv = sb3_vec.FormationVecEnv(cfg, B)
    N = venv.n
    ref = auvform_env.parallel_env(name, duration=0.5)
    ro, _ = ref.reset(seed=0)
    first = _obs_array(ref, ro)
    venv.seed(0)
    vo = venv.reset()
    rng = np.random.default_rng(1)
    for k in range(25):
        a = rng.uniform(-1, 1, size=(N, 3))
        acts = np.tile(a, (B, 1))
        vo, vr, vd, vinfo = venv.step(acts)
        ro, _, rterm, rtrunc, _ = ref.step({ag: a[i] for i, ag in enumerate(ref.possible_agents)})
        if k < 24:
            assert not vd.any() and all(not d for d in vinfo)
    assert rtrunc["follower_0"] and not rterm["follower_0"]
    final = _obs_array(ref, ro)
    assert vd.all()
    for b in range(B):
        for j in range(N):
            info = vinfo[b * N + j]
            assert info["TimeLimit.truncated"] is True
            assert np.array_equal(info["terminal_observation"], final[j])
            # the returned observation is the first of the next episode (same-step reset)
            assert np.array_equal(vo[b * N + j], first[j])
    # the next step carries on normally
    vo, vr, vd, vinfo = venv.step(np.zeros((B * N, 3), np.float32))
    assert not vd.any()


def test_sb3_terminal_observation_on_termination():
    cfg = EnvConfig.from_options(scenario="F1", lost_bound=1.0)  # followers start 3-4 m off: lost at once
    venv = sb3_vec.FormationVecEnv(cfg, 2)
    venv.seed(0)
    venv.reset()
    vo, vr, vd, vinfo = venv.step(np.zeros((4, 3), np.float32))
    assert vd.all()
    for info in vinfo:
        assert info["TimeLimit.truncated"] is False
        assert info["terminal_observation"].shape == (cfg.layout.dim,)
        assert np.hypot(*info["terminal_observation"][:2]) > 0.5


def test_sb3_seed_honoured():
    cfg = EnvConfig.from_options(scenario="random")

    def first_obs(seed):
        venv = sb3_vec.FormationVecEnv(cfg, 4)
        venv.seed(seed)
        return venv.reset(), [s.summary() for s in venv.batch.scenarios]

    a, sa = first_obs(10)
    b, sb = first_obs(10)
    c, sc = first_obs(11)
    assert a.tobytes() == b.tobytes() and sa == sb
    assert a.tobytes() != c.tobytes() and sa != sc
    # seed() applies to the next reset only, on the same instance too
    venv = sb3_vec.FormationVecEnv(cfg, 4)
    venv.seed(10)
    assert venv.reset().tobytes() == a.tobytes()
    assert venv.reset().tobytes() != a.tobytes()
    venv.seed(10)
    assert venv.reset().tobytes() == a.tobytes()
