"""Reward (Eq. 24), the Lyapunov value U2 (Eq. 30) and the ends of an episode, from the true state.

Reward per follower: -(e_x^2 + e_y^2) - c_phi e_phi^2 - c_u |a|^2 with e the true Eq. 24 error at
the observation's precision (float32, clipped to +-50 m, +-pi: the values the ideal observation of
layout 1 holds, so rewards do not depend on what a follower senses; e_x^2 + e_y^2 is summed in
float32, as release 0.1.0 did), and -lost_bound^2 on numerical blow-up. Ends: numerical (blow-up or
non-finite state), formation lost (a follower's |e_xy| above lost_bound), collision (two vehicles
closer than safety_radius; an end only with ``on_collision="terminate"``, the default); truncated at the
step limit.

Cost (the Safety-Gymnasium convention: a per-step cost next to the reward, for constrained RL), per
follower from its true distance d to the nearest other vehicle (leader included): 1 when d < safety_radius
(a collision), else the near-miss ramp ``near_miss_cost * (near_miss_radius - d) / (near_miss_radius -
safety_radius)`` for d < near_miss_radius, else 0. The ramp (default 0.1 at the safety radius down to 0 at
1 m) tells a learner it is getting close before anything happens; ``near_miss_cost=0`` gives the pure
indicator. The episode cost is the sum over steps; the cost rate its mean.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ._jit import get_num_threads, jitable, kernel, parallel_kernel, prange, renamed
from .formation import u2
from .observe import PARALLEL_MIN_ENVS


class RewardRec(NamedTuple):
    c_phi: float  # weight of e_phi^2
    c_u: float  # weight of |a|^2
    w_phi: float  # weight of e_phi^2 in U2 (Eq. 30): a gamma3 / (2 gamma2)
    lost_bound: float  # m
    safety_radius: float  # m
    e_lo: np.ndarray  # (3,) float32 clip bounds of (e_x, e_y, e_phi), as in the observation (arrays, not tuples:
    e_hi: np.ndarray  # numba's parallel build takes no tuple inside a record)
    terminate_on_collision: bool = True
    near_miss_radius: float = 1.0  # m
    near_miss_cost: float = 0.1


class Outcome(NamedTuple):
    """Per-step outputs of :func:`outcome` (B envs x N followers)."""

    r_pos: np.ndarray  # (B, N)
    r_phi: np.ndarray
    r_act: np.ndarray
    u2: np.ndarray
    reward: np.ndarray
    numerical: np.ndarray  # (B,) bool
    lost: np.ndarray
    collision: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    cost: np.ndarray  # (B, N)


def outcome_buffers(num_envs: int, n: int) -> Outcome:
    f = [np.empty((num_envs, n)) for _ in range(5)]
    return Outcome(*f, *(np.empty(num_envs, dtype=bool) for _ in range(5)), np.empty((num_envs, n)))


@jitable
def _outcome_envs(i0, i1, errors, act, pos_err, min_sep, nearest, ok, finite, steps, max_steps, w, out, done):
    """:func:`outcome` of envs i0..i1-1 (a compiled function of its own: the chunk body of the parallel kernel,
    whose parfor pass would drop writes through the ``out`` record in a ``prange`` body, numba #5872)."""
    band = w.near_miss_radius - w.safety_radius
    for b in range(i0, i1):
        num = not (ok[b] and finite[b])
        far = False
        for j in range(errors.shape[1]):
            # single precision, as the observation: e_x^2 + e_y^2 is a float32 sum (bit-identical to 0.1.0)
            ex = min(max(np.float32(errors[b, j, 0]), w.e_lo[0]), w.e_hi[0])
            ey = min(max(np.float32(errors[b, j, 1]), w.e_lo[1]), w.e_hi[1])
            ephi = min(max(np.float32(errors[b, j, 2]), w.e_lo[2]), w.e_hi[2])
            out.r_pos[b, j] = -(ex * ex + ey * ey)
            out.r_phi[b, j] = -w.c_phi * ephi * ephi
            out.r_act[b, j] = -w.c_u * (act[b, j, 0] ** 2 + act[b, j, 1] ** 2 + act[b, j, 2] ** 2)
            out.u2[b, j] = u2(ex, ey, ephi, w.w_phi)
            lb = w.lost_bound
            out.reward[b, j] = -(lb * lb) if num else out.r_pos[b, j] + out.r_phi[b, j] + out.r_act[b, j]
            far = far or pos_err[b, j] > w.lost_bound
            d = nearest[b, j]
            if num:
                out.cost[b, j] = 0.0
            elif d < w.safety_radius:
                out.cost[b, j] = 1.0
            elif d < w.near_miss_radius and band > 0.0:
                out.cost[b, j] = w.near_miss_cost * (w.near_miss_radius - d) / band
            else:
                out.cost[b, j] = 0.0
        out.numerical[b] = num
        out.lost[b] = far and not num
        out.collision[b] = min_sep[b] < w.safety_radius and not num
        out.terminated[b] = num or out.lost[b] or (out.collision[b] and w.terminate_on_collision)
        out.truncated[b] = steps[b] >= max_steps[b] and not out.terminated[b]
        done[b] = done[b] or out.terminated[b] or out.truncated[b]


def _outcome(errors, act, pos_err, min_sep, nearest, ok, finite, steps, max_steps, w, out, done, n_chunks):
    B = errors.shape[0]
    for c in prange(n_chunks):
        _outcome_envs(c * B // n_chunks, (c + 1) * B // n_chunks, errors, act, pos_err, min_sep, nearest, ok, finite,
                      steps, max_steps, w, out, done)  # fmt: skip


_outcome_serial = kernel(_outcome)
_outcome_parallel = parallel_kernel(renamed(_outcome, "_outcome_parallel"))


def outcome(errors, act, pos_err, min_sep, nearest, ok, finite, steps, max_steps, w, out, done) -> None:
    """Reward terms, U2, cost and episode ends of one step (module docstring); done[b] |= terminated | truncated.
    Large batches on every numba thread (the same result)."""
    threads = get_num_threads() if errors.shape[0] >= PARALLEL_MIN_ENVS else 1
    (_outcome_parallel if threads > 1 else _outcome_serial)(errors, act, pos_err, min_sep, nearest, ok, finite, steps,
                                                             max_steps, w, out, done, threads)  # fmt: skip
