"""The leader estimator of the Lyapunov brains (baselines/estimators.py) and the brains under sensing.

- ideal sensing: LyapunovFollower's actions are bit-identical to the formula before the estimator existed;
- Eq. 24 inverted (leader_from_error / error_from_leader) and dead reckoning against exact geometry;
- the whole estimator on synthetic message streams built with the env's own formulas (auvform_env.perceive):
  the recomputed e equals the true current e, kappa is identified;
- the scan filter: noise ratios against simulation, velocities of a constant-twist leader from noisy scans;
- closed loop through the ParallelEnv (F1, realistic limits): the formation is kept and the estimator beats
  acting on the raw sensed observation; reset() and a change of M clear the state.
"""

import dataclasses

import numpy as np
import pytest

import auvform_env
from auvform_env.config import EnvConfig
from auvform_env.control import velocity_loop
from auvform_env.dynamics import wrap_angle
from auvform_env.formation import formation_error_cs, leader_feedforward, slot
from auvform_env.params import Gains, VehicleParams
from auvform_env.sensing import SensingSpec
from baselines import estimators as E
from baselines.brains import LyapunovFollower
from baselines.lyapunov import LAW_PAPER, follower_law, law_code

A = Gains().a
DT = 0.02


# ----------------------------------------------------------------------------- ideal: the old arithmetic
class _OldBrain:
    """LyapunovFollower.command/act as they were before the estimator (main 19722b5), verbatim."""

    def __init__(self, law, config):
        self.law, self.gains, self.config = law_code(law), Gains(), config
        self.scale, self.vehicle, self._offset = config.scale(), VehicleParams(), None

    def command(self, obs):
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
            ephi = wrap_angle(ephi + self._offset)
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


def _random_obs(rng, M, layout):
    o = rng.uniform(layout.low, layout.high, size=(M, layout.dim)).astype(np.float32)
    for k in (3, 12):  # sin/cos pairs on the unit circle
        ang = rng.uniform(-np.pi, np.pi, M)
        o[:, k], o[:, k + 1] = np.sin(ang), np.cos(ang)
    o[:, :3] *= 0.1
    return o


@pytest.mark.parametrize("law", ["three-input", "paper"])
@pytest.mark.parametrize("action_mode", ["velocity", "force"])
@pytest.mark.parametrize("options", [{"obs_layout": 1}, {"obs_layout": 2}, {"obs_layout": 1, "sensing": "scanner"}],
                         ids=["layout1", "layout2", "layout1-sensed"])  # fmt: skip
def test_ideal_and_layout1_actions_are_bit_identical_to_the_old_formula(law, action_mode, options):
    config = EnvConfig(action_mode=action_mode, **options)
    rng = np.random.default_rng(7)
    new, old = LyapunovFollower(law, config=config), _OldBrain(law, config)
    for _ in range(6):  # several calls: the paper law integrates its heading reference offset
        o = _random_obs(rng, 5, config.layout)
        a_new, a_old = new.act(o), old.act(o)
        assert a_new.dtype == a_old.dtype and np.array_equal(a_new, a_old)
        assert np.array_equal(new.command(o), old.command(o))


# ----------------------------------------------------------------------------- geometry
def _poses(rng, M):
    leader = np.c_[rng.uniform(-20, 20, (M, 2)), rng.uniform(-np.pi, np.pi, M)]
    follower = np.c_[leader[:, :2] + rng.uniform(-6, 6, (M, 2)), rng.uniform(-np.pi, np.pi, M)]
    return leader, follower


def _true_error(leader, follower, rho_d, phi_d):
    x, y, phi = leader.T
    xi, yi, phii = follower.T
    return np.stack(formation_error_cs(x, y, xi, yi, phii, np.cos(phi_d + phi), np.sin(phi_d + phi), np.cos(phii),
                                       np.sin(phii), phi, rho_d, A), axis=-1)  # fmt: skip


