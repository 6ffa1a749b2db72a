"""Reference paths of Sections 4.1 and 6, with analytic derivatives, and their compiled form.

A path is a planar curve p(t) = x_d(t) + i y_d(t). Section 4.1 maps it to the vehicle's
reference variables through Eq. 1 with v_d = 0 (the reference heading is the path tangent):

    phi_d = atan2(y_d', x_d'),   u_d = |p'|,   r_d = (x_d' y_d'' - y_d' x_d'') / u_d^2,

and for the exact derivative of the leader's velocity command (Eq. 16) also

    u_d' = (x_d' x_d'' + y_d' y_d'') / u_d,
    r_d' = (x_d' y_d''' - y_d' x_d''') / u_d^2 - 2 r_d u_d' / u_d.

Families (each a frozen dataclass; :data:`PATH_TYPES` names them for scenario files):

- :class:`RadialPath`: the paper's three-/four-corner, circle and sine paths, in closed form;
- :class:`LissajousPath`: x = cx + ax sin(wx t + dx), y = cy + ay sin(wy t + dy) (ellipses with
  wx = wy), in closed form;
- :class:`WaypointPath`: a C2 quintic spline through waypoints at a cruise speed (the lawn-mower
  survey of an AUV: :meth:`WaypointPath.lawnmower`);
- :class:`LinePath`; and any user subclass of :class:`Path` that implements ``derivatives(t)``.

The compiled step evaluates every path from data (:class:`CompiledPath`, built by
:meth:`Path.compile`): the two closed-form families by kind code and 8 parameters, everything
else as a piecewise quintic polynomial in time (power basis, exact derivatives up to p''').
Waypoint and line paths *are* such polynomials; a user path is fitted once by
:func:`fit_path` (quintic Hermite interpolation of p, p', p'' on a uniform grid, refined until
the stated tolerances hold; its measured errors are kept in ``CompiledPath.fit_error``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from ._jit import inlined
from .dynamics import jit_wrap_angle

# Columns of a reference table, shape (..., 7).
REF_FIELDS = ("x_d", "y_d", "phi_d", "u_d", "r_d", "u_d_dot", "r_d_dot")
PATH_RADIAL, PATH_LISSAJOUS, PATH_PPOLY = 0, 1, 2  # kind codes of CompiledPath
N_PATH_PARAMS = 8  # closed-form parameters per path (radial uses 6)
PP_DEGREE = 5  # every compiled piecewise polynomial is stored as a quintic
# fit_path tolerances (over interval midpoints and quarter points of the fitted grid)
FIT_TOL_POS = 1e-9  # m
FIT_TOL_REF = 1e-7  # phi_d (rad), u_d (m/s), r_d (rad/s)
FIT_MAX_PIECES = 1 << 16


class Path:
    """Base class: a smooth planar curve with p'(t) != 0 (so phi_d is defined)."""

    name = "custom"

    def derivatives(self, t):
        """Return p, p', p'', p''' (complex arrays shaped like t)."""
        raise NotImplementedError

    def reference(self, t) -> np.ndarray:
        """Reference table (..., 7) with the columns of :data:`REF_FIELDS`."""
        return reference_table(*self.derivatives(np.asarray(t, dtype=float)))

    def compile(self, t_end: float) -> CompiledPath:
        """The data the compiled step evaluates on [0, t_end]: by default :func:`fit_path`."""
        return fit_path(self, t_end)


def reference_table(p, dp, ddp, dddp) -> np.ndarray:
    """Section 4.1: (x_d, y_d, phi_d, u_d, r_d, u_d', r_d') from p and its first three derivatives."""
    p, dp, ddp, dddp = (np.asarray(z, dtype=complex) for z in (p, dp, ddp, dddp))
    u_d = np.abs(dp)
    r_d = (np.conj(dp) * ddp).imag / u_d**2  # (x' y'' - y' x'') / u_d^2
    u_d_dot = (np.conj(dp) * ddp).real / u_d
    r_d_dot = (np.conj(dp) * dddp).imag / u_d**2 - 2.0 * r_d * u_d_dot / u_d
    phi_d = np.arctan2(dp.imag, dp.real)
    return np.stack([p.real, p.imag, phi_d, u_d, r_d, u_d_dot, r_d_dot], axis=-1)


