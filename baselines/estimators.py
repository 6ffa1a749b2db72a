"""The leader estimator of the observation-driven brains: what a follower makes of a *sensed* observation.

Under sensing (:mod:`auvform_env.sensing`, observation layout 2 of :mod:`auvform_env.perceive`) the entries
0-14 of a follower's observation are computed by the env from its *held* leader estimate: the pose of the
last scan or message, ``leader_pose_age`` = tau (entry 15) seconds old, and the leader's body velocities of
the last message (entries 8-10, valid when entry 18 is 1). Nothing in the env dead-reckons the leader; this
module does, for :class:`baselines.brains.LyapunovFollower`, from the observation alone (so an analytic and
a learned follower receive the same information).

Frames and names as in :mod:`auvform_env.formation`: follower i's reference point P_i, heading phi_i; the
leader's P, phi and body twist (u, v, r); psi = phi - phi_i; the slot (rho_d, phi_d), beta = phi_d + psi; the
P-C distance a. Vectors written p_L are the leader's reference point in follower i's *current* body frame.

1. The leader from the observation (Eq. 24 inverted). Eq. 24 (corrected, :func:`~auvform_env.formation.
   formation_error_cs`) is e = R(-phi_i) (P + rho_d (cos, sin)(phi_d + phi) - P_i - a (cos, sin) phi_i), so

       p_L = R(-phi_i) (P - P_i) = e + (a, 0) - rho_d (cos beta, sin beta)          (:func:`leader_from_error`)

   and conversely e = p_L + rho_d (cos beta, sin beta) - (a, 0), e_phi = psi          (:func:`error_from_leader`).

2. Dead reckoning (:func:`dead_reckon`). Assumption: the leader's body twist (u, v, r) stayed constant over
   the age tau. Then its body frame turned by r tau and its reference point moved along the arc

       d = (u A - v B, u B + v A),  A = sin(r tau) / r = tau sinc(r tau),  B = (1 - cos(r tau)) / r
                                                                        = tau sin(r tau / 2) sinc(r tau / 2)

   (in the leader's frame at the start of the interval; sinc x = sin x / x, so r -> 0 gives the straight line
   d = tau (u, v) without a branch), :func:`twist_arc`. In follower i's current frame:
   p_L(now) = p_L + R(psi) d, psi(now) = psi + r tau.

3. The slot. The env evaluates phi_d = phibar + omega_s t - kappa phi_held at the *current* t with the held
   leader heading phi_held, and phi_d_rate = omega_s - kappa r_obs with the observed r (0 while entry 18 is 0).
   With an estimated leader heading phi_hat and yaw rate r_hat the consistent slot is

       phi_d(now) = phi_d - kappa (phi_hat - phi_held),   phi_d_rate(now) = phi_d_rate - kappa (r_hat - r_obs)

   (:func:`slot_update`). For the message's twist (r_hat = r_obs) this is phi_d + (phi_d_rate - omega_s) tau:
   advancing phi_d by phi_d_rate tau is right for omega_s = 0 (every registered scenario) and would count
   omega_s tau twice otherwise. kappa (0 for slots fixed in the leader frame, 1 for Formation 3) is not
   observed; it is identified from the observation (:func:`identify_kappa`): when the held heading jumps by
   dh between two control steps (a new scan or message) while the follower's own heading changes by its
   dead-reckoned amount, the env's phi_d changes by omega_s dt - kappa dh exactly, and omega_s = phi_d_rate +
   kappa r_obs, so kappa = (phi_d_rate dt - dphi_d) / (dh - r_obs dt) (used when |dh - r_obs dt| > 0.02 rad;
   exact up to the float32 rounding of the observation, ~1e-5). It starts at 0.

4. The scanner-only case (entry 17 = 1, entry 18 = 0): the leader's velocities are estimated by a filter on
   the scanned poses (:class:`ScanFilter`). The follower dead-reckons its own pose in a private inertial frame
   from its own velocities (entries 5-7, exact: its INS/DVL) over control_dt each call (the average of the
   twists at the two ends of the interval, :func:`twist_arc`), turns each new scan (detected by the pose age
   dropping) into a leader pose z = (X, Y, Phi) in that frame at the scan time t - tau, and runs an
   alpha-beta filter with a constant-twist (constant-turn) prediction on the pose, the earth-frame velocity
   V = R(Phi) (u, v) and the yaw rate r:

       predict over T = t_scan - t_prev:  (X, Y) += [A, -B; B, A] V  (twist_arc of V: the arc of step 2),
                                          V <- R(r T) V,  Phi += r T,  r unchanged
       innovation  nu = z - prediction (heading wrapped)
       update      (X, Y) += alpha_p nu_xy,  V += (beta_p / T) nu_xy,  Phi += alpha_h nu_phi,
                   r += (beta_h / T) nu_phi;      read out (u, v) = R(-Phi) V

   The constant-turn prediction follows the leader's steady turns without the lag a constant-velocity
   alpha-beta filter has (A T^2 (1 - alpha) / beta for a centripetal acceleration A); keeping V in the earth
   frame keeps the 5 deg heading noise out of the velocity state. The gains start with the growing-memory
   least-squares values alpha_n = 2 (2n - 1) / (n (n + 1)), beta_n = 6 / (n (n + 1)) of the n-th fused scan
   (n = 2: alpha = beta = 1, the two-point start) and stay at the steady values :class:`FilterGains` once
   those are larger. A scan farther than the gate from the prediction restarts the filter (a lost and
   re-acquired leader, or an episode that restarted without :meth:`LeaderEstimator.reset`, as in the vector
   env's autoreset); so does a row whose pose is no longer valid. The filtered pose at the last scan is
   brought to the current time by step 2 with the filter's twist (or the message's, below).

The estimator's output for a row without any leader pose (entry 17 = 0) is flagged ``hold``: the brain then
commands zero velocity (it knows nothing of where the formation is; waiting costs least). Under
``"scanner+acoustic"`` the scanned poses go through the same filter (its position/heading smoothing is what
the law needs: the 5 deg heading noise would otherwise swing the slot by rho_d x 5 deg), and the twist used
for dead reckoning and for the law's feed-forward is the message's (constant-velocity assumption). Under
``"acoustic"`` the held message (exact at its send time) is dead-reckoned as it is, without a filter. With
observation layout 1 there are no ages or validity flags: :class:`baselines.brains.LyapunovFollower` then
uses the observation as it is and this module is not involved.

5. A stale message under ``"acoustic"`` alone (:meth:`LeaderEstimator._carry_on`). A lost broadcast leaves a
   follower with a message one period older than it should be; at the start of an episode that message shows the
   leader at rest at its start pose while it is already running its start transient, and the follower waits
   there until it passes the 20 m loss bound (5 of the 8 cells of the acoustic target table missed in session 17
   were this). Its neighbours are exact under this mode, and they did receive the message it lost. So once the
   held message is older than ``stale_after`` (the longest age a received broadcast reaches before the next one
   arrives: msg_period + packet time + latency, plus STALE_MARGIN_S for the propagation), and while any
   neighbour is in view, the leader dead-reckoned under the message's twist is corrected by the velocity its
   neighbours imply. A neighbour k at its slot moves with the formation: V_k = V_L + omega x (p_k - p_L), the
   slots turning about the leader at omega = omega_s + (1 - kappa) r = phi_d_rate + r. So

       V_nb = mean_k V_k - omega x (mean_k p_k - p_L),    V_k = v_k_rel + (u_i, v_i)

   (entries 19-22 + 6k: a neighbour's position, and its velocity minus the follower's, in the follower frame; the
   follower's own velocity is its body twist, current neglected; :func:`neighbour_velocity`). Where V_nb differs
   from the dead-reckoned leader's velocity V_dr = R(psi) (u, v) by more than STALE_GATE_MPS, the difference is
   integrated in the private frame, and the feed-forward twist is V_nb in the estimated leader frame (with the
   message's r):

       p_L(now) = p_L(dead-reckoned over tau) + R(-phi_i) D,   D' = R(phi_i) (V_nb - V_dr) where they differ,
       D = 0 at each new message

   The heading stays the message's, dead-reckoned. Where the two agree (steady flight, a steady turn: there the
   constant twist is exact, and the omega term keeps the outer and inner slots' speeds, omega rho_d apart, from
   biasing V_nb) nothing changes; at the start V_dr is 0 and V_nb the formation's run after the leader. A row
   without a neighbour in view, or with a current message, is estimated exactly as without this rule.

Calls: one per control step (the private clock and own pose advance by control_dt per call), rows in a
fixed order; the state is per row.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from auvform_env.dynamics import twist_arc, wrap_angle  # twist_arc: the one copy (the CBF filter's too)
from auvform_env.perceive import NB0, NBW, growing_gains  # growing_gains: the one copy; re-exported here

KAPPA_MIN_JUMP = 0.02  # rad: smallest held-heading jump used to identify kappa (float32 rounding -> ~1e-5 error)
STALE_MARGIN_S = 0.5  # s: beyond the longest age of a received broadcast before a stale one is corrected (5.)
STALE_GATE_MPS = 0.25  # m/s: the neighbours correct a stale message where they contradict it by more (5.)


# ---------------------------------------------------------------------------------------------- pure functions
def dead_reckon(px, py, psi, u, v, r, tau):
    """The leader's pose (p_L, psi) in the follower's current frame, aged tau, advanced by its constant body
    twist (u, v, r) over tau: p_L + R(psi) twist_arc(u, v, r, tau), psi + r tau (psi not wrapped)."""
    dx, dy, dth = twist_arc(u, v, r, tau)
    c, s = np.cos(psi), np.sin(psi)
    return px + c * dx - s * dy, py + s * dx + c * dy, psi + dth


def leader_from_error(ex, ey, beta, rho_d, a):
    """p_L = e + (a, 0) - rho_d (cos beta, sin beta): the leader's reference point in the follower frame from
    the Eq. 24 error e (corrected), the slot bearing beta = phi_d + psi and the P-C distance a."""
    return ex + a - rho_d * np.cos(beta), ey - rho_d * np.sin(beta)


def error_from_leader(px, py, psi, phi_d, rho_d, a):
    """Eq. 24 (corrected) from the leader's pose (p_L, psi) in the follower frame: e = p_L + rho_d (cos beta,
    sin beta) - (a, 0) with beta = phi_d + psi, e_phi = psi (wrapped; the leader heading is phi_i^d, Eq. 19)."""
    beta = phi_d + psi
    return px + rho_d * np.cos(beta) - a, py + rho_d * np.sin(beta), wrap_angle(psi)


def neighbour_velocity(obs, lx=0.0, ly=0.0, omega=0.0):
    """The leader's velocity (vx, vy) implied by the neighbours in view, in the follower frame, and their count
    (M,) (module docstring, 5). Each neighbour's earth-frame velocity is its velocity relative to the follower
    (layout 2's entries 21-22 + 6k, mask 24 + 6k) plus the follower's own body twist (entries 5-6); a neighbour
    holding a slot that turns at ``omega`` (rad/s) about the leader's reference point p_L = (lx, ly) moves at
    V_L + omega x (p_k - p_L), so V_L = mean_k V_k - omega x (mean_k p_k - p_L) (with omega = 0: the neighbours'
    mean velocity). (0, 0) where the count is 0."""
    M = obs.shape[0]
    K = (obs.shape[1] - NB0) // NBW
    nb = obs[:, NB0 : NB0 + NBW * K].reshape(M, K, NBW)
    seen = nb[:, :, NBW - 1] > 0.5
    n = seen.sum(axis=1)
    w = seen / np.maximum(n, 1)[:, None]
    mean = lambda q: (w * nb[:, :, q]).sum(axis=1)  # noqa: E731
    dx, dy = mean(0) - lx, mean(1) - ly
    vx = np.where(n > 0, mean(2) + obs[:, 5] + omega * dy, 0.0)
    vy = np.where(n > 0, mean(3) + obs[:, 6] - omega * dx, 0.0)
    return vx, vy, n


def slot_update(phi_d, phi_d_rate, kappa, dphi, r_hat, r_obs):
    """phi_d and its rate for a leader heading moved by dphi from the held one and an estimated yaw rate r_hat
    (the env's used r_obs): phi_d - kappa dphi, phi_d_rate - kappa (r_hat - r_obs) (module docstring, 3)."""
    return phi_d - kappa * dphi, phi_d_rate - kappa * (r_hat - r_obs)


def identify_kappa(dphi_d, dh, phi_d_rate, r_obs, dt, kappa):
    """kappa = (phi_d_rate dt - dphi_d) / (dh - r_obs dt) where |dh - r_obs dt| > KAPPA_MIN_JUMP, else the
    given kappa (module docstring, 3). dphi_d, dh: the wrapped changes of phi_d and of the held leader heading
    over one control step dt."""
    den = dh - r_obs * dt
    ok = np.abs(den) > KAPPA_MIN_JUMP
    return np.where(ok, (phi_d_rate * dt - dphi_d) / np.where(ok, den, 1.0), kappa)


def alpha_beta_noise_ratios(alpha, beta):
    """Steady-state noise reduction of an alpha-beta filter on white measurement noise of deviation sigma and a
    still (or constant-velocity) target: (std of the updated position / sigma, std of the velocity * T / sigma),

        var_x / sigma^2 = (2 alpha^2 + 2 beta - 3 alpha beta) / (alpha (4 - 2 alpha - beta)),
        var_v T^2 / sigma^2 = 2 beta^2 / (alpha (4 - 2 alpha - beta))

    (Kalata 1984, "The tracking index", IEEE T-AES 20(2); checked by simulation in tests/test_estimators.py).
    """
    den = alpha * (4.0 - 2.0 * alpha - beta)
    return np.sqrt((2.0 * alpha**2 + 2.0 * beta - 3.0 * alpha * beta) / den), np.sqrt(2.0 * beta**2 / den)


def benedict_bordner(alpha):
    """beta = alpha^2 / (2 - alpha): the Benedict-Bordner pairing (minimises noise plus manoeuvre lag)."""
    return alpha * alpha / (2.0 - alpha)


# ---------------------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class FilterGains:
    """Steady gains of :class:`ScanFilter` and its gate.

    What limits the estimate is the heading: the scanner's relative heading (sigma 5 deg) swings the slot
    about the leader by rho_d x the heading error (0.26 m at 3 m for 5 deg), more than the position noise
    (0.05 m + 1 % of range along, 1 deg across: sigma ~0.08 m at the 3-4 m of these formations). The heading
    filter is therefore the one tuned against lag: its steady error is noise plus the lag behind the leader's
    yaw acceleration (~0.1-0.3 rad/s^2 on these paths; a lag of A T^2 (1 - alpha) / beta for an alpha-beta
    filter, 0.44 rad at the Benedict-Bordner pair (0.2, 0.022) on F4, which is why those were dropped).
    Chosen by replaying recorded sensed observations through the estimator (grid alpha_h 0.2-1, beta_h
    0.04-0.3, alpha_p 0.2-0.7, beta_p 0.05-0.4; F1 and F4, realistic limits, "scanner", seeds 0-1): alpha_h =
    0.35, beta_h = 0.1 (error of the estimated e: 0.12 m on F1, 0.21 m on F4, against 0.24 and 0.33 m for the
    raw scans; flat within 0.01 m for alpha_h 0.25-0.5, beta_h 0.08-0.18); alpha_p = 0.4, beta_p = 0.1
    (position hardly matters next to the heading: 0.119-0.128 m over the grid). In closed loop (three-input
    law, 60 s, RMS of the true |e_xy| over the last 20 s, seeds 0-2): 0.16 m on F1 and 0.30 m on F4, against
    0.40 and 0.52 m acting on the raw scans.

    Noise reduction on a steadily moving leader (:func:`alpha_beta_noise_ratios`; the lag comes on top):
    position std 0.57 sigma (~0.045 m), speed std 0.127 sigma / T (~0.05 m/s at T = 0.2 s, against sqrt 2 sigma
    / T ~0.57 m/s for the difference of two scans); heading std 0.55 x 5 deg = 2.8 deg, yaw-rate std
    0.134 x 5 deg / T = 0.058 rad/s (the difference of two scans: 0.62 rad/s).

    gate_m, gate_rad: a scan farther than this from the prediction restarts the filter (sigma is < 0.4 m
    even at the scanner's 30 m range; a 2 m or 1 rad jump is a lost leader or a restarted episode).
    """

    alpha_p: float = 0.4
    beta_p: float = 0.1
    alpha_h: float = 0.35
    beta_h: float = 0.1
    gate_m: float = 2.0
    gate_rad: float = 1.0

    def __post_init__(self):
        for name in ("alpha_p", "alpha_h"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v <= 1.0:
                raise ValueError(f"FilterGains.{name} must be a number in (0, 1], got {v!r}")
        for name in ("beta_p", "beta_h"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v < 2.0:
                raise ValueError(f"FilterGains.{name} must be a number in (0, 2), got {v!r}")
        for name in ("gate_m", "gate_rad"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0.0:
                raise ValueError(f"FilterGains.{name} must be a number > 0, got {v!r}")


class Estimate(NamedTuple):
    """What the law needs, per row (M,): layout 1's quantities from the estimated leader, and ``hold``."""

    ex: np.ndarray
    ey: np.ndarray
    ephi: np.ndarray  # = psi, wrapped
    psi: np.ndarray
    phi_d: np.ndarray
    u: np.ndarray  # the leader's body twist used for the feed-forward (m/s, m/s, rad/s)
    v: np.ndarray
    r: np.ndarray
    phi_d_rate: np.ndarray
    rho_d: np.ndarray
    hold: np.ndarray  # bool: no leader pose yet (entry 17 = 0): command zero velocity


def estimated_observation(obs, est: Estimate) -> np.ndarray:
    """(M, 15) float32: layout 1's observation (:data:`auvform_env.observe.OBS_NAMES`) of the estimated leader.

    Entries 0-4 and 8-14 come from ``est`` (e, sin/cos psi, the leader twist, rho_d, sin/cos phi_d, phi_d_rate),
    the follower's own twist 5-7 from ``obs`` (its navigation is exact), clipped to layout 1's bounds: what the
    env would have observed under ideal sensing were the estimate the truth. A policy trained under ideal sensing
    reads this under another sensing (:class:`agents.policy.NumpyPolicy`), the estimate its Lyapunov law acts on.
    """
    from auvform_env.observe import OBS_HIGH, OBS_LOW

    obs = np.asarray(obs, dtype=float)
    cols = (est.ex, est.ey, est.ephi, np.sin(est.psi), np.cos(est.psi), obs[:, 5], obs[:, 6], obs[:, 7], est.u,
            est.v, est.r, est.rho_d, np.sin(est.phi_d), np.cos(est.phi_d), est.phi_d_rate)  # fmt: skip
    return np.clip(np.stack(cols, axis=-1), OBS_LOW, OBS_HIGH).astype(np.float32)


# ---------------------------------------------------------------------------------------------- the filter
class ScanFilter:
    """Alpha-beta filter with constant-twist prediction on scanned leader poses in a private frame (module
    docstring, 4), for M rows. State at the time ``t`` of the last fused scan: pose (X, Y, Phi), earth-frame
    velocity (VX, VY) and yaw rate r; ``n`` scans fused since the last (re)start (0: empty).

    The velocity is kept in the earth frame (it turns at r: a constant body twist) so that heading noise, which
    is 5 deg against the bearing's 1 deg, does not leak into it; the body (u, v) are read out with the filtered
    heading (:meth:`body_twist`).
    """

    def __init__(self, M: int, gains: FilterGains | None = None):
        self.gains = gains or FilterGains()
        self.n = np.zeros(M, dtype=np.int64)
        self.t = np.zeros(M)
        self.pose = np.zeros((M, 3))
        self.vel = np.zeros((M, 2))
        self.r = np.zeros(M)

    def predict(self, t, rows=slice(None)):
        """Pose (k, 3) and earth velocity (k, 2) of ``rows`` predicted to times t (k,) (the state is unchanged):
        X += [A, -B; B, A] V (twist_arc of the earth velocity), V turned by r T, Phi += r T."""
        T = t - self.t[rows]
        vx, vy = self.vel[rows].T
        dx, dy, dth = twist_arc(vx, vy, self.r[rows], T)
        c, s = np.cos(dth), np.sin(dth)
        X, Y, P = self.pose[rows].T
        return np.stack([X + dx, Y + dy, P + dth], axis=-1), np.stack([c * vx - s * vy, s * vx + c * vy], axis=-1)

    def body_twist(self):
        """(M, 3): the body twist (u, v, r) = (R(-Phi) V, r) at the last fused scan."""
        c, s = np.cos(self.pose[:, 2]), np.sin(self.pose[:, 2])
        vx, vy = self.vel.T
        return np.stack([c * vx + s * vy, -s * vx + c * vy, self.r], axis=-1)

    def update(self, rows, z, t):
        """Fuse measurements z (k, 3) = (X, Y, Phi) taken at times t (k,) into ``rows`` (k,) (int indices).
        Returns the bool mask (k,) of rows (re)started: empty, or the scan outside the gate."""
        g = self.gains
        n = self.n[rows]
        T = t - self.t[rows]
        pose, vel = self.predict(t, rows)
        nu = z - pose
        nu[:, 2] = wrap_angle(nu[:, 2])
        gate = (np.hypot(nu[:, 0], nu[:, 1]) > g.gate_m) | (np.abs(nu[:, 2]) > g.gate_rad)
        start = (n == 0) | gate | ~(T > 0.0)
        ap, bp = growing_gains(n + 1, g.alpha_p, g.beta_p)
        ah, bh = growing_gains(n + 1, g.alpha_h, g.beta_h)
        Ts = np.where(start, 1.0, T)
        pose = pose + np.stack([ap * nu[:, 0], ap * nu[:, 1], ah * nu[:, 2]], axis=-1)
        pose[:, 2] = wrap_angle(pose[:, 2])
        vel = vel + (bp / Ts)[:, None] * nu[:, :2]
        self.pose[rows] = np.where(start[:, None], z, pose)
        self.vel[rows] = np.where(start[:, None], 0.0, vel)
        self.r[rows] = np.where(start, 0.0, self.r[rows] + bh * nu[:, 2] / Ts)
        self.n[rows] = np.where(start, 1, n + 1)
        self.t[rows] = t
        return start


# ---------------------------------------------------------------------------------------------- the estimator
class LeaderEstimator:
    """Per-row estimator state over calls (one call per control step): the private clock and own pose, the
    previous observation's held heading, phi_d and pose age, kappa, and the :class:`ScanFilter`.

    ``scanner``: the pose comes from scans (modes "scanner", "scanner+acoustic"): filter it. ``a``: the P-C
    distance (Gains.a). ``message_twist``: when a message's velocities are valid, dead-reckon and feed forward
    with them (default); False keeps the filter's twist under "scanner+acoustic" (measured with the three-input
    law, realistic limits, seeds 0-2: steady RMS 0.16 against 0.15 m on F1, 0.30 against 0.33 m on F4: the
    1-3 s old message loses to 5 Hz scans on F4's sharper turns, wins on F1). ``stale_after`` (s, without the
    scanner only): the age beyond which a held message is corrected by the neighbours' velocity (module
    docstring, 5); None never does. Rows are re-initialised by :meth:`reset` and when M changes.
    """

    def __init__(self, control_dt: float, a: float, scanner: bool, gains: FilterGains | None = None,
                 message_twist: bool = True, stale_after: float | None = None):  # fmt: skip
        if stale_after is not None and not (isinstance(stale_after, (int, float)) and stale_after > 0):
            raise ValueError(f"stale_after must be None or a number of seconds > 0, got {stale_after!r}")
        self.stale_after = None if stale_after is None else float(stale_after)
        self.message_twist = bool(message_twist)
        self.dt = float(control_dt)
        self.a = float(a)
        self.scanner = bool(scanner)
        self.gains = gains or FilterGains()
        self.M = None

    def reset(self):
        self.M = None

    def _init(self, M):
        self.M = M
        self.t = 0.0  # private clock (s)
        self.own = np.zeros((M, 3))  # own pose in the private frame (x, y, phi)
        self.own_twist = None  # own twist at the previous call
        self.prev_age = np.full(M, np.inf)
        self.prev_ok = np.zeros(M, dtype=bool)
        self.prev_h = np.zeros(M)  # held leader heading in the private frame
        self.prev_phi_d = np.zeros(M)
        self.kappa = np.zeros(M)
        self.filter = ScanFilter(M, self.gains) if self.scanner else None
        self.carry = np.zeros((M, 2))  # D of module docstring 5: the neighbours' correction (private frame)
        self.carry_sent = np.full(M, np.nan)  # send time (private clock) of the message D belongs to

    def __call__(self, obs) -> Estimate:
        """Estimate for observations (M, >= 19) of layout 2 (float64)."""
        M = obs.shape[0]
        if self.M != M:
            self._init(M)
        dt, a = self.dt, self.a
        # ---- own pose in the private frame: the average twist of the interval, exact arc
        twist = obs[:, 5:8]
        if self.own_twist is not None:
            self.t += dt
            dx, dy, dth = twist_arc(*(0.5 * (self.own_twist + twist)).T, dt)
            c, s = np.cos(self.own[:, 2]), np.sin(self.own[:, 2])
            self.own[:, 0] += c * dx - s * dy
            self.own[:, 1] += s * dx + c * dy
            self.own[:, 2] = wrap_angle(self.own[:, 2] + dth)
        self.own_twist = twist.copy()
        xi, yi, phii = self.own.T
        ci, si = np.cos(phii), np.sin(phii)
        # ---- the held leader pose of the observation (follower frame) and the private-frame measurement
        ok = obs[:, 17] > 0.5
        vel_ok = obs[:, 18] > 0.5
        tau = obs[:, 15].copy()
        psi = np.arctan2(obs[:, 3], obs[:, 4])
        phi_d = np.arctan2(obs[:, 12], obs[:, 13])
        rho_d, rate = obs[:, 11], obs[:, 14]
        r_obs = obs[:, 10]
        px, py = leader_from_error(obs[:, 0], obs[:, 1], phi_d + psi, rho_d, a)
        h = wrap_angle(phii + psi)
        new = ok & ((tau < self.prev_age + 0.5 * dt) | ~self.prev_ok)
        restarted = np.zeros(M, dtype=bool)
        if self.scanner:
            rows = np.flatnonzero(new)
            z = np.stack([xi + ci * px - si * py, yi + si * px + ci * py, h], axis=-1)[rows]
            restarted[rows] = self.filter.update(rows, z, self.t - tau[rows])
            self.filter.n[~ok] = 0
        # ---- kappa, from the exact relation of the env's phi_d to the held heading (not across restarts)
        idf = new & self.prev_ok & ~restarted
        k_new = identify_kappa(wrap_angle(phi_d - self.prev_phi_d), wrap_angle(h - self.prev_h), rate, r_obs, dt,
                               self.kappa)  # fmt: skip
        self.kappa = np.where(idf, k_new, self.kappa)
        self.prev_age, self.prev_ok, self.prev_h, self.prev_phi_d = np.where(ok, tau, np.inf), ok, h, phi_d
        # ---- the pose to dead-reckon: the filter's (scanner) or the observation's, and the twist
        if self.scanner:
            fx, fy, fphi = self.filter.pose.T
            dX, dY = fx - xi, fy - yi
            use = ok & (self.filter.n > 0)
            px = np.where(use, ci * dX + si * dY, px)
            py = np.where(use, -si * dX + ci * dY, py)
            psi_p = np.where(use, wrap_angle(fphi - phii), psi)
            tau = np.where(use, self.t - self.filter.t, tau)
            tw = self.filter.body_twist()
            msg = vel_ok & self.message_twist
            u, v, r = (np.where(msg, obs[:, 8 + q], tw[:, q]) for q in range(3))
        else:
            psi_p = psi
            u, v, r = obs[:, 8], obs[:, 9], r_obs
        px, py, psi_n = dead_reckon(px, py, psi_p, u, v, r, tau)
        if self.stale_after is not None and not self.scanner:
            px, py, u, v = self._carry_on(obs, ok, tau, u, v, r, psi_n, px, py)
        phi_d, rate = slot_update(phi_d, rate, self.kappa, wrap_angle(psi_n - psi), r, r_obs)
        ex, ey, ephi = error_from_leader(px, py, psi_n, phi_d, rho_d, a)
        psi_n = wrap_angle(psi_n)
        return Estimate(ex, ey, ephi, psi_n, phi_d, u, v, r, rate, rho_d, ~ok)

    def _carry_on(self, obs, ok, tau, u, v, r, psi_n, px, py):
        """Module docstring, 5: (px, py, u, v) of rows holding a message older than ``stale_after``, the held
        leader dead-reckoned to the present (position (px, py), heading psi_n, the message's twist (u, v, r)),
        corrected by D, the integral of the neighbours' velocity V_nb less the dead-reckoned one over the steps
        where they differ by more than STALE_GATE_MPS; at those steps (u, v) is V_nb in the leader frame. Every
        other row keeps (px, py, u, v) as they are."""
        T, dt = self.stale_after, self.dt
        sent = self.t - tau
        self.carry[~(np.abs(sent - self.carry_sent) < 0.5 * dt)] = 0.0  # a new message (or the first)
        self.carry_sent = sent
        stale = ok & (tau > T)
        if not stale.any():
            return px, py, u, v
        ci, si = np.cos(self.own[:, 2]), np.sin(self.own[:, 2])
        c, s = np.cos(psi_n), np.sin(psi_n)
        here = lambda: (px + ci * self.carry[:, 0] + si * self.carry[:, 1],  # noqa: E731
                        py - si * self.carry[:, 0] + ci * self.carry[:, 1])  # fmt: skip
        # the slots turn at omega_s + (1 - kappa) r = phi_d_rate + r about the leader (the env's phi_d_rate, with
        # the message's r: slot_update leaves it as it is under "acoustic")
        vx, vy, n = neighbour_velocity(obs, *here(), r + obs[:, 14])
        dvx, dvy = vx - (c * u - s * v), vy - (s * u + c * v)  # V_nb less the dead-reckoned velocity
        use = stale & (n > 0) & (np.hypot(dvx, dvy) > STALE_GATE_MPS)
        # over the last period, or the part of it past the stale age
        w = np.where(use, np.minimum(dt, tau - T), 0.0)[:, None]
        self.carry += w * np.stack([ci * dvx - si * dvy, si * dvx + ci * dvy], axis=-1)
        lx, ly = here()
        return (np.where(stale, lx, px), np.where(stale, ly, py), np.where(use, c * vx + s * vy, u),
                np.where(use, -s * vx + c * vy, v))  # fmt: skip


__all__ = ["twist_arc", "dead_reckon", "leader_from_error", "error_from_leader", "slot_update", "identify_kappa",
           "growing_gains", "neighbour_velocity", "alpha_beta_noise_ratios", "benedict_bordner", "FilterGains",
           "Estimate", "ScanFilter", "LeaderEstimator", "estimated_observation"]  # fmt: skip
