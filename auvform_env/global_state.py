"""The global state for centralised critics (PettingZoo ``state()``), batched over envs.

State of an env with N followers (float32, ``12 + 11 N`` entries), from the true state:

==================  ==========================  =====================================================
index               name                        meaning (units)
==================  ==========================  =====================================================
0                   t                           time since reset (s)
1-6                 x, y, phi, u, v, r          the leader's pose and body velocities (m, rad, m/s, rad/s)
7-11                x_d, y_d, phi_d, u_d, r_d   the leader's reference at t (Section 4.1)
12 + 6i ... +5      x_i, y_i, phi_i, u_i, ...   follower i's pose and velocities
12 + 6N + 2i, +1    slot_x_i, slot_y_i          follower i's slot point C_i^d (Eq. 19), earth frame (m)
12 + 8N + 3i ...+2  e_x_i, e_y_i, e_phi_i       follower i's true Eq. 24 error (m, m, rad)
==================  ==========================  =====================================================

Values are clipped to +-1e6 (non-finite values after a numerical blow-up become 0), so the state always lies
in :func:`state_space`.
"""

from __future__ import annotations

import numpy as np

from ._jit import kernel
from .formation import slot
from .world import reference_at

STATE_BOUND = 1e6


def state_names(n: int) -> tuple:
    own = ("x", "y", "phi", "u", "v", "r")
    return (("t",) + tuple(f"leader_{f}" for f in own) + ("x_d", "y_d", "phi_d", "u_d", "r_d")
            + tuple(f"f{i}_{f}" for i in range(n) for f in own)
            + tuple(f"f{i}_slot_{c}" for i in range(n) for c in "xy")
            + tuple(f"f{i}_{e}" for i in range(n) for e in ("e_x", "e_y", "e_phi")))  # fmt: skip


def state_dim(n: int) -> int:
    return 12 + 11 * n


def state_space(n: int):
    import gymnasium

    return gymnasium.spaces.Box(-STATE_BOUND, STATE_BOUND, shape=(state_dim(n),), dtype=np.float32)


@kernel
def _global_state(y, t, world, errors, out):
    n = errors.shape[1]
    for b in range(y.shape[0]):
        row = out[b]
        row[0] = t[b]
        for q in range(6):
            row[1 + q] = y[b, q]
        xd, yd, pd, ud, rd, _, _ = reference_at(t[b], b, world)
        row[7], row[8], row[9], row[10], row[11] = xd, yd, pd, ud, rd
        phi = y[b, 2]
        for j in range(n):
            for q in range(6):
                row[12 + 6 * j + q] = y[b, 6 + 6 * j + q]
            sl = world.slots[b, j]
            phi_d, _ = slot(sl[1], sl[2], sl[3], t[b], phi, y[b, 5])
            row[12 + 6 * n + 2 * j] = y[b, 0] + sl[0] * np.cos(phi_d + phi)
            row[13 + 6 * n + 2 * j] = y[b, 1] + sl[0] * np.sin(phi_d + phi)
            for q in range(3):
                row[12 + 8 * n + 3 * j + q] = errors[b, j, q]
        for q in range(row.shape[0]):
            v = row[q]
            row[q] = min(max(v, -STATE_BOUND), STATE_BOUND) if np.isfinite(v) else 0.0


def global_state(y, t, world, errors) -> np.ndarray:
    """(B, 12 + 11 N) float32 global state of every env (module docstring)."""
    out = np.empty((y.shape[0], state_dim(errors.shape[1])), dtype=np.float32)
    _global_state(y, t, world, errors, out)
    return out


__all__ = ["STATE_BOUND", "state_names", "state_dim", "state_space", "global_state"]