@inlined
def tangent_reference(x, y, dx, dy, ddx, ddy, dddx, dddy):
    """Section 4.1 in real arithmetic from (x, y) and their first three derivatives (module docstring)."""
    u2 = dx * dx + dy * dy
    u_d = np.sqrt(u2)
    r_d = (dx * ddy - dy * ddx) / u2
    du_d = (dx * ddx + dy * ddy) / u_d
    dr_d = (dx * dddy - dy * dddx) / u2 - 2.0 * r_d * du_d / u_d
    return x, y, np.arctan2(dy, dx), u_d, r_d, du_d, dr_d


def radial_derivatives(t, R0, A, Omega, c, omega, b):
    """p and its first three derivatives for p = (R0 + A cos(Omega t + c)) exp(i (omega t + b)).

    Broadcasts over arrays of t and of the parameters (one radial path per environment).
    """
    ph = Omega * t + c
    R = R0 + A * np.cos(ph)
    R1 = -A * Omega * np.sin(ph)
    R2 = -A * Omega**2 * np.cos(ph)
    R3 = A * Omega**3 * np.sin(ph)
    w = omega
    e = np.exp(1j * (w * t + b))
    return (
        R * e,
        (R1 + 1j * w * R) * e,
        (R2 + 2j * w * R1 - w**2 * R) * e,
        (R3 + 3j * w * R2 - 3 * w**2 * R1 - 1j * w**3 * R) * e,
    )


@inlined
def radial_reference(t, R0, A, Omega, c, omega, b):
    """Section 4.1 reference of the radial path, in closed form (real arithmetic, broadcasts).

    With p = R e^(i theta), theta = omega t + b, the path velocity, acceleration and jerk in the
    frame rotating with theta (Rk the k-th derivative of R) are q1 = R1 + i R omega,
    q2 = (R2 - R omega^2) + 2 i R1 omega, q3 = (R3 - 3 R1 omega^2) + i (3 R2 omega - R omega^3). The
    formulas of the module docstring are rotation invariant, so u_d = |q1|,
    r_d = Im(conj(q1) q2)/u_d^2, etc., and phi_d = theta + arg(q1). Returns (x_d, y_d, phi_d, u_d, r_d, u_d', r_d').
    """
    ph = Omega * t + c
    cph = np.cos(ph)
    sph = np.sin(ph)
    R = R0 + A * cph
    R1 = -A * Omega * sph
    R2 = -A * Omega * Omega * cph
    R3 = A * Omega * Omega * Omega * sph
    th = omega * t + b
    a_r = R1
    a_i = R * omega
    b_r = R2 - R * omega * omega
    b_i = 2.0 * R1 * omega
    c_i = 3.0 * R2 * omega - R * omega * omega * omega
    c_r = R3 - 3.0 * R1 * omega * omega
    u2 = a_r * a_r + a_i * a_i
    u_d = np.sqrt(u2)
    r_d = (a_r * b_i - a_i * b_r) / u2
    du_d = (a_r * b_r + a_i * b_i) / u_d
    dr_d = (a_r * c_i - a_i * c_r) / u2 - 2.0 * r_d * du_d / u_d
    return R * np.cos(th), R * np.sin(th), jit_wrap_angle(th + np.arctan2(a_i, a_r)), u_d, r_d, du_d, dr_d


