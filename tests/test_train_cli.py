"""``python -m agents.train``: user errors are one line and exit 2 before any work; a resumed run appends
to monitor.csv and continues the step count; ``--scenario-file`` trains on a TOML scenario."""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import json
import os
import signal

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from agents import train as tr  # noqa: E402

torch.set_num_threads(1)

TINY = dict(scenario="F1", single=True, duration=2.0, num_scenarios=2, n_steps=32, batch_size=64, n_epochs=2,
            eval_every=0, eval_f1=False, checkpoint_every=0, eval_seeds=(7,))  # fmt: skip
TINY_ARGS = ["--scenario", "F1", "--single", "--duration", "2", "--num-scenarios", "2", "--n-steps", "32",
             "--batch-size", "64", "--n-epochs", "2", "--eval-every", "0", "--no-eval-f1", "--checkpoint-every", "0",
             "--eval-seeds", "7"]  # fmt: skip
HAVE_SCENARIO_IO = importlib.util.find_spec("auvform_env.scenario_io") is not None


def _run_cli(argv, capsys):
    rc = tr.main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


USER_ERRORS = {
    "zero timesteps": (["--total-timesteps", "0"], "total_timesteps must be an int >= 1, got 0"),
    "negative timesteps": (["--total-timesteps", "-100"], "total_timesteps must be an int >= 1"),
    "fractional timesteps": (["--total-timesteps", "2.5"], "--total-timesteps: expected an integer"),
    "resume without checkpoint": (["--resume"], "--resume: no checkpoint in"),
    "bad JSON": (["--random-options", "{disturbance_prob: 0.5"], "--random-options: not valid JSON"),
    "JSON not an object": (["--random-options", "[0.5]"], "--random-options: expected a JSON object"),
    "unknown random key": (["--random-options", '{"disturbance_probability": 0.5}'],
                           r"random_options has unknown keys \['disturbance_probability'\]"),
    "n_followers as random key": (["--random-options", '{"n_followers": 2}'], "n_followers is its own flag"),
    "bad random value": (["--random-options", '{"rho_range": [3, 1]}'], "rho_range"),
    "unknown scenario": (["--scenario", "F9"], "scenario must be"),
    "unknown flag": (["--total-timestep", "10"], "unrecognized arguments|ambiguous|expected"),
    "bad limits": (["--limits", "strict"], "limits must be"),
    "missing init-from": (["--init-from", "/nonexistent/run"], "--init-from /nonexistent/run: model.zip is missing"),
    "missing scenario file": (["--scenario-file", "/nonexistent/f.toml"], "--scenario-file /nonexistent/f.toml"),
    "scenario and scenario file": (["--scenario", "F1", "--scenario-file", "x.toml"], "not both"),
    "zero action repeat": (["--action-repeat", "0"], "action_repeat must be an int >= 1"),
    "bad net arch": (["--net-arch", "64,x"], "--net-arch: expected comma-separated integers"),
    "unknown layout": (["--obs-layout", "3"], r"obs_layout must be one of \[1, 2\], got 3"),
    "too many neighbours": (["--n-neighbours", "65"], r"n_neighbours must be an int in \[0, 64\], got 65"),
    "fractional neighbours": (["--n-neighbours", "1.5"], "--n-neighbours: expected an integer"),
    "unknown sensing": (["--sensing", "sonar"], "sensing must be one of ideal, scanner, acoustic"),
}


@pytest.mark.parametrize("case", sorted(USER_ERRORS))
def test_user_error_is_one_line_exit_2(case, tmp_path, capsys):
    extra, pattern = USER_ERRORS[case]
    out = tmp_path / "run"
    rc, stdout, err = _run_cli(extra + ["--out", str(out)], capsys)
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("python -m agents.train: error: "), err
    assert "Traceback" not in err and stdout == ""
    import re

    assert re.search(pattern, lines[0]), lines[0]
    assert not out.exists()  # checked before any work starts


