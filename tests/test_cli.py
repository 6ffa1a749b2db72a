"""The ``auvform`` command line: outcomes, not just exit codes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from agents import cli
from auvform_env.scenarios import SCENARIOS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("fig4_trajectories.png", "fig5_errors.png", "fig6_commands.png", "fig7_forces.png")


def test_scenarios_json_lists_exactly_the_registry(capsys):
    assert cli.main(["scenarios", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [s["name"] for s in listed] == list(SCENARIOS)
    for entry in listed:
        assert entry == json.loads(json.dumps(SCENARIOS[entry["name"]].summary()))


def test_scenarios_text_one_line_each(capsys):
    assert cli.main(["scenarios"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 + len(SCENARIOS)
    for line, (name, s) in zip(lines[1:], SCENARIOS.items()):
        assert line.split()[0] == name
        assert s.path.name in line and s.description in line


def test_simulate_writes_metrics_and_figures(tmp_path, capsys):
    out = tmp_path / "tmp"
    assert cli.main(["simulate", "F1", "--duration", "5", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "leader" in text and "follower_1" in text
    m = json.loads((out / "metrics.json").read_text())
    for key in ("scenario", "law", "limits", "rmap", "duration_s", "wall_time_s", "leader", "follower_0", "follower_1"):
        assert key in m, key
    assert (m["scenario"], m["law"], m["limits"], m["rmap"], m["duration_s"]) == (
        "F1",
        "three-input",
        "none",
        "robust",
        5.0,
    )
    for key in ("settling_time_s", "steady_rms_m", "peak_force", "rms_force", "control_effort", "min_separation_m"):
        assert key in m["leader"] and key in m["follower_0"]
    s = m["summary"]
    assert s["diverged"] is False and s["max_settling_time_s"] < 2.0
    assert m["wall_time_s"]["simulate_s"] < 5.0
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, name


def test_simulate_options_reach_the_run(tmp_path, capsys):
    out = tmp_path / "paper"
    args = ["simulate", "F1", "--duration", "1", "--law", "paper", "--limits", "realistic", "--rmap", "printed"]
    assert cli.main([*args, "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert (m["law"], m["limits"], m["rmap"], m["controller"]) == ("paper", "realistic", "printed", "lyapunov-paper")
    assert m["summary"]["leader_peak_force"][0] <= 2000.0 + 1e-9  # realistic limits clip F_u at 2 kN


def test_unknown_scenario_exits_2_listing_names(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate", "NOPE"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "NOPE" in err
    for name in SCENARIOS:
        assert name in err


def test_unknown_scenario_exit_code_in_a_real_process():
    proc = subprocess.run(
        [sys.executable, "-m", "agents.cli", "simulate", "NOPE"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "F1" in proc.stderr and "Traceback" not in proc.stderr


def test_table_markdown(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cli, "_registry", lambda: {"F1": SCENARIOS["F1"]})
    md = tmp_path / "table.md"
    assert cli.main(["table", "--limits", "none,realistic", "--law", "three-input", "--out", str(md)]) == 0
    rows = [r for r in md.read_text().splitlines() if r.startswith("| F1 ")]
    assert len(rows) == 2
    assert all(r.count("|") == cli.TABLE_HEADER.count("|") for r in rows)
    assert "| none | three-input |" in rows[0] and "| realistic | three-input |" in rows[1]
    assert rows[0].rstrip().endswith("| no |")
    assert cli.TABLE_HEADER in capsys.readouterr().out


def test_table_rejects_bad_choice(capsys):
    assert cli.main(["table", "--limits", "none,huge"]) == 2
    err = capsys.readouterr().err
    assert "realistic" in err and len(err.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- scenario files


def test_export_prints_the_toml(capsys):
    from auvform_env.scenario_io import from_toml, to_toml

    assert cli.main(["scenarios", "--export", "F4"]) == 0
    out = capsys.readouterr().out
    assert out == to_toml(SCENARIOS["F4"])
    assert from_toml(out) == SCENARIOS["F4"]


def test_export_writes_the_file(tmp_path, capsys):
    from auvform_env.scenario_io import load_scenario

    f = tmp_path / "f4.toml"
    assert cli.main(["scenarios", "--export", "F4", "--out", str(f)]) == 0
    assert capsys.readouterr().out == ""
    assert load_scenario(f) == SCENARIOS["F4"]


def test_simulate_from_a_scenario_file_matches_by_name(tmp_path, capsys):
    f = tmp_path / "f1.toml"
    assert cli.main(["scenarios", "--export", "F1", "--out", str(f)]) == 0
    a, b = tmp_path / "by_file", tmp_path / "by_name"
    assert cli.main(["simulate", "--scenario-file", str(f), "--duration", "1", "--out", str(a)]) == 0
    assert cli.main(["simulate", "F1", "--duration", "1", "--out", str(b)]) == 0
    ma, mb = (json.loads((d / "metrics.json").read_text()) for d in (a, b))
    for m in (ma, mb):
        del m["wall_time_s"]
    assert ma == mb and ma["scenario"] == "F1"


def test_run_scenario_accepts_a_scenario_object(tmp_path):
    s = SCENARIOS["F1"].with_options(name="my-F1")
    m = cli.run_scenario(s, str(tmp_path), duration=0.5, quiet=True)
    assert m["scenario"] == "my-F1" and m["duration_s"] == 0.5
    with pytest.raises(ValueError, match="random"):
        cli.run_scenario("random", str(tmp_path), quiet=True)


def _bad_f4(tmp_path):
    from auvform_env.scenario_io import to_toml

    lines = to_toml(SCENARIOS["F4"]).splitlines()
    n = [i for i, ln in enumerate(lines) if ln.startswith("rho_d =")][1]
    lines[n] = "rho_d = -1.0"
    f = tmp_path / "bad.toml"
    f.write_text("\n".join(lines) + "\n")
    return f, n + 1


@pytest.mark.parametrize(
    "args, expected",
    [
        (["simulate", "--scenario-file", "{bad}"], "{bad}:{line}: slots[1].rho_d: must be > 0 (m), got -1.0"),
        (["simulate", "--scenario-file", "{missing}"], "{missing}: no such scenario file"),
        (["simulate", "F1", "--scenario-file", "{bad}"], "not both"),
        (["simulate"], "--scenario-file"),
        (["scenarios", "--export", "NOPE"], "unknown scenario 'NOPE'"),
        (["scenarios", "--out", "x.toml"], "--out needs --export"),
        (["scenarios", "--export", "F4", "--out", "{tmp}/no/such/dir/f4.toml"], "cannot write"),
    ],
)
def test_scenario_file_errors_one_line_exit_2(tmp_path, capsys, args, expected):
    bad, line = _bad_f4(tmp_path)
    fill = dict(bad=bad, line=line, missing=tmp_path / "missing.toml", tmp=tmp_path)
    with pytest.raises(SystemExit) as exc:
        cli.main([a.format(**fill) for a in args])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith(f"auvform {args[0]}: error: ") and expected.format(**fill) in err


def test_bad_scenario_file_in_a_real_process(tmp_path):
    bad, line = _bad_f4(tmp_path)
    proc = subprocess.run(
        [sys.executable, "-m", "agents.cli", "simulate", "--scenario-file", str(bad)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == f"auvform simulate: error: {bad}:{line}: slots[1].rho_d: must be > 0 (m), got -1.0\n"
