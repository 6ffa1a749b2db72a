"""``auvform train --engine rllib`` (agents.engines.rllib): two iterations on the built-in local Ray, resume, two
through ``address`` against a head this file starts, the export against the module, and refused values.

Runs in the ``rllib`` venv (``make test`` runs it there; RLlib pins another gymnasium than the main venv's). Every
Ray address stays on the loopback: ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` keeps Ray from replacing 127.0.0.1 by the
machine's interface address (its Linux default), and usage statistics are off. The head is stopped by the ids of
its own processes (its process group and the raylet's workers), not with ``ray stop``, which ends every Ray
process on the machine.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time

import pytest

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # read when ray is imported
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from agents import evaluate as ev  # noqa: E402
from agents import train as tr  # noqa: E402
from agents.policy import NumpyPolicy  # noqa: E402

pytestmark = [pytest.mark.rllib,  # every env runner registers RLlib's env id again: gymnasium warns, harmlessly
              pytest.mark.filterwarnings("ignore:.*Overriding environment rllib-multi-agent-env-v0")]
try:
    import ray

    from agents.engines import rllib as R
except ImportError as exc:  # the main venv collects this file and deselects it (-m "not rllib"): no skip there
    ray = R = None
    MISSING = str(exc)


@pytest.fixture(scope="module", autouse=True)
def _needs_rllib():
    if ray is None:
        pytest.fail(f"needs Ray RLlib: run this file in the rllib venv (make test does): {MISSING}")

TINY = dict(engine="rllib", scenario="F1", single=True, duration=2.0, num_scenarios=2, n_steps=32, batch_size=64,
            n_epochs=2, eval_every=0, eval_f1=False, checkpoint_every=0, eval_seeds=(7,))  # fmt: skip
BATCH = 32 * 2 * 1  # n_steps x num_scenarios x followers: follower decisions per iteration


def _compare_export(algo, cfg, tmp):
    """Max |export - module| over random observations: the network alone, and raw obs through the filter."""
    from ray.rllib.utils.filter import MeanStdFilter, RunningStat

    path = R.write_policy(algo, cfg, os.path.join(tmp, "now.npz"), 0, 0.0)
    pol = NumpyPolicy.load(path, config=cfg.env_config())
    module = R.learner_module(algo)
    rng = np.random.default_rng(0)
    dim = cfg.env_config().layout.dim
    x = rng.normal(0.0, 3.0, (256, dim)).astype(np.float32)
    net = float(np.abs(pol.policy_action(x) - R.module_action(module, x)).max())
    mean, std = R.filter_stats(algo)
    raw = (rng.normal(0.0, 2.0, (256, dim)) * (std + 0.1) + mean).astype(np.float32)
    # the connector's own arithmetic: RLlib's MeanStdFilter with the run's statistics, not updating them
    from ray.rllib.core import COMPONENT_ENV_TO_MODULE_CONNECTOR

    state = algo.env_runner.get_state(components=COMPONENT_ENV_TO_MODULE_CONNECTOR)[COMPONENT_ENV_TO_MODULE_CONNECTOR]
    (fs,) = [v for k, v in state.items() if "MeanStdFilter" in k]
    f = MeanStdFilter(np.array((dim,)), clip=R.OBS_CLIP)
    f.running_stats = RunningStat.from_state(fs[R.SharedMeanStdFilter.KEY]["running_stats"][0])
    pipe = float(np.abs(pol.act(raw) - R.module_action(module, f(raw, update=False))).max())
    return net, pipe


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """Two iterations on the built-in local Ray (0 env runners); the export is compared once mid-run."""
    tmp = str(tmp_path_factory.mktemp("rl"))
    out = os.path.join(tmp, "run")
    seen = {}

    def hook(trainer):
        if trainer.num_timesteps > 0 and "net" not in seen:
            seen["net"], seen["pipe"] = _compare_export(trainer.algo, trainer.cfg, tmp)
            seen["ray_up"] = ray.is_initialized()

    assert not ray.is_initialized()
    t0 = time.perf_counter()
    tr.train(tr.TrainConfig(total_timesteps=2 * BATCH, out_dir=out, **TINY), step_hook=hook)
    seen["wall"] = time.perf_counter() - t0
    seen["ray_after"] = ray.is_initialized()
    return out, seen


def test_two_iterations_on_local_ray(local_run):
    out, seen = local_run
    assert seen["ray_up"] and not seen["ray_after"]  # train started its own Ray and shut it down
    state = json.load(open(os.path.join(out, "checkpoint", "state.json")))
    assert state["num_timesteps"] == 2 * BATCH
    assert os.path.isdir(os.path.join(out, "checkpoint", R.ALGO_DIR))
    assert json.load(open(os.path.join(out, "result.json")))["num_timesteps"] == 2 * BATCH
    cfg = tr.TrainConfig.from_json(json.load(open(os.path.join(out, "config.json"))))
    assert cfg.engine == "rllib"
    lines = open(os.path.join(out, "curve.csv")).read().splitlines()
    assert lines[0].split(",") == list(tr.CURVE_FIELDS)
    assert [int(r.split(",")[0]) for r in lines[1:]] == [0, 2 * BATCH]
    path = os.path.join(out, "policy.npz")
    pol = NumpyPolicy.load(path, config=cfg.env_config())
    assert pol.meta["engine"] == "rllib" and pol.meta["action_repeat"] == cfg.action_repeat
    rows = ev.evaluate([f"rl={path}"], ["F1"], [0], duration=2.0)
    assert len(rows) == 1 and rows[0]["controller"] == "rl" and rows[0]["steps"] > 0


def test_export_equals_module_deterministic_action(local_run):
    _, seen = local_run
    assert seen["net"] < 1e-6, seen
    assert seen["pipe"] < 1e-5, seen  # float32 observations through the filter


def test_status_line_when_not_a_terminal(tmp_path, capsys):
    out = str(tmp_path / "run")
    tr.main(["--engine", "rllib", "--total-timesteps", str(BATCH), "--out", out, "--scenario", "F1", "--single",
             "--duration", "2", "--num-scenarios", "2", "--n-steps", "32", "--batch-size", "64", "--n-epochs", "1",
             "--eval-every", "0", "--no-eval-f1", "--checkpoint-every", "0", "--eval-seeds", "7"])  # fmt: skip
    text = capsys.readouterr().out
    assert f"train: {BATCH}/{BATCH} steps (100%)" in text, text[-2000:]
    assert os.path.exists(os.path.join(out, "policy.npz"))


def test_resume_continues_from_the_checkpoint(tmp_path, monkeypatch):
    out = str(tmp_path / "cut")
    cfg = tr.TrainConfig(total_timesteps=2 * BATCH, out_dir=out, **TINY)
    saved = {}

    def stop_after_one(trainer):  # a real SIGINT after the first iteration, caught by train's handler
        if trainer.num_timesteps > 0:
            saved["w"] = {k: v.clone() for k, v in R.learner_module(trainer.algo).state_dict().items()}
            saved["filter"] = R.filter_stats(trainer.algo)
            os.kill(os.getpid(), signal.SIGINT)

    handler_before = signal.getsignal(signal.SIGINT)
    tr.train(cfg, step_hook=stop_after_one)
    assert signal.getsignal(signal.SIGINT) is handler_before
    state = json.load(open(os.path.join(out, "checkpoint", "state.json")))
    assert state["num_timesteps"] == BATCH and not os.path.exists(os.path.join(out, "result.json"))

    restored = {}

    def check_restored(trainer):
        if not restored:
            w = R.learner_module(trainer.algo).state_dict()
            restored["w"] = max(float((w[k] - saved["w"][k]).abs().max()) for k in saved["w"])
            restored["filter"] = [float(np.abs(a - b).max()) for a, b in zip(R.filter_stats(trainer.algo),
                                                                               saved["filter"])]  # fmt: skip
            restored["n"] = trainer.num_timesteps

    real = R.train
    monkeypatch.setattr(R, "train", lambda c, resume=False, step_hook=None, export=True: real(
        c, resume=resume, step_hook=check_restored, export=export))  # fmt: skip
    assert tr.main(["--resume", "--out", out, "--total-timesteps", str(2 * BATCH)]) == 0  # the CLI keeps the engine
    assert restored == {"w": 0.0, "filter": [0.0, 0.0], "n": BATCH}
    assert json.load(open(os.path.join(out, "result.json")))["num_timesteps"] == 2 * BATCH
    steps = [int(r.split(",")[0]) for r in open(os.path.join(out, "curve.csv")).read().splitlines()[1:]]
    assert steps == [0, 2 * BATCH]
    assert os.path.exists(os.path.join(out, "policy.npz"))


EASY = {"offset_range": [0.3, 1.0], "leader_offset_range": [0.0, 0.3], "disturbance_prob": 0.0,
        "mass_change_prob": 0.0, "time_varying_prob": 0.0, "current_max": 0.0}  # fmt: skip


def test_short_ppo_holds_the_formation_like_sb3(tmp_path):
    """test_agents.py's ~15 s SB3 run (one follower 0.3-1 m from its slot, 100 k decisions, seed 0) on RLlib, with
    the same assertions: the mapped hyper-parameters learn as SB3's do. Measured: steady RMS mean 0.51 m, worst
    1.20 m (SB3: 0.49 / 1.33 m), zero actions 6.8 m; about 70 s on 2 loaded cores."""
    from agents.engines.common import held_out_scores

    class ZeroAction:
        def reset(self, seed=None):
            pass

        def act(self, obs):
            return np.zeros((len(obs), 3), dtype=np.float32)

    cfg = tr.TrainConfig(engine="rllib", scenario="random", n_followers=1, random_options=EASY, duration=6.0,
                         num_scenarios=16, total_timesteps=100_000, n_steps=40, batch_size=640, n_epochs=10,
                         gamma=0.95, action_repeat=5, reward_scale=0.01, log_std_init=-1.0, learning_rate=1e-3,
                         eval_every=0, eval_f1=False, checkpoint_every=0, seed=0, out_dir=str(tmp_path / "ppo"),
                         eval_seeds=(3,))  # fmt: skip
    run = tr.train(cfg)
    pol = NumpyPolicy.load(os.path.join(run, "policy.npz"), config=cfg.env_config())
    held_out = dataclasses.replace(cfg, eval_seeds=(123,), eval_scenarios=16)  # one follower: per-follower rows
    e_pol = np.array([r["steady_rms_m"] for r in held_out_scores(pol, held_out)])
    e_zero = np.array([r["steady_rms_m"] for r in held_out_scores(ZeroAction(), held_out)])
    print("steady RMS |e_xy|: trained mean", np.mean(e_pol), "max", np.max(e_pol), "zero", np.nanmean(e_zero))
    assert np.all(np.isfinite(e_pol))  # no episode ended early
    assert np.mean(e_pol) < 1.0 and np.max(e_pol) < 2.0, (np.mean(e_pol), np.max(e_pol))
    assert np.mean(e_pol) < 0.25 * np.nanmean(e_zero)


def test_thin_env_and_the_pettingzoo_wrapper_give_the_same_episodes():
    cfg = tr.TrainConfig(engine="rllib", duration=3.0, residual=True, residual_gate_m=0.3, termination_penalty=50.0)
    train = {k: getattr(cfg, k) for k in ("action_repeat", "reward_scale", "termination_penalty",
                                          "bootstrap_terminations", "residual", "residual_scale", "residual_gate_m")}
    envs = [R.FormationRLlibEnv({"env_config": cfg.env_config(), "train": train, "inner": inner})
            for inner in ("batch", "pettingzoo")]  # fmt: skip
    rng = np.random.default_rng(0)
    first = [e.reset(seed=5) for e in envs]
    np.testing.assert_array_equal(np.stack(list(first[0][0].values())), np.stack(list(first[1][0].values())))
    steps = 0
    while True:
        act = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in envs[0].possible_agents}
        (o1, r1, t1, u1, i1), (o2, r2, t2, u2, i2) = (e.step(act) for e in envs)
        assert r1 == r2 and t1 == t2 and u1 == u2 and i1 == i2
        np.testing.assert_array_equal(np.stack(list(o1.values())), np.stack(list(o2.values())))
        steps += 1
        if u1["__all__"] or t1["__all__"]:
            break
    assert steps == 3.0 / (0.02 * cfg.action_repeat) and "env_return" in i1["follower_0"]


# ----------------------------------------------------------------------------- a head started here


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop_processes(pgid: int) -> None:
    """End the head's processes by id: its process group (``ray start`` ran in a session of its own) and the
    workers its raylet started (each in a session of its own)."""
    import psutil  # ray ships it

    procs = []
    for p in psutil.process_iter():
        try:
            if os.getpgid(p.pid) == pgid:
                procs.append(p)
        except (ProcessLookupError, psutil.Error):
            pass
    kids = []
    for p in procs:
        try:
            kids += p.children(recursive=True)
        except psutil.Error:
            pass
    everyone = list({p.pid: p for p in procs + kids}.values())
    for p in everyone:
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(everyone, timeout=5)
    for p in alive:  # gcs_server and the autoscaler monitor outlive SIGTERM for a while
        try:
            p.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(alive, timeout=5)


@pytest.fixture
def ray_head():
    """``ray start --head`` on the loopback with 2 CPUs; yields (address, gcs pid); its processes ended after."""
    temp = tempfile.mkdtemp(prefix="rayh", dir="/tmp")  # short: Ray's socket paths live under it
    port = _free_port()
    exe = os.path.join(os.path.dirname(sys.executable), "ray")
    p = subprocess.Popen([exe, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                          "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats",
                          "--temp-dir", temp], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)  # fmt: skip
    try:
        text, _ = p.communicate(timeout=120)
        assert p.returncode == 0, text
        assert "Local node IP: 127.0.0.1" in text, text
        yield f"127.0.0.1:{port}", p.pid
    finally:
        _stop_processes(p.pid)
        import shutil

        shutil.rmtree(temp, ignore_errors=True)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


def test_two_iterations_through_address(ray_head, tmp_path):
    address, pgid = ray_head
    out = str(tmp_path / "run")
    assert not ray.is_initialized()
    cfg = tr.TrainConfig(total_timesteps=2 * BATCH, out_dir=out, address=address, num_env_runners=1, **TINY)
    nodes = {}

    def hook(trainer):
        nodes["n"] = [n["NodeManagerAddress"] for n in ray.nodes() if n["Alive"]]
        nodes["runners"] = trainer.algo.env_runner_group.num_remote_env_runners()

    tr.train(cfg, step_hook=hook)
    assert nodes == {"n": ["127.0.0.1"], "runners": 1}  # joined the head and sampled in its worker
    assert not ray.is_initialized()  # disconnected ...
    assert _group_alive(pgid)  # ... and the cluster is still running
    assert json.load(open(os.path.join(out, "result.json")))["num_timesteps"] == 2 * BATCH
    NumpyPolicy.load(os.path.join(out, "policy.npz"), config=cfg.env_config())


# ----------------------------------------------------------------------------- refused values


@pytest.mark.parametrize("kw, field", [
    (dict(num_env_runners=-1), "num_env_runners"),
    (dict(num_env_runners=1.5), "num_env_runners"),
    (dict(algorithm="mappo"), "algorithm"),
    (dict(init_from="runs/x"), "init_from"),
    (dict(progress_bar="bar"), "progress_bar"),
    (dict(address=""), "address"),
])  # fmt: skip
def test_bad_values_raise_naming_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        R.check_config(tr.TrainConfig(**{"engine": "rllib", **kw}))


@pytest.mark.parametrize("argv, field", [
    (["--num-env-runners", "-1"], "num_env_runners"),
    (["--progress-bar", "bar"], "progress_bar"),
    (["--init-from", "somewhere"], "init_from"),
])  # fmt: skip
def test_cli_refuses_before_any_work(argv, field, tmp_path, capsys):
    out = str(tmp_path / "never")
    assert tr.main(["--engine", "rllib", "--out", out, *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0], err
    assert not os.path.exists(out) and not ray.is_initialized()