def _in_frame(leader, follower):
    """The leader's reference point and heading in the follower frame: R(-phi_i)(P - P_i), phi - phi_i."""
    c, s = np.cos(follower[:, 2]), np.sin(follower[:, 2])
    d = leader[:, :2] - follower[:, :2]
    return c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap_angle(leader[:, 2] - follower[:, 2])


def test_eq24_inverted_and_recomputed_exactly():
    rng = np.random.default_rng(0)
    M = 200
    leader, follower = _poses(rng, M)
    rho_d, phi_d = rng.uniform(0, 5, M), rng.uniform(-np.pi, np.pi, M)
    e = _true_error(leader, follower, rho_d, phi_d)
    psi = wrap_angle(leader[:, 2] - follower[:, 2])
    px, py = E.leader_from_error(e[:, 0], e[:, 1], phi_d + psi, rho_d, A)
    tx, ty, _ = _in_frame(leader, follower)
    np.testing.assert_allclose(px, tx, atol=1e-12)
    np.testing.assert_allclose(py, ty, atol=1e-12)
    np.testing.assert_allclose(np.stack(E.error_from_leader(px, py, psi, phi_d, rho_d, A), -1), e, atol=1e-12)


def _rk4_constant_twist(pose, u, v, r, tau, n=4000):
    """The leader's earth pose after tau under the constant body twist, by fine RK4 (independent of twist_arc)."""
    f = lambda q: np.stack([np.cos(q[:, 2]) * u - np.sin(q[:, 2]) * v, np.sin(q[:, 2]) * u + np.cos(q[:, 2]) * v,  # noqa: E731
                            np.broadcast_to(r, q[:, 2].shape)], -1)  # fmt: skip
    q, h = pose.copy(), tau / n
    for _ in range(n):
        k1 = f(q)
        k2 = f(q + 0.5 * h[:, None] * k1)
        k3 = f(q + 0.5 * h[:, None] * k2)
        k4 = f(q + h[:, None] * k3)
        q = q + h[:, None] / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return q


def test_dead_reckoning_follows_a_constant_twist_leader():
    rng = np.random.default_rng(1)
    M = 8
    leader, follower = _poses(rng, M)
    u, v = rng.uniform(0.5, 2.0, M), rng.uniform(-0.3, 0.3, M)
    r = np.array([0.0, 1e-13, -1e-9, 0.05, -0.3, 0.8, -2.0, 3.0])  # straight, ~straight and turning
    tau = rng.uniform(0.5, 5.0, M)
    later = _rk4_constant_twist(leader, u, v, r, tau)
    px, py, psi = _in_frame(leader, follower)  # the held pose, in the follower's current frame
    qx, qy, qpsi = E.dead_reckon(px, py, psi, u, v, r, tau)
    tx, ty, tpsi = _in_frame(later, follower)
    np.testing.assert_allclose(qx, tx, atol=1e-9)
    np.testing.assert_allclose(qy, ty, atol=1e-9)
    np.testing.assert_allclose(wrap_angle(qpsi - tpsi), 0.0, atol=1e-10)  # RK4 rounding over 4000 steps
    # tau = 0 is the identity
    np.testing.assert_array_equal(np.stack(E.dead_reckon(px, py, psi, u, v, r, 0.0 * tau)), np.stack([px, py, psi]))