@inlined
def lissajous_reference(t, cx, cy, ax, ay, wx, wy, dx, dy):
    """Section 4.1 reference of x = cx + ax sin(wx t + dx), y = cy + ay sin(wy t + dy) (closed form)."""
    px = wx * t + dx
    py = wy * t + dy
    sx, cxs, sy, cys = np.sin(px), np.cos(px), np.sin(py), np.cos(py)
    return tangent_reference(
        cx + ax * sx, cy + ay * sy, ax * wx * cxs, ay * wy * cys, -ax * wx * wx * sx, -ay * wy * wy * sy,
        -ax * wx * wx * wx * cxs, -ay * wy * wy * wy * cys,
    )  # fmt: skip


@inlined
def _quintic(c, s):
    """p, p', p'', p''' at local time s of c[0] s^5 + c[1] s^4 + ... + c[5] (Horner)."""
    p = ((((c[0] * s + c[1]) * s + c[2]) * s + c[3]) * s + c[4]) * s + c[5]
    d1 = (((5.0 * c[0] * s + 4.0 * c[1]) * s + 3.0 * c[2]) * s + 2.0 * c[3]) * s + c[4]
    d2 = ((20.0 * c[0] * s + 12.0 * c[1]) * s + 6.0 * c[2]) * s + 2.0 * c[3]
    d3 = (60.0 * c[0] * s + 24.0 * c[1]) * s + 6.0 * c[2]
    return p, d1, d2, d3


@inlined
def ppoly_reference(t, breaks, coefs, n):
    """Section 4.1 reference of a piecewise quintic: pieces [breaks[k], breaks[k+1]), k < n, power basis
    coefs[k, axis] (axis 0: x, 1: y), local time t - breaks[k]; the end pieces extrapolate."""
    lo = 0
    hi = n - 1
    while lo < hi:  # the last k with breaks[k] <= t
        mid = (lo + hi + 1) // 2
        if breaks[mid] <= t:
            lo = mid
        else:
            hi = mid - 1
    s = t - breaks[lo]
    x, dx, ddx, dddx = _quintic(coefs[lo, 0], s)
    y, dy, ddy, dddy = _quintic(coefs[lo, 1], s)
    return tangent_reference(x, y, dx, dy, ddx, ddy, dddx, dddy)


@inlined
def path_reference(t, kind, prm, breaks, coefs, n):
    """The reference of a compiled path at t: the kernel-side twin of :meth:`Path.reference`."""
    if kind == PATH_RADIAL:
        return radial_reference(t, prm[0], prm[1], prm[2], prm[3], prm[4], prm[5])
    if kind == PATH_LISSAJOUS:
        return lissajous_reference(t, prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7])
    return ppoly_reference(t, breaks, coefs, n)


@dataclass(frozen=True, eq=False)
class CompiledPath:
    """What the compiled step evaluates: ``kind`` (PATH_RADIAL, PATH_LISSAJOUS or PATH_PPOLY), closed-form
    ``params`` (8), or ``breaks`` (K + 1,) and power-basis ``coefs`` (K, 2, 6) of a piecewise quintic.

    ``t_end``: the end of the interval it was built for (a fitted path extrapolates its last piece beyond);
    ``fit_error``: for a fitted path, the measured maximum errors against ``derivatives`` (m, rad, m/s, rad/s).
    """

    kind: int
    params: tuple = (0.0,) * N_PATH_PARAMS
    breaks: np.ndarray | None = None
    coefs: np.ndarray | None = None
    t_end: float = math.inf
    fit_error: dict | None = None

    @property
    def n_pieces(self) -> int:
        return 0 if self.breaks is None else len(self.breaks) - 1

    def reference(self, t) -> np.ndarray:
        """The reference table this data gives (numpy; the kernel evaluates the same formulas)."""
        t = np.asarray(t, dtype=float)
        if self.kind == PATH_RADIAL:
            cols = radial_reference(t, *self.params[:6])
        elif self.kind == PATH_LISSAJOUS:
            cols = lissajous_reference(t, *self.params)
        else:
            k = np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0, self.n_pieces - 1)
            s = t - self.breaks[k]
            cx, cy = self.coefs[k, 0], self.coefs[k, 1]
            px = [_quintic(np.moveaxis(cx, -1, 0), s)[i] for i in range(4)]
            py = [_quintic(np.moveaxis(cy, -1, 0), s)[i] for i in range(4)]
            cols = tangent_reference(px[0], py[0], px[1], py[1], px[2], py[2], px[3], py[3])
        return np.stack(np.broadcast_arrays(*cols), axis=-1)


