"""agents/curves.py on synthetic curve.csv files: the Student-t interval on known data, runs evaluated at
different step counts, NaN steady RMS, and the errors (a missing file, a malformed --recipe)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from agents import curves
from agents.train import CURVE_FIELDS


def _write(path, steps, ret, rms):
    path.mkdir(parents=True, exist_ok=True)
    with open(path / "curve.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CURVE_FIELDS)
        w.writeheader()
        for s, r, e in zip(steps, ret, rms):
            w.writerow({"timesteps": s, "control_periods": 5 * s, "wall_s": 1.0, "eval_return_mean": r,
                        "eval_steady_rms_mean": e, "f1_steady_rms_max": "nan", "f1_return_mean": -1.0,
                        "train_ep_return_mean": "nan"})  # fmt: skip
    return str(path)


def test_interval_is_the_student_t_one_for_known_data(tmp_path):
    steps = [0, 100, 200]
    runs = [_write(tmp_path / f"r{k}", steps, [-10.0 - k, -5.0 + 2 * k, -1.0], [3.0, 1.0 + k, 0.5])
            for k in range(3)]  # fmt: skip
    rows = curves.aggregate({"A": runs})
    assert [r["timesteps"] for r in rows] == steps and not rows[0]["interpolated"]
    # step 100: returns -5, -3, -1: mean -3, sd 2, t(0.975, 2) = 4.302653
    half = 4.302652729911275 * 2.0 / math.sqrt(3)
    r = rows[1]
    assert r["eval_return_mean"] == pytest.approx(-3.0)
    assert r["eval_return_mean_lo"] == pytest.approx(-3.0 - half)
    assert r["eval_return_mean_hi"] == pytest.approx(-3.0 + half)
    assert r["eval_steady_rms_mean"] == pytest.approx(2.0) and r["eval_return_mean_n"] == 3
    # step 200: identical values, a zero-width interval
    assert rows[2]["eval_return_mean_lo"] == pytest.approx(-1.0) == rows[2]["eval_return_mean_hi"]


def test_nan_values_are_left_out_and_a_single_value_has_no_interval(tmp_path):
    a = _write(tmp_path / "a", [0, 100], [-1.0, -2.0], [float("nan"), 1.0])
    b = _write(tmp_path / "b", [0, 100], [-3.0, -4.0], [2.0, float("nan")])
    c = _write(tmp_path / "c", [0, 100], [-5.0, -6.0], [4.0, float("nan")])
    rows = curves.aggregate({"A": [a, b, c]})
    assert rows[0]["eval_steady_rms_mean"] == pytest.approx(3.0) and rows[0]["eval_steady_rms_mean_n"] == 2
    assert rows[1]["eval_steady_rms_mean"] == pytest.approx(1.0) and rows[1]["eval_steady_rms_mean_n"] == 1
    assert math.isnan(rows[1]["eval_steady_rms_mean_lo"]) and math.isnan(rows[1]["eval_steady_rms_mean_hi"])


def test_mismatched_step_counts_are_interpolated_on_the_common_range(tmp_path):
    a = _write(tmp_path / "a", [0, 100, 200, 300], [0.0, -10.0, -20.0, -30.0], [1.0, 1.0, 1.0, 1.0])
    b = _write(tmp_path / "b", [0, 150, 250], [0.0, -30.0, -50.0], [2.0, 2.0, 2.0])
    rows = curves.aggregate({"A": [a, b]})
    got = [r["timesteps"] for r in rows]
    assert got == [0, 100, 150, 200, 250]  # the union inside [0, 250], the range both runs cover
    assert all(r["interpolated"] for r in rows)
    by = {r["timesteps"]: r for r in rows}
    # a: -10 s / 100; b: -0.2 s: at 150 a = -15, b = -30; at 250 a = -25, b = -50
    assert by[150]["eval_return_mean"] == pytest.approx((-15.0 - 30.0) / 2)
    assert by[250]["eval_return_mean"] == pytest.approx((-25.0 - 50.0) / 2)
    assert by[100]["eval_return_mean"] == pytest.approx((-10.0 - 20.0) / 2)
    c = _write(tmp_path / "c", [400, 500], [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="do not overlap"):
        curves.aggregate({"A": [a, c]})


def test_interpolation_propagates_nan():
    xp = np.array([0.0, 100.0, 200.0])
    fp = np.array([1.0, np.nan, 3.0])
    out = curves._interp(np.array([0.0, 50.0, 100.0, 150.0, 200.0]), xp, fp)
    assert out[0] == 1.0 and out[4] == 3.0 and np.isnan(out[1:4]).all()


def test_a_resumed_runs_duplicate_step_keeps_the_later_row(tmp_path):
    a = _write(tmp_path / "a", [0, 100, 100, 200], [0.0, -1.0, -2.0, -3.0], [1.0] * 4)
    c = curves.load_curve(a)
    assert list(c["timesteps"]) == [0, 100, 200] and list(c["eval_return_mean"]) == [0.0, -2.0, -3.0]


def test_missing_file_is_a_clear_value_error(tmp_path):
    with pytest.raises(ValueError, match=r"nope/curve.csv: no such file"):
        curves.aggregate({"A": [str(tmp_path / "nope")]})
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "curve.csv").write_text("timesteps,wall_s\n0,1\n")
    with pytest.raises(ValueError, match="missing column"):
        curves.load_curve(str(bad))


def test_cli_writes_png_and_csv_and_reports_errors_in_one_line(tmp_path, capsys):
    runs = [_write(tmp_path / f"r{k}", [0, 100, 200], [-3.0 - k, -2.0, -1.0 + k], [2.0, 1.0, 0.5 + 0.1 * k])
            for k in range(3)]  # fmt: skip
    out = tmp_path / "fig"
    rc = curves.main(["--recipe", "A=" + ",".join(runs), "--recipe", "B=" + ",".join(runs[:2]), "--out", str(out)])
    assert rc == 0
    assert (out / "curves.png").stat().st_size > 1000
    with open(out / "curves.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["recipe"] for r in rows] == ["A"] * 3 + ["B"] * 3
    capsys.readouterr()
    for argv, msg in (
        (["--recipe", "A", "--out", str(out)], "expected LABEL=run_a,run_b"),
        (["--recipe", f"A={tmp_path / 'missing'}", "--out", str(out)], "no such file"),
        (["--recipe", f"A={runs[0]}", "--recipe", f"A={runs[1]}", "--out", str(out)], "given twice"),
    ):
        assert curves.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err


def test_report_has_a_learning_curve_section(tmp_path, capsys):
    """auvform report --curves: the figure, its CSV and each recipe's last evaluation (mean [95 % interval])."""
    import agents.evaluate as ev
    from agents import report

    out = str(tmp_path / "eval")
    ev.evaluate(["lyapunov"], ["F1"], [0], duration=0.3, out_dir=out)
    runs = [_write(tmp_path / f"r{k}", [0, 100, 200], [-5.0 - 2 * k, -3.0, -1.0 - 2 * k], [2.0, 1.0, 0.4 + 0.1 * k])
            for k in range(3)]  # fmt: skip
    assert report.main([out, "--no-figures", "--curves", "A=" + ",".join(runs), "--curves", "B=" + runs[0]]) == 0
    text = open(f"{out}/report.md").read()
    assert "## Learning curves" in text and "![learning curves](learning_curves.png)" in text
    half = 4.302652729911275 * 0.1 / math.sqrt(3)  # last step RMS 0.4, 0.5, 0.6: mean 0.5, sd 0.1
    assert f"| A | 3 | 200 | 0.5 [{0.5 - half:.3g}, {0.5 + half:.3g}] | -3 [" in text
    assert "| B | 1 | 200 | 0.4 | -1 |" in text  # one run: no interval
    assert (tmp_path / "eval" / "learning_curves.png").stat().st_size > 1000
    capsys.readouterr()
    assert report.main([out, "--curves", "A"]) == 2
    assert "--curves 'A': expected LABEL=run_a,run_b" in capsys.readouterr().err
    assert report.main([out, "--curves", f"A={tmp_path / 'nope'}"]) == 2
    assert "no such file" in capsys.readouterr().err
