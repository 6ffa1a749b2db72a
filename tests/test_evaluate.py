"""Evaluation: scores from the true state, any scenario spec, episode files, and one-line user errors."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from agents import evaluate as ev
from agents import results
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.scenarios import SCENARIOS, get_scenario
from baselines.brains import LyapunovFollower

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def strip(rows, drop=("wall_s",)):
    """Rows comparable with ==: NaN as a string, wall time aside."""
    return [{k: ("nan" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items() if k not in drop}
            for r in rows]  # fmt: skip


# ----------------------------------------------------------------------------- scores from the true state


def test_true_errors_are_the_batch_errors_and_equal_the_clean_observation():
    b = FormationBatch(EnvConfig(scenario="F3-1"), 1)
    obs = b.reset(seed=0)
    brain = LyapunovFollower("three-input")
    for _ in range(30):
        e = ev.true_errors(b, 0)
        assert e.dtype == np.float64 and e.shape == (b.n, 3)
        np.testing.assert_array_equal(e, b.errors[0])
        np.testing.assert_allclose(e, obs[0, :, :3], atol=2e-5)  # the observation is the same Eq. 24, float32
        obs = b.step(brain.act(obs[0])[None])[0]


class _Oracle:
    """The three-input law, acting on the *clean* observation whatever the env hands it.

    With the env's observations corrupted, the closed loop is unchanged; so an evaluation that scored
    from the observation would see the noise, one that scores from the true state would not.
    """

    name = "lyapunov-3in"

    def __init__(self, clean):
        self.inner = LyapunovFollower("three-input")
        self.clean = clean
        self.corrupted_inputs = 0

    def reset(self, seed=None):
        self.inner.reset(seed)

    def act(self, o):
        if "obs" in self.clean:
            truth = self.clean["obs"][0]
            assert o.shape == truth.shape
            self.corrupted_inputs += int(np.abs(o[:, :3] - truth[:, :3]).mean() > 0.5)
            o = truth
        return self.inner.act(o)


def test_scores_come_from_the_true_state_not_the_observation(monkeypatch):
    kw = dict(scenarios=["F1", "random-3"], seeds=[0, 1], limits="realistic", duration=1.5, init_noise=0.5,
              keep_trajectories=True)  # fmt: skip
    clean_rows, clean_trajs = ev.evaluate([_Oracle({})], **kw)

    store = {}
    real_step, real_reset = FormationBatch.step_checked, FormationBatch.reset  # every view steps through it
    rng = np.random.default_rng(0)

    def corrupt(batch, obs):
        store["obs"] = obs.copy()
        noise = rng.normal(0.0, 0.3, obs.shape).astype(np.float32)
        noise[..., :3] += np.float32(1.0)  # every error component off by ~1 m / 1 rad
        batch.obs[...] = obs + noise  # what the env returns and what batch.obs holds: both corrupted
        return batch.obs.copy()

    def noisy_step(self, actions):
        obs, *rest = real_step(self, actions)
        return (corrupt(self, obs), *rest)

    def noisy_reset(self, seed=None, scenarios=None):
        return corrupt(self, real_reset(self, seed=seed, scenarios=scenarios))

    monkeypatch.setattr(FormationBatch, "step_checked", noisy_step)
    monkeypatch.setattr(FormationBatch, "reset", noisy_reset)
    oracle = _Oracle(store)
    noisy_rows, noisy_trajs = ev.evaluate([oracle], **kw)

    steps = sum(r["steps"] for r in noisy_rows)
    assert oracle.corrupted_inputs == steps > 0  # the noise really reached the controller, at every step
    assert strip(noisy_rows) == strip(clean_rows)
    for key, tr in clean_trajs.items():
        np.testing.assert_array_equal(noisy_trajs[key].errors, tr.errors)
        np.testing.assert_array_equal(noisy_trajs[key].lyapunov, tr.lyapunov)
    # and the noise is large enough to move the scores, had they been computed from the observation
    tr = clean_trajs[("lyapunov-3in", "F1", 0)]
    shifted = ev.score_trajectory(_with_errors(tr, tr.errors[:, 1:] + 1.0), _episode(clean_rows[0]))
    assert abs(shifted["steady_rms_m"] - clean_rows[0]["steady_rms_m"]) > 0.5


def _with_errors(tr, fol_errors):
    import dataclasses

    err = tr.errors.copy()
    err[:, 1:] = fol_errors
    return dataclasses.replace(tr, errors=err)


def _episode(row):
    return {"truncated": not row["terminated_early"], "steps": row["steps"], "return_per_follower": [0.0],
            "collision": row["collision"], "formation_lost": row["formation_lost"],
            "numerical_error": row["numerical_error"]}  # fmt: skip


def test_follower_lyapunov_uses_the_scenario_gains():
    g = get_scenario("F1").gains
    _, trajs = ev.evaluate(["lyapunov-3in"], ["F1"], [0], duration=0.3, keep_trajectories=True)
    tr = trajs[("lyapunov-3in", "F1", 0)]
    e = tr.errors[:, 1:]
    u2 = 0.5 * (e[..., 0] ** 2 + e[..., 1] ** 2) + g.a * g.gamma[2] * e[..., 2] ** 2 / (2 * g.gamma[1])
    np.testing.assert_allclose(tr.lyapunov[:, 1:], u2, rtol=1e-12)
    assert tr.a == g.a


# ----------------------------------------------------------------------------- scenario specs


def test_evaluate_takes_scenario_objects_names_and_limits():
    mine = get_scenario("F1").with_options(name="my-F1")
    rows = ev.evaluate(["lyapunov-3in"], [mine, "F1", "F1@none"], [0, 1], duration=0.5, init_noise=0.3)
    assert [r["scenario"] for r in rows] == ["my-F1"] * 2 + ["F1"] * 2 + ["F1@none"] * 2
    assert [r["limits"] for r in rows] == ["realistic"] * 4 + ["none"] * 2
    # a Scenario object is perturbed by the seed exactly like its registered name
    assert strip(rows[:2], ("wall_s", "scenario")) == strip(rows[2:4], ("wall_s", "scenario"))


def test_seed_perturbs_any_scenario_with_the_documented_draws():
    s = get_scenario("F4")

    def reference(scenario, seed, radius):  # the draws of the issue, written out
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA11F]))
        out = []
        for f in scenario.followers0:
            r, a = radius * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
            out.append((f[0] + r * math.cos(a), f[1] + r * math.sin(a), f[2] + rng.uniform(-0.2, 0.2), *f[3:]))
        return tuple(out)

    for seed in (0, 3):
        got = ev.episode_scenario("F4", seed, "realistic", 0.5).followers0
        np.testing.assert_allclose(got, reference(s, seed, 0.5), rtol=0, atol=1e-15)
        obj = ev.episode_scenario(s.with_options(name="x"), seed, "realistic", 0.5).followers0
        np.testing.assert_array_equal(obj, got)
    for spec in ("random", "random-4"):  # the random families too: same draws on top of the drawn start
        base = ev.episode_scenario(spec, 2, "none", 0.0)
        moved = ev.episode_scenario(spec, 2, "none", 0.5)
        np.testing.assert_allclose(moved.followers0, reference(base, 2, 0.5), atol=1e-15)
    assert ev.episode_scenario("F4", 0, "none", 0.0).followers0 == s.followers0


def test_random_spec_runs_the_scenario_the_env_draws():
    scen = ev.episode_scenario("random", 4, "realistic", 0.0, duration=2.0)
    b = FormationBatch(EnvConfig(scenario="random", limits="realistic", duration=2.0), 1)
    b.reset(seed=4)
    assert scen == b.scenarios[0]


def test_scenario_file_spec(tmp_path):
    """A .toml path (or PATH@LIMITS) runs like the scenario it holds; the row label is the file stem."""
    from auvform_env.scenario_io import save_scenario

    path = tmp_path / "my_case.toml"
    save_scenario(get_scenario("F1").with_options(name="inner-name"), str(path))
    rows = ev.evaluate(["lyapunov-3in"], [str(path), f"{path}@none", "F1"], [0], duration=0.3, init_noise=0.4)
    assert [r["scenario"] for r in rows] == ["my_case", "my_case@none", "F1"]
    assert [r["limits"] for r in rows] == ["realistic", "none", "realistic"]
    assert strip(rows[:1], ("wall_s", "scenario")) == strip(rows[2:], ("wall_s", "scenario"))
    with pytest.raises(ValueError, match="no such"):
        ev.resolve_spec(str(tmp_path / "absent.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text().replace("duration = ", "duration = -", 1))
    with pytest.raises(ValueError, match="bad.toml:"):
        ev.resolve_spec(str(bad))


def test_bad_specs_are_refused_before_any_episode(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("an episode ran")

    monkeypatch.setattr(ev, "run_episode", boom)
    for spec, match in (("F9", "allowed: F1"), ("F1@huge", "limits"), ("random-x", "random-N"), ("", "allowed")):
        with pytest.raises(ValueError, match=match):
            ev.evaluate(["lyapunov"], ["F1", spec], [0])
    with pytest.raises(ValueError, match="twice"):
        ev.evaluate(["lyapunov"], ["F1", "F1"], [0])
    with pytest.raises(ValueError, match="unknown controller"):
        ev.evaluate(["lyapunov", "nope"], ["F1"], [0])
    with pytest.raises(ValueError, match="init_noise"):
        ev.evaluate(["lyapunov"], ["F1"], [0], init_noise=float("nan"))
    with pytest.raises(ValueError, match="duration"):
        ev.evaluate(["lyapunov"], ["F1"], [0], duration=0.0)


# ----------------------------------------------------------------------------- episode files


def test_episode_file_round_trip_without_pickle(tmp_path):
    _, trajs = ev.evaluate(["lyapunov"], ["F2-1@none"], [0], duration=0.5, keep_trajectories=True)
    tr = trajs[("lyapunov", "F2-1@none", 0)]
    path = results.episode_path(str(tmp_path), "lyapunov", "F2-1@none", 0)
    results.save_episode(tr, path, {"row": {"seed": 0, "x": float("nan")}})
    with np.load(path, allow_pickle=False) as z:  # plain arrays only
        assert all(z[k].dtype != object for k in z.files)
    back = results.load_episode(path)
    for k in results.EPISODE_ARRAYS:
        np.testing.assert_array_equal(getattr(back, k), getattr(tr, k))
    assert (back.scenario, back.controller, back.a, back.diverged_time) == (tr.scenario, tr.controller, tr.a, None)
    assert back.info["meta"]["row"]["seed"] == 0 and math.isnan(back.info["meta"]["row"]["x"])


def test_episode_paths_are_sanitised_and_distinct(tmp_path):
    out = str(tmp_path)
    labels = ["F1", "F1@none", "a/b", "../x", "..", "a b", "a_b", "a__b", "a~5Fb", "", "é"]
    paths = {results.episode_path(out, c, s, 0) for c in labels for s in labels}
    assert len(paths) == len(labels) ** 2
    for p in paths:
        assert os.path.dirname(p) == os.path.join(out, "episodes")
        assert "/" not in os.path.basename(p) and " " not in os.path.basename(p)
    assert os.path.basename(results.episode_path(out, "lyapunov-3in", "F1@none", 3)) == "lyapunov-3in__F1@none__s3.npz"


def test_evaluate_writes_one_episode_file_per_row_and_report_reads_only_files(tmp_path, monkeypatch):
    out = str(tmp_path / "run")
    rows = ev.evaluate(["lyapunov", "lyapunov-3in"], ["F1@none", "random-3"], [0, 1], duration=0.6, out_dir=out)
    files = sorted(os.listdir(os.path.join(out, "episodes")))
    assert len(files) == len(rows) == 8
    for r in rows:
        tr = results.load_episode(results.episode_path(out, r["controller"], r["scenario"], r["seed"]))
        assert strip([{**ev.score_trajectory(tr, tr.info["meta"]["episode"])}]) == strip(
            [{k: r[k] for k in ev.score_trajectory(tr, tr.info["meta"]["episode"])}]
        )
    assert strip(results.read_rows(os.path.join(out, "episodes.csv"))) == strip(rows)

    def boom(*a, **k):
        raise AssertionError("the report ran an episode")

    monkeypatch.setattr(ev, "run_episode", boom)
    monkeypatch.setattr(ev, "make_controller", boom)
    from agents.report import write_report

    text = open(write_report(out)).read()
    for sc in ("F1@none", "random-3"):
        for kind in ("trajectories", "errors", "forces"):
            name = f"{sc}_{kind}.png"
            assert os.path.getsize(os.path.join(out, "figures", name)) > 1000
            assert f"figures/{name}" in text
    code = (
        "import sys; from agents.report import write_report; write_report(sys.argv[1])\n"
        "bad = [m for m in ('agents.evaluate', 'baselines.brains', 'agents.policy') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, out], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": ROOT})  # fmt: skip
    assert proc.returncode == 0, proc.stderr


def test_report_without_episode_files_still_writes_tables(tmp_path):
    out = str(tmp_path / "old")
    ev.evaluate(["lyapunov"], ["F1"], [0], duration=0.3, out_dir=out)
    for f in os.listdir(os.path.join(out, "episodes")):
        os.remove(os.path.join(out, "episodes", f))
    from agents.report import write_report

    text = open(write_report(out)).read()
    assert "| lyapunov |" in text and "No figures" in text


# ----------------------------------------------------------------------------- command-line user errors


def _cli(*args, patch_episodes=True, cwd=None):
    """``auvform ARGS`` in a real process; episodes raise, so a user error must be found before them."""
    code = (
        "import sys\n"
        "import agents.evaluate as ev\n"
        "def boom(*a, **k):\n"
        "    raise SystemExit('an episode ran')\n"
        f"if {patch_episodes!r}: ev.run_episode = boom\n"
        "from agents.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd or ROOT, env={**os.environ, "PYTHONPATH": ROOT})  # fmt: skip


def _user_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith(("auvform evaluate: error:", "auvform report: error:")), lines[0]
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


BAD_SEEDS = ("a", "5-", "-", "1.5", "1-2-3", "3-1", " ", "", "0,,2", "-1", "0,0")


@pytest.mark.parametrize("text", BAD_SEEDS)
def test_parse_seeds_rejects(text):
    with pytest.raises(ValueError, match="--seeds"):
        ev.parse_seeds(text)


def test_parse_seeds_accepts():
    assert ev.parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert ev.parse_seeds("0,2,5") == [0, 2, 5]
    assert ev.parse_seeds("7") == [7]
    assert ev.parse_seeds("0-2,5") == [0, 1, 2, 5]


@pytest.mark.parametrize("text", ("a", "5-", "-", "1.5", "1-2-3", "3-1", " "))
def test_cli_bad_seeds(tmp_path, text):
    _user_error(_cli("evaluate", "--seeds", text, "--out", str(tmp_path / "o")), "--seeds")
    assert not (tmp_path / "o").exists()


def test_cli_unknown_controller_and_scenario(tmp_path):
    line = _user_error(_cli("evaluate", "--controllers", "lyapunov,nope", "--seeds", "0", "--out", str(tmp_path)))
    assert "nope" in line and all(c in line for c in ev.CONTROLLERS)
    line = _user_error(_cli("evaluate", "--scenarios", "F1,F9", "--seeds", "0", "--out", str(tmp_path)))
    assert "F9" in line and all(n in line for n in SCENARIOS) and "random-N" in line
    _user_error(_cli("evaluate", "--scenarios", "", "--seeds", "0", "--out", str(tmp_path)), "no scenarios")
    _user_error(_cli("evaluate", "--scenario-file", str(tmp_path / "x.toml"), "--out", str(tmp_path)), "x.toml")
    _user_error(_cli("evaluate", "--controllers", "p=" + str(tmp_path / "no.npz"), "--out", str(tmp_path)), "no.npz")


def test_cli_out_must_be_a_writable_directory(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    _user_error(_cli("evaluate", "--seeds", "0", "--out", str(f)), "file")
    _user_error(_cli("evaluate", "--seeds", "0", "--out", str(f / "sub")), "not a writable directory")
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            _user_error(_cli("evaluate", "--seeds", "0", "--out", str(ro)), "not a writable directory")
        finally:
            ro.chmod(0o700)


@pytest.mark.parametrize(
    "args, needle",
    [(("--init-noise", "-0.1"), "--init-noise"), (("--init-noise", "nan"), "--init-noise"),
     (("--init-noise", "inf"), "--init-noise"), (("--init-noise", "x"), "--init-noise"),
     (("--duration", "0"), "--duration"), (("--duration", "-1"), "--duration"), (("--duration", "inf"), "--duration"),
     (("--duration", "nan"), "--duration"), (("--limits", "huge"), "--limits"), (("--bogus",), "--bogus")],
)  # fmt: skip
def test_cli_bad_numbers_and_options(tmp_path, args, needle):
    _user_error(_cli("evaluate", "--seeds", "0", "--out", str(tmp_path), *args), needle)


def test_cli_debug_shows_the_traceback(tmp_path):
    proc = _cli("evaluate", "--seeds", "5-", "--out", str(tmp_path), "--debug")
    assert proc.returncode != 0 and "Traceback" in proc.stderr and "UserError" in proc.stderr


def test_cli_report_errors(tmp_path):
    _user_error(_cli("report", str(tmp_path / "absent")), "no such directory")
    _user_error(_cli("report", str(tmp_path)), "episodes.csv")  # an empty directory
    run = tmp_path / "run"
    _user_error(_cli("report"), "RUN_DIR")
    ev.evaluate(["lyapunov"], ["F1"], [0, 1], duration=0.3, out_dir=str(run))
    csv_path = run / "episodes.csv"
    good = csv_path.read_text()
    csv_path.write_text("")
    _user_error(_cli("report", str(run)), "empty")
    csv_path.write_text(good.splitlines()[0] + "\n")
    _user_error(_cli("report", str(run)), "no episodes")
    csv_path.write_text(good[: len(good) - 40])  # cut inside the last row
    _user_error(_cli("report", str(run)), "truncated")
    csv_path.write_text("a,b\n1,2\n")
    _user_error(_cli("report", str(run)), "missing columns")
    csv_path.write_text(good.replace(",False,", ",maybe,", 1))
    _user_error(_cli("report", str(run)), "malformed")
    csv_path.write_text(good)
    proc = _cli("report", str(run), "--no-figures")
    assert proc.returncode == 0, proc.stderr
    assert (run / "report.md").exists()


def test_cli_evaluate_then_report_end_to_end(tmp_path):
    out = tmp_path / "ev"
    args = ["--controllers", "lyapunov-3in", "--scenarios", "F1@none", "--seeds", "0,2", "--duration", "0.5"]
    proc = _cli("evaluate", *args, "--init-noise", "0", "--out", str(out), "--report", patch_episodes=False)
    assert proc.returncode == 0, proc.stderr
    assert len(results.read_rows(str(out / "episodes.csv"))) == 2
    assert sorted(os.listdir(out / "episodes")) == ["lyapunov-3in__F1@none__s0.npz", "lyapunov-3in__F1@none__s2.npz"]
    assert "figures/F1@none_errors.png" in (out / "report.md").read_text()


def test_cli_scenario_files_alone_run_only_the_files(tmp_path):
    """--scenario-file without --scenarios runs the files only; with --scenarios, both."""
    from auvform_env.scenario_io import save_scenario

    f = tmp_path / "mine.toml"
    save_scenario(get_scenario("F1"), str(f))
    base = ["--controllers", "lyapunov-3in", "--seeds", "0", "--duration", "0.3", "--scenario-file", str(f)]
    proc = _cli("evaluate", *base, "--out", str(tmp_path / "a"), patch_episodes=False)
    assert proc.returncode == 0, proc.stderr
    assert [r["scenario"] for r in results.read_rows(str(tmp_path / "a" / "episodes.csv"))] == ["mine"]
    proc = _cli("evaluate", *base, "--scenarios", "F1", "--out", str(tmp_path / "b"), patch_episodes=False)
    assert proc.returncode == 0, proc.stderr
    assert [r["scenario"] for r in results.read_rows(str(tmp_path / "b" / "episodes.csv"))] == ["F1", "mine"]


def test_overview_table_cells():
    from agents.report import overview_table

    def row(c, s, rms, early=False, coll=False, lost=False):
        return {"controller": c, "scenario": s, "steady_rms_m": rms, "terminated_early": early, "collision": coll,
                "formation_lost": lost, "numerical_error": False}  # fmt: skip

    rows = [row("a", "F1", 0.1), row("a", "F1", 0.3), row("b", "F1", float("nan"), True, coll=True),
            row("b", "F1", 0.2), row("a", "F4", float("nan"), True, lost=True), row("b", "F4", 0.5)]  # fmt: skip
    lines = overview_table(rows)
    assert lines[0] == "| scenario | a | b |"
    assert lines[2] == "| F1 | 0.2 [2/2] | 0.2 [1/2] (1c) |"
    assert lines[3] == "| F4 | - [0/1] (1l) | 0.5 [1/1] |"


# ----------------------------------------------------------------------------- sensing and observation layouts

_DATA = os.path.join(os.path.dirname(__file__), "data")
# layout-1 policies trained under ideal sensing (the ppo and residual shipped until session 10), under their names
PPO1 = "ppo=" + os.path.join(_DATA, "layout1_ppo_velocity.npz")
RES1 = "residual=" + os.path.join(_DATA, "layout1_residual_velocity.npz")


def test_each_controller_runs_on_its_own_layout_under_the_evaluation_sensing():
    """Lyapunov brains on layout 2 (K = n_neighbours), layout-1 policies (the ppo and residual of sessions
    1-10) on their file's layout 1; under ideal
    sensing layout 2's first 15 entries are layout 1's, so the Lyapunov rows equal a layout-1 evaluation's."""
    kw = dict(scenarios=["F1"], seeds=[0], duration=1.0, init_noise=0.3)
    rows = ev.evaluate(["lyapunov-3in", PPO1, RES1], n_neighbours=2, **kw)
    assert [(r["obs_layout"], r["n_neighbours"]) for r in rows] == [(2, 2), (1, 0), (1, 0)]
    assert [r["sensing"] for r in rows] == ["ideal"] * 3 and {r["sensing_options"] for r in rows} == {""}
    assert [r["trained_sensing"] for r in rows] == ["", "ideal", "ideal"]
    (v1,) = ev.evaluate(["lyapunov-3in"], obs_layout=1, **kw)
    assert (v1["obs_layout"], v1["n_neighbours"]) == (1, 0)
    drop = ("wall_s", "obs_layout", "n_neighbours")
    assert strip([v1], drop) == strip(rows[:1], drop)


