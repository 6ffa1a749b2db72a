"""Reliability contract, property-based: whatever a user passes, the library either runs with every
observation and reward finite, or raises a ``ValueError``/``TypeError`` that names the field (or the
agent) at fault. Any other exception (AttributeError, OverflowError, numba TypingError, ...) or a
non-finite value fails.

Covered: every field of EnvConfig (as env options), RandomSpec (``random={...}``), Slot,
Disturbance, ParamChange, Scenario, VehicleParams, Gains and Limits; actions in every view
(ParallelEnv, single env, vector env, SB3 adapter, FormationBatch); the vector env's and the SB3
adapter's own arguments. Values: ints (huge too), floats (NaN, inf, subnormal, huge), bools,
strings, None, lists/tuples/arrays of the wrong length or dtype, dicts and nested junk, plus
near-valid values so that construction often succeeds and the run is checked for finiteness.
One environment per test is reused where the options allow (kernels compile once per process).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import auvform_env
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.gym_env import AUVFormationEnv, AUVFormationVectorEnv
from auvform_env.params import Gains, Limits, VehicleParams
from auvform_env.random_family import RandomSpec
from auvform_env.scenarios import SCENARIOS, Disturbance, ParamChange, Scenario, Slot

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
F1 = SCENARIOS["F1"]

# ----------------------------------------------------------------------------- value strategies
SPECIAL = [0, 0.0, -0.0, 1, -1, 2, 0.5, 1e-300, 5e-324, -1e-300, 1e300, -1e300, 1e6, 1e7, 1e-4, 2**63 - 1, 2**64,
           10**400, -(2**63), math.nan, math.inf, -math.inf, True, False, np.float32(0.5), np.int64(3)]  # fmt: skip
numbers = st.one_of(
    st.sampled_from(SPECIAL),
    st.floats(-10.0, 10.0),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-5, 100),
    st.integers(-(2**80), 2**80),
)
leaves = st.one_of(numbers, st.none(), st.booleans(), st.text(max_size=4),
                   st.sampled_from(["F1", "random", "none", ""]))  # fmt: skip
junk = st.recursive(
    leaves,
    lambda inner: st.one_of(
        st.lists(inner, max_size=7),
        st.lists(inner, max_size=7).map(tuple),
        st.dictionaries(st.text(max_size=3), inner, max_size=2),
        hnp.arrays(st.sampled_from([np.float64, np.float32, np.int64, np.bool_, np.complex128]),
                   hnp.array_shapes(min_dims=0, max_dims=2, max_side=4)),  # fmt: skip
    ),
    max_leaves=8,
)


def vectors(n):
    """Near-valid vectors: n (or n +- 1) numbers, mostly plausible."""
    return st.lists(st.one_of(st.floats(0.01, 1e3), numbers), min_size=max(0, n - 1), max_size=n + 1).map(tuple)


def values_for(default):
    """Junk, or a value shaped like the field's default."""
    if isinstance(default, bool):
        like = st.booleans()
    elif isinstance(default, (int, float)):
        like = st.one_of(numbers, st.floats(0.0, 10 * abs(default) + 1), st.just(default))
    elif isinstance(default, tuple) and all(isinstance(x, (int, float)) for x in default):
        like = vectors(len(default))
    elif isinstance(default, str):
        like = st.sampled_from([default, default.upper(), "x", ""])
    else:
        like = st.just(default)
    return st.one_of(junk, like, like)


def _finite(*arrays):
    for a in arrays:
        a = np.asarray(a, dtype=float) if not isinstance(a, dict) else np.asarray(list(a.values()), dtype=float)
        assert np.isfinite(a).all(), a


def outcome(fn, names):
    """fn() runs, or raises ValueError/TypeError whose message names one of ``names``; anything else fails."""
    try:
        fn()
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        assert any(n in msg for n in names), f"{type(exc).__name__} does not name {names}: {msg}"
        event("rejected with a named error")
        return False
    event("ran, every value finite")
    return True


