"""Table I (vehicle) and Table II (controller) parameters as validated frozen dataclasses.

Table I prints hydrodynamic coefficients as *positive magnitudes* (X_u = 70 kg/s) and added
masses with Fossen's sign (X_udot = -30 kg). Eq. 2's printed A, B, D, H only give a
passive (energy-dissipating) plant when read that way; see ``../shared/paper/ERRATA.md``
row "2 + Table I". The derived diagonals are computed, never typed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from . import validate as V

BIG = 1e6  # bound of every physical coefficient and gain (Table I/II values are 10..300)


@dataclass(frozen=True)
class VehicleParams:
    """Table I: the horizontal-plane AUV model of Eq. 2 (Repoulas & Papadopoulos, 2007)."""

    m: float = 185.0  # mass (kg)
    I_z: float = 50.0  # yaw moment of inertia (kg m^2)
    X_u: float = 70.0  # surge linear drag (kg/s), magnitude
    X_uu: float = 100.0  # surge quadratic drag (kg/m), magnitude
    Y_v: float = 100.0  # sway linear drag (kg/s), magnitude
    Y_vv: float = 200.0  # sway quadratic drag (kg/m), magnitude
    N_r: float = 50.0  # yaw linear drag (kg m^2/s), magnitude
    N_rr: float = 100.0  # yaw quadratic drag (kg m^2), magnitude
    X_udot: float = -30.0  # surge added mass (kg), Fossen sign
    Y_vdot: float = -80.0  # sway added mass (kg), Fossen sign
    N_rdot: float = -30.0  # yaw added inertia (kg m^2), Fossen sign

    def __post_init__(self):
        for name in ("m", "I_z", "X_u", "X_uu", "Y_v", "Y_vv", "N_r", "N_rr"):
            V.number(self, name, lo=0.0, lo_open=True, hi=BIG)
        for name in ("X_udot", "Y_vdot", "N_rdot"):
            V.number(self, name, mag=BIG)
        for name, total in (("m11", self.m11), ("m22", self.m22), ("m33", self.m33)):
            if total <= 0:
                raise ValueError(f"VehicleParams.{name} (rigid body minus added mass) must be > 0, got {total}")

    # Rigid-body plus added mass (kg, kg, kg m^2): the inertia of Eq. 2.
    @property
    def m11(self) -> float:
        return self.m - self.X_udot

    @property
    def m22(self) -> float:
        return self.m - self.Y_vdot

    @property
    def m33(self) -> float:
        return self.I_z - self.N_rdot

    @property
    def mass(self) -> np.ndarray:
        """(m11, m22, m33), the diagonal of M."""
        return np.array([self.m11, self.m22, self.m33])

    @property
    def linear_drag(self) -> np.ndarray:
        """(X_u, Y_v, N_r) as positive magnitudes."""
        return np.array([self.X_u, self.Y_v, self.N_r])

    @property
    def quadratic_drag(self) -> np.ndarray:
        """(X_u|u|, Y_v|v|, N_r|r|) as positive magnitudes."""
        return np.array([self.X_uu, self.Y_vv, self.N_rr])

    # Eq. 2 matrices (diagonals). A and D dissipate, B conserves kinetic energy.
    @property
    def A(self) -> np.ndarray:
        return np.diag(-self.linear_drag / self.mass)

    @property
    def B(self) -> np.ndarray:
        m11, m22, m33 = self.mass
        return np.diag([m22 / m11, -m11 / m22, (m11 - m22) / m33])

    @property
    def D(self) -> np.ndarray:
        return np.diag(-self.quadratic_drag / self.mass)

    @property
    def H(self) -> np.ndarray:
        return np.diag(1.0 / self.mass)

    def coefficients(self) -> np.ndarray:
        """The 9 numbers the Eq. 2 kernel needs: (m11, m22, m33, X_u, Y_v, N_r, X_uu, Y_vv, N_rr)."""
        return np.concatenate([self.mass, self.linear_drag, self.quadratic_drag])


@dataclass(frozen=True)
class Gains:
    """Table II controller gains and geometry (names disambiguated, see ERRATA "Table II").

    ``k`` are the kinematic tracking gains of Eq. 9 (k1, k2, k3), ``K`` the dynamic gains of
    Eq. 16 (diagonal of K), ``gamma`` the formation gains of Eqs. 27-31 (printed beta_i in
    Table II), ``a`` the distance from a follower's reference point P_i to its control point
    C_i (m).
    """

    k: tuple = (10.0, 10.0, 60.0)
    K: tuple = (10.0, 10.0, 10.0)
    gamma: tuple = (50.0, 70.0, 20.0)
    a: float = 0.5  # P-C distance (m)

    def __post_init__(self):
        for name in ("k", "K", "gamma"):
            V.vector(self, name, 3, lo=0.0, lo_open=True, hi=BIG)
        V.number(self, "a", lo=0.0, lo_open=True, hi=100.0, unit="m")


@dataclass(frozen=True)
class Limits:
    """Actuator and command limits. ``None`` in a field means unlimited.

    force_max: (F_u, F_v, tau_r) magnitudes (N, N, N m) for every vehicle.
    speed_max: (u, v, r) command magnitudes (m/s, m/s, rad/s) for every velocity command.
    """

    name: str = "none"
    force_max: tuple | None = None
    speed_max: tuple | None = None

    def __post_init__(self):
        V.text(self, "name")
        for name in ("force_max", "speed_max"):
            V.vector(self, name, 3, lo=0.0, lo_open=True, hi=1e9, allow_none=True)

    def force_array(self) -> np.ndarray:
        return np.full(3, np.inf) if self.force_max is None else np.asarray(self.force_max)

    def speed_array(self) -> np.ndarray:
        return np.full(3, np.inf) if self.speed_max is None else np.asarray(self.speed_max)


LIMITS = {
    "none": Limits("none"),
    # Chosen from the measured steady-state needs of every Section 6 scenario under both laws
    # (t > 5 s, outside disturbance windows): at most 1.0 kN surge, 0.5 kN sway, 0.24 kN m
    # yaw, and commands of 2.8 m/s surge, 1.3 m/s sway, 1.1 rad/s yaw rate. These bounds keep
    # about 2x margin on forces and clip the start-from-rest transient, which asks for up to
    # 0.7 MN. They do not reject Section 6's 2.5 kN disturbance while it acts.
    "realistic": Limits("realistic", force_max=(2000.0, 1000.0, 500.0), speed_max=(3.5, 1.5, 1.5)),
}


def get_limits(name: str) -> Limits:
    if not isinstance(name, str) or name not in LIMITS:
        raise ValueError(f"limits must be one of {sorted(LIMITS)}, got {name!r}")
    return LIMITS[name]


def replace_checked(obj, **changes):
    """dataclasses.replace that names unknown fields and their allowed values."""
    allowed = [f.name for f in fields(obj)]
    for key in changes:
        if key not in allowed:
            raise ValueError(f"unknown field {key!r} for {type(obj).__name__}; allowed: {allowed}")
    from dataclasses import replace

    return replace(obj, **changes)


__all__ = ["VehicleParams", "Gains", "Limits", "LIMITS", "get_limits", "replace_checked", "field"]
