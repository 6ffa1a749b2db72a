"""Reference paths of Sections 4.1 and 6, with analytic derivatives.

A path is a planar curve p(t) = x_d(t) + i y_d(t). Section 4.1 maps it to the vehicle's
reference variables through Eq. 1 with v_d = 0 (the reference heading is the path tangent):

    phi_d = atan2(y_d', x_d'),   u_d = |p'|,   r_d = (x_d' y_d'' - y_d' x_d'') / u_d^2,

and for the exact derivative of the leader's velocity command (Eq. 16) also

    u_d' = (x_d' x_d'' + y_d' y_d'') / u_d,
    r_d' = (x_d' y_d''' - y_d' x_d''') / u_d^2 - 2 r_d u_d' / u_d.

A user path subclasses :class:`Path` and implements ``derivatives(t)`` (p, p', p'', p''' as
complex arrays); everything else follows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._jit import inlined
from .dynamics import jit_wrap_angle

# Columns of a reference table, shape (..., 7).
REF_FIELDS = ("x_d", "y_d", "phi_d", "u_d", "r_d", "u_d_dot", "r_d_dot")


class Path:
    """Base class: a smooth planar curve with p'(t) != 0 (so phi_d is defined)."""

    name = "custom"

    def derivatives(self, t):
        """Return p, p', p'', p''' (complex arrays shaped like t)."""
        raise NotImplementedError

    def reference(self, t) -> np.ndarray:
        """Reference table (..., 7) with the columns of :data:`REF_FIELDS`."""
        return reference_table(*self.derivatives(np.asarray(t, dtype=float)))


def reference_table(p, dp, ddp, dddp) -> np.ndarray:
    """Section 4.1: (x_d, y_d, phi_d, u_d, r_d, u_d', r_d') from p and its first three derivatives."""
    p, dp, ddp, dddp = (np.asarray(z, dtype=complex) for z in (p, dp, ddp, dddp))
    u_d = np.abs(dp)
    r_d = (np.conj(dp) * ddp).imag / u_d**2  # (x' y'' - y' x'') / u_d^2
    u_d_dot = (np.conj(dp) * ddp).real / u_d
    r_d_dot = (np.conj(dp) * dddp).imag / u_d**2 - 2.0 * r_d * u_d_dot / u_d
    phi_d = np.arctan2(dp.imag, dp.real)
    return np.stack([p.real, p.imag, phi_d, u_d, r_d, u_d_dot, r_d_dot], axis=-1)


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
        for f in ("R0", "A", "Omega", "c", "omega", "b"):
            if not math.isfinite(getattr(self, f)):
                raise ValueError(f"RadialPath.{f} must be finite, got {getattr(self, f)!r}")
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


@dataclass(frozen=True)
class LinePath(Path):
    """Straight line at constant speed: p(t) = p0 + speed * t * exp(i heading)."""

    name: str = "line"
    x0: float = 0.0
    y0: float = 0.0
    heading: float = 0.0
    speed: float = 1.0

    def __post_init__(self):
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"LinePath.speed must be > 0, got {self.speed!r}")

    def derivatives(self, t):
        e = np.exp(1j * self.heading)
        z = np.zeros_like(t, dtype=complex)
        return complex(self.x0, self.y0) + self.speed * t * e, z + self.speed * e, z, z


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


PATHS = {"three-corner": three_corner, "four-corner": four_corner, "circle": circle, "sine": sine}


def get_path(name: str) -> Path:
    if name not in PATHS:
        raise ValueError(f"path must be one of {sorted(PATHS)}, got {name!r}")
    return PATHS[name]()
