"""Section 4.1 reference variables of every path, against finite differences of the curve."""

from __future__ import annotations

import math

import numpy as np
import pytest

from auvform_env.references import PATHS, REF_FIELDS, LinePath, Path, RadialPath, WaypointPath, get_path

H = 1e-4  # central-difference step (s)
T = np.linspace(0.0, 60.0, 241)


class Lissajous(Path):
    """A user path: an ellipse-like figure eight, only derivatives() implemented."""

    name = "lissajous"

    def derivatives(self, t):
        t = np.asarray(t, dtype=float)
        w = 0.1
        p = 8 * np.sin(w * t) + 1j * 4 * np.sin(2 * w * t)
        dp = 8 * w * np.cos(w * t) + 1j * 8 * w * np.cos(2 * w * t)
        ddp = -8 * w**2 * np.sin(w * t) - 1j * 16 * w**2 * np.sin(2 * w * t)
        dddp = -8 * w**3 * np.cos(w * t) - 1j * 32 * w**3 * np.cos(2 * w * t)
        return p, dp, ddp, dddp


ALL_PATHS = {**{n: f() for n, f in PATHS.items()}, "line": LinePath(x0=1.0, y0=-2.0, heading=0.7, speed=1.3)}
ALL_PATHS["user"] = Lissajous()


def central(path, t):
    return (path.reference(t + H) - path.reference(t - H)) / (2 * H)


@pytest.mark.parametrize("name", sorted(ALL_PATHS))
def test_reference_derivatives_match_finite_differences(name):
    """Exact within every smooth piece: a waypoint spline is C2, so its third derivative jumps at the waypoints
    and a central difference straddling one errs by O(H x jump); samples within 2H of a waypoint are left out."""
    path = ALL_PATHS[name]
    T = globals()["T"]
    if isinstance(path, WaypointPath):
        knots = path.compile(60.0).breaks
        T = T[np.min(np.abs(T[:, None] - knots[None, :]), axis=1) > 2 * H]
    ref = path.reference(T)
    assert ref.shape == (len(T), 7)
    d = central(path, T)
    x_d, y_d, phi_d, u_d, r_d, u_dd, r_dd = ref.T
    # positions: Eq. 1 with v_d = 0, i.e. the reference moves along its heading at speed u_d
    np.testing.assert_allclose(d[:, 0], u_d * np.cos(phi_d), atol=1e-7)
    np.testing.assert_allclose(d[:, 1], u_d * np.sin(phi_d), atol=1e-7)
    # heading rate (phi_d is wrapped, so difference the wrapped values and re-wrap)
    dphi = np.angle(np.exp(1j * (path.reference(T + H)[:, 2] - path.reference(T - H)[:, 2]))) / (2 * H)
    np.testing.assert_allclose(dphi, r_d, atol=1e-7)
    np.testing.assert_allclose(d[:, 3], u_dd, atol=1e-7)
    np.testing.assert_allclose(d[:, 4], r_dd, atol=1e-7)
    assert np.all(u_d > 0)
    assert np.all(np.abs(phi_d) <= math.pi)


@pytest.mark.parametrize("name", sorted(ALL_PATHS))
def test_reference_has_no_sway(name):
    """v_d = -sin(phi_d) x_d' + cos(phi_d) y_d' = 0: phi_d is the tangent heading (ERRATA row 7)."""
    path = ALL_PATHS[name]
    ref = path.reference(T)
    d = central(path, T)
    v_d = -np.sin(ref[:, 2]) * d[:, 0] + np.cos(ref[:, 2]) * d[:, 1]
    np.testing.assert_allclose(v_d, 0.0, atol=1e-7)


