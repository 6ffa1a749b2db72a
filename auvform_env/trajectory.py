"""A recorded run of one environment, controller-agnostic: what the metrics and figures read."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """Arrays over T recorded times; vehicle axis 0 is the leader, 1..N the followers.

    poses (T, N+1, 3): x, y, phi (m, m, rad); velocities (T, N+1, 3): u, v, r;
    commands (T, N+1, 3): velocity commands u_c, v_c, r_c (NaN where a vehicle is
    force-driven); forces (T, N+1, 3): F_u, F_v, tau_r applied by the controller (N, N, N m);
    errors (T, N+1, 3): leader (x - x_d, y - y_d, phi - phi_d), followers e_i of Eq. 24;
    lyapunov (T, N+1): U1 (Eq. 11) for the leader, U2 (Eq. 30) for the followers;
    ref (T, 7): the reference table (see references.REF_FIELDS).
    """

    scenario: str
    controller: str
    t: np.ndarray
    poses: np.ndarray
    velocities: np.ndarray
    commands: np.ndarray
    forces: np.ndarray
    errors: np.ndarray
    lyapunov: np.ndarray
    ref: np.ndarray
    slots: np.ndarray  # (N, 4): rho_d, phibar, kappa, omega_s
    a: float = 0.5
    diverged_time: float | None = None
    info: dict = field(default_factory=dict)

    @property
    def n_followers(self) -> int:
        return self.poses.shape[1] - 1

    def position_error(self) -> np.ndarray:
        """(T, N+1) position error norms (m): leader |[x - x_d, y - y_d]|, followers |e_xy|."""
        return np.hypot(self.errors[..., 0], self.errors[..., 1])

    def slot_points(self) -> np.ndarray:
        """(T, N, 2) desired control points C_i^d of the followers (for drawing)."""
        from .formation import slot_points

        x, y, phi = (self.poses[:, 0, k][:, None] for k in range(3))
        return slot_points(x, y, phi, self.slots[None], self.t[:, None])