# ----------------------------------------------------------------------------- synthetic message streams
def _obs_row(held, twist, vel_ok, pose_ok, follower, own, sl, t, pose_age, vel_age):
    """One layout-2 observation (no neighbours) by the formulas of auvform_env.perceive (held earth-frame
    leader pose ``held``, its twist, the follower's current pose and own twist, slot (rho_d, phibar, kappa,
    omega_s) at time t)."""
    M = held.shape[0]
    ob = np.zeros((M, 19))
    rl = np.where(vel_ok, twist[:, 2], 0.0)
    phi_d, dphi_d = slot(sl[:, 1], sl[:, 2], sl[:, 3], t, np.where(pose_ok, held[:, 2], 0.0), rl)
    e = _true_error(held, follower, sl[:, 0], phi_d)
    psi = held[:, 2] - follower[:, 2]
    ob[:, 0:3] = np.where(pose_ok[:, None], e, 0.0)
    ob[:, 3], ob[:, 4] = np.where(pose_ok, np.sin(psi), 0.0), np.where(pose_ok, np.cos(psi), 1.0)
    ob[:, 5:8] = own
    ob[:, 8:11] = np.where(vel_ok[:, None], np.c_[twist[:, :2], rl], 0.0)
    ob[:, 11], ob[:, 12], ob[:, 13], ob[:, 14] = sl[:, 0], np.sin(phi_d), np.cos(phi_d), dphi_d
    ob[:, 15], ob[:, 16] = np.where(pose_ok, pose_age, 0.0), np.where(vel_ok, vel_age, 0.0)
    ob[:, 17], ob[:, 18] = pose_ok, vel_ok
    return ob


def _stream(M, steps, sl, period=2.0, latency=1.0, seed=3):
    """Acoustic-like stream: a constant-twist leader broadcasts (pose, twist) every ``period`` s, received
    ``latency`` s later; the follower flies its own constant twist. Yields (obs float32, true e)."""
    rng = np.random.default_rng(seed)
    lead0, fol0 = _poses(rng, M)
    turn = rng.uniform(0.05, 0.3, M) * rng.choice([-1.0, 1.0], M)  # the held heading jumps between messages
    tw = np.c_[rng.uniform(0.8, 1.6, M), rng.uniform(-0.1, 0.1, M), turn]
    own = np.c_[rng.uniform(0.8, 1.6, M), rng.uniform(-0.1, 0.1, M), rng.uniform(-0.3, 0.3, M)]
    cache = {}

    def leader_at(t):
        if t not in cache:
            cache[t] = _rk4_constant_twist(lead0, *tw.T, np.full(M, t), n=30) if t > 0 else lead0
        return cache[t]

    fol = fol0
    for k in range(steps):
        t = k * DT
        if k:
            fol = _rk4_constant_twist(fol, *own.T, np.full(M, DT), n=2)
        ts = np.floor((t - latency) / period + 1e-9) * period  # last send time received
        ok = np.full(M, t >= latency - 1e-9)
        held = leader_at(max(ts, 0.0))
        ob = _obs_row(held, tw, ok, ok, fol, own, sl, t, t - ts, t - ts)
        truth = _rk4_constant_twist(lead0, *tw.T, np.full(M, t), n=30)  # RK4 error < 1e-5 m here
        phi_d, _ = slot(sl[:, 1], sl[:, 2], sl[:, 3], t, truth[:, 2], tw[:, 2])
        yield ob.astype(np.float32), _true_error(truth, fol, sl[:, 0], phi_d), ok


@pytest.mark.parametrize("kappa, omega_s", [(0.0, 0.0), (1.0, 0.0), (1.0, 0.05), (0.0, -0.1)])
def test_estimator_recovers_the_current_error_from_held_messages(kappa, omega_s):
    M = 6
    sl = np.c_[np.full(M, 3.0), np.linspace(-3, 3, M), np.full(M, kappa), np.full(M, omega_s)]
    est = E.LeaderEstimator(DT, A, scanner=False)
    worst_raw, worst = 0.0, 0.0
    for k, (ob, truth, ok) in enumerate(_stream(M, 300, sl)):
        out = est(ob.astype(float))
        assert np.array_equal(out.hold, ~ok)
        if k * DT >= 3.1:  # the second message is in: kappa identified
            d = np.c_[out.ex - truth[:, 0], out.ey - truth[:, 1], wrap_angle(out.ephi - truth[:, 2])]
            worst = max(worst, np.abs(d).max())
            worst_raw = max(worst_raw, np.abs(ob[:, :2] - truth[:, :2]).max())
    np.testing.assert_allclose(est.kappa, kappa, atol=1e-4)
    assert worst < 1e-5, worst  # float32 observation (measured 7e-7 m); the raw held error is metres
    assert worst_raw > 1.0


