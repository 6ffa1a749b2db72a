"""Behaviour fingerprint of the default world: closed loops and env reward sequences.

``python tests/fingerprint.py OUT.npz`` records, with the code of the checkout it runs in:

- every registered scenario's continuous-time closed loop (both laws x both limits; plus the
  leader recovery on the realistic half), sampled every 0.5 s over the whole duration: states,
  forces, errors;
- every registered scenario (and the random family, two seeds) through the PettingZoo
  ParallelEnv with default options for a whole episode under the three-input brain plus
  seeded noise (clipping exercised): the reward of every step and the last observation;
- the force-mode env and the Gymnasium vector env (random family, B = 16, autoreset) with
  seeded random actions.

``tests/test_fingerprint.py`` re-runs this and compares with the file recorded on main
e66f757 (``tests/data/fingerprint_e66f757.npz``) to 1e-12 relative: a refactor that changes
behaviour with default options fails it.
"""

from __future__ import annotations

import sys

import numpy as np

VEC_STEPS = 400


def closed_loop_records() -> dict:
    from auvform_env.scenarios import SCENARIOS
    from baselines.closed_loop import simulate

    out = {}
    for name, s in SCENARIOS.items():
        for law in ("three-input", "paper"):
            for lim, rec in (("none", False), ("realistic", False), ("realistic", True)):
                tr = simulate(s, law=law, limits=lim, record_dt=0.5, leader_recovery=rec)
                key = f"cl/{name}/{law}/{lim}/{int(rec)}"
                out[key + "/state"] = np.concatenate([tr.poses, tr.velocities], -1)
                out[key + "/forces"] = tr.forces
                out[key + "/errors"] = tr.errors
    return out


def _brain_with_noise(config, seed):
    from baselines.brains import LyapunovFollower

    brain = LyapunovFollower("three-input", config=config)
    rng = np.random.default_rng(seed)
    return lambda obs: brain.act(obs) + rng.uniform(-0.3, 0.3, size=(obs.shape[0], 3))


def env_records() -> dict:
    import gymnasium as gym

    import auvform_env
    from auvform_env.scenarios import SCENARIOS

    out = {}
    cases = [(n, 0, {}) for n in SCENARIOS] + [("random", 0, {}), ("random", 1, {})]
    cases += [("F1", 0, {"limits": "realistic"}), ("F4", 0, {"action_mode": "force"})]
    for name, seed, opts in cases:
        env = auvform_env.parallel_env(name, **opts)
        act = _brain_with_noise(env.config, seed)
        obs, _ = env.reset(seed=seed)
        rewards = []
        while env.agents:
            o = np.stack([obs[a] for a in env.possible_agents])
            a = act(o)
            obs, rew, _, _, _ = env.step({ag: a[i] for i, ag in enumerate(env.possible_agents)})
            rewards.append([rew[ag] for ag in env.possible_agents])
        key = f"env/{name}/{seed}/" + ",".join(f"{k}={v}" for k, v in sorted(opts.items()))
        out[key + "/reward"] = np.asarray(rewards)
        # layout 2 (the default since 0.3) begins with layout 1's 15 entries, which must not change
        out[key + "/last_obs"] = np.stack([obs[a][:15] for a in env.possible_agents]).astype(float)
    vec = gym.make_vec("AUVFormation-v0", num_envs=16, vectorization_mode="vector_entry_point")
    obs, _ = vec.reset(seed=3)
    rng = np.random.default_rng(3)
    rew = []
    for _ in range(VEC_STEPS):
        obs, r, term, trunc, _ = vec.step(rng.uniform(-1.2, 1.2, (16, 3)).astype(np.float32))
        rew.append(r)
    out["vec/reward"] = np.asarray(rew)
    out["vec/last_obs"] = obs[:, :15].astype(float)
    return out


def records() -> dict:
    return {**closed_loop_records(), **env_records()}


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **records())
    print(f"wrote {sys.argv[1]}")