def _run_parallel(env, steps=3, seed=0):
    obs, _ = env.reset(seed=seed)
    _finite(*obs.values())
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        if not env.agents:
            break
        obs, rew, _, _, info = env.step({a: rng.uniform(-1.5, 1.5, 3) for a in env.agents})
        _finite(*obs.values(), rew)
        for a in info.values():
            assert all(math.isfinite(v) for v in a.values() if isinstance(v, float)), a


# ----------------------------------------------------------------------------- options records
ENV_FIELDS = [f for f in dataclasses.fields(EnvConfig) if f.name not in ("random",)]
ENV_DEFAULTS = {f.name: (f.default if f.default is not dataclasses.MISSING else None) for f in ENV_FIELDS}


@st.composite
def env_options(draw):
    opts = {}
    for name in draw(st.lists(st.sampled_from(sorted(ENV_DEFAULTS)), min_size=1, max_size=3, unique=True)):
        opts[name] = draw(values_for(ENV_DEFAULTS[name]))
    if "duration" not in opts or draw(st.booleans()):
        opts["duration"] = draw(st.sampled_from([0.1, 1.0, 60.0]))  # a short episode unless drawn
    return opts


@settings(max_examples=500, **SETTINGS)
@given(env_options())
def test_env_options(opts):
    def run():
        scenario = opts.pop("scenario", "F1")
        _run_parallel(auvform_env.parallel_env(scenario, **opts))

    outcome(run, [*opts, "scenario"])


# the edges of every valid range: the run must stay finite there too
ENV_EDGES = dict(control_dt=[1e-4, 1.0], substeps=[1, 1000], c_phi=[0.0, 1e6], c_u=[0.0, 1e6], lost_bound=[0.0, 1e6],
                 safety_radius=[0.0, 1e3], action_scale=[(1e6,) * 3, (5e-324,) * 3, None], duration=[5e-324, 0.1],
                 action_mode=["velocity", "force"], limits=[None, "none", "realistic"],
                 rmap=["exact", "printed", "robust"], leader_recovery=[True, False])  # fmt: skip
RANDOM_EDGES = dict(n_followers=[1, 64], rho_range=[(5e-324, 5e-324), (1e3, 1e3), (0.1, 1e3)],
                    min_slot_gap=[0.0, 100.0], offset_range=[(0.0, 0.0), (1e3, 1e3)],
                    leader_offset_range=[(0.0, 0.0), (1e3, 1e3)], time_varying_prob=[0.0, 1.0],
                    disturbance_prob=[0.0, 1.0], disturbance_max=[0.0, 1e7], current_max=[0.0, 10.0],
                    mass_change_prob=[0.0, 1.0], mass_factor_range=[(5e-324, 5e-324), (1e3, 1e3)],
                    duration=[5e-324, 0.06], paths=[("circle",), ("lawnmower", "ellipse")])  # fmt: skip


@st.composite
def edges(draw, table):
    names = draw(st.lists(st.sampled_from(sorted(table)), min_size=1, max_size=len(table), unique=True))
    return {n: draw(st.sampled_from(table[n])) for n in names}


@settings(max_examples=300, **SETTINGS)
@given(edges(ENV_EDGES), edges(RANDOM_EDGES), st.booleans())
def test_valid_extremes_stay_finite(env_opts, rnd, random):
    """Options at the edges of their ranges always construct, and every observation and reward is finite."""
    if random:
        rnd.setdefault("n_followers", 3)
        rnd.setdefault("duration", 0.06)
        env = auvform_env.parallel_env("random", random=rnd, **env_opts)
    else:
        env = auvform_env.parallel_env("F1", **env_opts)
    _run_parallel(env, steps=3)


RANDOM_DEFAULTS = {f.name: f.default for f in dataclasses.fields(RandomSpec)}


@settings(max_examples=600, **SETTINGS)
@given(st.lists(st.sampled_from(sorted(RANDOM_DEFAULTS)), min_size=1, max_size=2, unique=True), st.data())
def test_random_spec_fields(names, data):
    rnd = {n: data.draw(values_for(RANDOM_DEFAULTS[n]), label=n) for n in names}
    rnd.setdefault("n_followers", data.draw(st.integers(1, 6)))
    rnd.setdefault("duration", 1.0)
    seed = data.draw(st.integers(0, 2**32 - 1))
    outcome(lambda: _run_parallel(auvform_env.parallel_env("random", random=rnd), steps=2, seed=seed), list(rnd))