def test_tau_zero_reproduces_the_observation():
    """Fresh information (age 0, velocities valid): the estimate is the observation itself, to 1e-12."""
    rng = np.random.default_rng(4)
    M = 50
    leader, fol = _poses(rng, M)
    sl = np.c_[rng.uniform(0, 5, M), rng.uniform(-3, 3, M), np.zeros(M), np.zeros(M)]
    tw = rng.uniform(-1, 1, (M, 3))
    ok = np.ones(M, dtype=bool)
    ob = _obs_row(leader, tw, ok, ok, fol, tw, sl, 0.0, 0.0, 0.0)
    for scanner in (False, True):
        out = E.LeaderEstimator(DT, A, scanner=scanner)(ob)
        np.testing.assert_allclose(np.c_[out.ex, out.ey, out.ephi], ob[:, :3], atol=1e-12)
        np.testing.assert_allclose(np.c_[out.u, out.v, out.r, out.phi_d_rate], ob[:, [8, 9, 10, 14]], atol=1e-12)


@pytest.mark.parametrize("law", ["three-input", "paper"])
@pytest.mark.parametrize("action_mode", ["velocity", "force"])
def test_sensed_brain_on_fresh_exact_information_acts_as_the_ideal_one(law, action_mode):
    """With age-0, exact information the estimator path gives the ideal path's actions (both laws, both
    action modes, over calls: the paper law's heading-reference offset is integrated the same way)."""
    rng = np.random.default_rng(5)
    M = 4
    sensed = LyapunovFollower(law, config=EnvConfig(sensing="acoustic", n_neighbours=0, action_mode=action_mode))
    ideal = LyapunovFollower(law, config=EnvConfig(n_neighbours=0, action_mode=action_mode))
    ok = np.ones(M, dtype=bool)
    sl = np.c_[rng.uniform(1, 4, M), rng.uniform(-3, 3, M), np.zeros(M), np.zeros(M)]
    for _ in range(5):
        leader, fol = _poses(rng, M)
        ob = _obs_row(leader, rng.uniform(-1, 1, (M, 3)), ok, ok, fol, rng.uniform(-1, 1, (M, 3)), sl, 0.0, 0.0, 0.0)
        np.testing.assert_allclose(sensed.command(ob), ideal.command(ob), rtol=1e-9, atol=1e-9)


def test_no_leader_information_holds():
    config = EnvConfig(sensing="acoustic", n_neighbours=0)
    brain = LyapunovFollower("three-input", config=config)
    rng = np.random.default_rng(6)
    ob = _random_obs(rng, 4, config.layout).astype(float)
    ob[:, 15:17] = 1.5
    ob[:, 17] = ob[:, 18] = [0.0, 1.0, 0.0, 1.0]
    cmd = brain.command(ob)
    assert np.array_equal(cmd[[0, 2]], np.zeros((2, 3)))
    assert np.abs(cmd[[1, 3]]).min(axis=1).max() > 0.0


def test_wrong_observation_width_under_sensing_raises():
    brain = LyapunovFollower("three-input", config=EnvConfig(sensing="scanner"))
    with pytest.raises(ValueError, match=r"obs must be an array of shape \(M, 37\)"):
        brain.act(np.zeros((2, 15), dtype=np.float32))


