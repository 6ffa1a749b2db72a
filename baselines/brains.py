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
from auvform_env.observe import OBS_DIM as OBS_DIM_V1
from auvform_env.params import Gains, VehicleParams

from .estimators import STALE_MARGIN_S, LeaderEstimator
from .lyapunov import LAW_PAPER, follower_law, law_code


def stale_age(sensing) -> float | None:
    """Under ``"acoustic"`` alone, the age (s) past which a held message is stale (a broadcast was lost): the
    longest a received one is held, msg_period + packet time + latency, plus STALE_MARGIN_S for the propagation
    (:mod:`baselines.estimators`, 5). None under every other mode: the scanner sees the leader itself."""
    if not sensing.acoustic_on or sensing.scanner_on:
        return None
    ac = sensing.acoustic
    return float(ac.msg_period_s + ac.packet_s + ac.latency_s + STALE_MARGIN_S)


def leader_estimator(config: EnvConfig, a: float) -> LeaderEstimator:
    """The estimator every observation-driven controller uses under ``config``'s sensing (P-C distance a)."""
    sn = config.sensing
    return LeaderEstimator(config.control_dt, a, sn.scanner_on, stale_after=stale_age(sn))


class LyapunovFollower:
    """The paper's formation law (``law="paper"``, Eqs. 27-28) or the three-input law on observations.

    The command is computed from the observation alone: e (indices 0-2), psi (3-4), the
    leader's velocities (8-10) and the slot (11-14) give L1, L2 of Eq. 26. The paper law's
    internal heading reference phi_i^d (Eq. 28) is integrated here over ``control_dt``, as its
    offset from the leader heading (zero at reset, i.e. phi_i^d(0) = phi(0)). In force mode
    the command goes through Eq. 16 with the nominal model and V_c' = 0.

    Observations are (M, D) with D = ``config.layout.dim``, one row per follower (M = N in the ParallelEnv,
    num_envs in the single-follower vector env), one call per control step. What is read depends on
    ``config.sensing.mode`` and ``config.layout``:

    - ``"ideal"`` (any layout): entries 0-14 as they are (exact and current).
    - sensing with layout 2: entries 0-14 describe the *held* leader estimate, ``leader_pose_age`` old; the
      :class:`~baselines.estimators.LeaderEstimator` dead-reckons it to the present (and, from scans, filters it
      and estimates the leader's velocities when no message gives them) and recomputes e, psi and the slot
      (:mod:`baselines.estimators`). Its state is kept per row across calls, cleared by :meth:`reset` and when
      M changes. A row with no leader pose yet (``leader_pose_valid`` = 0) is commanded zero velocity.
    - sensing with layout 1: the observation carries no age or validity, so nothing can be dead-reckoned: it is
      used as it is (as under ideal sensing).

    To act on the raw sensed observation instead (the comparison of the estimator), give a config whose
    sensing is ``"ideal"``: ``dataclasses.replace(config, sensing=SensingSpec())``.
    """

    def __init__(self, law="three-input", gains: Gains | None = None, config: EnvConfig | None = None,
                 vehicle: VehicleParams | None = None):  # fmt: skip
        self.law = law_code(law)
        self.name = "lyapunov" if self.law == LAW_PAPER else "lyapunov-3in"
        self.gains = gains or Gains()
        self.config = config or EnvConfig()
        self.scale = self.config.scale()
        self.vehicle = vehicle or VehicleParams()
        self.layout = self.config.layout
        mode = self.config.sensing.mode
        self._estimator = None
        if mode != "ideal" and self.layout.version == 2:
            self._estimator = leader_estimator(self.config, self.gains.a)
        self._offset = None

    def reset(self, seed=None):
        self._offset = None
        if self._estimator is not None:
            self._estimator.reset()

    def _check(self, obs):
        need = self.layout.dim if self._estimator is not None else OBS_DIM_V1
        if obs.ndim != 2 or (obs.shape[1] != need if self._estimator is not None else obs.shape[1] < need):
            what = f"(M, {need})" if self._estimator is not None else f"(M, D >= {need})"
            raise ValueError(f"obs must be an array of shape {what} for layout {self.layout.version} under "
                             f"sensing {self.config.sensing.mode!r}, got shape {obs.shape}")  # fmt: skip

    def command(self, obs):
        """Velocity command (M, 3) in physical units for observations (M, D)."""
        return self.command_and_estimate(obs)[0]

    def command_and_estimate(self, obs):
        """:meth:`command` and the leader :class:`~baselines.estimators.Estimate` it was computed from (None when
        no estimator runs: ideal sensing, or layout 1), so a residual policy reads the same estimate."""
        obs = np.asarray(obs, dtype=float)
        self._check(obs)
        est = None
        if self._estimator is None:
            ex, ey, ephi = obs[:, 0], obs[:, 1], obs[:, 2]
            psi = np.arctan2(obs[:, 3], obs[:, 4])
            phi_d = np.arctan2(obs[:, 12], obs[:, 13])
            u, v, r = obs[:, 8], obs[:, 9], obs[:, 10]
            om, rho_d, hold = r + obs[:, 14], obs[:, 11], None
        else:
            est = self._estimator(obs)
            ex, ey, ephi, psi, phi_d, u, v, r = est.ex, est.ey, est.ephi, est.psi, est.phi_d, est.u, est.v, est.r
            om, rho_d, hold = r + est.phi_d_rate, est.rho_d, est.hold
        g1, g2, g3 = self.gains.gamma
        a = self.gains.a
        l1, l2 = leader_feedforward(psi, phi_d + psi, u, v, om, rho_d)
        if self.law == LAW_PAPER:
            if self._offset is None or self._offset.shape != ex.shape:
                self._offset = np.zeros_like(ex)
            ephi = wrap_angle(ephi + self._offset)  # e_phi = phi_i^d - phi_i, wrapped as in formation_error
        uc, vc, rc, dphiref = follower_law(self.law, ex, ey, ephi, l1, l2, r, g1, g2, g3, a)
        if self.law == LAW_PAPER:
            step = (dphiref - r) * self.config.control_dt
            self._offset = self._offset + (step if hold is None else np.where(hold, 0.0, step))
        cmd = np.stack([uc, vc, rc], axis=-1)
        if hold is not None:
            cmd[hold] = 0.0  # no leader information yet: stop and wait (estimators module docstring)
        return cmd, est

    def act(self, obs):
        return self.act_and_estimate(obs)[0]

    def act_and_estimate(self, obs):
        """:meth:`act` and the estimate of :meth:`command_and_estimate`."""
        cmd, est = self.command_and_estimate(obs)
        if self.config.action_mode == "force":
            obs = np.asarray(obs, dtype=float)
            ui, vi, ri = obs[:, 5], obs[:, 6], obs[:, 7]
            K = self.gains.K
            z = np.zeros_like(ui)
            cmd = np.stack(
                velocity_loop(ui, vi, ri, *cmd.T, z, z, z, K[0], K[1], K[2], *self.vehicle.coefficients()), axis=-1
            )
        return np.clip(cmd / self.scale, -1.0, 1.0).astype(np.float32), est