def test_init_from_another_layout_refused(tmp_path, capsys):
    src = tmp_path / "v1run"
    src.mkdir()
    (src / "config.json").write_text(json.dumps(tr.TrainConfig(obs_layout=1).to_json()))
    (src / "model.zip").write_text("x")
    (src / "vecnormalize.pkl").write_text("x")
    rc, _, err = _run_cli(["--init-from", str(src), "--out", str(tmp_path / "run")], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "was trained with --obs-layout 1, this run has --obs-layout 2 --n-neighbours 3" in err
    assert not (tmp_path / "run").exists()
    # a run of release 0.1 (its config.json has no obs_layout) was layout 1
    old = tr.TrainConfig.from_json({k: v for k, v in tr.TrainConfig().to_json().items()
                                    if k not in ("obs_layout", "n_neighbours", "sensing")})  # fmt: skip
    assert (old.obs_layout, old.n_neighbours, old.sensing) == (1, 0, "ideal")


def test_train_under_sensing_then_evaluate_loads_the_policy(tmp_path, capsys):
    """`auvform train --sensing acoustic --n-neighbours 1` exports a policy recording both; `auvform evaluate` runs
    it on its layout, under its sensing or (recorded) another."""
    from agents.cli import main
    from agents.results import read_meta, read_rows

    out = tmp_path / "run"
    rc = main(["train", *TINY_ARGS, "--sensing", "acoustic", "--n-neighbours", "1", "--total-timesteps", "128",
               "--out", str(out)])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    cfg = json.load(open(out / "config.json"))
    assert (cfg["obs_layout"], cfg["n_neighbours"], cfg["sensing"]) == (2, 1, "acoustic")
    mine = f"mine={out / 'policy.npz'}"
    for sensing, expect_opts in (("acoustic", []), ("ideal", []), ("acoustic", ["acoustic.loss=0.3"])):
        ev_out = tmp_path / f"ev_{sensing}_{len(expect_opts)}"
        extra = [a for o in expect_opts for a in ("--sensing-option", o)]
        rc = main(["evaluate", "--controllers", f"lyapunov-3in,{mine}", "--scenarios", "F1", "--seeds", "0",
                   "--duration", "1", "--sensing", sensing, *extra, "--out", str(ev_out)])  # fmt: skip
        assert rc == 0, capsys.readouterr().err
        rows = read_rows(str(ev_out / "episodes.csv"))
        assert [(r["controller"], r["obs_layout"], r["n_neighbours"]) for r in rows] == [
            ("lyapunov-3in", 2, 3), ("mine", 2, 1)]  # fmt: skip
        assert rows[1]["trained_sensing"] == "acoustic" and rows[1]["sensing"] == sensing
        pol = read_meta(str(ev_out))["policies"]["mine"]
        assert pol["n_neighbours"] == 1 and pol["obs_dim"] == 25
        assert pol["sensing_mismatch"] == (sensing != "acoustic" or bool(expect_opts))
    capsys.readouterr()


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(tr.UsageError, match="total_timesteps"):
        tr.main(["--total-timesteps", "0", "--out", str(tmp_path / "r"), "--debug"])


def test_user_error_in_a_subprocess_exits_2(tmp_path):
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, "-m", "agents.train", "--resume", "--out", str(tmp_path / "none")],
                       capture_output=True, text=True, env=env, cwd=root, timeout=120)  # fmt: skip
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr


def _monitor(path):
    with open(path, newline="") as fh:
        lines = fh.read().splitlines()
    comments = [x for x in lines if x.startswith("#")]
    rows = list(csv.DictReader([x for x in lines if not x.startswith("#")]))
    return comments, rows


def test_resume_appends_to_monitor_and_continues_the_step_count(tmp_path, capsys):
    out = str(tmp_path / "run")
    calls = []

    def hook(trainer):  # at the fourth rollout start: a real SIGINT, caught by train's handler
        calls.append(trainer.model.num_timesteps)
        if len(calls) == 4:
            os.kill(os.getpid(), signal.SIGINT)

    tr.train(tr.TrainConfig(total_timesteps=640, out_dir=out, **TINY), step_hook=hook, export=False)
    n_cut = json.load(open(os.path.join(out, "checkpoint", "state.json")))["num_timesteps"]
    assert n_cut == 3 * 64  # three complete rollouts of 32 steps x 2 envs
    _, first = _monitor(os.path.join(out, "monitor.csv"))
    assert len(first) >= 8  # 2 s episodes of 20 decisions: 4 rollouts hold 12 of them

    rc, stdout, err = _run_cli(["--resume", "--out", out, "--total-timesteps", "640"], capsys)
    assert rc == 0, err
    n_final = json.load(open(os.path.join(out, "result.json")))["num_timesteps"]
    assert n_final == 640  # continued from n_cut, not restarted (a restart would also give 640: see below)
    comments, rows = _monitor(os.path.join(out, "monitor.csv"))
    assert len(comments) == 1  # one header: the file was appended to, not rewritten
    assert rows[: len(first)] == first  # the first part's episodes are kept, unchanged
    resumed = rows[len(first):]
    # the resumed part simulated n_final - n_cut decisions on 2 envs: its episodes are that many, not 640's
    assert (n_final - n_cut) // 20 - 2 <= len(resumed) <= (n_final - n_cut) // 20 + 2, (len(resumed), n_cut)
    assert all(int(r["l"]) == 20 for r in rows)
    t = [float(r["t"]) for r in rows]
    assert t == sorted(t)  # the resumed part's t continues after the first part's