def test_sensing_reaches_every_controller_and_is_recorded(tmp_path):
    kw = dict(scenarios=["F1"], seeds=[0], duration=3.0, init_noise=0.3)
    names = ["lyapunov-3in", PPO1, RES1]
    ideal = ev.evaluate(names, **kw)
    opts = {"mode": "scanner+acoustic", "acoustic": {"latency_s": 2.0, "loss": 0.2}}
    sensed = ev.evaluate(names, sensing=opts, out_dir=str(tmp_path / "run"), **kw)
    for a, b in zip(ideal, sensed):  # the same scenario, other information: another closed loop
        assert a["return"] != b["return"], a["controller"]
    assert {r["sensing"] for r in sensed} == {"scanner+acoustic"}
    assert {r["sensing_options"] for r in sensed} == {"acoustic.latency_s=2.0;acoustic.loss=0.2"}
    again = ev.evaluate(names, sensing=opts, **kw)  # the sensors' noise and losses come from the seed
    assert strip(again) == strip(sensed)
    back = results.read_rows(str(tmp_path / "run" / "episodes.csv"))
    # the layout-1 policies, trained under ideal sensing, read the leader estimate in a layout-2 env (the default
    # policy_input="estimated"; tests/test_estimated_input.py)
    assert [(r["sensing"], r["obs_layout"], r["n_neighbours"], r["trained_sensing"]) for r in back] == [
        ("scanner+acoustic", 2, 3, ""), ("scanner+acoustic", 2, 3, "ideal"), ("scanner+acoustic", 2, 3, "ideal")]
    meta = results.read_meta(str(tmp_path / "run"))
    assert meta["sensing_mode"] == "scanner+acoustic" and meta["sensing"]["acoustic"]["latency_s"] == 2.0
    assert meta["n_neighbours"] == 3 and meta["controller_layouts"]["ppo"]["obs_dim"] == 37
    assert meta["controller_layouts"]["lyapunov-3in"]["obs_dim"] == 37 and meta["policy_input"] == "estimated"
    for p in ("ppo", "residual"):
        assert meta["policies"][p]["trained_sensing_mode"] == "ideal" and meta["policies"][p]["sensing_mismatch"]
        assert meta["policies"][p]["input"] == "estimated" and meta["policies"][p]["obs_dim"] == 15
    raw = ev.evaluate(names, sensing=opts, policy_input="raw", **kw)
    assert [(r["obs_layout"], r["n_neighbours"]) for r in raw] == [(2, 3), (1, 0), (1, 0)]
    assert strip(raw[:1]) == strip(sensed[:1])  # the law is the same either way


