"""Observation layout 2: what a follower perceives of the leader and of its neighbours (option ``obs_layout=2``).

Layout 2 (float32, ``19 + 6 K`` entries for ``n_neighbours = K``; 37 with the default K = 3):

=========  =================  ======  ===============  ==============================================================
index      name               unit    range            meaning
=========  =================  ======  ===============  ==============================================================
0-14       (layout 1)                                  :mod:`auvform_env.observe`'s table (e_x, e_y, e_phi, sin_psi,
                                                       cos_psi, u_i, v_i, r_i, u, v, r, rho_d, sin/cos phi_d,
                                                       phi_d_rate), computed from the follower's *leader estimate*
15         leader_pose_age    s       [0, 1000]        age of the leader pose in 0-4 (0 under ideal sensing)
16         leader_vel_age     s       [0, 1000]        age of the leader velocities in 8-10 (0 under ideal sensing)
17         leader_pose_valid  -       {0, 1}           1 once the follower has any leader pose (else 0-4 = 0, 0, 0,
                                                       0, 1)
18         leader_vel_valid   -       {0, 1}           1 once it has leader velocities (else 8-10 = 0)
19 + 6k    nb{k}_x            m       [-50, 50]        neighbour k (k-th nearest), position, follower frame, ahead
                                                       (scanner: its track's, predicted to now; see below)
20 + 6k    nb{k}_y            m       [-50, 50]        ... to port
21 + 6k    nb{k}_u            m/s     [-20, 20]        its earth-frame velocity minus the follower's, follower frame
22 + 6k    nb{k}_v            m/s     [-20, 20]        ... (scanner: its track's; 0 while not yet estimated)
23 + 6k    nb{k}_is_leader    -       {0, 1}           1 if neighbour k is the leader
24 + 6k    nb{k}_mask         -       {0, 1}           1 if slot k holds a vehicle; else the slot is all zeros
=========  =================  ======  ===============  ==============================================================

Neighbours are the K nearest other vehicles (other followers and, when sensed, the leader), nearest first (ties
by index, the leader first), within the scanner's range and field of view (:class:`~auvform_env.sensing.
ScannerParams`), zero-padded with mask 0 when fewer are visible.

Under each ``sensing`` mode (:mod:`auvform_env.sensing`):

- ``"ideal"`` (default): everything exact and current; the first 15 entries equal layout 1 bit for bit.
- ``"scanner"``: the leader estimate is the pose of the last scan that saw the leader (range, bearing and
  relative heading turned into an earth-frame pose with the follower's own pose at the scan), held until the
  next one that does; no leader velocities (entries 8-10 = 0, 18 = 0). Neighbours are those of the last scan
  (ordered by its measured ranges), each followed by an alpha-beta track in the earth frame, keyed by vehicle
  (the scanner tracks identities; :func:`track_gains`, :func:`track_update`): updated at each scan, its
  velocity is entries 21-22 + 6k and its position, predicted to the current time with that velocity (p +
  v (t - t_scan)), entries 19-20 + 6k. At a vehicle's first sighting the position is the scan's, held, and
  the velocity 0; the second scan gives the two-scan difference, later ones the filter. A vehicle that drops
  out of the scan (out of range or view, or no longer among the K nearest) loses its track and starts a new
  one when seen again; a reset starts every track again. (Before the tracks: the last scan's positions,
  held, and the difference of the last two scans, noise sqrt(2) sigma / scan period, e.g. 0.3-0.5 m/s at
  1-3 m.)
- ``"acoustic"``: the leader estimate is the last message received (pose and velocities at its send time, aged
  by ``msg_age``); neighbours (other followers only: the leader is known only by the modem) are exact.
- ``"scanner+acoustic"``: pose from the scanner, velocities from the last message.

A follower's own pose and velocities are taken as known exactly (its navigation: INS/DVL), so held
earth-frame estimates are re-expressed in its current frame at every step. Nothing here dead-reckons the
leader estimate of entries 0-18 (the scanner's neighbour tracks above are predicted, the leader's entry of the
neighbour block included): that is the controller's estimator (:mod:`baselines.brains`), so analytic and
learned followers get the same information. Rewards, ends and scores use the true state (:mod:`auvform_env.outcome`).

Cost: exact neighbours (ideal, acoustic) take N + 1 squared distances and K minimum passes over them per follower,
O(N^2 K) per env and step, branch-free (an insertion sort mispredicted its branches: the layout-2 kernel took 1.6x
as long at N = 5, 1.8x at N = 16). At B = 1024 on one thread (``benchmarks/bench_perception.py``) the ideal
layout-2 kernel takes ~0.5 ms per step at N = 5 (layout 1's 0.3 ms) and ~6 ms at N = 16. With the scanner the
entries of a scan are ordered and their tracks updated once per scan (O(N K^2) per env; a square root per entry
for the gains) and predicted and re-expressed every step (O(N K)); the whole kernel takes ~0.5 ms at N = 5; the
O(N^2) scan itself runs at the scan rate in :mod:`auvform_env.sensing`. On both threads a sensed step at N = 64
takes ~55 ms, a quarter of it here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ._jit import get_num_threads, inlined, jitable, kernel, parallel_kernel, prange, renamed
from .dynamics import jit_wrap_angle
from .formation import formation_error_cs, slot
from .observe import OBS_DIM as OBS_DIM_V1
from .observe import OBS_HIGH as OBS_HIGH_V1
from .observe import OBS_LOW as OBS_LOW_V1
from .observe import OBS_NAMES as OBS_NAMES_V1
from .observe import PARALLEL_MIN_ENVS, observe_envs
from .sensing import run_sensors

LAYOUTS = (1, 2)
MAX_NEIGHBOURS = 64
LEADER_FIELDS = ("leader_pose_age", "leader_vel_age", "leader_pose_valid", "leader_vel_valid")
NEIGHBOUR_FIELDS = ("x", "y", "u", "v", "is_leader", "mask")
NB0 = OBS_DIM_V1 + len(LEADER_FIELDS)  # index of the first neighbour entry (19)
NBW = len(NEIGHBOUR_FIELDS)
AGE_MAX = 1000.0  # s


@dataclass(frozen=True)
class ObsLayout:
    """An observation layout: version, neighbour count, names and bounds (what a policy file records)."""

    version: int = 2
    n_neighbours: int = 3

    def __post_init__(self):
        if self.version not in LAYOUTS:
            raise ValueError(f"obs_layout must be one of {list(LAYOUTS)}, got {self.version!r}")
        if self.version == 1:
            object.__setattr__(self, "n_neighbours", 0)

    @property
    def names(self) -> tuple:
        if self.version == 1:
            return OBS_NAMES_V1
        nb = tuple(f"nb{k}_{f}" for k in range(self.n_neighbours) for f in NEIGHBOUR_FIELDS)
        return OBS_NAMES_V1 + LEADER_FIELDS + nb

    @property
    def dim(self) -> int:
        return OBS_DIM_V1 if self.version == 1 else NB0 + NBW * self.n_neighbours

    @property
    def high(self) -> np.ndarray:
        if self.version == 1:
            return OBS_HIGH_V1.copy()
        nb = np.tile(np.array([50, 50, 20, 20, 1, 1], dtype=np.float32), self.n_neighbours)
        return np.concatenate([OBS_HIGH_V1, np.array([AGE_MAX, AGE_MAX, 1, 1], dtype=np.float32), nb])

    @property
    def low(self) -> np.ndarray:
        lo = -self.high
        lo[11] = 0.0  # rho_d
        if self.version == 2:
            lo[OBS_DIM_V1 : NB0] = 0.0
            lo[NB0 + 4 :: NBW] = 0.0  # is_leader
            lo[NB0 + 5 :: NBW] = 0.0  # mask
        return lo

    def space(self):
        import gymnasium

        return gymnasium.spaces.Box(self.low, self.high, shape=(self.dim,), dtype=np.float32)

    def describe(self) -> dict:
        return {"obs_layout_version": self.version, "n_neighbours": self.n_neighbours, "obs_dim": self.dim,
                "obs_names": list(self.names)}  # fmt: skip


class Perception(NamedTuple):
    """Per-env buffers of layout 2 (B envs, N followers, K neighbour slots, L = K + 1 scan entries)."""

    obs: np.ndarray  # (B, N, 19 + 6K) float32: the layout of the module docstring
    lead: np.ndarray  # (B, N, 6) leader estimate, earth frame: x, y, phi (m, rad), u, v, r (m/s, rad/s)
    lead_cs: np.ndarray  # (B, N, 2) cos, sin of its phi
    pose_t: np.ndarray  # (B, N) time of the pose estimate (s)
    vel_t: np.ndarray  # (B, N) time of the velocity estimate (s)
    pose_ok: np.ndarray  # (B, N) bool
    vel_ok: np.ndarray  # (B, N) bool
    sc_id: np.ndarray  # (B, N, L) int64 vehicle of each entry of the last scan (0 leader, 1 + k follower k; -1 none)
    sc_p: np.ndarray  # (B, N, L, 2) its tracked earth-frame position at that scan (m; :func:`track_update`)
    sc_v: np.ndarray  # (B, N, L, 2) its tracked earth-frame velocity (m/s)
    sc_vok: np.ndarray  # (B, N, L) bool: the velocity is estimated (seen in the scan before too)
    sc_r: np.ndarray  # (B, N, L) measured range (m): the ordering key
    sc_t: np.ndarray  # (B, N) time of the last scan (s)
    pv_id: np.ndarray  # (B, N, L) the scan before: ids
    pv_p: np.ndarray  # (B, N, L, 2) and tracked positions (m)
    best: np.ndarray  # (B, N, K + 1, 2) scanner: [k, 1] the k-th nearest entry of the last scan, [K, 0] how many
    #                   (held between scans)
    nb_id: np.ndarray  # (B, N, K) int64 vehicle in each neighbour slot: 0 the leader, 1 + m follower m, -1 none
    veh: np.ndarray  # (B, 4, N + 1) scratch: earth-frame x, y, vx, vy of every vehicle (leader first)
    d2: np.ndarray  # (B, N + 1) scratch: squared distance of every vehicle from the follower at hand (inf once
    #                 out of reach or picked)
    sc_n: np.ndarray  # (B, N, L) scans fused into each entry's track (1 at the first sighting)
    pv_v: np.ndarray  # (B, N, L, 2) the scan before: track velocities (m/s)
    pv_n: np.ndarray  # (B, N, L) and scan counts


def perception_buffers(B: int, N: int, K: int) -> Perception:
    L = K + 1
    z = lambda *s: np.zeros(s)  # noqa: E731
    ids = lambda: np.full((B, N, L), -1, dtype=np.int64)  # noqa: E731
    return Perception(np.zeros((B, N, NB0 + NBW * K), dtype=np.float32), z(B, N, 6), z(B, N, 2), z(B, N), z(B, N),
                      np.zeros((B, N), dtype=bool), np.zeros((B, N), dtype=bool), ids(), z(B, N, L, 2),
                      z(B, N, L, 2), np.zeros((B, N, L), dtype=bool), z(B, N, L), z(B, N), ids(), z(B, N, L, 2),
                      z(B, N, K + 1, 2), np.full((B, N, K), -1, dtype=np.int64), z(B, 4, N + 1),
                      z(B, N + 1), z(B, N, L), z(B, N, L, 2), z(B, N, L))  # fmt: skip


@inlined
def _write_neighbour(ob, k, dx, dy, dvx, dvy, c, s, is_leader, lo, hi):
    """Neighbour slot k of ob from earth-frame offsets (position, velocity) and the follower's cos/sin heading;
    the position and velocity entries clipped to [lo, hi] as stored (the flags are within their bounds)."""
    q = NB0 + NBW * k
    ob[q] = c * dx + s * dy
    ob[q + 1] = -s * dx + c * dy
    ob[q + 2] = c * dvx + s * dvy
    ob[q + 3] = -s * dvx + c * dvy
    for f in range(q, q + 4):
        ob[f] = min(max(ob[f], lo[f]), hi[f])
    ob[q + 4] = 1.0 if is_leader else 0.0
    ob[q + 5] = 1.0


# ---------------------------------------------------------------------------------------------- scan tracks
TRACK_ACCEL = 5.0  # m/s^2: sigma_a of the tracks' manoeuvre model (:func:`track_gains`)
TRACK_LAMBDA_MAX = 2.0 + math.sqrt(2.0)  # the tracking index at which Kalata's beta reaches 1 (track_gains)
TRACK_SIGMA_MIN = 1e-9  # m: floor of the measurement noise (a noise-free scanner: Lambda beyond the cap)


@inlined
def track_gains(T, sigma):
    """Steady alpha-beta gains of a scanned vehicle's track: scan interval T (s), measurement noise sigma (m,
    per axis).

    The alpha-beta filter with these gains is the steady-state Kalman filter of the constant-velocity model
    with piecewise-constant white acceleration of deviation sigma_a = ``TRACK_ACCEL`` (Kalata 1984, "The
    tracking index: a generalized parameter for alpha-beta and alpha-beta-gamma target trackers", IEEE T-AES
    20(2), 174-182; Bar-Shalom, Li & Kirubarajan 2001, "Estimation with Applications to Tracking and
    Navigation", Sec. 6.5): tracking index Lambda = sigma_a T^2 / sigma,

        r = (4 + Lambda - sqrt(8 Lambda + Lambda^2)) / 4,   alpha = 1 - r^2,   beta = 2 (1 - r)^2

    (equivalently Lambda^2 = beta^2 / (1 - alpha)). Beyond Lambda = 2 + sqrt 2 (beta = 1, alpha = 0.91; e.g. a
    noise-free scanner) the track would react faster than the two-scan difference it replaces, towards the
    marginally stable alpha = 1, beta = 2: there it is that difference, alpha = beta = 1 (deadbeat). At the
    default 5 Hz scanner (T = 0.2 s, sigma from :func:`scan_sigma`) and sigma_a = 5 m/s^2: the difference for
    a vehicle within ~2.3 m (sigma < 0.059 m), Lambda = 3.0 (alpha 0.90, beta 0.94) at 3 m (sigma 0.068 m),
    1.2 (0.78, 0.57) at 10 m, 0.66 (0.68, 0.37) at 20 m: velocity noise 0.93, 0.47, 0.36 of the difference's
    (Kalata's steady variances; tests/test_scan_tracker.py). The near vehicles, the ones the safety filter
    acts on, are followed fastest. sigma_a = 5 m/s^2 is the order of the manoeuvres that matter: the leader's
    brake after its start transient (3.5 -> 1.2 m/s in 0.3 s, ~7 m/s^2) and the followers' filtered commands
    through the K = 10 1/s velocity loop. Measured under the filter (``lyapunov-3in+cbf``, scanner, F1,
    F2-five, F2-3, disturbance @realistic and random-6, seeds 0-9, ``alpha2_scanner`` = 10): 0 collisions at
    5 m/s^2; 1 at 2 m/s^2 (smoother tracks, 0.62 and 0.45 of the difference's noise at 1 and 3 m, but a
    longer lag behind the brake); 1 with the two-scan difference, held between scans (the code before the
    tracks). A constant-velocity Kalman filter proper would carry a 2x2
    covariance per axis and track; at a fixed range its gains converge to these within a few scans, so the
    steady gains (after the least-squares start of :func:`track_update`) give nearly its estimate at no
    per-step cost and with no state beyond the position, velocity and scan count.
    """
    lam = TRACK_ACCEL * T * T / max(sigma, TRACK_SIGMA_MIN)
    if lam >= TRACK_LAMBDA_MAX:
        return 1.0, 1.0
    r = (4.0 + lam - math.sqrt(8.0 * lam + lam * lam)) / 4.0
    return 1.0 - r * r, 2.0 * (1.0 - r) * (1.0 - r)


@inlined
def growing_gains(n, alpha_ss, beta_ss):
    """Alpha-beta gains for the n-th fused measurement (n >= 2; scalars or arrays): the growing-memory
    least-squares start alpha_n = 2 (2n - 1) / (n (n + 1)), beta_n = 6 / (n (n + 1)) (n = 2: alpha = beta = 1, the
    two-measurement difference), floored at the steady values. One copy for the scanner's tracks here and the
    leader estimator of :mod:`baselines.estimators`."""
    n = np.maximum(n * 1.0, 2.0)
    return np.maximum(2.0 * (2.0 * n - 1.0) / (n * (n + 1.0)), alpha_ss), np.maximum(6.0 / (n * (n + 1.0)), beta_ss)


@inlined
def track_update(px, py, vx, vy, n, zx, zy, T, sigma):
    """One scan into a vehicle's track (earth frame): the track (px, py) (m), (vx, vy) (m/s) after n >= 1 scans,
    the new measured position (zx, zy) (m) T (s) after the last, its noise sigma (m). Returns the new
    (px, py, vx, vy).

    Predict with constant velocity, correct by the innovation nu = z - (p + v T):

        p <- p + v T + alpha nu,   v <- v + (beta / T) nu,

    with the growing-memory gains of the (n + 1)-th scan (:func:`growing_gains`: n = 1 gives the two-scan
    difference), floored at the steady gains :func:`track_gains`.
    """
    a_ss, b_ss = track_gains(T, sigma)
    alpha, beta = growing_gains(n + 1.0, a_ss, b_ss)
    qx, qy = px + vx * T, py + vy * T
    nx, ny = zx - qx, zy - qy
    return qx + alpha * nx, qy + alpha * ny, vx + beta / T * nx, vy + beta / T * ny


@inlined
def scan_sigma(rng, sig_r0, sig_rf, sig_b):
    """Per-axis position noise (m) of a scan at measured range rng (m): the RMS of the along-range deviation
    sig_r0 + sig_rf rng and the across-range one rng sig_b (:class:`~auvform_env.sensing.ScannerParams`)."""
    sr = sig_r0 + sig_rf * rng
    sb = rng * sig_b
    return math.sqrt(0.5 * (sr * sr + sb * sb))


@jitable
def _perceive_envs(i0, i1, y, t, slots, a, finite, hcs, reset, envs, mode, sensed, ps, obs_v1, lo, hi, max_range,
                   half_fov, sig_r0, sig_rf, sig_b):  # fmt: skip
    """Layout 2 for the envs envs[i0:i1] after the world step (or a reset) and the sensors' step.

    mode: 0 ideal, 1 scanner, 2 acoustic, 3 scanner + acoustic. ``obs_v1`` is layout 1 of the same state and
    ``hcs`` the cos/sin of every heading (:func:`auvform_env.observe.observe_envs`, just before); layout 1 is
    copied under ideal sensing so that both layouts agree bit for bit. Envs whose state is not finite keep their
    previous observation.
    """
    scan_on = mode == 1 or mode == 3
    ac_on = mode == 2 or mode == 3
    n = slots.shape[1]
    K = (ps.obs.shape[2] - NB0) // NBW
    L = K + 1
    for i in range(i0, i1):
        b = envs[i]
        tb = t[b]
        if reset:
            for j in range(n):
                ps.pose_ok[b, j] = False
                ps.vel_ok[b, j] = False
                ps.sc_t[b, j] = -math.inf
                ps.best[b, j, K, 0] = 0.0  # no scan entries held
                for q in range(6):
                    ps.lead[b, j, q] = 0.0
                for m in range(L):
                    ps.sc_id[b, j, m] = -1
                    ps.pv_id[b, j, m] = -1
        if not finite[b]:
            continue
        exact_nb = K > 0 and not scan_on
        if exact_nb:  # every vehicle's position and earth-frame velocity once, not once per pair
            veh = ps.veh[b]
            for m in range(n + 1):
                p = 6 * m
                cm, sm = hcs[b, m, 0], hcs[b, m, 1]
                veh[0, m], veh[1, m] = y[b, p], y[b, p + 1]
                veh[2, m] = cm * y[b, p + 3] - sm * y[b, p + 4]
                veh[3, m] = sm * y[b, p + 3] + cm * y[b, p + 4]
        for j in range(n):
            o = 6 + 6 * j
            xj, yj, pj, uj, vj = y[b, o], y[b, o + 1], y[b, o + 2], y[b, o + 3], y[b, o + 4]
            cj, sj = hcs[b, j + 1, 0], hcs[b, j + 1, 1]
            vxj, vyj = cj * uj - sj * vj, sj * uj + cj * vj  # own earth-frame velocity
            ob = ps.obs[b, j]
            # ------------------------------------------------ the leader estimate and the formation block
            if mode == 0:
                for q in range(OBS_DIM_V1):
                    ob[q] = obs_v1[b, j, q]
                ob[15] = ob[16] = 0.0
                ob[17] = ob[18] = 1.0
            else:
                new_scan = scan_on and sensed.scan_t[b, j] == tb
                if new_scan and sensed.leader_valid[b, j]:
                    xr, yr = sensed.leader[b, j, 3], sensed.leader[b, j, 4]
                    ps.lead[b, j, 0] = xj + cj * xr - sj * yr
                    ps.lead[b, j, 1] = yj + sj * xr + cj * yr
                    ps.lead[b, j, 2] = jit_wrap_angle(pj + sensed.leader[b, j, 2])
                    ps.lead_cs[b, j, 0], ps.lead_cs[b, j, 1] = np.cos(ps.lead[b, j, 2]), np.sin(ps.lead[b, j, 2])
                    ps.pose_t[b, j] = tb
                    ps.pose_ok[b, j] = True
                if ac_on and sensed.have_msg[b, j]:
                    if not scan_on and (not ps.pose_ok[b, j] or ps.pose_t[b, j] != sensed.msg_sent_t[b, j]):
                        ps.lead[b, j, 0] = sensed.msg[b, j, 0]
                        ps.lead[b, j, 1] = sensed.msg[b, j, 1]
                        ps.lead[b, j, 2] = sensed.msg[b, j, 2]
                        ps.lead_cs[b, j, 0], ps.lead_cs[b, j, 1] = np.cos(ps.lead[b, j, 2]), np.sin(ps.lead[b, j, 2])
                        ps.pose_t[b, j] = sensed.msg_sent_t[b, j]
                        ps.pose_ok[b, j] = True
                    ps.lead[b, j, 3] = sensed.msg[b, j, 3]
                    ps.lead[b, j, 4] = sensed.msg[b, j, 4]
                    ps.lead[b, j, 5] = sensed.msg[b, j, 5]
                    ps.vel_t[b, j] = sensed.msg_sent_t[b, j]
                    ps.vel_ok[b, j] = True
                vel_ok = ps.vel_ok[b, j]
                rl = ps.lead[b, j, 5] if vel_ok else 0.0
                phi_d, dphi_d = slot(slots[b, j, 1], slots[b, j, 2], slots[b, j, 3], tb,
                                     ps.lead[b, j, 2] if ps.pose_ok[b, j] else 0.0, rl)  # fmt: skip
                cd, sd = np.cos(phi_d), np.sin(phi_d)
                if ps.pose_ok[b, j]:
                    xl, yl, pl = ps.lead[b, j, 0], ps.lead[b, j, 1], ps.lead[b, j, 2]
                    cphi, sphi = ps.lead_cs[b, j, 0], ps.lead_cs[b, j, 1]  # set with the estimate, not every step
                    ex, ey, ephi = formation_error_cs(xl, yl, xj, yj, pj, cd * cphi - sd * sphi, sd * cphi + cd * sphi,
                                                      cj, sj, pl, slots[b, j, 0], a)  # fmt: skip
                    ob[0], ob[1], ob[2] = ex, ey, ephi
                    ob[3], ob[4] = sphi * cj - cphi * sj, cphi * cj + sphi * sj
                    ob[15] = tb - ps.pose_t[b, j]
                    ob[17] = 1.0
                else:
                    ob[0] = ob[1] = ob[2] = ob[3] = 0.0
                    ob[4] = 1.0
                    ob[15] = 0.0
                    ob[17] = 0.0
                ob[5], ob[6], ob[7] = uj, vj, y[b, o + 5]
                if vel_ok:
                    ob[8], ob[9], ob[10] = ps.lead[b, j, 3], ps.lead[b, j, 4], rl
                    ob[16] = tb - ps.vel_t[b, j]
                    ob[18] = 1.0
                else:
                    ob[8] = ob[9] = ob[10] = 0.0
                    ob[16] = 0.0
                    ob[18] = 0.0
                ob[11], ob[12], ob[13], ob[14] = slots[b, j, 0], sd, cd, dphi_d
            # ------------------------------------------------ the neighbour block
            nb = 0  # slots filled
            if exact_nb:
                # exact: the K nearest of the leader (not under "acoustic") and the other followers within range
                # and field of view, by squared distance (the same order as the distance, without a square
                # root per pair); vehicle m = 0 is the leader, m = 1 + k follower k. Candidates out of reach get
                # d2 = inf, then K passes of a branch-free minimum pick them nearest first; a strict < keeps the
                # first of equal distances (ties by index, the leader first).
                veh = ps.veh[b]
                d2 = ps.d2[b]
                m0 = 0 if mode == 0 else 1
                r2 = max_range * max_range
                for m in range(n + 1):  # no branch: a loop the compiler vectorises
                    dx, dy = veh[0, m] - xj, veh[1, m] - yj
                    d = dx * dx + dy * dy
                    d2[m] = d if d <= r2 else np.inf
                d2[j + 1] = np.inf  # not itself
                if m0 == 1:
                    d2[0] = np.inf
                if half_fov < math.pi:
                    for m in range(m0, n + 1):
                        if d2[m] < np.inf:
                            dx, dy = veh[0, m] - xj, veh[1, m] - yj
                            if np.abs(np.arctan2(-sj * dx + cj * dy, cj * dx + sj * dy)) > half_fov:
                                d2[m] = np.inf
                for k in range(K):
                    bd, m = np.inf, -1
                    for mm in range(n + 1):
                        if d2[mm] < bd:
                            bd, m = d2[mm], mm
                    if m < 0:
                        break
                    d2[m] = np.inf
                    _write_neighbour(ob, k, veh[0, m] - xj, veh[1, m] - yj, veh[2, m] - vxj, veh[3, m] - vyj, cj, sj,
                                     m == 0, lo, hi)  # fmt: skip
                    ps.nb_id[b, j, k] = m
                    nb = k + 1
            elif K > 0:
                if sensed.scan_t[b, j] == tb:  # a new scan: its entries, each into its vehicle's track
                    for m in range(L):
                        ps.pv_id[b, j, m] = ps.sc_id[b, j, m]
                        ps.pv_p[b, j, m, 0], ps.pv_p[b, j, m, 1] = ps.sc_p[b, j, m, 0], ps.sc_p[b, j, m, 1]
                        ps.pv_v[b, j, m, 0], ps.pv_v[b, j, m, 1] = ps.sc_v[b, j, m, 0], ps.sc_v[b, j, m, 1]
                        ps.pv_n[b, j, m] = ps.sc_n[b, j, m]
                    dt_scan = tb - ps.sc_t[b, j]
                    for m in range(L):
                        if m == 0:
                            ok = sensed.leader_valid[b, j]
                            meas = sensed.leader[b, j]
                            vid = 0
                        else:
                            ok = sensed.nbr_valid[b, j, m - 1]
                            meas = sensed.nbr[b, j, m - 1]
                            vid = sensed.nbr_id[b, j, m - 1] + 1
                        if not ok:
                            ps.sc_id[b, j, m] = -1
                            continue
                        px, py = xj + cj * meas[3] - sj * meas[4], yj + sj * meas[3] + cj * meas[4]
                        ps.sc_id[b, j, m] = vid
                        ps.sc_r[b, j, m] = meas[0]
                        # a vehicle of the scan before continues its track; any other starts one here
                        vx = vy = 0.0
                        cnt = 0.0
                        for mm in range(L):
                            if ps.pv_id[b, j, mm] == vid and dt_scan > 0.0:
                                px, py, vx, vy = track_update(ps.pv_p[b, j, mm, 0], ps.pv_p[b, j, mm, 1],
                                                              ps.pv_v[b, j, mm, 0], ps.pv_v[b, j, mm, 1],
                                                              ps.pv_n[b, j, mm], px, py, dt_scan,
                                                              scan_sigma(meas[0], sig_r0, sig_rf, sig_b))  # fmt: skip
                                cnt = ps.pv_n[b, j, mm]
                        ps.sc_p[b, j, m, 0], ps.sc_p[b, j, m, 1] = px, py
                        ps.sc_v[b, j, m, 0], ps.sc_v[b, j, m, 1] = vx, vy
                        ps.sc_n[b, j, m] = cnt + 1.0
                        ps.sc_vok[b, j, m] = cnt > 0.0
                    ps.sc_t[b, j] = tb
                    # the K nearest entries by measured range (leader first on ties), once per scan: best[k, 1]
                    # holds entry k's index, best[K, 0] how many there are
                    count = 0
                    for k in range(K):
                        pick = -1
                        for m in range(L):
                            if ps.sc_id[b, j, m] < 0:
                                continue
                            taken = False
                            for kk in range(k):
                                if int(ps.best[b, j, kk, 1]) == m:
                                    taken = True
                            if not taken and (pick < 0 or ps.sc_r[b, j, m] < ps.sc_r[b, j, pick]):
                                pick = m
                        if pick < 0:
                            break
                        ps.best[b, j, k, 1] = pick
                        count += 1
                    ps.best[b, j, K, 0] = count
                age = tb - ps.sc_t[b, j]
                nb = int(ps.best[b, j, K, 0])
                for k in range(nb):  # the tracks, predicted to now, in the current frame
                    pick = int(ps.best[b, j, k, 1])
                    ps.nb_id[b, j, k] = ps.sc_id[b, j, pick]
                    vx = ps.sc_v[b, j, pick, 0]
                    vy = ps.sc_v[b, j, pick, 1]
                    known = ps.sc_vok[b, j, pick]  # (else vx = vy = 0: the position is held)
                    _write_neighbour(ob, k, ps.sc_p[b, j, pick, 0] + vx * age - xj,
                                     ps.sc_p[b, j, pick, 1] + vy * age - yj, vx - vxj if known else 0.0,
                                     vy - vyj if known else 0.0, cj, sj, ps.sc_id[b, j, pick] == 0, lo, hi)  # fmt: skip
            for k in range(nb, K):  # the empty slots: all zeros (within every bound)
                ps.nb_id[b, j, k] = -1
                for q in range(NB0 + NBW * k, NB0 + NBW * (k + 1)):
                    ob[q] = 0.0
            # under ideal sensing the formation block is layout 1's, clipped to the same bounds already
            if mode != 0:
                for q in range(NB0):
                    ob[q] = min(max(ob[q], lo[q]), hi[q])


def followers_only(obs, n_out: int) -> np.ndarray:
    """Layout-2 observations (M, 19 + 6 K) without the leader's neighbour entry: (M, 19 + 6 ``n_out``).

    The neighbour block keeps the valid entries of other followers in their order (nearest first), moves them
    up over the leader's entry and pads with zero slots (mask 0) to ``n_out``; entries 0-18 are unchanged. The
    leader is already in entries 0-18 (its pose and velocities in Eq. 24's error geometry); for a learner, its
    second appearance in the block, in other units and in any slot, is a confound (docs/results/ppo_recipe,
    session 8). An env with K = ``n_out`` + 1 slots always leaves ``n_out`` followers here when that many are in
    reach. Pure numpy, batched; the dtype is ``obs``'s.
    """
    obs = np.asarray(obs)
    if obs.ndim != 2 or obs.shape[1] < NB0 or (obs.shape[1] - NB0) % NBW:
        raise ValueError(f"followers_only takes layout-2 observations (M, 19 + 6 K), got shape {obs.shape}")
    if isinstance(n_out, bool) or not isinstance(n_out, (int, np.integer)) or not 0 <= n_out <= MAX_NEIGHBOURS:
        raise ValueError(f"n_out must be an int in [0, {MAX_NEIGHBOURS}], got {n_out!r}")
    m, k = obs.shape[0], (obs.shape[1] - NB0) // NBW
    block = obs[:, NB0:].reshape(m, k, NBW)
    keep = (block[..., NBW - 1] != 0) & (block[..., 4] == 0)  # valid, and not the leader
    order = np.argsort(~keep, axis=1, kind="stable")  # the kept entries first, in their order
    kept = np.take_along_axis(keep, order, axis=1)[..., None]
    block = np.where(kept, np.take_along_axis(block, order[..., None], axis=1), 0)
    out = np.zeros((m, NB0 + NBW * n_out), dtype=obs.dtype)
    out[:, :NB0] = obs[:, :NB0]
    n = min(k, n_out)
    out[:, NB0 : NB0 + NBW * n] = block[:, :n].reshape(m, NBW * n)
    return out


MODE_CODES = {"ideal": 0, "scanner": 1, "acoustic": 2, "scanner+acoustic": 3}


def _sense_perceive(y, t, slots, a, lo1, hi1, seen, sense_on, sP, sst, snz, sensed, perceive_on, mode, ps, lo, hi,
                    max_range, half_fov, reset, envs, n_chunks):  # fmt: skip
    """What the true state says (:func:`~auvform_env.observe.observe_envs`), then the sensors
    (:func:`~auvform_env.sensing.step_sensing`'s body) and layout 2 (:func:`_perceive_envs`), env by env in one
    parallel region: three regions per step cost three thread hand-overs, each a time slice on a loaded machine,
    and three passes over the state. The order within an env is the order of the three separate kernels, so the
    result is theirs bit for bit. Layout 1's table of the true state is written only under ideal sensing (mode 0),
    the one mode that reads it.

    The three bodies are compiled functions of their own, called once per chunk, because numba's parfor pass
    drops writes to arrays reached through a NamedTuple inside a ``prange`` body (numba issues #5872, #7135,
    #10338: ``ps.lead[b, j, 0] = x`` had no effect, so under sensing no leader estimate or scan was ever held in
    batches of >= 64 envs on several threads); a call is opaque to that pass.
    """
    n_envs = envs.shape[0]
    sig_r0, sig_rf, sig_b = sP.sig_r0, sP.sig_rf, sP.sig_b  # the scanner's noise: the tracks' gains
    for c in prange(n_chunks):
        i0, i1 = c * n_envs // n_chunks, (c + 1) * n_envs // n_chunks
        observe_envs(i0, i1, y, t, slots, a, lo1, hi1, seen, envs, mode == 0)
        if sense_on:
            run_sensors(envs, i0, i1, t, y, reset, sP, sst, snz, sensed)
        if perceive_on:
            _perceive_envs(i0, i1, y, t, slots, a, seen.finite, seen.heading_cs, reset, envs, mode, sensed, ps,
                           seen.obs, lo, hi, max_range, half_fov, sig_r0, sig_rf, sig_b)  # fmt: skip


_sense_perceive_serial = kernel(_sense_perceive)
_sense_perceive_parallel = parallel_kernel(renamed(_sense_perceive, "_sense_perceive_parallel"))


def sense_and_perceive(y, t, slots, a, seen, sensing, ps, perceive_on, reset, envs, lo, hi, max_range,
                       half_fov) -> None:  # fmt: skip
    """After a world step (or a reset of ``envs``): what the true state says
    (:func:`~auvform_env.observe.observe_envs`), the sensors' step of ``sensing`` (a
    :class:`~auvform_env.sensing.Sensing`; nothing in ideal mode) and, with ``perceive_on``, layout 2
    (:func:`_perceive_envs`), fused into one compiled call (:func:`_sense_perceive`); large batches on every
    numba thread (the same result)."""
    if sensing.active:
        sensing.refill()
    mode = MODE_CODES[sensing.spec.mode]
    threads = get_num_threads() if len(envs) >= PARALLEL_MIN_ENVS else 1
    fn = _sense_perceive_parallel if threads > 1 else _sense_perceive_serial
    fn(y, t, slots, a, OBS_LOW_V1, OBS_HIGH_V1, seen, sensing.active, sensing.rec, sensing.state, sensing.noise,
       sensing.out, bool(perceive_on), mode, ps, lo, hi, max_range, half_fov, bool(reset), envs, threads)  # fmt: skip


__all__ = ["LAYOUTS", "MAX_NEIGHBOURS", "LEADER_FIELDS", "NEIGHBOUR_FIELDS", "ObsLayout", "Perception",
           "perception_buffers", "sense_and_perceive", "MODE_CODES", "followers_only"]  # fmt: skip