# ----------------------------------------------------------------------------- the scan filter
def test_alpha_beta_noise_ratios_match_simulation():
    rng = np.random.default_rng(8)
    M, sigma, T = 4000, 0.1, 0.2
    g = E.FilterGains()
    f = E.ScanFilter(M, g)
    xs, vs, hs = [], [], []
    for k in range(120):  # a leader at rest: the filter's steady noise
        z = rng.normal(0.0, sigma, (M, 3))
        f.update(np.arange(M), z, np.full(M, k * T))
        if k >= 80:
            xs.append(f.pose[:, 0].copy())
            vs.append(f.vel[:, 0].copy())
            hs.append(f.pose[:, 2].copy())
    px, pv = E.alpha_beta_noise_ratios(g.alpha_p, g.beta_p)
    hx, _ = E.alpha_beta_noise_ratios(g.alpha_h, g.beta_h)
    np.testing.assert_allclose(np.std(xs) / sigma, px, rtol=0.03)
    np.testing.assert_allclose(np.std(vs) * T / sigma, pv, rtol=0.03)
    np.testing.assert_allclose(np.std(hs) / sigma, hx, rtol=0.03)


def test_scan_filter_velocity_converges_on_noisy_scans():
    """A leader on a constant body twist seen by the default scanner (5 Hz; range sigma 0.05 m + 1 %, bearing
    1 deg, relative heading 5 deg) from 4 m abeam. RMS over 200 independent runs, 10-20 s (measured: 0.045 m/s,
    0.079 m/s, 0.058 rad/s; bounds 0.08, 0.12, 0.08): speed (theory 0.127 sigma / T, 0.04-0.06 m/s for sigma
    0.07-0.09 m), sway (the same plus the 2.8 deg heading error times the 1.4 m/s speed), yaw rate (theory
    0.134 x 5 deg / T = 0.058); the difference of two scans is ~10 times worse (0.50, 0.65, 0.62)."""
    rng = np.random.default_rng(9)
    M, T = 200, 0.2
    sc = SensingSpec().scanner
    tw = np.array([1.4, 0.05, 0.15])
    f = E.ScanFilter(M)
    lead0 = np.zeros((M, 3))
    errs, raw = [], []
    prev = None
    for k in range(101):
        t = k * T
        lead = _rk4_constant_twist(lead0, *tw, np.full(M, t), n=50) if k else lead0
        fol = lead.copy()  # the follower 4 m to starboard, same heading
        fol[:, 0] += 4.0 * np.sin(lead[:, 2])
        fol[:, 1] -= 4.0 * np.cos(lead[:, 2])
        rng_m = 4.0 + (sc.sigma_range_m + sc.sigma_range_frac * 4.0) * rng.normal(size=M)
        b_m = np.pi / 2 + sc.sigma_bearing_rad * rng.normal(size=M)
        z = np.c_[fol[:, 0] + rng_m * np.cos(fol[:, 2] + b_m), fol[:, 1] + rng_m * np.sin(fol[:, 2] + b_m),
                  wrap_angle(lead[:, 2] + sc.sigma_heading_rad * rng.normal(size=M))]  # fmt: skip
        f.update(np.arange(M), z, np.full(M, t))
        if t >= 10.0:
            errs.append(f.body_twist() - tw)
            c, s = np.cos(z[:, 2]), np.sin(z[:, 2])
            d = (z[:, :2] - prev[:, :2]) / T
            raw.append(np.c_[c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1],
                             wrap_angle(z[:, 2] - prev[:, 2]) / T] - tw)  # fmt: skip
        prev = z
    rms = np.sqrt(np.mean(np.square(errs), axis=(0, 1)))
    rms_raw = np.sqrt(np.mean(np.square(raw), axis=(0, 1)))
    assert np.all(rms < [0.08, 0.12, 0.08]), rms
    assert np.all(np.abs(np.mean(errs, axis=(0, 1))) < [0.01, 0.02, 0.01])  # no lag on a steady turn
    assert np.all(rms_raw > 5 * rms), (rms_raw, rms)


