"""Scenario files: exact round trips, same numbers as by name, one-line errors naming the key and the line."""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import pytest

import auvform_env
from auvform_env import references
from auvform_env.references import LinePath, Path, RadialPath
from auvform_env.scenario_io import PATH_TYPES, from_toml, load_scenario, resolve_scenario, save_scenario, to_toml
from auvform_env.scenarios import SCENARIOS, Disturbance, ParamChange, Scenario, get_scenario
from baselines.closed_loop import simulate

F4 = to_toml(SCENARIOS["F4"])


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_round_trip_every_registered_scenario(name):
    s = SCENARIOS[name]
    assert from_toml(to_toml(s)) == s
    assert to_toml(from_toml(to_toml(s))) == to_toml(s)


def test_round_trip_every_field_changed():
    """Non-default vehicle, gains, current, limits, windows and a line path survive too."""
    s = SCENARIOS["F1"].with_options(
        path=LinePath("my line", x0=1.5, y0=-2.25, heading=0.1 + 1e-12, speed=math.pi / 3),
        current=(0.1, -1e-300),
        limits="realistic",
        duration=12.345678901234567,
        disturbances=(Disturbance(1.0, 2.0, (1.0, -2.0, 3.5)), Disturbance(3.0, 4.0)),
        param_changes=(ParamChange(5.0, 6.0, (("N_rr", 0.5), ("m11", 2.0))), ParamChange(7.0, 8.0)),
        vehicle=dataclasses.replace(SCENARIOS["F1"].vehicle, m=200.0 / 3, X_udot=-1e-3),
        gains=dataclasses.replace(SCENARIOS["F1"].gains, k=(1.0, 2.0, 3.0), a=0.25),
        description='quotes " and \\ backslash, tab\t, newline\n, unicode \u03c6 and \x7f',
        figure="",
    )
    assert from_toml(to_toml(s)) == s


@pytest.mark.skipif(not hasattr(references, "LissajousPath"), reason="references.LissajousPath not in this branch")
def test_round_trip_lissajous_path():
    s = SCENARIOS["F1"].with_options(path=references.LissajousPath(ax=8.0, wy=0.2))
    assert from_toml(to_toml(s)) == s
    assert 'type = "lissajous"' in to_toml(s)


@pytest.mark.skipif(not hasattr(references, "WaypointPath"), reason="references.WaypointPath not in this branch")
def test_round_trip_waypoint_path():
    s = SCENARIOS["F1"].with_options(path=references.WaypointPath(((0.0, 0.0), (10.0, 0.0), (10.0, 5.5)), speed=0.8))
    assert from_toml(to_toml(s)) == s
    assert 'type = "waypoint"' in to_toml(s)


def test_a_new_path_type_needs_only_the_registry(monkeypatch):
    """Generic over the dataclass fields: tuple fields (waypoints) become arrays of arrays, and back."""

    @dataclasses.dataclass(frozen=True)
    class Polyline(Path):
        points: tuple
        speed: float = 1.0
        name: str = "poly"

        def derivatives(self, t):
            raise NotImplementedError

    monkeypatch.setitem(PATH_TYPES, "polyline", Polyline)
    s = SCENARIOS["F1"].with_options(path=Polyline(((0.0, 0.0), (10.0, -2.5), (1e-7, 3.0)), speed=0.75))
    text = to_toml(s)
    assert "points = [[0.0, 0.0], [10.0, -2.5], [1e-07, 3.0]]" in text
    assert from_toml(text) == s
    bad = text.replace("speed = 0.75", "speed = [0.75]")
    n = bad.splitlines().index("speed = [0.75]") + 1
    assert _error(bad) == f"f4.toml:{n}: path.speed: must be a number, got [0.75] (an array)"
    bad = text.replace("points = [[", "# points = [[")
    assert _error(bad).startswith(f"f4.toml:{bad.splitlines().index('[path]') + 1}: path.points: missing key")


def test_multiline_strings_do_not_confuse_the_line_numbers():
    text = F4.replace('figure = "Fig. 13"', 'figure = """\n[[slots]]\nrho_d = 1\n"""')
    text, n = _edit(text, "rho_d =", "rho_d = -1.0", occurrence=2)  # the string's line is the first hit
    assert _error(text) == f"f4.toml:{n}: slots[1].rho_d: must be > 0 (m), got -1.0"