PARTS = {
    "Slot": (Slot, dict(rho_d=2.0, phibar=1.57, kappa=0.0, omega_s=0.0), lambda r: dict(slots=(r, F1.slots[1]))),
    "Disturbance": (Disturbance, dict(t0=0.02, t1=0.06, force=(2500.0, 2500.0, 2500.0)),
                    lambda r: dict(disturbances=(r,))),
    "ParamChange": (ParamChange, dict(t0=0.0, t1=0.06, factors=(("m11", 16.0),)), lambda r: dict(param_changes=(r,))),
    "VehicleParams": (VehicleParams, {f.name: f.default for f in dataclasses.fields(VehicleParams)},
                      lambda r: dict(vehicle=r)),
    "Gains": (Gains, {f.name: f.default for f in dataclasses.fields(Gains)}, lambda r: dict(gains=r)),
}  # fmt: skip


@settings(max_examples=700, **SETTINGS)
@given(st.sampled_from(sorted(PARTS)), st.data())
def test_scenario_parts(part, data):
    cls, defaults, into = PARTS[part]
    names = data.draw(st.lists(st.sampled_from(sorted(defaults)), min_size=1, max_size=2, unique=True))
    kw = dict(defaults, **{n: data.draw(values_for(defaults[n]), label=n) for n in names})
    if part == "ParamChange" and "factors" in names and data.draw(st.booleans()):
        kw["factors"] = ((data.draw(st.sampled_from(["m11", "N_rr", "mass", 3])), data.draw(numbers)),)
    keys = names + (["factor"] if part == "ParamChange" else []) + (["m11", "m22", "m33"] if part == "VehicleParams"
                                                                   else [])  # fmt: skip

    def run():
        rec = cls(**kw)
        _run_parallel(auvform_env.parallel_env(F1.with_options(duration=0.1, **into(rec))))

    outcome(run, keys)


SCENARIO_FIELDS = {f.name: getattr(F1, f.name) for f in dataclasses.fields(Scenario)}


@settings(max_examples=500, **SETTINGS)
@given(st.lists(st.sampled_from(sorted(SCENARIO_FIELDS)), min_size=1, max_size=2, unique=True), st.data())
def test_scenario_fields(names, data):
    kw = {}
    for n in names:
        default = SCENARIO_FIELDS[n]
        if n in ("leader0", "current"):
            v = data.draw(st.one_of(junk, vectors(len(default))), label=n)
        elif n == "followers0":
            v = data.draw(st.one_of(junk, st.lists(vectors(6), min_size=1, max_size=3).map(tuple)), label=n)
        elif n in ("slots", "disturbances", "param_changes"):
            v = data.draw(st.one_of(junk, st.just(()), st.just(list(default)), st.just((Slot(1.0, 0.0),) * 2)))
        else:
            v = data.draw(values_for(default), label=n)
        kw[n] = v
    if "duration" not in kw:
        kw["duration"] = 0.1

    def run():
        _run_parallel(auvform_env.parallel_env(Scenario(**{**SCENARIO_FIELDS, **kw})))

    outcome(run, names)


@settings(max_examples=200, **SETTINGS)
@given(st.sampled_from(["name", "force_max", "speed_max"]), st.data())
def test_limits_fields(name, data):
    default = {"name": "x", "force_max": (2000.0, 1000.0, 500.0), "speed_max": (3.5, 1.5, 1.5)}[name]
    value = data.draw(values_for(default))
    if outcome(lambda: Limits(**{name: value}), [name]):
        lim = Limits(**{name: value})
        assert not np.isnan(lim.force_array()).any() and not np.isnan(lim.speed_array()).any()


