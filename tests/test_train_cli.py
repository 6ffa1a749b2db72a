"""``python -m agents.train``: user errors are one line and exit 2 before any work; a resumed run appends
to monitor.csv and continues the step count; ``--scenario-file`` trains on a TOML scenario."""

from __future__ import annotations

import csv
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