def test_path_registry_names_the_written_types():
    assert PATH_TYPES["radial"] is RadialPath and PATH_TYPES["line"] is LinePath


def test_user_path_subclass_is_refused_on_export():
    class Spiral(Path):
        name = "spiral"

        def derivatives(self, t):
            raise NotImplementedError

    @dataclasses.dataclass(frozen=True)
    class MyRadial(RadialPath):  # a subclass may behave differently: not written as "radial"
        pass

    for path, cls in ((Spiral(), "Spiral"), (MyRadial(), "MyRadial")):
        s = SCENARIOS["F1"].with_options(path=path)
        with pytest.raises(ValueError, match=cls) as exc:
            to_toml(s)
        assert "radial" in str(exc.value) and "line" in str(exc.value)


def test_exported_f4_simulates_identically(tmp_path):
    f = tmp_path / "f4.toml"
    save_scenario(SCENARIOS["F4"], f)
    a, b = simulate("F4"), simulate(load_scenario(f))
    for fld in dataclasses.fields(a):
        va, vb = getattr(a, fld.name), getattr(b, fld.name)
        if isinstance(va, np.ndarray):
            assert np.array_equal(va, vb, equal_nan=True), fld.name
    assert np.array_equal(a.poses, b.poses) and a.diverged_time == b.diverged_time


def _rewards(scenario, steps=200):
    env = auvform_env.parallel_env(scenario)
    env.reset(seed=0)
    out = []
    for _ in range(steps):
        if not env.agents:
            break
        _, rew, _, _, _ = env.step({a: np.zeros(3, dtype=np.float32) for a in env.agents})
        out.append([rew[a] for a in sorted(rew)])
    return np.array(out)


def test_exported_f4_env_rewards_identical(tmp_path):
    f = tmp_path / "f4.toml"
    f.write_text(F4)
    by_name, by_file = _rewards("F4"), _rewards(load_scenario(f))
    assert by_name.shape == by_file.shape and by_name.shape[0] > 0
    assert np.array_equal(by_name, by_file)


# ----------------------------------------------------------------------------- resolve_scenario


def test_resolve_scenario(tmp_path):
    f = tmp_path / "f4.toml"
    f.write_text(F4)
    s = SCENARIOS["F4"]
    assert resolve_scenario(s) is s
    assert resolve_scenario("F4") == s
    assert resolve_scenario("random") == "random"
    assert resolve_scenario(str(f)) == s
    assert resolve_scenario(f) == s
    missing = str(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="missing.toml"):
        resolve_scenario(missing)
    with pytest.raises(ValueError) as exc:
        resolve_scenario("nope")
    assert ".toml" in str(exc.value) and all(n in str(exc.value) for n in SCENARIOS)
    with pytest.raises(ValueError):
        resolve_scenario(42)


def test_get_scenario_with_options_still_round_trips():
    s = get_scenario("F1", limits="realistic", duration=5.0)
    assert from_toml(to_toml(s)) == s


# ----------------------------------------------------------------------------- bad files


def _edit(text, old, new, occurrence=0):
    """Replace the ``occurrence``-th line that starts with ``old``; return the text and that 1-based line number."""
    lines = text.splitlines()
    hits = [i for i, ln in enumerate(lines) if ln.startswith(old)]
    i = hits[occurrence]
    if new is None:
        del lines[i]
    else:
        lines[i] = new
    return "\n".join(lines) + "\n", i + 1


def _line_of(text, start, occurrence=0):
    return [i + 1 for i, ln in enumerate(text.splitlines()) if ln.startswith(start)][occurrence]


def _error(text, source="f4.toml"):
    with pytest.raises(ValueError) as exc:
        from_toml(text, source)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_syntax_error_names_the_line():
    text, n = _edit(F4, "duration =", "duration = = 60.0")
    msg = _error(text)
    assert msg.startswith(f"f4.toml:{n}: TOML syntax error: ")
    text, n = _edit(F4, "[vehicle]", "[vehicle")
    assert _error(text).startswith(f"f4.toml:{n}: TOML syntax error: ")


def test_duplicate_key_is_a_syntax_error():
    text, n = _edit(F4, "kappa =", "kappa = 0.0\nkappa = 1.0", occurrence=2)
    assert _error(text).startswith(f"f4.toml:{n + 1}: TOML syntax error: ")