# ----------------------------------------------------------------------------- actions, every view
actions_junk = st.one_of(
    junk,
    hnp.arrays(st.sampled_from([np.float64, np.float32, np.int32, np.bool_, np.complex64, object, "U2"]),
               st.sampled_from([(3,), (2,), (4,), (1, 3), ()]), elements=None),  # fmt: skip
    hnp.arrays(np.float64, (3,), elements=st.floats(allow_nan=True, allow_infinity=True)),
    hnp.arrays(np.float32, (3,), elements=st.floats(width=32, allow_nan=False, allow_infinity=False)),
    st.lists(st.one_of(st.floats(-2, 2), st.booleans()), min_size=3, max_size=3),
)


@pytest.fixture(scope="module")
def par_env():
    return auvform_env.parallel_env("F4", duration=60.0)


@settings(max_examples=400, **SETTINGS)
@given(st.lists(actions_junk, min_size=1, max_size=2), st.data())
def test_parallel_env_actions(par_env, bad, data):
    env = par_env
    env.reset(seed=0)
    acts = {a: np.zeros(3, np.float32) for a in env.agents}
    who = data.draw(st.lists(st.sampled_from(env.agents), min_size=len(bad), max_size=len(bad), unique=True))
    for a, v in zip(who, bad):
        acts[a] = v

    def run():
        obs, rew, _, _, _ = env.step(acts)
        _finite(*obs.values(), rew)

    if outcome(run, who):  # bools are never actions, alone or beside floats
        assert not any(isinstance(v, (bool, np.bool_)) or np.asarray(v).dtype == bool for v in bad)
    else:
        msg = ""
        try:
            env.step(acts)
        except ValueError as exc:
            msg = str(exc)
        assert "(3,)" in msg or "finite" in msg, msg


@pytest.fixture(scope="module")
def single_env():
    return AUVFormationEnv(scenario="F1")


@settings(max_examples=250, **SETTINGS)
@given(actions_junk)
def test_single_env_actions(single_env, action):
    single_env.reset(seed=0)

    def run():
        obs, rew, *_ = single_env.step(action)
        _finite(obs, rew)

    outcome(run, ["action"])


@pytest.fixture(scope="module")
def vec_env():
    return AUVFormationVectorEnv(num_envs=3, scenario="F1")


batch_actions = st.one_of(
    junk,
    hnp.arrays(st.sampled_from([np.float64, np.float32, np.int64, np.bool_, np.complex128, object]),
               st.sampled_from([(3, 3), (3,), (2, 3), (3, 1, 3), (9, 3), (6, 3), (3, 2, 3), (2, 3, 3)]), elements=None),
    hnp.arrays(np.float64, (3, 3), elements=st.floats(allow_nan=True, allow_infinity=True)),
    hnp.arrays(np.float64, (6, 3), elements=st.floats(-1e300, 1e300)),
    hnp.arrays(np.float32, st.sampled_from([(3, 3), (6, 3), (3, 2, 3)]), elements=st.floats(-5, 5, width=32)),
)  # fmt: skip


@settings(max_examples=250, **SETTINGS)
@given(batch_actions)
def test_vector_env_actions(vec_env, actions):
    vec_env.reset(seed=0)

    def run():
        obs, rew, *_ = vec_env.step(actions)
        _finite(obs, rew)

    outcome(run, ["actions"])


@pytest.fixture(scope="module")
def batch():
    return FormationBatch(EnvConfig.from_options(scenario="F1"), 3)


@settings(max_examples=200, **SETTINGS)
@given(batch_actions)
def test_batch_actions(batch, actions):
    batch.reset(seed=0)

    def run():
        obs, rew, *_ = batch.step(actions)
        _finite(obs, rew)

    outcome(run, ["actions"])


@pytest.fixture(scope="module")
def sb3_env():
    pytest.importorskip("stable_baselines3")
    from agents.sb3_vec import FormationVecEnv

    return FormationVecEnv(EnvConfig.from_options(scenario="F1"), num_scenarios=3)  # 6 SB3 envs


@settings(max_examples=200, **SETTINGS)
@given(batch_actions)
def test_sb3_adapter_actions(sb3_env, actions):
    sb3_env.reset()

    def run():
        obs, rew, *_ = sb3_env.step(actions)
        _finite(obs, rew)

    outcome(run, ["actions"])