def _power_coefs(ppoly) -> np.ndarray:
    """scipy PPoly coefficients (deg + 1, K) -> (K, 6) power basis, padded to a quintic."""
    c = np.asarray(ppoly.c, dtype=float)
    out = np.zeros((c.shape[1], PP_DEGREE + 1))
    out[:, PP_DEGREE + 1 - c.shape[0] :] = c.T
    return out


def _ppoly_path(breaks, cx, cy, t_end, fit_error=None) -> CompiledPath:
    return CompiledPath(PATH_PPOLY, breaks=np.ascontiguousarray(breaks, dtype=float),
                        coefs=np.ascontiguousarray(np.stack([cx, cy], axis=1)), t_end=float(t_end),
                        fit_error=fit_error)  # fmt: skip


def _reference_errors(path, compiled, t) -> dict:
    ref, got = path.reference(t), compiled.reference(t)
    d = np.abs(got - ref)
    d[:, 2] = np.abs(np.angle(np.exp(1j * (got[:, 2] - ref[:, 2]))))
    return {"position_m": float(np.max(np.hypot(d[:, 0], d[:, 1]))), "phi_d_rad": float(np.max(d[:, 2])),
            "u_d": float(np.max(d[:, 3])), "r_d": float(np.max(d[:, 4])), "u_d_dot": float(np.max(d[:, 5])),
            "r_d_dot": float(np.max(d[:, 6]))}  # fmt: skip


def fit_path(path: Path, t_end: float, tol_pos: float = FIT_TOL_POS, tol_ref: float = FIT_TOL_REF) -> CompiledPath:
    """A piecewise quintic through ``path`` on [0, t_end]: quintic Hermite interpolation of p, p', p''
    (``scipy.interpolate.BPoly.from_derivatives``) on a uniform grid, halved until, at every interval's
    midpoint and quarter points, the position is within ``tol_pos`` (m) and phi_d, u_d, r_d within ``tol_ref``.

    Hermite interpolation of order 5 errs as O(h^6) in p (O(h^3) in p'''); a smooth path of the paper's
    scale needs about 0.1 s pieces. Raises ``ValueError`` for a path that cannot be fitted (not smooth,
    or p' = 0 somewhere: phi_d is undefined there).
    """
    from scipy.interpolate import BPoly, PPoly

    if not (math.isfinite(t_end) and t_end > 0):
        raise ValueError(f"fit_path: t_end must be a finite time > 0 (s), got {t_end!r}")
    k = max(8, int(math.ceil(t_end / 0.1)))
    while True:
        tk = np.linspace(0.0, t_end, k + 1)
        p, dp, ddp, _ = (np.asarray(z, dtype=complex) for z in path.derivatives(tk))
        if not (np.isfinite(p).all() and np.isfinite(dp).all() and np.isfinite(ddp).all()):
            raise ValueError(f"path {path.name!r}: derivatives(t) returned non-finite values on [0, {t_end}]")
        if np.min(np.abs(dp)) <= 1e-9:
            raise ValueError(f"path {path.name!r}: p'(t) = 0 near t = {tk[np.argmin(np.abs(dp))]:.3f} s "
                             "(the reference heading phi_d is undefined where the path stops)")  # fmt: skip
        pieces = []
        for part in (np.real, np.imag):
            bp = BPoly.from_derivatives(tk, np.stack([part(p), part(dp), part(ddp)], axis=-1))
            pieces.append(_power_coefs(PPoly.from_bernstein_basis(bp)))
        cp = _ppoly_path(tk, pieces[0], pieces[1], t_end)
        tq = (tk[:-1, None] + np.array([0.25, 0.5, 0.75])[None, :] * np.diff(tk)[:, None]).ravel()
        err = _reference_errors(path, cp, tq)
        if err["position_m"] <= tol_pos and max(err["phi_d_rad"], err["u_d"], err["r_d"]) <= tol_ref:
            return _ppoly_path(tk, pieces[0], pieces[1], t_end, fit_error={**err, "pieces": k})
        if 2 * k > FIT_MAX_PIECES:
            raise ValueError(f"path {path.name!r} could not be fitted within {tol_pos} m with {k} pieces on "
                             f"[0, {t_end}] s (is it smooth?); errors {err}")  # fmt: skip
        k *= 2