def test_negative_rho_d():
    text, n = _edit(F4, "rho_d =", "rho_d = -1.0", occurrence=1)
    assert _error(text, "my.toml") == f"my.toml:{n}: slots[1].rho_d: must be > 0 (m), got -1.0"


def test_unknown_key_lists_allowed_keys():
    text, n = _edit(F4, "kappa =", "kapa = 0.0", occurrence=3)
    msg = _error(text)
    assert msg.startswith(f"f4.toml:{n}: slots[3].kapa: unknown key; allowed: ")
    assert all(k in msg for k in ("rho_d", "phibar", "kappa", "omega_s"))
    text, n = _edit(F4, "duration =", "duration = 60.0\nspeed = 3.0")
    msg = _error(text)
    assert msg.startswith(f"f4.toml:{n + 1}: speed: unknown key; allowed: ") and "followers0" in msg
    text, n = _edit(F4, "X_uu =", "X_uuu = 100.0")
    assert _error(text).startswith(f"f4.toml:{n}: vehicle.X_uuu: unknown key; allowed: m, I_z, ")


def test_missing_key_points_at_its_table():
    text, _ = _edit(F4, "phibar =", None, occurrence=2)
    n = _line_of(text, "[[slots]]", 2)
    msg = _error(text)
    assert msg.startswith(f"f4.toml:{n}: slots[2].phibar: missing key")
    text, _ = _edit(F4, "leader0 =", None)
    assert _error(text).startswith("f4.toml:1: leader0: missing key")
    text, _ = _edit(F4, "type =", None)
    n = _line_of(text, "[path]")
    assert _error(text).startswith(f"f4.toml:{n}: path.type: missing key")


def test_bool_is_not_a_number():
    text, n = _edit(F4, "rho_d =", "rho_d = true", occurrence=4)
    assert _error(text) == f"f4.toml:{n}: slots[4].rho_d: must be a number, got True (a boolean)"
    text, n = _edit(F4, "duration =", 'duration = "60"')
    assert _error(text).startswith(f"f4.toml:{n}: duration: must be a number, got '60'")


def test_wrong_array_length():
    text, n = _edit(F4, "leader0 =", "leader0 = [1.0, 2.0, 3.0]")
    assert _error(text) == (
        f"f4.toml:{n}: leader0: must be 6 numbers (x, y, phi, u, v, r), got 3: [1.0, 2.0, 3.0] (an array)"
    )
    start = _line_of(F4, "followers0 = [")
    lines = F4.splitlines()
    lines[start + 1] = "    [1.0, 2.0, 3.0, 0.0, 0.0],"  # followers0[1], one number short
    msg = _error("\n".join(lines))
    assert msg.startswith(f"f4.toml:{start + 2}: followers0[1]: must be 6 numbers (x, y, phi, u, v, r), got 5")
    text, n = _edit(F4, "k =", "k = [10.0, 10.0]")
    assert _error(text).startswith(f"f4.toml:{n}: gains.k: must be 3 numbers")
    text, n = _edit(F4, "current =", "current = [0.3]")
    assert _error(text).startswith(f"f4.toml:{n}: current: must be 2 numbers")


def test_followers0_must_match_the_slots():
    start = _line_of(F4, "followers0 = [")
    lines = F4.splitlines()
    del lines[start]
    assert _error("\n".join(lines)).startswith(f"f4.toml:{start}: followers0: must hold one state per slot (5), got 4")


def test_unknown_path_type_and_bad_path_values():
    text, n = _edit(F4, "type =", 'type = "spiral"')
    msg = _error(text)
    assert msg.startswith(f"f4.toml:{n}: path.type: unknown path type 'spiral'")
    assert all(t in msg for t in PATH_TYPES)
    text, _ = _edit(F4, "A =", "A = 12.0")  # RadialPath names R0 in its check
    assert _error(text).startswith(f"f4.toml:{_line_of(text, 'R0 =')}: path.R0: must exceed |A|")
    text, n = _edit(F4, "omega =", "omega = 1")  # an integer is a number
    assert from_toml(text).path.omega == 1.0


