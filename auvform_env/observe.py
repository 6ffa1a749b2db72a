"""The follower observation: what a follower brain (analytic or learned) sees of the true state.

Observation of follower i (float32, ``OBS_DIM`` = 15, layout version 1), shared by the Lyapunov
baseline and learned policies:

=====  ============  =====  ========================================================
index  name          unit   meaning
=====  ============  =====  ========================================================
0      e_x           m      Eq. 24 formation error, follower frame, surge axis
1      e_y           m      Eq. 24 formation error, follower frame, sway axis
2      e_phi         rad    phi - phi_i: leader heading minus own heading (Eq. 19)
3      sin_psi       -      sin(psi), psi = phi - phi_i
4      cos_psi       -      cos(psi)
5      u_i           m/s    own surge velocity
6      v_i           m/s    own sway velocity
7      r_i           rad/s  own yaw rate
8      u             m/s    leader surge velocity
9      v             m/s    leader sway velocity
10     r             rad/s  leader yaw rate
11     rho_d         m      slot distance
12     sin_phi_d     -      sin of slot bearing phi_d (leader frame)
13     cos_phi_d     -      cos of slot bearing phi_d
14     phi_d_rate    rad/s  d(phi_d)/dt (non-zero for time-varying slots, Formation 3)
=====  ============  =====  ========================================================

Values are clipped to ``OBS_LOW``/``OBS_HIGH`` (errors +-50 m, velocities +-20); in every
Section 6 scenario they are O(1) after the first second. :func:`observe_envs` also returns what the
true state says, for rewards, termination and scoring: the unclipped float64 Eq. 24 errors, |e_xy|
and the closest approach of any two vehicles. It runs inside the batch's fused perception kernel
(:func:`auvform_env.perceive.sense_and_perceive`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ._jit import jitable
from .formation import formation_error_cs, slot

OBS_LAYOUT_VERSION = 1
PARALLEL_MIN_ENVS = 64  # below this, thread start-up costs more than it saves
OBS_NAMES = (
    "e_x", "e_y", "e_phi", "sin_psi", "cos_psi", "u_i", "v_i", "r_i", "u", "v", "r",
    "rho_d", "sin_phi_d", "cos_phi_d", "phi_d_rate",
)  # fmt: skip
OBS_DIM = len(OBS_NAMES)
OBS_HIGH = np.array([50, 50, math.pi, 1, 1, 20, 20, 20, 20, 20, 20, 50, 1, 1, 20], dtype=np.float32)
OBS_LOW = -OBS_HIGH
OBS_LOW[11] = 0.0


class Observed(NamedTuple):
    """Outputs of :func:`observe_envs` for B envs x N followers."""

    obs: np.ndarray  # (B, N, OBS_DIM) float32, the table above
    errors: np.ndarray  # (B, N, 3) float64: the true e_x, e_y, e_phi (Eq. 24), unclipped
    pos_err: np.ndarray  # (B, N): |e_xy| (m)
    min_sep: np.ndarray  # (B,): closest approach of any two vehicles (m)
    finite: np.ndarray  # (B,) bool: the state was finite (else obs[b] is left as it was)
    nearest: np.ndarray  # (B, N): distance from each follower to its nearest other vehicle, leader included (m)
    heading_cs: np.ndarray  # (B, N + 1, 2): cos, sin of every vehicle's heading (leader first), for perception


def observed_buffers(num_envs: int, n: int) -> Observed:
    B, N = num_envs, n
    return Observed(np.zeros((B, N, OBS_DIM), dtype=np.float32), np.zeros((B, N, 3)), np.zeros((B, N)),
                    np.zeros(B), np.ones(B, dtype=bool), np.zeros((B, N)), np.zeros((B, N + 1, 2)))  # fmt: skip


@jitable
def observe_envs(i0, i1, y, t, slots, a, lo, hi, out, envs, table):
    """The observation table of the module docstring (e_i of Eq. 24, corrected) for the envs envs[i0:i1].

    Four trigonometric calls per follower: the slot direction phi_d + phi and psi come from the leader's
    cos/sin by angle-sum products. finite[b] is False when env b's state holds a non-finite value (its
    observation is then left as it was, so an observation never holds NaN). ``table`` False skips the
    table (``out.obs``) and computes only what the true state says (errors, |e_xy|, separations): under
    sensing the observation is built from the sensed leader (:mod:`auvform_env.perceive`) and the table of
    the true state is never read. ``out.heading_cs`` keeps the cos/sin of every heading for the perception
    kernel that follows (two trigonometric calls per vehicle saved there). A compiled function of its own,
    called once per thread's chunk, so the fused perception kernel
    (:func:`auvform_env.perceive.sense_and_perceive`) runs it in the same parallel region as the sensors.
    """
    obs, errors, pos_err, min_sep, finite, near = out.obs, out.errors, out.pos_err, out.min_sep, out.finite, out.nearest
    hcs = out.heading_cs
    n = slots.shape[1]
    for i in range(i0, i1):
        b = envs[i]
        x, yl, phi, u, v, r = y[b, 0], y[b, 1], y[b, 2], y[b, 3], y[b, 4], y[b, 5]
        sep2 = 1e18
        ok = np.isfinite(x) & np.isfinite(yl) & np.isfinite(phi) & np.isfinite(u) & np.isfinite(v) & np.isfinite(r)
        for j in range(n):
            o = 6 + 6 * j
            ok &= np.isfinite(y[b, o]) & np.isfinite(y[b, o + 1]) & np.isfinite(y[b, o + 2])
            ok &= np.isfinite(y[b, o + 3]) & np.isfinite(y[b, o + 4]) & np.isfinite(y[b, o + 5])
        if ok:
            cphi, sphi = np.cos(phi), np.sin(phi)
            hcs[b, 0, 0], hcs[b, 0, 1] = cphi, sphi
            for j in range(n):
                near[b, j] = (y[b, 6 + 6 * j] - x) ** 2 + (y[b, 7 + 6 * j] - yl) ** 2
            for j in range(n):
                o = 6 + 6 * j
                xi, yi, phii = y[b, o], y[b, o + 1], y[b, o + 2]
                phi_d, dphi_d = slot(slots[b, j, 1], slots[b, j, 2], slots[b, j, 3], t[b], phi, r)
                cd, sd, ci, si = np.cos(phi_d), np.sin(phi_d), np.cos(phii), np.sin(phii)
                hcs[b, j + 1, 0], hcs[b, j + 1, 1] = ci, si
                ex, ey, ephi = formation_error_cs(x, yl, xi, yi, phii, cd * cphi - sd * sphi, sd * cphi + cd * sphi,
                                                  ci, si, phi, slots[b, j, 0], a)  # fmt: skip
                errors[b, j, 0], errors[b, j, 1], errors[b, j, 2] = ex, ey, ephi
                if table:
                    ob = obs[b, j]
                    ob[0], ob[1], ob[2], ob[3], ob[4] = ex, ey, ephi, sphi * ci - cphi * si, cphi * ci + sphi * si
                    ob[5], ob[6], ob[7], ob[8], ob[9], ob[10] = y[b, o + 3], y[b, o + 4], y[b, o + 5], u, v, r
                    ob[11], ob[12], ob[13], ob[14] = slots[b, j, 0], sd, cd, dphi_d
                    for k in range(ob.shape[0]):
                        ob[k] = min(max(ob[k], lo[k]), hi[k])
                pos_err[b, j] = np.sqrt(ex * ex + ey * ey)
                sep2 = min(sep2, (xi - x) ** 2 + (yi - yl) ** 2)
                for k in range(j + 1, n):
                    q = 6 + 6 * k
                    d2 = (xi - y[b, q]) ** 2 + (yi - y[b, q + 1]) ** 2
                    sep2 = min(sep2, d2)
                    near[b, j] = min(near[b, j], d2)
                    near[b, k] = min(near[b, k], d2)
                near[b, j] = np.sqrt(near[b, j])
        finite[b] = ok
        min_sep[b] = np.sqrt(sep2) if ok else 0.0