def test_bad_sensing_options_are_refused_before_any_episode(monkeypatch):
    monkeypatch.setattr(ev, "run_episode", lambda *a, **k: pytest.fail("an episode ran"))
    with pytest.raises(ValueError, match="sensing"):
        ev.evaluate(["lyapunov"], ["F1"], [0], sensing="sonar")
    with pytest.raises(ValueError, match="rate_hz"):
        ev.evaluate(["lyapunov"], ["F1"], [0], sensing={"mode": "scanner", "scanner": {"rate_hz": 0.0}})
    with pytest.raises(ValueError, match="n_neighbours"):
        ev.evaluate(["lyapunov"], ["F1"], [0], n_neighbours=-1)


def test_sensing_option_text_round_trips():
    from agents.sensing_options import options_text, parse_options, spec_of

    items = ["scanner.sigma_range_m=0.2", "acoustic.latency_s=2", "acoustic.loss=0.2", "acoustic.burst=true"]
    spec = spec_of(parse_options("scanner+acoustic", items))
    assert spec.scanner.sigma_range_m == 0.2 and spec.acoustic.latency_s == 2.0
    assert spec.acoustic.burst is not None and spec.acoustic.burst.mean_loss == pytest.approx(0.2)
    text = options_text(spec)
    assert spec_of(parse_options("scanner+acoustic", text.split(";"))) == spec
    assert options_text(spec_of("scanner+acoustic")) == "" and options_text(spec_of("acoustic")) == ""
    # parameters of a sensor the mode does not use are not the row's
    assert options_text(spec_of({"mode": "scanner", "acoustic": {"loss": 0.3}})) == ""