def test_unknown_limits():
    text, n = _edit(F4, "limits =", 'limits = "huge"')
    msg = _error(text)
    assert msg.startswith(f"f4.toml:{n}: limits: must be one of ") and "'huge'" in msg and "realistic" in msg


def test_bad_windows():
    s = SCENARIOS["uncertainty"].with_options(disturbances=(Disturbance(20.0, 25.0, (1.0, 2.0, 3.0)),))
    text = to_toml(s)
    bad, n = _edit(text, "factors =", "factors = { m11 = 16.0, m44 = 2.0 }")
    assert _error(bad).startswith(f"f4.toml:{n}: param_changes[0].factors.m44: unknown key; allowed: m11, m22")
    bad, n = _edit(text, "factors =", "factors = { m11 = -16.0 }")
    assert _error(bad) == f"f4.toml:{n}: param_changes[0].factors.m11: must be > 0, got -16.0"
    bad, n = _edit(text, "t1 =", "t1 = 10.0")  # the disturbance comes first in the file
    assert _error(bad).startswith(f"f4.toml:{_line_of(bad, 't0 =')}: disturbances[0].t0: t0, t1 must be finite")
    bad, n = _edit(text, "force =", "force = [1.0, 2.0]")
    assert _error(bad).startswith(f"f4.toml:{n}: disturbances[0].force: must be 3 numbers")


def test_wrong_shapes_of_tables():
    text, n = _edit(F4, "[vehicle]", "vehicle_ = 1\n[vehicle]")  # a key after [[slots]] belongs to the last slot
    assert _error(text).startswith(f"f4.toml:{n}: slots[4].vehicle_: unknown key")
    text, n = _edit(F4, "[vehicle]", "vehicle = 1")
    assert _error(text) == f"f4.toml:{n}: slots[4].vehicle: unknown key; allowed: rho_d, phibar, kappa, omega_s"
    text = F4.replace("[[slots]]", "[slots]", 1)  # then [[slots]] redefines a table: tomllib's error and line
    assert _error(text).startswith(f"f4.toml:{_line_of(text, '[[slots]]')}: TOML syntax error: ")
    mini = "name = 'x'\nslots = 3\nleader0 = [0, 0, 0, 0, 0, 0]\nfollowers0 = [[1, 1, 0, 0, 0, 0]]\n"
    mini += "[path]\ntype = 'line'\n"
    assert _error(mini) == "f4.toml:2: slots: must be an array of tables ([[slots]]), got 3"
    assert _error(mini.replace("slots = 3", "slots = [1]")) == "f4.toml:2: slots[0]: must be a table, got 1"
    assert _error(mini.replace("slots = 3", "slots = []")).startswith("f4.toml:2: slots: must hold at least one Slot")


def test_load_scenario_errors_name_the_file(tmp_path):
    f = tmp_path / "bad.toml"
    text, n = _edit(F4, "rho_d =", "rho_d = -1.0", occurrence=1)
    f.write_text(text)
    with pytest.raises(ValueError) as exc:
        load_scenario(f)
    assert str(exc.value) == f"{f}:{n}: slots[1].rho_d: must be > 0 (m), got -1.0"
    with pytest.raises(ValueError, match="no such scenario file"):
        load_scenario(tmp_path / "none.toml")
    g = tmp_path / "latin1.toml"
    g.write_bytes(b'name = "\xe9"\n')
    with pytest.raises(ValueError, match="latin1.toml"):
        load_scenario(g)


def test_minimal_file_uses_the_defaults():
    text = """
name = "mini"
leader0 = [0.0, -1.0, 0.0, 0.0, 0.0, 0.0]
followers0 = [[-2.0, 1.0, 0.0, 0.0, 0.0, 0.0]]
[path]
type = "radial"
[[slots]]
rho_d = 2
phibar = 1.5
"""
    s = from_toml(text)
    assert isinstance(s, Scenario) and s.path == RadialPath() and s.slots[0].rho_d == 2.0
    assert (s.duration, s.limits, s.current, s.disturbances, s.description) == (60.0, "none", (0.0, 0.0), (), "")
    assert from_toml(to_toml(s)) == s


def test_readme_excerpt_is_a_valid_file():
    readme = (pathlib.Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = readme.split("## Scenario files", 1)[1].split("```toml", 1)[1].split("```", 1)[0]
    s = from_toml(block, "README.md")
    assert s.n_followers >= 1