@pytest.mark.skipif(not HAVE_SCENARIO_IO, reason="auvform_env.scenario_io (load_scenario) is not in this tree yet")
def test_train_on_a_scenario_file(tmp_path, capsys):
    from auvform_env import scenario_io
    from auvform_env.scenarios import get_scenario

    path = tmp_path / "f1.toml"
    if hasattr(scenario_io, "save_scenario"):
        scenario_io.save_scenario(get_scenario("F1"), path)
    else:
        path.write_text(scenario_io.to_toml(get_scenario("F1")))
    out = tmp_path / "run"
    args = [a for a in TINY_ARGS if a not in ("--scenario", "F1")]
    rc, _, err = _run_cli(args + ["--scenario-file", str(path), "--total-timesteps", "128", "--out", str(out)],
                          capsys)  # fmt: skip
    assert rc == 0, err
    cfg = json.load(open(out / "config.json"))
    assert cfg["scenario_file"] == str(path)
    from agents.policy import NumpyPolicy

    NumpyPolicy.load(str(out / "policy.npz"))
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n[[slots]]\nrho_d = -1.0\n")
    rc, _, err = _run_cli(args + ["--scenario-file", str(bad), "--out", str(tmp_path / "r2")], capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "bad.toml" in err, err


def test_a_run_off_a_terminal_prints_status_lines(tmp_path, capsys):
    """stdout is not a terminal under pytest: progress 'auto' prints a status line at the first rollout boundary
    past every --status-every steps (rollouts of 64 here) and one at the end, then the wall time."""
    rc, out, err = _run_cli(TINY_ARGS + ["--total-timesteps", "320", "--status-every", "128",
                                         "--out", str(tmp_path / "run")], capsys)  # fmt: skip
    assert rc == 0, err
    lines = out.splitlines()
    status = [x for x in lines if x.startswith("train: ")]
    assert [int(x.split()[1].split("/")[0].replace(",", "")) for x in status] == [128, 256, 320], status
    assert all("/320 steps" in x and "steps/s" in x and "left" in x for x in status)
    assert status[-1].startswith("train: 320/320 steps (100%)") and "held-out steady RMS" in status[-1]
    assert lines[-1].startswith("run ") and lines[-1].endswith("s wall this session")
    rc, out, _ = _run_cli(TINY_ARGS + ["--total-timesteps", "64", "--status-every", "0",
                                       "--out", str(tmp_path / "quiet")], capsys)  # fmt: skip
    assert rc == 0 and not [x for x in out.splitlines() if x.startswith("train: ")]


def _field_docs(cls):
    """Field name -> the docstring under it, whitespace collapsed (what tyro shows as its help)."""
    import ast
    import inspect

    body = ast.parse(inspect.getsource(cls)).body[0].body
    return {a.target.id: " ".join(b.value.value.split()) for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}


def test_help_lists_every_field_with_its_doc(capsys):
    import re

    with pytest.raises(SystemExit) as exc:
        tr.main(["--help"])
    assert exc.value.code == 0
    text = " ".join(re.sub("[│╭╮╰╯─]", " ", capsys.readouterr().out).split())
    docs = {**_field_docs(tr.TrainConfig), **{k: v for k, v in _field_docs(tr.TrainArgs).items() if k != "config"}}
    assert len(docs) == len(dataclasses.fields(tr.TrainConfig)) + len(dataclasses.fields(tr.TrainArgs)) - 1
    for name, doc in docs.items():
        assert re.search(f"--{name.replace('_', '-')}[ ,]", text), name  # a bool: --single, --no-single
        assert " ".join(doc.split()[:6]) in text, (name, doc)


def test_numbers_are_written_as_before():
    args = tr.parse_args(["--total-timesteps", "2.5e6", "--eval-seeds", "1e4,2", "--net-arch", "32,32",
                          "--log-std-init", "-1.6", "--random-options", '{"disturbance_prob": 0.5}',
                          "--out", "r"])  # fmt: skip
    cfg = args.config
    assert (cfg.total_timesteps, cfg.eval_seeds, cfg.net_arch) == (2_500_000, (10_000, 2), (32, 32))
    assert cfg.log_std_init == -1.6
    assert cfg.random_options == {"disturbance_prob": 0.5} and cfg.out_dir == "r"
    assert tr.parse_args(["--out-dir", "s"]).config.out_dir == "s"


def test_the_makefile_policies_commands_parse():
    """`make policies`: every training command parses (the Makefile's own variables expanded), ppo and residual on
    layout 2 with the one nearest other follower (session 11), residual-safe under the filter, and both recipes."""
    import re
    import shlex

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = open(os.path.join(root, "Makefile")).read().replace("\\\n", " ")
    variables = dict(re.findall(r"^([A-Z0-9_]+) :?= (.*)$", text, flags=re.M))
    text = re.sub(r"\$\(([A-Z0-9_]+)\)", lambda m: variables.get(m.group(1), m.group(0)), text)
    commands = [line.split("-m agents.train", 1)[1] for line in text.splitlines() if "-m agents.train" in line]
    assert len(commands) == 5
    cfgs = [tr.parse_args(shlex.split(cmd)).config for cmd in commands]
    for cmd, cfg in zip(commands, cfgs):
        assert cfg.total_timesteps >= 1_000_000 and cfg.action_repeat == 5 and cfg.out_dir.startswith("runs/"), cmd
    ppo, residual, safe = cfgs[:3], cfgs[3], cfgs[4]
    for cfg in (*ppo, residual):
        assert (cfg.obs_layout, cfg.n_neighbours, cfg.neighbours) == (2, 1, "followers")
    assert residual.residual and residual.seed == 1 and residual.random_options["mass_factor_range"] == [1.0, 16.0]
    assert safe.residual and safe.safety_filter == "cbf" and safe.random_options == residual.random_options
    assert "agents/recipes/ppo_f1.sh 0" in text and "agents/recipes/ppo_sensed.sh 0" in text


def test_the_ppo_f1_recipe_command_parses():
    import shlex

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = open(os.path.join(root, "agents", "recipes", "ppo_f1.sh")).read().replace("\\\n", " ")
    (cmd,) = [line.split("-m agents.train", 1)[1] for line in text.splitlines() if "-m agents.train" in line]
    cmd = cmd.replace('"$SEED"', "0").replace('"$OUT"', "runs/ppo_f1_s0")
    cfg = tr.parse_args(shlex.split(cmd)).config
    assert (cfg.obs_layout, cfg.n_neighbours, cfg.neighbours) == (2, 1, "followers")  # session 10: layout 2
    assert (cfg.total_timesteps, cfg.abs_error_weight) == (4_000_000, 3.0)
    assert (cfg.error_obs_gain, cfg.learning_rate, cfg.learning_rate_final) == (5.0, 3e-4, 0.0)


def test_an_older_config_json_still_loads():
    new = ("engine", "algorithm", "num_env_runners", "address", "status_every")
    old = {k: v for k, v in tr.TrainConfig().to_json().items() if k not in new}
    old["progress_bar"] = False  # a bool before the status lines
    cfg = tr.TrainConfig.from_json(old)
    assert (cfg.engine, cfg.algorithm, cfg.progress_bar, cfg.status_every) == ("sb3", "ppo", "lines", 100_000)
    assert tr.TrainConfig.from_json({**old, "progress_bar": True}).progress_bar == "bar"


def test_an_engine_that_cannot_run_here_is_one_line(tmp_path, capsys, monkeypatch):
    from agents import engines

    missing = dataclasses.replace(engines.ENGINES["rllib"], requires=("auvform_test_no_such_module",))
    monkeypatch.setitem(engines.ENGINES, "rllib", missing)
    monkeypatch.setattr(tr, "train", lambda *a, **k: pytest.fail("training started"))
    rc, out, err = _run_cli(["--engine", "rllib", "--out", str(tmp_path / "run")], capsys)
    assert rc == 2 and out == "" and not (tmp_path / "run").exists()
    assert err == ('python -m agents.train: error: engine rllib needs the rllib extra (pip install "auvform[rllib]"): '
                   "No module named 'auvform_test_no_such_module'\n")  # fmt: skip


def test_an_algorithm_whose_module_is_missing_is_one_line(tmp_path, capsys, monkeypatch):
    from agents import algorithms

    missing = dataclasses.replace(algorithms.ALGORITHMS["mappo"], wrap_env="agents.no_such_mappo:wrap_env")
    monkeypatch.setitem(algorithms.ALGORITHMS, "mappo", missing)
    rc, out, err = _run_cli(["--algorithm", "mappo", "--out", str(tmp_path / "run")], capsys)
    assert rc == 2 and out == "" and not (tmp_path / "run").exists()
    assert err.startswith("python -m agents.train: error: algorithm mappo is not available: agents.no_such_mappo"), err
    assert len(err.splitlines()) == 1


def test_a_new_algorithm_is_one_registry_entry_and_its_module(tmp_path, monkeypatch):
    """An entry naming its env wrapper and policy: the SB3 engine builds both, and the run exports as ever."""
    from agents import algorithms

    (tmp_path / "tiny_algo.py").write_text(
        "from stable_baselines3.common.vec_env import VecEnvWrapper\n"
        "SEEN = []\n"
        "class Marked(VecEnvWrapper):\n"
        "    def reset(self):\n"
        "        return self.venv.reset()\n"
        "    def step_wait(self):\n"
        "        return self.venv.step_wait()\n"
        "def wrap_env(venv, env_config):\n"
        "    SEEN.append(env_config.layout.dim)\n"
        "    return Marked(venv)\n"
        "def policy_kwargs(local_dim, base_kwargs):\n"
        "    return 'MlpPolicy', {**base_kwargs, 'net_arch': dict(pi=[8], vf=[8])}\n"
    )  # fmt: skip
    monkeypatch.syspath_prepend(str(tmp_path))
    entry = algorithms.Algorithm("tiny", "a test algorithm", wrap_env="tiny_algo:wrap_env",
                                 policy_kwargs="tiny_algo:policy_kwargs")  # fmt: skip
    monkeypatch.setitem(algorithms.ALGORITHMS, "tiny", entry)
    out = tr.train(tr.TrainConfig(algorithm="tiny", total_timesteps=64, out_dir=str(tmp_path / "run"), **TINY))
    import tiny_algo

    assert tiny_algo.SEEN == [37]
    from agents.policy import NumpyPolicy

    pol = NumpyPolicy.load(os.path.join(out, "policy.npz"))
    assert [w.shape for w, _ in pol.weights] == [(8, 37)]


def test_held_out_evaluation_is_auvform_evaluates(tmp_path, monkeypatch):
    """curve.csv's held-out columns come from agents.evaluate's episode runner and scorer: its F1 column is
    `auvform evaluate --scenarios F1 --seeds 0 --init-noise 0` of the exported policy, to the last digit."""
    from agents import evaluate as ev

    episodes = []
    real = ev.score_trajectory
    monkeypatch.setattr(ev, "score_trajectory", lambda traj, ep: episodes.append(traj.scenario) or real(traj, ep))
    cfg = tr.TrainConfig(total_timesteps=128, out_dir=str(tmp_path / "run"), residual=True, residual_scale=0.05,
                         **{**TINY, "eval_f1": True})  # residual: the formation holds, every score is finite
    out = tr.train(cfg)
    with open(os.path.join(out, "curve.csv"), newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == tr.CURVE_FIELDS and len(rows) == 1  # eval_every 0: at the end only
    assert len(episodes) == 2  # the training scenario from eval_seeds[0], and F1
    monkeypatch.setattr(ev, "score_trajectory", real)
    f1 = ev.evaluate([f"mine={os.path.join(out, 'policy.npz')}"], ["F1"], [0], init_noise=0.0)[0]
    assert 0 < float(rows[0]["f1_steady_rms_max"]) == pytest.approx(f1["steady_rms_m"], rel=1e-12)
    assert float(rows[0]["f1_return_mean"]) == pytest.approx(f1["return_per_follower"], rel=1e-12)


def test_held_out_episodes_are_the_training_envs_draws_of_the_eval_seeds():
    from agents.engines.common import held_out_episodes
    from auvform_env.batch import FormationBatch

    cfg = tr.TrainConfig(eval_seeds=(10_001, 10_002), eval_scenarios=3, n_followers=2)
    episodes = held_out_episodes(cfg)
    assert len(episodes) == 6 and len({seed for _, seed in episodes}) == 6
    batch = FormationBatch(cfg.env_config(), 3)
    batch.reset(seed=10_002)
    assert [s for s, _ in episodes[3:]] == batch.scenarios and all(s.n_followers == 2 for s, _ in episodes)
    assert held_out_episodes(cfg) == episodes  # deterministic


@pytest.mark.parametrize("case", ["fractional timesteps", "unknown flag", "bad JSON", "bad net arch", "zero timesteps"])
def test_one_line_without_tyros_error_hook(case, tmp_path, capsys, monkeypatch):
    """The hook is tyro 1.0's private API: without it, tyro's own error box is condensed to the one line."""
    import contextlib
    import re

    monkeypatch.setattr(tr, "_tyro_error_hook", contextlib.nullcontext)
    extra, pattern = USER_ERRORS[case]
    rc, stdout, err = _run_cli(extra + ["--out", str(tmp_path / "run")], capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("python -m agents.train: error: "), err
    flag = extra[0].split("=")[0]
    assert re.search(pattern, lines[0]) or flag in lines[0], lines[0]