def _check_finite(obj, names):
    for f in names:
        v = getattr(obj, f)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ValueError(f"{type(obj).__name__}.{f} must be a finite number, got {v!r}")


@dataclass(frozen=True)
class RadialPath(Path):
    """p(t) = R(t) exp(i theta(t)), R = R0 + A cos(Omega t + c), theta = omega t + b.

    Section 6 writes the three-/four-corner paths as x_d = 2(5 + cos(a t/50)) cos(6 t/50 + b),
    y_d = 2(5 + cos(a t/50)) sin(6 t/50 + b): R0 = 10 m, A = 2 m, Omega = a/50, omega = 0.12.
    The circle is A = 0. The paper's "circle modulated with a sinusoidal wave" is not
    defined there; ours is R = 10 + 0.5 sin(1.2 t): ten 0.5 m waves per revolution.
    """

    name: str = "radial"
    R0: float = 10.0  # mean radius (m)
    A: float = 0.0  # radial modulation amplitude (m)
    Omega: float = 0.0  # radial modulation frequency (rad/s)
    c: float = 0.0  # radial modulation phase (rad)
    omega: float = 0.12  # angular rate about the origin (rad/s)
    b: float = 0.0  # initial polar angle (rad)

    def __post_init__(self):
        _check_finite(self, ("R0", "A", "Omega", "c", "omega", "b"))
        if self.R0 - abs(self.A) <= 0:
            raise ValueError(f"RadialPath.R0 must exceed |A| (radius stays > 0), got R0={self.R0}, A={self.A}")
        if self.omega == 0:
            raise ValueError("RadialPath.omega must be non-zero (the path must move)")

    @property
    def params(self) -> tuple:
        """(R0, A, Omega, c, omega, b), the arguments of :func:`radial_derivatives`."""
        return (self.R0, self.A, self.Omega, self.c, self.omega, self.b)

    def derivatives(self, t):
        return radial_derivatives(t, *self.params)

    def reference(self, t) -> np.ndarray:
        return np.stack(np.broadcast_arrays(*radial_reference(np.asarray(t, dtype=float), *self.params)), axis=-1)

    def compile(self, t_end: float) -> CompiledPath:
        return CompiledPath(PATH_RADIAL, params=tuple(float(x) for x in self.params) + (0.0, 0.0))


