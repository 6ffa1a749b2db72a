"""Follower brains: ``act(obs) -> action`` over a batch of observations, ``reset(seed)``.

Every controller of the comparison (Lyapunov laws here, PPO and residual policies in
``agents``) implements this interface and reads the same observation
(:data:`auvform_env.batch.OBS_NAMES`), so one evaluation loop scores them all.
"""

from __future__ import annotations

import numpy as np

from auvform_env.config import EnvConfig
from auvform_env.control import velocity_loop
from auvform_env.dynamics import wrap_angle
from auvform_env.formation import leader_feedforward
from auvform_env.params import Gains, VehicleParams

from .lyapunov import LAW_PAPER, follower_law, law_code


class LyapunovFollower:
    """The paper's formation law (``law="paper"``, Eqs. 27-28) or the three-input law on observations.

    The command is computed from the observation alone: e (indices 0-2), psi (3-4), the
    leader's velocities (8-10) and the slot (11-14) give L1, L2 of Eq. 26. The paper law's
    internal heading reference phi_i^d (Eq. 28) is integrated here over ``control_dt``, as its
    offset from the leader heading (zero at reset, i.e. phi_i^d(0) = phi(0)). In force mode
    the command goes through Eq. 16 with the nominal model and V_c' = 0.
    """

    def __init__(self, law="three-input", gains: Gains | None = None, config: EnvConfig | None = None,
                 vehicle: VehicleParams | None = None):  # fmt: skip
        self.law = law_code(law)
        self.name = "lyapunov" if self.law == LAW_PAPER else "lyapunov-3in"
        self.gains = gains or Gains()
        self.config = config or EnvConfig()
        self.scale = self.config.scale()
        self.vehicle = vehicle or VehicleParams()
        self._offset = None

    def reset(self, seed=None):
        self._offset = None

    def command(self, obs):
        """Velocity command (M, 3) in physical units for observations (M, OBS_DIM)."""
        obs = np.asarray(obs, dtype=float)
        g1, g2, g3 = self.gains.gamma
        a = self.gains.a
        ex, ey, ephi = obs[:, 0], obs[:, 1], obs[:, 2]
        psi = np.arctan2(obs[:, 3], obs[:, 4])
        phi_d = np.arctan2(obs[:, 12], obs[:, 13])
        u, v, r = obs[:, 8], obs[:, 9], obs[:, 10]
        l1, l2 = leader_feedforward(psi, phi_d + psi, u, v, r + obs[:, 14], obs[:, 11])
        if self.law == LAW_PAPER:
            if self._offset is None or self._offset.shape != ex.shape:
                self._offset = np.zeros_like(ex)
            ephi = wrap_angle(ephi + self._offset)  # e_phi = phi_i^d - phi_i, wrapped as in formation_error
        uc, vc, rc, dphiref = follower_law(self.law, ex, ey, ephi, l1, l2, r, g1, g2, g3, a)
        if self.law == LAW_PAPER:
            self._offset = self._offset + (dphiref - r) * self.config.control_dt
        return np.stack([uc, vc, rc], axis=-1)

    def act(self, obs):
        cmd = self.command(obs)
        if self.config.action_mode == "force":
            obs = np.asarray(obs, dtype=float)
            ui, vi, ri = obs[:, 5], obs[:, 6], obs[:, 7]
            K = self.gains.K
            z = np.zeros_like(ui)
            cmd = np.stack(
                velocity_loop(ui, vi, ri, *cmd.T, z, z, z, K[0], K[1], K[2], *self.vehicle.coefficients()), axis=-1
            )
        return np.clip(cmd / self.scale, -1.0, 1.0).astype(np.float32)