def test_cli_evaluate_under_sensing_end_to_end(tmp_path, capsys):
    from agents.cli import main

    out = tmp_path / "ev"
    rc = main(["evaluate", "--sensing", "scanner+acoustic", "--n-neighbours", "3", "--controllers",
               ",".join(["lyapunov-3in", PPO1, RES1]), "--scenarios", "F1", "--seeds", "0", "--duration", "10",
               "--out", str(out)])  # fmt: skip
    printed = capsys.readouterr().out
    assert rc == 0
    rows = results.read_rows(str(out / "episodes.csv"))
    assert [r["controller"] for r in rows] == ["lyapunov-3in", "ppo", "residual"]
    assert {r["sensing"] for r in rows} == {"scanner+acoustic"}
    assert [(r["obs_layout"], r["n_neighbours"], r["trained_sensing"], r["policy_input"]) for r in rows] == [
        (2, 3, "", ""), (2, 3, "ideal", "estimated"), (2, 3, "ideal", "estimated")]  # fmt: skip
    assert all(r["steps"] == 500 and math.isfinite(r["return"]) for r in rows)
    header = (out / "episodes.csv").read_text().splitlines()[0].split(",")
    assert {"sensing", "sensing_options", "obs_layout", "n_neighbours", "trained_sensing"} <= set(header)
    assert "Sensing: `scanner+acoustic`." in printed
    assert "ppo (layout 2, K=3, trained under ideal, reading the leader estimate)" in printed
    assert "| scenario | lyapunov-3in | ppo | residual |" in printed
    rc = main(["evaluate", "--sensing", "acoustic", "--sensing-option", "acoustic.latency_s=2", "--controllers",
               "lyapunov-3in", "--scenarios", "F1", "--seeds", "0", "--duration", "1", "--out", str(tmp_path / "o")])
    assert rc == 0
    (row,) = results.read_rows(str(tmp_path / "o" / "episodes.csv"))
    assert (row["sensing"], row["sensing_options"]) == ("acoustic", "acoustic.latency_s=2.0")