@dataclass(frozen=True)
class LissajousPath(Path):
    """x_d = cx + ax sin(wx t + dx), y_d = cy + ay sin(wy t + dy): ellipses (wx = wy), figure eights (wy = 2 wx).

    The default is an ellipse of semi-axes 10 m and 6 m centred at the origin, flown anticlockwise at
    0.1 rad/s (0.6-1.0 m/s), starting at (10, 0). p' must not vanish (checked over 1000 s).
    """

    name: str = "lissajous"
    cx: float = 0.0  # centre (m)
    cy: float = 0.0
    ax: float = 10.0  # amplitudes (m)
    ay: float = 6.0
    wx: float = 0.1  # angular frequencies (rad/s)
    wy: float = 0.1
    dx: float = math.pi / 2  # phases (rad)
    dy: float = 0.0

    def __post_init__(self):
        _check_finite(self, ("cx", "cy", "ax", "ay", "wx", "wy", "dx", "dy"))
        t = np.linspace(0.0, 1000.0, 200001)
        sp = np.hypot(self.ax * self.wx * np.cos(self.wx * t + self.dx),
                      self.ay * self.wy * np.cos(self.wy * t + self.dy))  # fmt: skip
        if sp.min() <= 1e-3 * max(sp.max(), 1e-300):
            raise ValueError(f"LissajousPath: the path stops (|p'| = 0) near t = {t[np.argmin(sp)]:.2f} s; "
                             "the reference heading phi_d is undefined there (choose the phases dx, dy so it moves)")

    @property
    def params(self) -> tuple:
        return (self.cx, self.cy, self.ax, self.ay, self.wx, self.wy, self.dx, self.dy)

    def derivatives(self, t):
        t = np.asarray(t, dtype=float)
        px, py = self.wx * t + self.dx, self.wy * t + self.dy
        ax, ay, wx, wy = self.ax, self.ay, self.wx, self.wy
        return (
            (self.cx + ax * np.sin(px)) + 1j * (self.cy + ay * np.sin(py)),
            ax * wx * np.cos(px) + 1j * ay * wy * np.cos(py),
            -ax * wx**2 * np.sin(px) - 1j * ay * wy**2 * np.sin(py),
            -ax * wx**3 * np.cos(px) - 1j * ay * wy**3 * np.cos(py),
        )

    def reference(self, t) -> np.ndarray:
        return np.stack(np.broadcast_arrays(*lissajous_reference(np.asarray(t, dtype=float), *self.params)), -1)

    def compile(self, t_end: float) -> CompiledPath:
        return CompiledPath(PATH_LISSAJOUS, params=tuple(float(x) for x in self.params))


def ellipse(a: float = 10.0, b: float = 6.0, omega: float = 0.1, center=(0.0, 0.0)) -> LissajousPath:
    """x = cx + a cos(omega t), y = cy + b sin(omega t): an ellipse flown anticlockwise."""
    return LissajousPath("ellipse", center[0], center[1], a, b, omega, omega, math.pi / 2, 0.0)