def test_corner_paths_speed_and_turn_rate_ranges():
    """ERRATA: u_d in [0.96, 1.57] m/s and r_d in [-0.36, 0.44] rad/s on the three-/four-corner paths."""
    t = np.linspace(0.0, 2 * math.pi / 0.12, 100001)  # one full revolution (and whole corner periods)
    u = np.concatenate([get_path(n).reference(t)[:, 3] for n in ("three-corner", "four-corner")])
    r = np.concatenate([get_path(n).reference(t)[:, 4] for n in ("three-corner", "four-corner")])
    assert u.min() >= 0.96 - 1e-9 and u.max() <= 1.57
    assert r.min() >= -0.36 - 1e-9 and r.max() <= 0.44 + 1e-9
    # the bounds are tight, not loose guesses
    assert u.min() < 0.961 and u.max() > 1.565
    assert r.min() < -0.359 and r.max() > 0.439


@pytest.mark.parametrize(("name", "a", "b"), [("three-corner", 18, -math.pi / 6), ("four-corner", 24, 0.0)])
def test_corner_paths_are_section6_formula(name, a, b):
    t = np.linspace(0, 100, 1001)
    ref = get_path(name).reference(t)
    R = 2 * (5 + np.cos(a * t / 50))
    np.testing.assert_allclose(ref[:, 0], R * np.cos(6 * t / 50 + b), atol=1e-12)
    np.testing.assert_allclose(ref[:, 1], R * np.sin(6 * t / 50 + b), atol=1e-12)


def test_circle_and_sine_paths():
    t = np.linspace(0, 100, 1001)
    c = get_path("circle").reference(t)
    np.testing.assert_allclose(np.hypot(c[:, 0], c[:, 1]), 10.0, rtol=1e-14)
    np.testing.assert_allclose(c[:, 3], 1.2, rtol=1e-13)
    np.testing.assert_allclose(c[:, 4], 0.12, rtol=1e-12)
    np.testing.assert_allclose(c[:, 5:], 0.0, atol=1e-14)
    s = get_path("sine").reference(t)
    np.testing.assert_allclose(np.hypot(s[:, 0], s[:, 1]), 10 + 0.5 * np.sin(1.2 * t), atol=1e-12)


def test_line_path():
    p = LinePath(x0=1.0, y0=2.0, heading=0.5, speed=2.0)
    ref = p.reference(np.array([0.0, 3.0]))
    np.testing.assert_allclose(ref[1, :2], [1 + 6 * math.cos(0.5), 2 + 6 * math.sin(0.5)])
    np.testing.assert_allclose(ref[:, 2:], [[0.5, 2.0, 0, 0, 0]] * 2, atol=1e-15)


def test_reference_shapes_broadcast():
    p = get_path("four-corner")
    assert p.reference(1.0).shape == (7,)
    assert p.reference(np.zeros((2, 3))).shape == (2, 3, 7)
    np.testing.assert_allclose(p.reference(np.array([2.0, 5.0]))[1], p.reference(5.0), rtol=1e-14)
    assert REF_FIELDS == ("x_d", "y_d", "phi_d", "u_d", "r_d", "u_d_dot", "r_d_dot")


def test_user_subclass_of_path_works():
    user = Lissajous()
    ref = user.reference(np.array([0.0, 10.0]))
    np.testing.assert_allclose(ref[0, :2], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ref[0, 3], math.hypot(0.8, 0.8))  # |p'(0)|
    np.testing.assert_allclose(ref[0, 2], math.pi / 4)
    with pytest.raises(NotImplementedError):
        Path().reference(0.0)


def test_path_validation():
    with pytest.raises(ValueError, match=r"path must be one of \['circle', 'ellipse', 'four-corner', 'lawnmower',"):
        get_path("square")
    with pytest.raises(ValueError, match=r"RadialPath\.R0 must exceed \|A\|"):
        RadialPath(R0=1.0, A=2.0)
    with pytest.raises(ValueError, match=r"RadialPath\.omega must be non-zero"):
        RadialPath(omega=0.0)
    with pytest.raises(ValueError, match=r"RadialPath\.b must be a finite number, got nan"):
        RadialPath(b=math.nan)
    with pytest.raises(ValueError, match=r"LinePath\.speed must be > 0"):
        LinePath(speed=0.0)
