"""The CLI's user-error contract, over the cases of the reliability issue and more: every bad invocation of
every command ends with exactly one line on stderr and exit status 2, checked before any work (no episode,
simulation or training runs), and no traceback."""

from __future__ import annotations

import shlex

import pytest

from agents import cli

CASES = [
    # evaluate
    "evaluate --seeds a", "evaluate --seeds 5-", "evaluate --seeds -", "evaluate --seeds 1.5", "evaluate --seeds 1-2-3",
    "evaluate --seeds 3-1", "evaluate --seeds ' '", "evaluate --seeds ''", "evaluate --controllers NOPE",
    "evaluate --controllers lyapunov,NOPE", "evaluate --scenarios NOPE", "evaluate --scenarios F1@tight",
    "evaluate --out existing_file", "evaluate --init-noise nan", "evaluate --init-noise -1", "evaluate --duration inf",
    "evaluate --duration 0", "evaluate --limits tight", "evaluate --action-mode torque",
    "evaluate --scenario-file missing.toml", "evaluate --scenario-file bad.toml",
    "evaluate --controllers ppo=missing.npz",
    "evaluate --controllers ppo=existing_file",
    # simulate
    "simulate", "simulate NOPE", "simulate F1 --limits tight", "simulate F1 --law pid", "simulate F1 --rmap inverse",
    "simulate F1 --duration -1", "simulate F1 --duration nan", "simulate F1 --duration inf",
    "simulate --scenario-file missing.toml", "simulate --scenario-file bad.toml", "simulate F1 --scenario-file x.toml",
    "simulate F1 --out existing_file",
    # scenarios, table, demo, the command itself
    "scenarios --export NOPE", "scenarios --export F1 --json", "scenarios --out x.toml", "table --limits tight",
    "table --law pid", "table --rmap inverse", "table --out emptydir", "demo --out existing_file", "nope", "--nope", "",
    # train
    "train --total-timesteps 0", "train --total-timesteps -5", "train --total-timesteps 1.5",
    "train --resume --out emptydir", "train --random-options '{bad'", "train --random-options '{\"nope\": 1}'",
    "train --random-options '{\"disturbance_prob\": 7}'", "train --scenario NOPE", "train --scenario-file missing.toml",
    "train --learning-rate -1", "train --n-steps 0", "train --seed x", "train --action-mode torque",
    # report
    "report", "report missing_dir", "report emptydir", "report truncdir", "report existing_file",
]  # fmt: skip

# the options of sensing and observation layouts: each bad value's one line names the option (the needle)
NEW_OPTIONS = {
    "evaluate --sensing sonar": "--sensing",
    "evaluate --sensing ''": "--sensing",
    "evaluate --n-neighbours -1": "--n-neighbours",
    "evaluate --n-neighbours 65": "--n-neighbours",
    "evaluate --n-neighbours 2.5": "--n-neighbours",
    "evaluate --n-neighbours x": "--n-neighbours",
    "evaluate --sensing-option x=1": "--sensing-option",
    "evaluate --sensing scanner --sensing-option scanner.sigma_range_m": "--sensing-option",
    "evaluate --sensing scanner --sensing-option scanner.sigma_range_m=abc": "--sensing-option",
    "evaluate --sensing scanner --sensing-option scanner.sigma_range_m=nan": "--sensing-option",
    "evaluate --sensing scanner --sensing-option scanner.rate_hz=-1": "rate_hz",
    "evaluate --sensing scanner --sensing-option scanner.range=5": "--sensing-option",
    "evaluate --sensing scanner --sensing-option scanner.n_neighbours=5": "--n-neighbours",
    "evaluate --sensing scanner --sensing-option acoustic.loss=0.2": "--sensing-option",
    "evaluate --sensing-option acoustic.loss=0.2": "--sensing-option",
    "evaluate --sensing acoustic --sensing-option acoustic.loss=1.5": "acoustic.loss",
    "evaluate --sensing acoustic --sensing-option acoustic.loss=0.1 --sensing-option acoustic.loss=0.2": "twice",
    "evaluate --sensing acoustic --sensing-option acoustic.burst=maybe": "acoustic.burst",
    "evaluate --sensing acoustic --sensing-option acoustic.burst.p_bad=0.1": "--sensing-option",
    "evaluate --sensing acoustic --sensing-option acoustic.burst.loss_in_bad=2": "loss_in_bad",
    "evaluate --sensing acoustic --sensing-option acoustic.packet_s=5": "msg_period_s",
    "train --obs-layout 3": "obs_layout",
    "train --obs-layout x": "--obs-layout",
    "train --n-neighbours -1": "n_neighbours",
    "train --n-neighbours 65": "n_neighbours",
    "train --sensing sonar": "sensing",
}
CASES += list(NEW_OPTIONS)


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "existing_file").write_text("x")
    (tmp_path / "emptydir").mkdir()
    (tmp_path / "truncdir").mkdir()
    (tmp_path / "truncdir" / "episodes.csv").write_text("controller,scenario,seed\nppo,F1")
    (tmp_path / "bad.toml").write_text('name = "x"\n[path]\ntype = "radial"\nR0 = -1.0\n')
    return tmp_path


@pytest.mark.parametrize("line", CASES)
def test_user_error_is_one_line_and_exit_2(line, workdir, capsys, monkeypatch):
    from agents import evaluate, train

    def forbidden(*a, **k):
        raise AssertionError(f"work started before the arguments were checked: {line}")

    monkeypatch.setattr(evaluate, "run_episode", forbidden)
    monkeypatch.setattr(train, "train", forbidden)
    monkeypatch.setattr(cli, "run_scenario", forbidden)
    monkeypatch.setattr(cli, "acceptance_table", forbidden)
    try:
        rc = cli.main(shlex.split(line))
    except SystemExit as exc:
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, (line, rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in err, (line, err)


@pytest.mark.parametrize("line", sorted(NEW_OPTIONS))
def test_new_option_errors_name_the_option(line, workdir, capsys, monkeypatch):
    from agents import evaluate, train

    monkeypatch.setattr(evaluate, "run_episode", lambda *a, **k: pytest.fail(f"an episode ran: {line}"))
    monkeypatch.setattr(train, "train", lambda *a, **k: pytest.fail(f"training ran: {line}"))
    rc = cli.main(shlex.split(line))
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, (line, err)
    assert NEW_OPTIONS[line] in err, (line, err)


def test_contract_covers_every_command():
    assert {c.split()[0] for c in CASES if c and not c.startswith("-")} >= {
        "evaluate", "simulate", "scenarios", "table", "demo", "train", "report"}  # fmt: skip