def test_report_shows_the_sensing_when_rows_differ(tmp_path):
    from agents.report import write_report

    kw = dict(scenarios=["F1"], seeds=[0, 1], duration=0.6, init_noise=0.3)
    ev.evaluate(["lyapunov-3in", PPO1], out_dir=str(tmp_path / "a"), **kw)
    ev.evaluate(["lyapunov-3in", PPO1], sensing="scanner", out_dir=str(tmp_path / "b"), **kw)
    text = open(write_report(str(tmp_path / "b"), figures=False)).read()
    assert "Sensing: `scanner`." in text
    assert "ppo (layout 2, K=3, trained under ideal, reading the leader estimate)" in text
    assert "| ppo |" in text and "[scanner]" not in text  # one sensing: the labels stay
    both = tmp_path / "both"
    both.mkdir()
    a = (tmp_path / "a" / "episodes.csv").read_text().splitlines()
    b = (tmp_path / "b" / "episodes.csv").read_text().splitlines()
    (both / "episodes.csv").write_text("\n".join(a + b[1:]) + "\n")
    text = open(write_report(str(both), figures=False)).read()
    for label in ("lyapunov-3in [ideal]", "ppo [ideal]", "lyapunov-3in [scanner]", "ppo [scanner]"):
        assert f"| {label} |" in text, label
    assert "P(ppo [scanner] steady RMS < lyapunov-3in [scanner])" in text
    assert "P(ppo [ideal] steady RMS < lyapunov-3in [ideal])" in text