@dataclass(frozen=True)
class WaypointPath(Path):
    """A C2 quintic spline through ``points`` ((x, y) pairs, m) flown at about ``speed`` (m/s).

    Waypoint k is reached at t_k = (chord length to it) / speed with velocity ``speed`` along the
    tangent and the acceleration of the circle through it and its neighbours (speed^2 kappa; zero at
    the ends); between them the spline is the quintic Hermite interpolant of those values
    (``scipy.interpolate.BPoly.from_derivatives``), so p, p', p'' are continuous and p''' is finite.
    After the last waypoint the path goes on straight at the cruise speed. The speed between
    waypoints stays within a few per cent of ``speed`` when the waypoints are close compared with
    the turn radii (see :meth:`lawnmower`).
    """

    points: tuple = ((0.0, 0.0), (10.0, 0.0))
    speed: float = 1.0  # cruise speed (m/s)
    name: str = "waypoints"
    _pp: tuple = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        try:
            pts = np.asarray(self.points, dtype=float)
        except (TypeError, ValueError):
            pts = None
        if pts is None or pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.isfinite(pts).all():
            raise ValueError(f"WaypointPath.points must be two or more finite (x, y) pairs, got {self.points!r}")
        if isinstance(self.speed, bool) or not (isinstance(self.speed, (int, float)) and math.isfinite(self.speed)
                                                and self.speed > 0):  # fmt: skip
            raise ValueError(f"WaypointPath.speed must be a finite number > 0 (m/s), got {self.speed!r}")
        chord = np.hypot(*np.diff(pts, axis=0).T)
        if chord.min() <= 1e-6:
            k = int(np.argmin(chord))
            raise ValueError(f"WaypointPath.points {k} and {k + 1} coincide: consecutive waypoints must differ")
        object.__setattr__(self, "points", tuple((float(x), float(y)) for x, y in pts))
        object.__setattr__(self, "_pp", _waypoint_spline(pts, float(self.speed)))

    @classmethod
    def lawnmower(cls, legs: int = 4, length: float = 40.0, spacing: float = 8.0, speed: float = 1.0,
                  origin=(0.0, 0.0), turn_points: int = 9, name: str = "lawnmower") -> WaypointPath:  # fmt: skip
        """The survey pattern: ``legs`` parallel legs of ``length`` (m) along +x / -x, ``spacing`` (m) apart,
        joined by semicircular turns of radius spacing/2 sampled by ``turn_points`` waypoints."""
        if not (isinstance(legs, int) and legs >= 1):
            raise ValueError(f"lawnmower: legs must be an int >= 1, got {legs!r}")
        pts = []
        x0, y0 = origin
        per_leg = max(2, int(math.ceil(length / spacing)) + 1)
        for k in range(legs):
            xs = np.linspace(0.0, length, per_leg)
            xs = xs if k % 2 == 0 else xs[::-1]
            pts += [(x0 + x, y0 + k * spacing) for x in xs]
            if k < legs - 1:  # semicircle to the next leg, centre at the leg's end
                cx, cy, r = (x0 + (length if k % 2 == 0 else 0.0), y0 + (k + 0.5) * spacing, 0.5 * spacing)
                sgn = 1.0 if k % 2 == 0 else -1.0
                th = np.linspace(-math.pi / 2, math.pi / 2, turn_points + 2)[1:-1]
                pts += [(cx + sgn * r * math.cos(a), cy + r * math.sin(a)) for a in th]
        return cls(tuple(pts), speed, name)

    @property
    def duration(self) -> float:
        """Time at which the last waypoint is reached (s)."""
        return float(self._pp[0][-2])

    def derivatives(self, t):
        t = np.asarray(t, dtype=float)
        breaks, cx, cy = self._pp
        k = np.clip(np.searchsorted(breaks, t, side="right") - 1, 0, len(breaks) - 2)
        s = t - breaks[k]
        dx = _quintic(np.moveaxis(cx[k], -1, 0), s)
        dy = _quintic(np.moveaxis(cy[k], -1, 0), s)
        return tuple(dx[i] + 1j * dy[i] for i in range(4))

    def compile(self, t_end: float) -> CompiledPath:
        breaks, cx, cy = self._pp
        return _ppoly_path(breaks, cx, cy, max(float(t_end), breaks[-1]))


EXTEND_S = 1e5  # s: the straight run after the last waypoint (one polynomial piece)


def _waypoint_spline(pts: np.ndarray, speed: float):
    """(breaks, cx, cy) of :class:`WaypointPath`: quintic Hermite pieces between waypoints + a straight run."""
    from scipy.interpolate import BPoly, PPoly

    n = len(pts)
    d = np.diff(pts, axis=0)
    chord = np.hypot(d[:, 0], d[:, 1])
    tk = np.concatenate([[0.0], np.cumsum(chord) / speed])
    tan = np.empty((n, 2))
    tan[0], tan[-1] = d[0] / chord[0], d[-1] / chord[-1]
    acc = np.zeros((n, 2))
    for i in range(1, n - 1):
        a, b = d[i - 1] / chord[i - 1], d[i] / chord[i]
        t = a + b
        nt = np.hypot(*t)
        tan[i] = t / nt if nt > 1e-12 else b
        # signed curvature of the circle through P_{i-1}, P_i, P_{i+1}: 2 sin(turn) / |P_{i+1} - P_{i-1}|
        cross = a[0] * b[1] - a[1] * b[0]
        span = np.hypot(*(pts[i + 1] - pts[i - 1]))
        kappa = 2.0 * cross / span if span > 1e-12 else 0.0
        acc[i] = speed * speed * kappa * np.array([-tan[i, 1], tan[i, 0]])
    out = []
    for ax in range(2):
        y = np.stack([pts[:, ax], speed * tan[:, ax], acc[:, ax]], axis=-1)
        c = _power_coefs(PPoly.from_bernstein_basis(BPoly.from_derivatives(tk, y)))
        line = np.zeros((1, PP_DEGREE + 1))
        line[0, -2], line[0, -1] = speed * tan[-1, ax], pts[-1, ax]
        out.append(np.concatenate([c, line]))
    breaks = np.concatenate([tk, [tk[-1] + EXTEND_S]])
    return breaks, out[0], out[1]


