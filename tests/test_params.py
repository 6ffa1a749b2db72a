"""Table I / Table II parameters, derived matrices of Eq. 2, limits, and input validation."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from auvform_env.params import LIMITS, Gains, Limits, VehicleParams, get_limits, replace_checked

TABLE_I = dict(
    m=185.0,
    I_z=50.0,
    X_u=70.0,
    X_uu=100.0,
    Y_v=100.0,
    Y_vv=200.0,
    N_r=50.0,
    N_rr=100.0,
    X_udot=-30.0,
    Y_vdot=-80.0,
    N_rdot=-30.0,
)


def test_defaults_are_table_I():
    p = VehicleParams()
    for name, value in TABLE_I.items():
        assert getattr(p, name) == value, name


def test_inertia_is_rigid_body_minus_added_mass():
    p = VehicleParams()
    assert (p.m11, p.m22, p.m33) == (215.0, 265.0, 80.0)
    np.testing.assert_array_equal(p.mass, [215.0, 265.0, 80.0])
    np.testing.assert_array_equal(p.H, np.diag([1 / 215.0, 1 / 265.0, 1 / 80.0]))


def test_printed_eq2_matrices_with_table_magnitudes_equal_the_derived_ones():
    """A, B, D, H exactly as printed under Eq. 2, fed with Table I read as positive magnitudes."""
    p = VehicleParams()
    m, Iz = p.m, p.I_z
    A = np.diag([p.X_u / (p.X_udot - m), p.Y_v / (p.Y_vdot - m), p.N_r / (p.N_rdot - Iz)])
    B = np.diag(
        [(m - p.Y_vdot) / (m - p.X_udot), (p.X_udot - m) / (m - p.Y_vdot), (p.Y_vdot - p.X_udot) / (Iz - p.N_rdot)]
    )
    D = np.diag([p.X_uu / (p.X_udot - m), p.Y_vv / (p.Y_vdot - m), p.N_rr / (p.N_rdot - Iz)])
    H = np.diag([1 / (m - p.X_udot), 1 / (m - p.Y_vdot), 1 / (Iz - p.N_rdot)])
    np.testing.assert_allclose(p.A, A, rtol=1e-15)
    np.testing.assert_allclose(p.B, B, rtol=1e-15)
    np.testing.assert_allclose(p.D, D, rtol=1e-15)
    np.testing.assert_allclose(p.H, H, rtol=1e-15)
    # dissipative signs
    assert np.all(np.diag(p.A) < 0) and np.all(np.diag(p.D) < 0)
    np.testing.assert_allclose(np.diag(p.B), [265 / 215, -215 / 265, -50 / 80])


def test_coefficients_layout():
    p = VehicleParams()
    np.testing.assert_array_equal(p.coefficients(), [215, 265, 80, 70, 100, 50, 100, 200, 100])
    q = VehicleParams(m=200.0, X_uu=7.0)
    c = q.coefficients()
    assert c[0] == 230.0 and c[1] == 280.0 and c[6] == 7.0


def test_gains_defaults_disambiguate_table_II():
    """ERRATA Table II rows: kinematic k = (10, 10, 60), dynamic K = (10, 10, 10), gamma (beta) = (50, 70, 20)."""
    g = Gains()
    assert g.k == (10.0, 10.0, 60.0)
    assert g.K == (10.0, 10.0, 10.0)
    assert g.gamma == (50.0, 70.0, 20.0)
    assert g.a == 0.5
    assert isinstance(Gains(k=[1, 2, 3]).k, tuple)


def test_params_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        VehicleParams().m = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        Gains().a = 1.0


@pytest.mark.parametrize("field", ["m", "I_z", "X_u", "X_uu", "Y_v", "Y_vv", "N_r", "N_rr"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_vehicle_parameters_rejected(field, value):
    with pytest.raises(ValueError, match=rf"VehicleParams\.{field} must be > 0"):
        VehicleParams(**{field: value})


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_vehicle_parameters_rejected(value):
    with pytest.raises(ValueError, match=r"VehicleParams\.m must be (finite|> 0), got"):
        VehicleParams(m=value)
    with pytest.raises(ValueError, match=r"VehicleParams\.Y_vdot must be finite"):
        VehicleParams(Y_vdot=value)


def test_fossen_signed_drag_is_rejected():
    """Table I's drags are magnitudes; a Fossen-signed X_u = -70 would make Eq. 2 unstable (ERRATA row 2)."""
    with pytest.raises(ValueError, match=r"X_u must be > 0"):
        VehicleParams(X_u=-70.0)


def test_non_positive_total_inertia_rejected():
    with pytest.raises(ValueError, match=r"m11 .* must be > 0"):
        VehicleParams(m=10.0, X_udot=20.0)
    with pytest.raises(ValueError, match=r"m33 .* must be > 0"):
        VehicleParams(I_z=10.0, N_rdot=10.0)


@pytest.mark.parametrize("field", ["k", "K", "gamma"])
def test_non_positive_gains_rejected(field):
    with pytest.raises(ValueError, match=rf"Gains\.{field} must be three finite numbers in \(0, 1e\+06\]"):
        Gains(**{field: (0.0, 1.0, 1.0)})
    with pytest.raises(ValueError, match=rf"Gains\.{field} must be three finite numbers"):
        Gains(**{field: (1.0, 1.0)})
    with pytest.raises(ValueError, match=rf"Gains\.{field} must be three finite numbers"):
        Gains(**{field: (1.0, math.nan, 1.0)})


def test_non_positive_lever_arm_rejected():
    with pytest.raises(ValueError, match=r"Gains\.a must be > 0"):
        Gains(a=0.0)


def test_limits_registry_and_arrays():
    assert set(LIMITS) == {"none", "realistic"}
    none = get_limits("none")
    assert np.all(np.isinf(none.force_array())) and np.all(np.isinf(none.speed_array()))
    real = get_limits("realistic")
    np.testing.assert_array_equal(real.force_array(), [2000.0, 1000.0, 500.0])
    np.testing.assert_array_equal(real.speed_array(), [3.5, 1.5, 1.5])
    # the realistic bounds sit below the start-from-rest transient's demands but above the steady
    # needs the params module documents (1.0 kN / 0.5 kN / 0.24 kN m; 2.8 m/s, 1.3 m/s, 1.1 rad/s)
    assert np.all(real.force_array() >= [1000.0, 500.0, 240.0])
    assert np.all(real.speed_array() >= [2.8, 1.3, 1.1])


def test_unknown_limits_name_lists_allowed_values():
    with pytest.raises(ValueError, match=r"limits must be one of \['none', 'realistic'\], got 'tight'"):
        get_limits("tight")


def test_bad_limits_rejected():
    with pytest.raises(ValueError, match=r"Limits\.force_max must be three finite numbers in \(0, 1e\+09\]"):
        Limits("x", force_max=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match=r"Limits\.speed_max must be three finite numbers"):
        Limits("x", speed_max=(1.0, 1.0))


def test_replace_checked_names_unknown_fields():
    p = replace_checked(VehicleParams(), m=200.0)
    assert p.m == 200.0 and p.m11 == 230.0
    with pytest.raises(ValueError, match=r"unknown field 'mass2' for VehicleParams; allowed: \['m', 'I_z'"):
        replace_checked(VehicleParams(), mass2=1.0)
    with pytest.raises(ValueError, match=r"VehicleParams\.m must be > 0"):
        replace_checked(VehicleParams(), m=-1.0)