def test_old_episode_csv_reads_as_layout_1_ideal(tmp_path):
    out = tmp_path / "run"
    ev.evaluate(["lyapunov"], ["F1"], [0], duration=0.3, out_dir=str(out))
    path = out / "episodes.csv"
    lines = [line.split(",") for line in path.read_text().splitlines()]
    new = [i for i, k in enumerate(lines[0]) if k in results.OPTIONAL_FIELDS]
    path.write_text("\n".join(",".join(v for i, v in enumerate(line) if i not in new) for line in lines) + "\n")
    (row,) = results.read_rows(str(path))
    assert (row["sensing"], row["sensing_options"], row["obs_layout"], row["n_neighbours"]) == ("ideal", "", 1, 0)


def test_safety_table_cells_cover_every_episode():
    """The report's safety overview: cost rate averaged over every episode (those that ended early too), the
    closest approach of any, the share filtered; a row without the columns (older CSV) reads nan / 0."""
    from agents.report import safety_table

    def row(c, s, rate, sep, filt, early=False):
        return {"controller": c, "scenario": s, "cost_rate": rate, "min_separation_m": sep, "filter_rate": filt,
                "terminated_early": early}  # fmt: skip

    rows = [row("a", "F1", 0.0, 2.0, 0.1), row("a", "F1", 0.5, 0.25, 0.3, early=True),
            row("b", "F1", float("nan"), 1.5, 0.0)]  # fmt: skip
    lines = safety_table(rows)
    assert lines[0] == "| scenario | a | b |"
    assert lines[2] == "| F1 | 0.25 / 0.25 / 20 % | - / 1.50 / 0 % |"