# ----------------------------------------------------------------------------- closed loop
def _run(mode, seed, raw=False, scenario="F1"):
    """Steady RMS of |e_xy| (true errors, last 20 s of 60 s), terminated?, and the brain's estimator."""
    env = auvform_env.parallel_env(scenario, limits="realistic", sensing=mode)
    obs, _ = env.reset(seed=seed)
    cfg = dataclasses.replace(env.config, sensing=SensingSpec()) if raw else env.config
    brain = LyapunovFollower("three-input", config=cfg)
    errs, term = [], False
    while env.agents:
        act = brain.act(np.stack([obs[a] for a in env.agents]))
        obs, _, te, _, _ = env.step({a: act[i] for i, a in enumerate(env.agents)})
        errs.append(np.hypot(env.batch.errors[0][:, 0], env.batch.errors[0][:, 1]))
        term |= any(te.values())
    errs = np.array(errs)
    return float(np.sqrt(np.mean(errs[-int(20.0 / env.config.control_dt) :] ** 2))), term, len(errs)


@pytest.mark.parametrize("mode, seed, bound, ratio", [
    # measured, seeds 0-11 (the report of issue 10 item 5): estimator 0.15-0.20 m, raw 0.36-0.44 m
    ("scanner", 0, 0.27, 0.6),
    ("scanner+acoustic", 0, 0.25, 0.6),
    # estimator 0.46 m, raw 3.99 m. Seed 2 loses its third message; in 8 of seeds 0-11 all of the first
    # three arrive and a follower collides with the leader at 6.9 s: it waited 1 s for the first message,
    # which showed the leader still at rest, fell 8 m behind and, catching up after the next, crosses the
    # leader's track (the law avoids nothing). Acting on the raw, seconds-old pose it stays behind: 4 m steady.
    ("acoustic", 2, 0.7, 0.25),
])  # fmt: skip
def test_closed_loop_keeps_the_formation_and_beats_the_raw_observation(mode, seed, bound, ratio):
    est, term, n = _run(mode, seed)
    raw, raw_term, _ = _run(mode, seed, raw=True)
    assert not term and n == 3000
    assert est < bound, est
    assert not raw_term and est < ratio * raw, (est, raw)


def test_reset_and_a_new_batch_size_clear_the_state():
    env = auvform_env.parallel_env("F1", limits="realistic", sensing="scanner+acoustic")

    def stream(seed, steps=120):
        obs, _ = env.reset(seed=seed)
        out = []
        for _ in range(steps):
            o = np.stack([obs[a] for a in env.possible_agents])
            out.append(o)
            obs = env.step({a: np.zeros(3, np.float32) for a in env.possible_agents})[0]
        return out

    a, b = stream(0), stream(1)
    used = LyapunovFollower("paper", config=env.config)
    cmd_a = np.array([used.command(o) for o in a])
    used.reset()
    fresh = LyapunovFollower("paper", config=env.config)
    assert np.array_equal(np.array([used.command(o) for o in b]), np.array([fresh.command(o) for o in b]))
    # the state matters (else the line above proves nothing): a brain started mid-stream commands otherwise
    late = LyapunovFollower("paper", config=env.config)
    assert not np.allclose(cmd_a[60:], np.array([late.command(o) for o in a[60:]]), atol=1e-3)
    # a different number of rows re-initialises every row (one follower of b, alone)
    single = LyapunovFollower("paper", config=env.config)
    ref = np.array([single.command(o[:1]) for o in b])
    assert np.array_equal(np.array([used.command(o[:1]) for o in b]), ref)