@dataclass(frozen=True)
class LinePath(Path):
    """Straight line at constant speed: p(t) = p0 + speed * t * exp(i heading)."""

    name: str = "line"
    x0: float = 0.0
    y0: float = 0.0
    heading: float = 0.0
    speed: float = 1.0

    def __post_init__(self):
        _check_finite(self, ("x0", "y0", "heading", "speed"))
        if not self.speed > 0:
            raise ValueError(f"LinePath.speed must be > 0, got {self.speed!r}")

    def derivatives(self, t):
        e = np.exp(1j * self.heading)
        z = np.zeros_like(t, dtype=complex)
        return complex(self.x0, self.y0) + self.speed * t * e, z + self.speed * e, z, z

    def compile(self, t_end: float) -> CompiledPath:
        c = np.zeros((1, 2, PP_DEGREE + 1))
        c[0, 0, -2:] = self.speed * math.cos(self.heading), self.x0
        c[0, 1, -2:] = self.speed * math.sin(self.heading), self.y0
        return _ppoly_path(np.array([0.0, max(float(t_end), 1.0)]), c[:, 0], c[:, 1], t_end)


def three_corner() -> RadialPath:
    """Section 6, a = 18, b = -pi/6 (Fig. 4)."""
    return RadialPath("three-corner", R0=10.0, A=2.0, Omega=18 / 50, omega=6 / 50, b=-math.pi / 6)


def four_corner() -> RadialPath:
    """Section 6, a = 24, b = 0 (Fig. 10)."""
    return RadialPath("four-corner", R0=10.0, A=2.0, Omega=24 / 50, omega=6 / 50, b=0.0)


def circle(radius: float = 10.0, omega: float = 0.12) -> RadialPath:
    """Section 6 circle (Fig. 17): radius 10 m at the corner paths' mean angular rate."""
    return RadialPath("circle", R0=radius, A=0.0, omega=omega)


def sine() -> RadialPath:
    """Section 6 circle modulated by a sinusoid (Fig. 18): R = 10 + 0.5 sin(1.2 t)."""
    return RadialPath("sine", R0=10.0, A=0.5, Omega=1.2, c=-math.pi / 2, omega=0.12)


def lawnmower() -> WaypointPath:
    """A four-leg survey, 40 m legs 8 m apart, at 1 m/s (:meth:`WaypointPath.lawnmower`)."""
    return WaypointPath.lawnmower()


PAPER_PATHS = ("three-corner", "four-corner", "circle", "sine")  # Section 6
# Named paths (a registry line is how a new path reaches the random family and the CLI).
PATHS = {"three-corner": three_corner, "four-corner": four_corner, "circle": circle, "sine": sine,
         "ellipse": ellipse, "lawnmower": lawnmower}  # fmt: skip
# Path classes by the type name scenario files use.
PATH_TYPES = {"radial": RadialPath, "line": LinePath, "lissajous": LissajousPath, "waypoint": WaypointPath}


def register_path(name: str, factory) -> None:
    """Add a named path (``factory()`` returns a :class:`Path`); it can then be drawn by the random family."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"register_path: name must be a non-empty string, got {name!r}")
    if not isinstance(factory(), Path):
        raise ValueError(f"register_path: factory() must return a Path, got {type(factory()).__name__}")
    PATHS[name] = factory
    _named_path.cache_clear()


@functools.cache
def _named_path(name: str) -> Path:
    return PATHS[name]()


def get_path(name: str) -> Path:
    if name not in PATHS:
        raise ValueError(f"path must be one of {sorted(PATHS)}, got {name!r}")
    return _named_path(name)