@settings(max_examples=150, **SETTINGS)
@given(st.sampled_from(["vector", "sb3"]), st.one_of(junk, st.integers(-3, 3)), st.one_of(junk, st.integers(-2, 3)))
def test_vector_arguments(kind, n, max_steps):
    if kind == "vector":
        names = ["num_envs", "max_episode_steps"]
        fn = lambda: AUVFormationVectorEnv(num_envs=n, max_episode_steps=max_steps)  # noqa: E731
    else:
        pytest.importorskip("stable_baselines3")
        from agents.sb3_vec import FormationVecEnv

        names = ["num_scenarios"]
        fn = lambda: FormationVecEnv(EnvConfig(scenario="F1"), num_scenarios=n)  # noqa: E731
    outcome(fn, names)


def test_order_errors_are_runtime_errors():
    from agents.sb3_vec import FormationVecEnv

    env = auvform_env.parallel_env("F1", render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="before reset"):
        env.render()
    with pytest.raises(RuntimeError, match="before reset"):
        AUVFormationEnv(render_mode="rgb_array").render()
    with pytest.raises(RuntimeError, match="before reset"):
        AUVFormationVectorEnv(num_envs=2, render_mode="rgb_array").render()
    with pytest.raises(RuntimeError, match="reset"):
        AUVFormationVectorEnv(num_envs=2).step(np.zeros((2, 3)))
    venv = FormationVecEnv(EnvConfig(scenario="F1"), num_scenarios=2)
    venv.reset()
    with pytest.raises(RuntimeError, match="step_async"):
        venv.step_wait()


# ----------------------------------------------------------------------------- no silent acceptance
def _in(lo, hi, lo_open=False, integer=False):
    """The documented valid set of a scalar field: a number (never a bool) within the bounds."""

    def ok(v):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            return False
        if integer and not isinstance(v, (int, np.integer)):
            return False
        if not integer and isinstance(v, (float, np.floating)) and not math.isfinite(v):
            return False
        return (v > lo if lo_open else v >= lo) and v <= hi

    return ok


# (record, field) -> the valid set stated in its docstring / error message
SCALAR_ORACLE = {
    (EnvConfig, "control_dt"): _in(1e-4, 1.0), (EnvConfig, "substeps"): _in(1, 1000, integer=True),
    (EnvConfig, "c_phi"): _in(0.0, 1e6), (EnvConfig, "c_u"): _in(0.0, 1e6), (EnvConfig, "lost_bound"): _in(0.0, 1e6),
    (EnvConfig, "safety_radius"): _in(0.0, 1e3), (EnvConfig, "duration"): _in(0.0, 1e6, lo_open=True),
    (RandomSpec, "n_followers"): _in(1, 64, integer=True), (RandomSpec, "min_slot_gap"): _in(0.0, 100.0),
    (RandomSpec, "time_varying_prob"): _in(0.0, 1.0), (RandomSpec, "disturbance_prob"): _in(0.0, 1.0),
    (RandomSpec, "mass_change_prob"): _in(0.0, 1.0), (RandomSpec, "disturbance_max"): _in(0.0, 1e7),
    (RandomSpec, "current_max"): _in(0.0, 10.0), (RandomSpec, "duration"): _in(0.0, 1e6, lo_open=True),
    (Slot, "rho_d"): _in(0.0, 1e4, lo_open=True), (Gains, "a"): _in(0.0, 100.0, lo_open=True),
}  # fmt: skip


@settings(max_examples=600, **SETTINGS)
@given(st.sampled_from(sorted(SCALAR_ORACLE, key=lambda k: (k[0].__name__, k[1]))), numbers)
def test_scalar_fields_accept_exactly_their_valid_set(key, value):
    """Construction succeeds if and only if the value is in the field's documented valid set: no invalid value
    is silently accepted, no valid one refused."""
    cls, name = key
    base = {Slot: dict(rho_d=2.0, phibar=0.0), Gains: {}, EnvConfig: {}, RandomSpec: {}}[cls]
    try:
        cls(**{**base, name: value})
        accepted = True
    except (ValueError, TypeError) as exc:
        assert name in str(exc), (key, value, exc)
        accepted = False
    assert accepted == SCALAR_ORACLE[key](value), (key, value)