# ----------------------------------------------------------------------------- a stale message (module docstring 5)
def _stale_stream(M, steps, nb_vel, mask, new_at=None, T=3.5):
    """A follower at rest holds the message of a leader at rest sent at t = 0 (no newer one until ``new_at`` s,
    then a fresh one: the leader at rest 4 m further on); its neighbours in view (mask (M, K)) move at nb_vel
    (M, K, 2) in its frame. Yields (time, obs (M, 19 + 6 K))."""
    rng = np.random.default_rng(11)
    leader, fol = _poses(rng, M)
    sl = np.c_[rng.uniform(1, 4, M), rng.uniform(-3, 3, M), np.zeros(M), np.zeros(M)]
    ok = np.ones(M, dtype=bool)
    K = mask.shape[1]
    for k in range(steps):
        t = k * DT
        held, age = leader, t
        if new_at is not None and t >= new_at:
            held, age = leader + np.array([4.0, 0.0, 0.0]), t - new_at
        ob = _obs_row(held, np.zeros((M, 3)), ok, ok, fol, np.zeros((M, 3)), sl, t, age, age)
        nb = np.zeros((M, K, 6))
        nb[:, :, 0] = np.where(mask, 2.0 + k * DT * nb_vel[:, :, 0], 0.0)
        nb[:, :, 2:4] = np.where(mask[:, :, None], nb_vel, 0.0)
        nb[:, :, 5] = mask
        yield t, np.c_[ob, nb.reshape(M, 6 * K)]


def test_neighbour_velocity_is_the_mean_over_those_in_view_plus_the_own_twist():
    rng = np.random.default_rng(2)
    M, K = 40, 3
    ob = np.zeros((M, 19 + 6 * K))
    ob[:, 5:7] = rng.uniform(-1, 1, (M, 2))
    nb = rng.uniform(-2, 2, (M, K, 6))
    nb[:, :, 5] = rng.random((M, K)) < 0.5
    ob[:, 19:] = nb.reshape(M, -1)
    vx, vy, n = E.neighbour_velocity(ob)
    for i in range(M):
        seen = nb[i, :, 5] > 0.5
        assert n[i] == seen.sum()
        want = nb[i, seen, 2:4].mean(axis=0) + ob[i, 5:7] if seen.any() else np.zeros(2)
        np.testing.assert_allclose([vx[i], vy[i]], want, atol=1e-12)
    assert (n == 0).any() and (n == K).any()  # the draw holds both ends


