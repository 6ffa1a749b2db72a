"""The Section 6 scenario registry: contents, initial conditions, windows, options and validation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from auvform_env.control import tracking_error
from auvform_env.formation import formation_error, slot
from auvform_env.references import LinePath
from auvform_env.scenarios import (
    COEFF_NAMES,
    PAPER_SCENARIOS,
    SCENARIOS,
    Disturbance,
    ParamChange,
    Scenario,
    Slot,
    get_scenario,
)
from baselines.closed_loop import disturbance_force, plant_coefficients

EXPECTED = {
    "F1",
    "F2-1",
    "F2-2",
    "F2-3",
    "F2-five",
    "F3-1",
    "F3-2",
    "F4",
    "F5",
    "disturbance",
    "uncertainty",
    "circle",
    "sine",
    "current",
}


def initial_errors(sc: Scenario):
    """Leader position error and follower |e_xy| at t = 0 (followers against the leader heading)."""
    ref = sc.path.reference(0.0)
    x, y, phi = sc.leader0[:3]
    e1, e2, _ = tracking_error(x, y, phi, ref[0], ref[1], ref[2])
    out = [math.hypot(e1, e2)]
    for s, f in zip(sc.slots, sc.followers0):
        phi_d, _ = slot(s.phibar, s.kappa, s.omega_s, 0.0, phi, 0.0)
        ex, ey, _ = formation_error(x, y, phi, f[0], f[1], f[2], phi, s.rho_d, phi_d, sc.gains.a)
        out.append(math.hypot(ex, ey))
    return np.array(out)


def test_registry_contents():
    assert set(SCENARIOS) == EXPECTED
    assert set(PAPER_SCENARIOS) == EXPECTED - {"current"}
    for name, sc in SCENARIOS.items():
        assert sc.name == name
        assert sc.n_followers == len(sc.slots) == len(sc.followers0)
        assert sc.limits == "none" and sc.duration == 60.0


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_vehicle_starts_at_rest_and_off_its_slot(name):
    sc = SCENARIOS[name]
    for state in (sc.leader0, *sc.followers0):
        assert tuple(state[3:]) == (0.0, 0.0, 0.0)
    err = initial_errors(sc)
    assert np.all(err[1:] > 0.45), err  # followers must have something to correct (F2-1: 0.5 m)


@pytest.mark.parametrize("name", ["F1", "disturbance", "uncertainty", "circle", "sine", "current"])
def test_formation1_initial_errors_are_the_papers(name):
    """Leader about 2 m, followers about 3 m and 4 m off (Section 6)."""
    err = initial_errors(SCENARIOS[name])
    np.testing.assert_allclose(err, [2.0, 3.0, 4.0], atol=0.05)


def test_follower_counts_and_paths():
    counts = {n: SCENARIOS[n].n_followers for n in EXPECTED}
    assert counts["F1"] == 2 and counts["F3-1"] == 2 and counts["F3-2"] == 2
    assert counts["F2-1"] == counts["F2-2"] == counts["F2-3"] == 4
    assert counts["F2-five"] == counts["F4"] == counts["F5"] == 5
    assert SCENARIOS["F2-3"].path.name == "four-corner" and SCENARIOS["F4"].path.name == "four-corner"
    assert SCENARIOS["F1"].path.name == "three-corner" and SCENARIOS["F5"].path.name == "three-corner"
    assert SCENARIOS["circle"].path.name == "circle" and SCENARIOS["sine"].path.name == "sine"


def test_formation_slot_geometry():
    assert [(s.rho_d, s.phibar) for s in SCENARIOS["F1"].slots] == [(2.0, math.pi / 2), (2.0, -math.pi / 2)]
    f4 = SCENARIOS["F4"].slots
    np.testing.assert_allclose(sorted(np.mod([s.phibar for s in f4], 2 * math.pi)), np.arange(5) * 2 * math.pi / 5)
    assert {s.rho_d for s in f4} == {3.0}
    # Formation 5: a crescent ahead of the leader (every slot within 60 degrees of the bow)
    assert all(math.cos(s.phibar) >= 0.5 - 1e-12 for s in SCENARIOS["F5"].slots)
    assert all(s.kappa == 0.0 for n in EXPECTED - {"F3-1", "F3-2"} for s in SCENARIOS[n].slots)


def test_disturbance_and_uncertainty_windows():
    d = SCENARIOS["disturbance"].disturbances
    assert len(d) == 1 and (d[0].t0, d[0].t1, d[0].force) == (20.0, 25.0, (2500.0, 2500.0, 2500.0))
    p = SCENARIOS["uncertainty"].param_changes
    assert len(p) == 1 and (p[0].t0, p[0].t1) == (15.0, 30.0)
    assert dict(p[0].factors) == {"m11": 16.0, "m22": 16.0, "m33": 16.0}
    assert SCENARIOS["current"].current == (0.3, 0.0)
    for n in EXPECTED - {"disturbance"}:
        assert SCENARIOS[n].disturbances == ()
    for n in EXPECTED - {"uncertainty"}:
        assert SCENARIOS[n].param_changes == ()


def test_window_kernels_are_active_on_half_open_intervals():
    dwin = np.array([[Disturbance(20.0, 25.0, (1.0, 2.0, 3.0)).row(), Disturbance(24.0, 30.0, (10.0, 0.0, 0.0)).row()]])
    for t, expected in ((19.999, 0), (20.0, 1), (24.5, 2), (25.0, 3), (30.0, 0)):
        out = disturbance_force(t, dwin, 0)
        want = {0: [0, 0, 0], 1: [1, 2, 3], 2: [11, 2, 3], 3: [10, 0, 0]}[expected]
        np.testing.assert_array_equal(out, want)
    c = tuple(np.arange(1.0, 10.0))
    pwin = np.array([[ParamChange(15.0, 30.0, (("m11", 16.0), ("N_rr", 0.5))).row()]])
    np.testing.assert_array_equal(plant_coefficients(14.99, c, pwin, 0), c)
    np.testing.assert_array_equal(plant_coefficients(15.0, c, pwin, 0), np.array(c) * [16, 1, 1, 1, 1, 1, 1, 1, 0.5])
    np.testing.assert_array_equal(plant_coefficients(30.0, c, pwin, 0), c)
    assert ParamChange(0, 1, (("Y_v", 2.0),)).row()[2:] == [2.0 if n == "Y_v" else 1.0 for n in COEFF_NAMES]


def test_get_scenario_with_options():
    sc = get_scenario("F1", limits="realistic", duration=5.0)
    assert sc.limits == "realistic" and sc.duration == 5.0
    assert SCENARIOS["F1"].limits == "none"  # registry untouched
    assert get_scenario("F1") is SCENARIOS["F1"]
    with pytest.raises(ValueError, match=r"unknown scenario option 'speed'; allowed: \[.*'duration'.*'limits'"):
        get_scenario("F1", speed=2.0)


def test_summary_is_json_serialisable():
    for sc in SCENARIOS.values():
        s = json.loads(json.dumps(sc.summary()))
        assert s["name"] == sc.name and s["n_followers"] == sc.n_followers and len(s["slots"]) == sc.n_followers


# ----------------------------------------------------------------------------- bad input


def test_unknown_scenario_name_lists_allowed_values():
    with pytest.raises(ValueError, match=r"scenario must be one of \['F1', 'F2-1'.*'uncertainty'\], got 'F9'"):
        get_scenario("F9")


@pytest.mark.parametrize("rho", [0.0, -1.0])
def test_slot_rho_d_must_be_positive(rho):
    with pytest.raises(ValueError, match=r"Slot\.rho_d must be > 0"):
        Slot(rho, 0.0)


def test_slot_fields_must_be_finite():
    with pytest.raises(ValueError, match=r"Slot\.phibar must be finite"):
        Slot(1.0, math.nan)
    with pytest.raises(ValueError, match=r"Slot\.kappa must be finite"):
        Slot(1.0, 0.0, kappa=math.inf)


def base_kwargs(**changes):
    kw = dict(
        name="t",
        description="test",
        path=LinePath(),
        slots=(Slot(2.0, math.pi / 2),),
        leader0=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        followers0=((0.0, 1.0, 0.0, 0.0, 0.0, 0.0),),
    )
    kw.update(changes)
    return kw


def test_valid_custom_scenario():
    sc = Scenario(**base_kwargs())
    assert sc.n_followers == 1


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        (
            dict(leader0=(math.nan, 0, 0, 0, 0, 0)),
            r"Scenario\.leader0 entries must be 6 finite numbers \(x, y, phi, u, v, r\)",
        ),
        (dict(leader0=(0, 0, 0, math.inf, 0, 0)), r"Scenario\.leader0 entries must be 6 finite numbers"),
        (dict(leader0=(0, 0, 0)), r"Scenario\.leader0 entries must be 6 finite numbers"),
        (dict(followers0=((0, 1, math.nan, 0, 0, 0),)), r"Scenario\.followers0 entries must be 6 finite numbers"),
        (dict(followers0=()), r"Scenario\.followers0 must hold one state per slot \(1\), got 0"),
        (dict(slots=(), followers0=()), r"Scenario\.slots must hold at least one Slot"),
        (dict(duration=0.0), r"Scenario\.duration must be > 0"),
        (dict(duration=math.nan), r"Scenario\.duration must be > 0"),
        (dict(limits="tight"), r"Scenario\.limits must be one of \['none', 'realistic'\], got 'tight'"),
        (dict(current=(0.1,)), r"Scenario\.current must be two finite numbers"),
        (dict(current=(0.1, math.nan)), r"Scenario\.current must be two finite numbers"),
    ],
)
def test_bad_scenarios_are_rejected_with_field_and_allowed_values(changes, pattern):
    with pytest.raises(ValueError, match=pattern):
        Scenario(**base_kwargs(**changes))


def test_bad_param_change_rejected():
    with pytest.raises(ValueError, match=r"ParamChange factor name must be one of \('m11', 'm22'.*got 'mass'"):
        ParamChange(0.0, 1.0, (("mass", 2.0),))
    with pytest.raises(ValueError, match=r"ParamChange factor for m11 must be > 0"):
        ParamChange(0.0, 1.0, (("m11", 0.0),))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(t0=5.0, t1=1.0), "Disturbance.t0"),
        (dict(t0=1.0, t1=2.0, force=(float("nan"), 0.0, 0.0)), "Disturbance.force"),
        (dict(t0=-1.0, t1=2.0), "Disturbance.t0"),
    ],
)
def test_bad_disturbance_window_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        Disturbance(**kwargs)


def test_bad_param_change_window_names_the_field():
    with pytest.raises(ValueError, match=r"ParamChange\.t0"):
        ParamChange(3.0, 3.0, (("m11", 2.0),))


def test_empty_limits_string_is_rejected_not_defaulted():
    from baselines.closed_loop import simulate

    with pytest.raises(ValueError, match="limits must be one of"):
        simulate("F1", limits="", duration=0.01)


def _field_types(rec):
    """Every field's value type, recursively through tuples and records (what checked construction normalises)."""
    import dataclasses

    def walk(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return (type(v).__name__, tuple((f.name, walk(getattr(v, f.name))) for f in dataclasses.fields(v)))
        if isinstance(v, (tuple, list)):
            return (type(v).__name__, tuple(walk(x) for x in v))
        return type(v).__name__

    return walk(rec)


@pytest.mark.parametrize("limits", ["none", "realistic"])
def test_random_family_records_equal_checked_construction(limits):
    """random_scenario builds its records with scenarios.trusted (no checks): the same values must pass every
    check of checked construction and give an equal record with the same value types."""
    import dataclasses

    from auvform_env.random_family import RandomSpec, random_scenario
    from auvform_env.scenarios import Scenario, Slot

    specs = [RandomSpec(n_followers=n, disturbance_prob=p, mass_change_prob=p, time_varying_prob=p)
             for n, p in ((1, 0.0), (3, 0.5), (5, 1.0), (8, 1.0))]  # fmt: skip
    rng = np.random.default_rng(7)
    for spec in specs:
        for _ in range(50):
            s = random_scenario(rng, spec, limits, 0.3)
            checked = Scenario(**{f.name: getattr(s, f.name) for f in dataclasses.fields(Scenario)})
            checked = dataclasses.replace(checked, slots=tuple(Slot(**dataclasses.asdict(x)) for x in s.slots))
            assert checked == s
            assert _field_types(checked) == _field_types(s)


def test_trusted_needs_every_field():
    from auvform_env.scenarios import Slot, trusted

    with pytest.raises(ValueError, match="omega_s"):
        trusted(Slot, rho_d=1.0, phibar=0.0, kappa=0.0)


def test_ring_fallback_without_a_gap_places_every_follower():
    """No flyable layout (slots 1 km out under the realistic surge limit) and no gap asked (min_slot_gap 0, no
    safety gap): the ring fallback puts every follower on the first ring, evenly, instead of dividing by zero."""
    from auvform_env.random_family import RandomSpec, random_scenario

    spec = RandomSpec(n_followers=3, rho_range=(1e3, 1e3), min_slot_gap=0.0)
    s = random_scenario(np.random.default_rng(0), spec, "realistic", 0.0)
    rho = np.array([sl.rho_d for sl in s.slots])
    bear = np.array([sl.phibar for sl in s.slots])
    assert np.allclose(rho, 1e3)
    gaps = np.sort(np.mod(bear - bear[0], 2 * np.pi))
    assert np.allclose(np.diff(np.append(gaps, 2 * np.pi)), 2 * np.pi / 3)
