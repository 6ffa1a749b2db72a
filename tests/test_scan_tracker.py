"""The scanner's per-vehicle alpha-beta tracks (auvform_env/perceive.py: track_gains, track_update and the scanner
branch of _perceive_envs): convergence on a vehicle at constant velocity under the scanner's noise, a velocity
error well below the two-scan difference it replaces, the gains against Kalata's relations, the restart of a
track on reset and when a vehicle leaves the scan, and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.perceive import NB0, NBW, TRACK_ACCEL, scan_sigma, track_gains, track_update
from auvform_env.sensing import ScannerParams

T = 0.2  # s: the default scan period (5 Hz)
SP = ScannerParams()


def noisy_track(v, rng_m, scans, seed, sigma=None):
    """A vehicle at constant earth velocity v (m/s) about rng_m (m) away, scanned every T s with the scanner's
    noise at that range (per axis, :func:`scan_sigma`). Returns (tracked velocities, two-scan differences),
    each (scans - 1, 2), from the second scan on."""
    sig = scan_sigma(rng_m, SP.sigma_range_m, SP.sigma_range_frac, SP.sigma_bearing_rad) if sigma is None else sigma
    g = np.random.default_rng(seed)
    truth = np.array([rng_m, 0.0]) + np.outer(np.arange(scans) * T, v)
    z = truth + sig * g.standard_normal((scans, 2))
    px, py, vx, vy, n = z[0, 0], z[0, 1], 0.0, 0.0, 1.0
    est, diff = [], []
    for k in range(1, scans):
        px, py, vx, vy = track_update(px, py, vx, vy, n, z[k, 0], z[k, 1], T, sig)
        n += 1.0
        est.append((vx, vy))
        diff.append((z[k] - z[k - 1]) / T)
    return np.array(est), np.array(diff)


# ---------------------------------------------------------------------------------------------- the filter alone
@pytest.mark.parametrize("rng_m", [1.0, 3.0, 10.0, 20.0])
def test_track_converges_to_the_true_velocity(rng_m):
    """A vehicle at 1.5 m/s: after 25 scans (5 s) the mean tracked velocity over the next 400 is within 3 standard
    errors of the truth, and each estimate within 4 deviations of the steady filter (Kalata's variance)."""
    v = np.array([1.2, -0.9])
    est, _ = noisy_track(v, rng_m, 426, seed=3)
    tail = est[25:]
    sig = scan_sigma(rng_m, SP.sigma_range_m, SP.sigma_range_frac, SP.sigma_bearing_rad)
    a, b = track_gains(T, sig)
    sd_v = math.sqrt(2.0 * b * b / (a * (4.0 - 2.0 * a - b))) * sig / T  # steady velocity deviation (m/s)
    err = tail - v
    # successive errors are correlated (memory ~1 / beta scans): the standard error with that many fewer samples
    se = sd_v / math.sqrt(len(tail) * b)
    np.testing.assert_array_less(np.abs(err.mean(axis=0)), 3 * se + 1e-3)
    assert np.abs(err).max() < 4.5 * sd_v
    assert err.std(axis=0).max() == pytest.approx(sd_v, rel=0.25)  # the analytic deviation of the steady filter


@pytest.mark.parametrize("rng_m,ratio", [(3.0, 0.97), (10.0, 0.55), (20.0, 0.42)])
def test_velocity_error_well_below_differencing(rng_m, ratio):
    """The tracked velocity's error deviation is a fraction of the two-scan difference's (sqrt 2 sigma / T):
    Kalata's 0.93 at 3 m, 0.47 at 10 m, 0.36 at 20 m for sigma_a = 5 m/s^2 (nearer vehicles are tracked with
    faster gains; within ~2.3 m, Lambda > 2 + sqrt 2, the track is the two-scan difference itself)."""
    v = np.array([0.8, 0.4])
    ests, diffs = [], []
    for seed in range(4):
        est, diff = noisy_track(v, rng_m, 300, seed=seed)
        ests.append(est[25:] - v)
        diffs.append(diff[25:] - v)
    sd_track, sd_diff = np.concatenate(ests).std(), np.concatenate(diffs).std()
    sig = scan_sigma(rng_m, SP.sigma_range_m, SP.sigma_range_frac, SP.sigma_bearing_rad)
    assert sd_diff == pytest.approx(math.sqrt(2.0) * sig / T, rel=0.1)  # the reference is what it claims
    assert sd_track / sd_diff < ratio


def test_near_vehicles_are_tracked_by_the_difference():
    """Within ~2.3 m (sigma < sigma_a T^2 / (2 + sqrt 2)) the steady gains are alpha = beta = 1: the estimate
    is the two-scan difference, bit for bit after the start."""
    sig = scan_sigma(1.0, SP.sigma_range_m, SP.sigma_range_frac, SP.sigma_bearing_rad)
    assert track_gains(T, sig) == (1.0, 1.0)
    est, diff = noisy_track(np.array([0.8, 0.4]), 1.0, 50, seed=2)
    np.testing.assert_allclose(est, diff, rtol=0, atol=1e-12)


def test_gains_follow_kalata_and_the_start():
    """Steady gains satisfy Lambda^2 = beta^2 / (1 - alpha) with Lambda = sigma_a T^2 / sigma; a noise-free
    scanner (Lambda beyond the cap) gets the two-scan difference; the second scan of a track is that difference."""
    for sig in (0.03, 0.07, 0.2, 0.5):
        a, b = track_gains(T, sig)
        lam = TRACK_ACCEL * T * T / sig
        if b < 1.0:
            assert b * b / (1.0 - a) == pytest.approx(lam * lam, rel=1e-9)
        assert 0.0 < a <= 1.0 and 0.0 < b <= 1.0 and b < 4.0 - 2.0 * a  # a stable alpha-beta filter
    assert track_gains(T, 0.0) == (1.0, 1.0)
    # the first update of a new track: position = the scan, velocity = the difference of the two scans
    px, py, vx, vy = track_update(1.0, 2.0, 0.0, 0.0, 1.0, 1.3, 1.9, T, 0.05)
    assert (px, py) == pytest.approx((1.3, 1.9)) and (vx, vy) == pytest.approx((1.5, -0.5))


# ---------------------------------------------------------------------------------------------- through the env
def make_batch(B=2, scanner=None, **options):
    cfg = EnvConfig.from_options(scenario="random", random={"n_followers": 5}, n_neighbours=3,
                                 sensing={"mode": "scanner", "scanner": scanner or {}}, **options)  # fmt: skip
    return FormationBatch(cfg, B)


def steer(batch, steps, seed=0, act_seed=1):
    """Reset and step with smooth random velocity commands; yields after the reset and after every step."""
    g = np.random.default_rng(act_seed)
    batch.reset(seed=seed)
    yield
    a = np.zeros((batch.num_envs, batch.n, 3))
    for _ in range(steps):
        a = np.clip(0.95 * a + 0.2 * g.standard_normal(a.shape), -1.0, 1.0)
        batch.step(a.copy())
        yield


def true_relative(batch):
    """(B, N, N + 1, 4): every vehicle's position and earth-frame velocity relative to each follower, in the
    follower's frame (vehicle 0 the leader, 1 + m follower m)."""
    v = batch.y.reshape(batch.num_envs, -1, 6)
    c, s = np.cos(v[..., 2]), np.sin(v[..., 2])
    ev = np.stack([c * v[..., 3] - s * v[..., 4], s * v[..., 3] + c * v[..., 4]], -1)
    d = v[:, None, :, :2] - v[:, 1:, None, :2]
    w = ev[:, None, :, :] - ev[:, 1:, None, :]
    cf, sf = c[:, 1:, None], s[:, 1:, None]
    rot = lambda q: np.stack([cf * q[..., 0] + sf * q[..., 1], -sf * q[..., 0] + cf * q[..., 1]], -1)  # noqa: E731
    return np.concatenate([rot(d), rot(w)], -1)


def test_env_neighbour_velocities_beat_differencing():
    """Through the env (random scenario, smooth random commands, 5 Hz scanner): the error of the perceived
    relative velocity of tracked neighbours against the truth, after each track's first 5 scans, has a deviation
    below 0.75 of the two-scan difference's, computed from the same scans (batch.sensing.out). Range noise
    0.2 m (the degradation sweep's largest), where the tracks smooth at every range of the formation."""
    batch = make_batch(B=4, scanner={"sigma_range_m": 0.2}, lost_bound=1e6, safety_radius=0.0)
    K = 3
    errs, diffs = [], []
    last = {}  # (b, j, vid) -> (scan time, earth position) of the raw scans: the difference reference
    for _ in steer(batch, 1500):
        out, t = batch.sensing.out, batch.t
        rel = true_relative(batch)
        ob = batch.obs
        v = batch.y.reshape(batch.num_envs, -1, 6)
        P = batch.perceived
        for b, j in zip(*np.nonzero(out.scan_t == t[:, None])):
            xj, yj, pj = v[b, j + 1, :3]
            c, s = math.cos(pj), math.sin(pj)
            ej = np.array([c * v[b, j + 1, 3] - s * v[b, j + 1, 4], s * v[b, j + 1, 3] + c * v[b, j + 1, 4]])
            for k in range(K):
                vid = P.nb_id[b, j, k]
                if vid < 0:
                    continue
                m = np.flatnonzero(P.sc_id[b, j] == vid)[0]
                meas = out.leader[b, j] if vid == 0 else out.nbr[b, j, list(out.nbr_id[b, j]).index(vid - 1)]
                z = np.array([xj + c * meas[3] - s * meas[4], yj + s * meas[3] + c * meas[4]])
                key = (b, j, vid)
                prev = last.get(key)
                if P.sc_n[b, j, m] >= 6 and prev is not None and abs(t[b] - prev[0] - 0.2) < 1e-6:
                    q = NB0 + NBW * k
                    errs.append(ob[b, j, q + 2 : q + 4] - rel[b, j, vid, 2:])
                    dv = (z - prev[1]) / 0.2 - ej
                    diffs.append([c * dv[0] + s * dv[1], -s * dv[0] + c * dv[1]] - rel[b, j, vid, 2:])
            seen = {0: out.leader[b, j]} if out.leader_valid[b, j] else {}
            for k in range(out.nbr.shape[2]):
                if out.nbr_valid[b, j, k]:
                    seen[1 + int(out.nbr_id[b, j, k])] = out.nbr[b, j, k]
            for key in [kk for kk in last if kk[:2] == (b, j) and kk[2] not in seen]:
                del last[key]
            for vid, meas in seen.items():
                last[(b, j, vid)] = (t[b], np.array([xj + c * meas[3] - s * meas[4], yj + s * meas[3] + c * meas[4]]))
    errs, diffs = np.array(errs), np.array(diffs)
    assert len(errs) > 2000
    ratio = errs.std() / diffs.std()
    assert ratio < 0.75, (ratio, errs.std(), diffs.std())


def test_tracks_restart_on_reset_and_on_leaving_the_scan():
    """A short, forward-looking scanner (vehicles leave and re-enter its view): at every new scan, an entry whose
    vehicle was in the scan before continues its track (count + 1, velocity estimated), any other starts one
    (count 1, no velocity: the neighbour slot's velocity is 0 and its position is the scan's, held); after a
    reset every track starts again."""
    batch = make_batch(B=3, scanner={"max_range_m": 6.0, "fov_rad": float(np.deg2rad(120.0))}, lost_bound=1e6,
                       safety_radius=0.0)  # fmt: skip
    P = batch.perceived
    fresh = cont = reset_checked = 0
    prev_ids = None
    for step, _ in enumerate(steer(batch, 800)):
        out, t = batch.sensing.out, batch.t
        new = out.scan_t == t[:, None]
        for b, j in zip(*np.nonzero(new)):
            for m in range(P.sc_id.shape[2]):
                vid = P.sc_id[b, j, m]
                if vid < 0:
                    continue
                before = step > 0 and vid in prev_ids[b, j]
                if before:
                    assert P.sc_n[b, j, m] >= 2 and P.sc_vok[b, j, m]
                    mm = list(P.pv_id[b, j]).index(vid)
                    assert P.sc_n[b, j, m] == P.pv_n[b, j, mm] + 1
                    cont += 1
                else:
                    assert P.sc_n[b, j, m] == 1 and not P.sc_vok[b, j, m]
                    assert P.sc_v[b, j, m, 0] == 0.0 and P.sc_v[b, j, m, 1] == 0.0
                    k = list(P.nb_id[b, j]).index(vid) if vid in P.nb_id[b, j] else -1
                    if k >= 0:
                        q = NB0 + NBW * k
                        assert batch.obs[b, j, q + 2] == 0.0 and batch.obs[b, j, q + 3] == 0.0
                    fresh += 1
                    reset_checked += step == 0
        prev_ids = P.sc_id.copy()
    assert cont > 500 and fresh > 50 + reset_checked and reset_checked > 0
    # a reset mid-run: every track restarts although the same vehicles are in view
    batch.reset(seed=5)
    ok = P.sc_id >= 0
    assert ok.any() and (P.sc_n[ok] == 1).all() and not P.sc_vok[ok].any()


def test_tracks_are_deterministic():
    """Same seed and commands: bit-identical neighbour blocks and track buffers; another noise seed differs."""
    runs = []
    for seed in (0, 0, 1):
        batch = make_batch(B=2, lost_bound=1e6, safety_radius=0.0)
        obs = [batch.obs.copy() for _ in steer(batch, 300, seed=seed)]
        runs.append((np.array(obs), batch.perceived.sc_p.copy(), batch.perceived.sc_v.copy()))
    for x, y in zip(runs[0], runs[1]):
        assert x.tobytes() == y.tobytes()
    assert runs[0][0].tobytes() != runs[2][0].tobytes()