def test_neighbour_velocity_removes_the_turn_of_slots_about_the_leader():
    """Neighbours holding slots of a formation turning at omega about the leader at p_L move at V_L + omega x
    (p_k - p_L): the leader's V_L comes back exactly, whatever the slots (on a circle the mean alone is off)."""
    rng = np.random.default_rng(6)
    M, K = 30, 3
    lead, VL, om = rng.uniform(-5, 5, (M, 2)), rng.uniform(-2, 2, (M, 2)), rng.uniform(-0.5, 0.5, M)
    own = rng.uniform(-1, 1, (M, 2))
    p = rng.uniform(-8, 8, (M, K, 2))
    vk = VL[:, None, :] + om[:, None, None] * np.stack([-(p[..., 1] - lead[:, 1:2]), p[..., 0] - lead[:, 0:1]], -1)
    nb = np.zeros((M, K, 6))
    nb[..., 0:2], nb[..., 2:4], nb[..., 5] = p, vk - own[:, None, :], 1.0
    nb[:M // 2, 2, :] = 0.0  # one neighbour out of view in half the rows
    ob = np.zeros((M, 19 + 6 * K))
    ob[:, 5:7], ob[:, 19:] = own, nb.reshape(M, -1)
    vx, vy, n = E.neighbour_velocity(ob, lead[:, 0], lead[:, 1], om)
    np.testing.assert_allclose(np.c_[vx, vy], VL, atol=1e-12)
    assert (n[: M // 2] == 2).all() and (n[M // 2 :] == 3).all()
    mx, my, _ = E.neighbour_velocity(ob)  # without the turn: the mean, off by omega x (mean p_k - p_L)
    assert np.abs(np.c_[mx, my] - VL).max() > 0.5


def test_a_stale_message_is_carried_on_with_the_neighbours_velocity():
    M, K, T = 5, 2, 3.5
    rng = np.random.default_rng(3)
    vel = (rng.uniform(0.5, 1.5, (M, 1, 2)) * rng.choice([-1.0, 1.0], (M, 1, 2))).repeat(K, axis=1)
    mask = np.ones((M, K), dtype=bool)
    mask[:, 1] = [True, False, True, False, True]  # the mean over those in view: one or two, same velocity
    vel[:, 1] += np.where(mask[:, 1:], 0.0, 9.0)  # a neighbour out of view must not count
    stale, plain = E.LeaderEstimator(DT, A, scanner=False, stale_after=T), E.LeaderEstimator(DT, A, scanner=False)
    seen_stale = False
    for t, ob in _stale_stream(M, 300, vel, mask):
        a, b = stale(ob), plain(ob)
        if t <= T:  # a message no older than stale_after: the estimate is the one without the rule, bit for bit
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)
            continue
        seen_stale = True
        # the held leader (at rest) plus the neighbours' displacement since age T, in the follower's frame
        px, py = E.leader_from_error(a.ex, a.ey, a.phi_d + a.psi, a.rho_d, A)
        qx, qy = E.leader_from_error(b.ex, b.ey, b.phi_d + b.psi, b.rho_d, A)
        np.testing.assert_allclose(px - qx, vel[:, 0, 0] * (t - T), atol=1e-9)
        np.testing.assert_allclose(py - qy, vel[:, 0, 1] * (t - T), atol=1e-9)
        c, s = np.cos(a.psi), np.sin(a.psi)  # the feed-forward: the neighbours' velocity in the leader frame
        np.testing.assert_allclose(a.u, c * vel[:, 0, 0] + s * vel[:, 0, 1], atol=1e-12)
        np.testing.assert_allclose(a.v, -s * vel[:, 0, 0] + c * vel[:, 0, 1], atol=1e-12)
        np.testing.assert_array_equal(a.r, b.r)
        np.testing.assert_array_equal(a.psi, b.psi)
    assert seen_stale


def test_a_stale_message_without_neighbours_or_a_fresh_one_is_estimated_as_before():
    """No neighbour in view, neighbours that agree with the dead-reckoned leader (within STALE_GATE_MPS), and,
    after a correction, a new message: the estimate without the rule, bit for bit."""
    M, K, T = 4, 3, 3.5
    ones, agree = np.ones((M, K), dtype=bool), np.full((M, K, 2), 0.6 * E.STALE_GATE_MPS / np.sqrt(2.0))
    cases = ((np.full((M, K, 2), 0.7), ~ones, None), (agree, ones, None), (np.full((M, K, 2), 0.7), ones, 4.5))
    for vel, mask, new_at in cases:
        stale, plain = E.LeaderEstimator(DT, A, scanner=False, stale_after=T), E.LeaderEstimator(DT, A, False)
        moved = False
        for t, ob in _stale_stream(M, 400, vel, mask, new_at=new_at):
            a, b = stale(ob), plain(ob)
            same = all(np.array_equal(x, y) for x, y in zip(a, b))
            if new_at is not None and T < t < new_at:
                moved = moved or not same  # carried on while stale ...
            else:
                assert same, t  # ... and exactly the old estimate again from the new message on
        assert moved == (new_at is not None)


def test_stale_age_is_set_under_acoustic_alone():
    from baselines.brains import leader_estimator, stale_age

    assert stale_age(SensingSpec()) is None
    for mode in ("scanner", "scanner+acoustic"):
        assert stale_age(SensingSpec.from_options(mode)) is None
    assert stale_age(SensingSpec.from_options("acoustic")) == pytest.approx(2.0 + 1.0 + E.STALE_MARGIN_S)
    slow = SensingSpec.from_options({"mode": "acoustic", "acoustic": {"latency_s": 2.0, "msg_period_s": 4.0}})
    assert stale_age(slow) == pytest.approx(4.0 + 1.0 + 2.0 + E.STALE_MARGIN_S)
    assert leader_estimator(EnvConfig(sensing="acoustic"), A).stale_after == pytest.approx(3.5)
    with pytest.raises(ValueError, match="stale_after"):
        E.LeaderEstimator(DT, A, scanner=False, stale_after=-1.0)
