"""Observation layout 2 and the sensed leader estimate (auvform_env/perceive.py), the global state
(auvform_env/global_state.py) and the sensing modes seen through the env, each against an independent plain-numpy
computation from the true state ``batch.y`` (leader first: y[b, 0:6] = x, y, phi, u, v, r; follower j at 6 + 6j).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import auvform_env
from auvform_env.batch import FormationBatch
from auvform_env.config import EnvConfig
from auvform_env.formation import slot_points
from auvform_env.global_state import state_space
from auvform_env.perceive import NB0, NBW, TRACK_ACCEL
from auvform_env.sensing import MODES, TIME_TOL

DT = 0.02  # EnvConfig's default control period
NB_HIGH = np.array([50.0, 50.0, 20.0, 20.0, 1.0, 1.0])  # layout 2's bounds of a neighbour slot
SCENARIOS = [("F1", {}), ("F2-five", {}), ("random", {"random": {"n_followers": 8}})]
LIMITED = {"max_range_m": 5.0, "fov_rad": float(np.deg2rad(130.0))}  # a short, forward-looking scanner
CALM = {"lost_bound": 1e6, "safety_radius": 0.0}  # no episode ends: one continuous run per env


# ---------------------------------------------------------------------------------------------- numpy helpers
def wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


def vehicles(y):
    """(B, 1 + N, 6) poses and body velocities, leader first."""
    return y.reshape(y.shape[0], -1, 6)


def earth_velocity(v):
    """(..., 6) pose + body velocities -> (..., 2) earth-frame velocity."""
    c, s = np.cos(v[..., 2]), np.sin(v[..., 2])
    return np.stack([c * v[..., 3] - s * v[..., 4], s * v[..., 3] + c * v[..., 4]], axis=-1)


def to_body(dx, dy, phi):
    """Earth-frame vector (dx, dy) in the frame of heading phi (x ahead, y to port)."""
    c, s = np.cos(phi), np.sin(phi)
    return c * dx + s * dy, -s * dx + c * dy


def to_earth(xr, yr, phi):
    c, s = np.cos(phi), np.sin(phi)
    return c * xr - s * yr, s * xr + c * yr


def neighbour_block(obs, K):
    return obs[..., NB0 : NB0 + NBW * K].reshape(obs.shape[:-1] + (K, NBW))


def ideal_neighbours(y, K, include_leader=True, max_range_m=30.0, fov_rad=2 * math.pi):
    """(B, N, K, 6) the exact neighbour block, (B, N) how many vehicles were visible (before the cut to K) and
    (B, N, K) the vehicle in each slot (0 the leader, 1 + m follower m, -1 none)."""
    V = vehicles(y)
    B, N = V.shape[0], V.shape[1] - 1
    own = V[:, 1:]
    dx = V[:, None, :, 0] - own[:, :, None, 0]  # (B, N, 1 + N): follower j -> vehicle m (0 the leader)
    dy = V[:, None, :, 1] - own[:, :, None, 1]
    phi = own[:, :, None, 2]
    rx, ry = to_body(dx, dy, phi)
    d = np.sqrt(dx * dx + dy * dy)
    ev = earth_velocity(V)
    rvx, rvy = to_body(ev[:, None, :, 0] - ev[:, 1:, None, 0], ev[:, None, :, 1] - ev[:, 1:, None, 1], phi)
    idx = np.arange(N + 1)
    ok = (idx[None, None, :] != 1 + np.arange(N)[None, :, None]) & (d <= max_range_m)
    if fov_rad < 2 * math.pi:
        ok &= np.abs(np.arctan2(ry, rx)) <= fov_rad / 2
    if not include_leader:
        ok[..., 0] = False
    key = np.where(ok, d, np.inf)
    order = np.lexsort((np.broadcast_to(idx, key.shape), key), axis=-1)[..., :K]  # by distance, ties by index
    take = lambda a: np.take_along_axis(a, order, axis=-1)  # noqa: E731
    cols = [take(rx), take(ry), take(rvx), take(rvy), (order == 0).astype(float), np.ones(order.shape)]
    full = np.stack(cols, axis=-1) * take(ok)[..., None]
    out = np.zeros((B, N, K, NBW))
    out[:, :, : full.shape[2]] = np.clip(full, -NB_HIGH, NB_HIGH)
    ids = np.full((B, N, K), -1)
    ids[:, :, : full.shape[2]] = np.where(take(ok), order, -1)
    return out, ok.sum(axis=-1), ids


def slot_array(batch):
    """(B, N, 4) rho_d, phibar, kappa, omega_s of every env's scenario."""
    return np.array([[[s.rho_d, s.phibar, s.kappa, s.omega_s] for s in sc.slots] for sc in batch.scenarios])


def leader_entries(lead, lead_ok, lead_r, own, slots, t, a):
    """(B, N, 15) layout 1 entries 0-4, 11-14 from a leader estimate (x, y, phi) (B, N, 3) and its yaw rate
    (without an estimate, 0-4 are 0, 0, 0, 0, 1 and the slot bearing is taken for a leader heading of 0)."""
    xl, yl, pl = lead[..., 0], lead[..., 1], np.where(lead_ok, lead[..., 2], 0.0)
    xi, yi, pi = own[..., 0], own[..., 1], own[..., 2]
    rho, bar, kap, om = (slots[..., k] for k in range(4))
    phi_d = bar + om * t[:, None] - kap * pl
    dx = xl + rho * np.cos(phi_d + pl) - xi - a * np.cos(pi)  # slot point C^d minus the control point C_i
    dy = yl + rho * np.sin(phi_d + pl) - yi - a * np.sin(pi)
    ex, ey = to_body(dx, dy, pi)
    e = np.zeros(lead.shape[:2] + (15,))
    e[..., 0], e[..., 1], e[..., 2] = ex, ey, wrap(pl - pi)
    e[..., 3], e[..., 4] = np.sin(pl - pi), np.cos(pl - pi)
    e[~lead_ok, :5] = (0.0, 0.0, 0.0, 0.0, 1.0)
    e[..., 5:8] = own[..., 3:6]
    e[..., 11], e[..., 12], e[..., 13], e[..., 14] = rho, np.sin(phi_d), np.cos(phi_d), om - kap * lead_r
    return e


def assert_entries(got, want, cols, atol=1e-4):
    """Entries ``cols`` of float32 observations against float64 values (angles at index 2 compared wrapped)."""
    g, w = got[..., cols].astype(float), want[..., cols]
    if 2 in cols:
        k = cols.index(2)
        g[..., k] = w[..., k] + wrap(g[..., k] - w[..., k])
    np.testing.assert_allclose(g, w, atol=atol, rtol=1e-5)


def run(batch, steps, seed=0, act_seed=1, scale=1.2):
    """Reset with ``seed`` and step ``steps`` times with smoothly varying random velocity commands (|a| up to
    ``scale``, so some are clipped); ended envs are reset in place. Yields the mask of the envs whose observation
    was just rebuilt by a reset (all True first, then False after each step, then the reset ones if any)."""
    rng = np.random.default_rng(act_seed)
    B, N = batch.num_envs, batch.n
    batch.reset(seed=seed)
    yield np.ones(B, dtype=bool)
    a = np.zeros((B, N, 3))
    for _ in range(steps):
        a = np.clip(0.9 * a + 0.5 * rng.standard_normal((B, N, 3)), -scale, scale)
        _, _, term, trunc, _ = batch.step(a.copy())
        yield np.zeros(B, dtype=bool)
        ended = term | trunc
        if ended.any():
            batch.reset_envs(ended)
            yield ended


def make_batch(scenario="random", B=3, **options):
    base = {"random": {"n_followers": 4}} if scenario == "random" else {}
    return FormationBatch(EnvConfig.from_options(scenario=scenario, **{**base, **options}), B)


# ---------------------------------------------------------------------------------------------- neighbour block
@pytest.mark.parametrize("K", [0, 1, 3, 8])
@pytest.mark.parametrize("scenario,options", SCENARIOS, ids=[s for s, _ in SCENARIOS])
@pytest.mark.parametrize("variant", ["ideal", "ideal-limited", "acoustic"])
def test_neighbour_block_against_numpy(variant, scenario, options, K):
    """The K nearest other vehicles (leader included under ideal sensing, excluded under "acoustic"), nearest
    first, in the follower frame, with relative velocities, flags, mask and zero padding; within the scanner's
    range and field of view."""
    scanner = LIMITED if variant == "ideal-limited" else {}
    mode = "acoustic" if variant == "acoustic" else "ideal"
    batch = make_batch(scenario, 3, n_neighbours=K, sensing={"mode": mode, "scanner": scanner}, **options)
    assert batch.obs.shape == (3, batch.n, NB0 + NBW * K)
    n_visible = []
    for _ in run(batch, 250):
        want, vis, ids = ideal_neighbours(batch.y, K, include_leader=mode == "ideal", **scanner)
        got = neighbour_block(batch.obs, K)
        np.testing.assert_array_equal(got[..., 4:], want[..., 4:])  # is_leader and mask exactly
        np.testing.assert_array_equal(batch.perceived.nb_id, ids)
        np.testing.assert_allclose(got[..., :4], want[..., :4], atol=1e-5, rtol=1e-6)
        n_visible.append(vis)
    n_visible = np.array(n_visible)
    # the runs exercise what they claim: padded slots when few are visible, the cut to K when many are
    if variant == "ideal-limited":
        assert n_visible.min() == 0 and n_visible.max() >= (1 if batch.n == 2 else 2)
    elif scenario != "F1":
        assert n_visible.min() == batch.n - (mode == "acoustic")  # everything within 30 m
    if K > 0 and scenario == "random":
        assert (n_visible > K).any() or K == 8


def test_neighbour_ties_by_index_leader_first():
    """Equal distances are ordered by vehicle index, the leader first (exact ties from a built start)."""
    base = auvform_env.scenarios.get_scenario("F2-five")
    # follower 0 at the origin heading +x: the leader, followers 1, 2 and 3 all exactly 2 m away
    fol = [(0, 0, 0, 0, 0, 0), (-2, 0, 0, 0, 0, 0), (0, 2, 0, 0, 0, 0), (0, -2, 0, 0, 0, 0), (9, 0, 0, 0, 0, 0)]
    sc = base.with_options(name="ties", leader0=(2.0, 0.0, 0.0, 0.0, 0.0, 0.0), followers0=tuple(fol))
    for mode, first in (("ideal", (0, 1, 2)), ("acoustic", (1, 2, 3))):
        batch = FormationBatch(EnvConfig(scenario=sc, n_neighbours=3, sensing=mode), 1)
        batch.reset(seed=0)
        nb = neighbour_block(batch.obs, 3)[0, 0]
        pos = {0: (2, 0), 1: (-2, 0), 2: (0, 2), 3: (0, -2)}
        np.testing.assert_array_equal(nb[:, :2], [pos[m] for m in first])
        np.testing.assert_array_equal(nb[:, 4], [m == 0 for m in first])
        np.testing.assert_array_equal(nb[:, 5], 1.0)
    # the scanner breaks ties the same way (no noise: the measured ranges tie exactly)
    quiet = {"sigma_range_m": 0.0, "sigma_range_frac": 0.0, "sigma_bearing_rad": 0.0, "sigma_heading_rad": 0.0}
    batch = FormationBatch(EnvConfig(scenario=sc, n_neighbours=3, sensing={"mode": "scanner", "scanner": quiet}), 1)
    batch.reset(seed=0)
    nb = neighbour_block(batch.obs, 3)[0, 0]
    np.testing.assert_allclose(nb[:, :2], [(2, 0), (-2, 0), (0, 2)], atol=1e-12)
    np.testing.assert_array_equal(nb[:, 4:], [(1, 1), (0, 1), (0, 1)])


# ---------------------------------------------------------------------------------------------- layout 1
@pytest.mark.parametrize("mode", MODES)
def test_layout2_starts_with_layout1_bit_for_bit(mode):
    """Layout 2's first 15 entries are layout 1's (same seed and actions) over a whole episode; under ideal
    sensing they are also layout 1 of the true state (the original kernel)."""
    runs = [make_batch("random", 4, obs_layout=v, sensing=mode, **CALM) for v in (1, 2)]
    assert runs[0].obs.shape[-1] == 15 and runs[1].obs.shape[-1] == NB0 + 3 * NBW
    steps = int(round(runs[0].config.random.duration / DT))
    resets = []
    for k, (m1, m2) in enumerate(zip(run(runs[0], steps), run(runs[1], steps))):
        np.testing.assert_array_equal(m1, m2)
        assert runs[0].obs.tobytes() == np.ascontiguousarray(runs[1].obs[..., :15]).tobytes()
        if mode == "ideal":
            assert runs[0].obs.tobytes() == runs[1].seen.obs.tobytes()
        if k and m1.any():
            resets.append(m1)
    assert len(resets) == 1 and resets[0].all()  # the run was one whole episode of every env, then its reset


def test_scanner_without_noise_is_ideal_but_for_the_velocities():
    """A noiseless scanner scanning every step gives the ideal leader pose, formation block and neighbour
    positions; the leader velocities are unknown (8-10 = 0, valid 0) and phi_d_rate lacks the -kappa r term."""
    quiet = {"sigma_range_m": 0.0, "sigma_range_frac": 0.0, "sigma_bearing_rad": 0.0, "sigma_heading_rad": 0.0,
             "rate_hz": 1.0 / DT}  # fmt: skip
    opts = {"random": {"n_followers": 4, "time_varying_prob": 0.5}}
    ideal = make_batch("random", 4, **opts)
    scan = make_batch("random", 4, sensing={"mode": "scanner", "scanner": quiet}, **opts)
    for _ in zip(run(ideal, 300), run(scan, 300)):
        assert ideal.y.tobytes() == scan.y.tobytes()
        o_i, o_s = ideal.obs, scan.obs
        assert_entries(o_s, o_i.astype(float), [0, 1, 2, 3, 4, 5, 6, 7, 11, 12, 13], atol=2e-5)
        np.testing.assert_array_equal(o_s[..., 8:11], 0.0)
        slots = slot_array(scan)
        np.testing.assert_allclose(o_s[..., 14], slots[..., 3], atol=1e-6)
        np.testing.assert_array_equal(o_s[..., 15:19], np.broadcast_to([0, 0, 1, 0], o_s.shape[:2] + (4,)))
        nb_i, nb_s = neighbour_block(o_i, 3), neighbour_block(o_s, 3)
        np.testing.assert_array_equal(nb_s[..., 4:], nb_i[..., 4:])
        np.testing.assert_allclose(nb_s[..., :2], nb_i[..., :2], atol=2e-5)


# ---------------------------------------------------------------------------------------------- scanner mode
def track_step(p, v, n, z, dt, rng, sp):
    """One scan into an alpha-beta track, from Kalata's relations (numpy; perceive.track_gains/track_update):
    Lambda = sigma_a dt^2 / sigma, sigma the per-axis scan noise at range rng; alpha = 1 - r^2, beta = 2 (1 - r)^2
    (alpha = beta = 1 beyond Lambda = 2 + sqrt 2), floored by the least-squares start of the (n + 1)-th scan."""
    sr, sb = sp.sigma_range_m + sp.sigma_range_frac * rng, rng * sp.sigma_bearing_rad
    lam = TRACK_ACCEL * dt * dt / max(math.sqrt(0.5 * (sr * sr + sb * sb)), 1e-9)
    if lam >= 2.0 + math.sqrt(2.0):
        a = b = 1.0
    else:
        r = (4.0 + lam - math.sqrt(8.0 * lam + lam * lam)) / 4.0
        a, b = 1.0 - r * r, 2.0 * (1.0 - r) ** 2
    m = n + 1.0
    a, b = max(2.0 * (2.0 * m - 1.0) / (m * (m + 1.0)), a), max(6.0 / (m * (m + 1.0)), b)
    q = p + v * dt
    return q + a * (z - q), v + b / dt * (z - q)


class ScannerReference:
    """The scanner-mode observation re-derived in numpy from ``batch.sensing.out`` and the follower's own pose:
    the leader pose of the last scan that saw it (earth frame), and the entries of the last scan (leader + the
    K nearest followers) as alpha-beta tracks in the earth frame (:func:`track_step`; a vehicle not in the scan
    before starts a track at its scan, velocity unknown), predicted to the current time."""

    def __init__(self, B, N, K, sp):
        self.K = K
        self.sp = sp
        self.lead = np.zeros((B, N, 3))
        self.lead_t = np.zeros((B, N))
        self.lead_ok = np.zeros((B, N), dtype=bool)
        self.scan_t = np.full((B, N), -np.inf)
        self.entries = [[[] for _ in range(N)] for _ in range(B)]  # (id, range, earth pos, earth vel, scans)

    def reset(self, mask):
        self.lead_ok[mask] = False
        self.scan_t[mask] = -np.inf
        for b in np.flatnonzero(mask):
            self.entries[b] = [[] for _ in self.entries[b]]

    def update(self, batch):
        out, t = batch.sensing.out, batch.t
        own = vehicles(batch.y)[:, 1:]
        for b, j in zip(*np.nonzero(out.scan_t == t[:, None])):
            xj, yj, pj = own[b, j, :3]

            def earth(m, xj=xj, yj=yj, pj=pj):
                ex, ey = to_earth(m[3], m[4], pj)
                return np.array([xj + ex, yj + ey])

            seen = []
            if out.leader_valid[b, j]:
                self.lead[b, j] = (*earth(out.leader[b, j]), wrap(pj + out.leader[b, j, 2]))
                self.lead_t[b, j], self.lead_ok[b, j] = t[b], True
                seen.append((0, out.leader[b, j, 0], earth(out.leader[b, j])))
            for k in range(out.nbr.shape[2]):
                if out.nbr_valid[b, j, k]:
                    seen.append((1 + out.nbr_id[b, j, k], out.nbr[b, j, k, 0], earth(out.nbr[b, j, k])))
            prev = {e[0]: e for e in self.entries[b][j]}
            dt = t[b] - self.scan_t[b, j]
            entries = []
            for vid, r, z in seen:
                if vid in prev:
                    _, _, p0, v0, n0 = prev[vid]
                    p, v = track_step(p0, np.zeros(2) if v0 is None else v0, n0, z, dt, r, self.sp)
                    entries.append((vid, r, p, v, n0 + 1))
                else:
                    entries.append((vid, r, z, None, 1))
            self.entries[b][j] = entries
            self.scan_t[b, j] = t[b]

    def neighbours(self, batch):
        own = vehicles(batch.y)[:, 1:]
        ev = earth_velocity(own)
        B, N = own.shape[:2]
        out = np.zeros((B, N, self.K, NBW))
        self.ids = np.full((B, N, self.K), -1)  # the vehicle in each slot (0 the leader, 1 + m follower m)
        for b in range(B):
            for j in range(N):
                near = sorted(self.entries[b][j], key=lambda e: e[1])[: self.K]  # stable: leader first on ties
                age = batch.t[b] - self.scan_t[b, j]
                for k, (vid, _, p, v, _) in enumerate(near):
                    p = p if v is None else p + v * age
                    out[b, j, k, :2] = to_body(p[0] - own[b, j, 0], p[1] - own[b, j, 1], own[b, j, 2])
                    if v is not None:
                        out[b, j, k, 2:4] = to_body(v[0] - ev[b, j, 0], v[1] - ev[b, j, 1], own[b, j, 2])
                    out[b, j, k, 4:] = (vid == 0, 1.0)
                    self.ids[b, j, k] = vid
        return np.clip(out, -NB_HIGH, NB_HIGH)


@pytest.mark.parametrize("mode", ["scanner", "scanner+acoustic"])
@pytest.mark.parametrize("scanner", [{}, LIMITED], ids=["default", "limited"])
def test_scanner_leader_estimate_and_neighbours(mode, scanner):
    """Entries 0-4 and 11-15, 17 from the last scan that saw the leader (numpy, from batch.sensing.out and the
    follower's pose at that scan), re-expressed at every step in the follower's current frame (held between
    scans), pose age = t - that scan; velocities 8-10 and 16, 18 from the last message ("scanner+acoustic") or 0;
    the neighbour block from the tracks of the scanned vehicles."""
    K = 3
    batch = make_batch("random", 3, n_neighbours=K, sensing={"mode": mode, "scanner": scanner},
                       random={"n_followers": 5})  # fmt: skip
    ref = ScannerReference(batch.num_envs, batch.n, K, batch.config.sensing.scanner)
    ages, stale = [], 0
    for reset in run(batch, 400):
        ref.reset(reset)
        ref.update(batch)
        out, t, obs = batch.sensing.out, batch.t, batch.obs
        own = vehicles(batch.y)[:, 1:]
        have = out.have_msg if mode == "scanner+acoustic" else np.zeros_like(ref.lead_ok)
        lead_r = np.where(have, out.msg[..., 5], 0.0)
        want = leader_entries(ref.lead, ref.lead_ok, lead_r, own, slot_array(batch), t, batch.gains.a)
        want[..., 8:11] = np.where(have[..., None], out.msg[..., 3:6], 0.0)
        assert_entries(obs, want, list(range(15)))
        np.testing.assert_allclose(obs[..., 15], np.where(ref.lead_ok, t[:, None] - ref.lead_t, 0.0), atol=1e-5)
        np.testing.assert_allclose(obs[..., 16], np.where(have, t[:, None] - out.msg_sent_t, 0.0), atol=1e-5)
        np.testing.assert_array_equal(obs[..., 17], ref.lead_ok)
        np.testing.assert_array_equal(obs[..., 18], have)
        np.testing.assert_allclose(neighbour_block(obs, K), ref.neighbours(batch), atol=1e-4, rtol=1e-5)
        np.testing.assert_array_equal(batch.perceived.nb_id, ref.ids)
        ages.append(obs[..., 15][ref.lead_ok])
        stale += int(((out.scan_t < t[:, None]) & ref.lead_ok).sum())
    ages = np.concatenate(ages)
    assert stale > 0 and ages.max() > 0  # held values were checked, not only fresh scans
    if not scanner:  # the leader is always in view: the age cycles through one scan period
        assert ages.max() == pytest.approx(0.2 - DT, abs=1e-5)
    else:  # out of view at times: the age runs past the scan period
        assert ages.max() > 0.5


def test_scanner_noise_statistics_through_the_env():
    """Scanned positions (the scanner's output in the env, batch.sensing.out: the measurements the neighbour
    tracks are fed with) minus the true ones: range error ~ N(0, sigma_range_m + sigma_range_frac * range),
    bearing error ~ N(0, sigma_bearing), leader relative heading (observation entries 3-4) ~ N(0,
    sigma_heading); over ~1.5e5 samples of 256 envs, near and far ranges separately."""
    sc = {"sigma_range_m": 0.02, "sigma_range_frac": 0.03, "sigma_bearing_rad": float(np.deg2rad(2.0)),
          "sigma_heading_rad": float(np.deg2rad(4.0)), "rate_hz": 1.0 / DT}  # fmt: skip
    # K = 8 >= the 5 other vehicles: every visible one is reported, no selection by the noisy range
    cfg = EnvConfig(scenario="random", random={"n_followers": 5, "rho_range": (2.0, 12.0)}, n_neighbours=8,
                    sensing={"mode": "scanner", "scanner": sc}, **CALM)  # fmt: skip
    batch = FormationBatch(cfg, num_envs=256)
    batch.reset(seed=3)
    z_r, z_b, rho_all, z_h = [], [], [], []
    for _ in range(30):
        batch.step(np.zeros((256, 5, 3)))
        out, t = batch.sensing.out, batch.t
        assert (out.scan_t == t[:, None]).all()
        V = vehicles(batch.y)
        own = V[:, 1:]
        assert out.leader_valid.all()
        # the leader's entry first, then the followers' (id 1 + m), as the tracks are keyed
        meas = np.concatenate([out.leader[:, :, None], out.nbr], axis=2)  # (B, N, 1 + K, 5)
        fid = np.concatenate([np.zeros(out.nbr_id.shape[:2] + (1,), dtype=int), out.nbr_id + 1], axis=2)
        used = np.concatenate([out.leader_valid[..., None], out.nbr_valid], axis=2)
        assert used.sum(-1).min() == 5  # all 5 other vehicles (the leader, 4 followers) were in view
        tgt = np.take_along_axis(V[:, None], np.maximum(fid, 0)[..., None], axis=2)  # (B, N, 1 + K, 6)
        tx, ty = to_body(tgt[..., 0] - own[:, :, None, 0], tgt[..., 1] - own[:, :, None, 1], own[:, :, None, 2])
        rho = np.hypot(tx, ty)
        sig = sc["sigma_range_m"] + sc["sigma_range_frac"] * rho
        z_r.append(((meas[..., 0] - rho) / sig)[used])
        z_b.append((wrap(meas[..., 1] - np.arctan2(ty, tx)) / sc["sigma_bearing_rad"])[used])
        rho_all.append(rho[used])
        psi = np.arctan2(batch.obs[..., 3], batch.obs[..., 4]).astype(float)
        z_h.append(wrap(psi - (V[:, :1, 2] - own[..., 2])).ravel() / sc["sigma_heading_rad"])
    z_r, z_b, rho, z_h = map(np.concatenate, (z_r, z_b, rho_all, z_h))
    assert z_r.size >= 1.5e5 and rho.min() < 3.0 and rho.max() > 10.0
    for z in (z_r, z_b):
        assert abs(z.mean()) < 4.0 / math.sqrt(z.size)
        assert z.std() == pytest.approx(1.0, abs=0.015)
    for band in (rho < 4.0, rho > 8.0):  # the range-proportional term: right near and far
        assert band.sum() > 2e4
        assert z_r[band].std() == pytest.approx(1.0, abs=0.03)
    assert abs(z_h.mean()) < 4.0 / math.sqrt(z_h.size)
    assert z_h.std() == pytest.approx(1.0, abs=0.03)


# ---------------------------------------------------------------------------------------------- acoustic link
@pytest.mark.parametrize("mode", ["acoustic", "scanner+acoustic"])
@pytest.mark.parametrize("latency", [0.0, 0.37])
def test_message_arrival_time_through_the_env(mode, latency):
    """A message sent at t_s (every msg_period_s from the reset) arrives at the first control step t >=
    t_s + range(t_s) / sound_speed + packet_s + latency_s; the observation then holds the leader's state at t_s
    (velocities 8-10; under "acoustic" the pose too) and its age t - t_s. No loss: every message arrives."""
    ac = {"sound_speed": 20.0, "packet_s": 0.3, "latency_s": latency, "msg_period_s": 2.0, "loss": 0.0}
    batch = make_batch("random", 6, sensing={"mode": mode, "acoustic": ac}, **CALM)
    period = int(round(ac["msg_period_s"] / DT))
    hist, got = [], set()
    prev_age = prev_valid = None
    for k, reset in enumerate(run(batch, 800, scale=0.6)):
        assert k == 0 or not reset.any()
        hist.append(batch.y.copy())
        obs, out, t = batch.obs, batch.sensing.out, batch.t
        age, valid = obs[..., 16].astype(float), obs[..., 18] == 1
        np.testing.assert_array_equal(valid, out.have_msg)
        np.testing.assert_allclose(age, out.msg_age, atol=1e-5)
        if mode == "acoustic":
            np.testing.assert_array_equal(obs[..., 15:18:2], obs[..., 16:19:2])  # pose and velocities: one message
        if k:
            new = valid & (~prev_valid | (age < prev_age + DT / 2))
            for b, j in zip(*np.nonzero(new)):
                s = int(round((t[b] - age[b, j]) / DT))  # the send step
                assert s % period == 0 and abs(t[b] - age[b, j] - s * DT) < 1e-5
                lead, fol = hist[s][b, :6], hist[s][b, 6 + 6 * j : 12 + 6 * j]
                delay = math.hypot(fol[0] - lead[0], fol[1] - lead[1]) / ac["sound_speed"] + ac["packet_s"] + latency
                assert k == s + math.ceil((delay - TIME_TOL) / DT), (b, j, s, k, delay)
                np.testing.assert_allclose(obs[b, j, 8:11], lead[3:6], atol=1e-6)
                got.add((b, j, s))
        # the whole formation block from the message's leader pose and rate (acoustic) or its rate only
        if mode == "acoustic" and valid.any():
            s_idx = np.round(out.msg_sent_t / DT).astype(int)  # the send step
            lead = np.array([[hist[s_idx[b, j]][b, :3] for j in range(batch.n)] for b in range(batch.num_envs)])
            r = np.where(valid, out.msg[..., 5], 0.0)
            want = leader_entries(lead, valid, r, vehicles(batch.y)[:, 1:], slot_array(batch), t, batch.gains.a)
            assert_entries(obs, want, [0, 1, 2, 3, 4, 11, 12, 13, 14])
        prev_age, prev_valid = age, valid
    last = len(hist) - 1
    sent = {(b, j, s) for b in range(batch.num_envs) for j in range(batch.n) for s in range(0, last - 120, period)}
    assert sent <= got and len(sent) >= 6 * 4 * 6


def _reception_table(loss, burst, B=256, n_bcast=40):
    """(B, N, n_bcast) bool: broadcast k reached follower j of env b, read from the observations' leader_vel_age."""
    ac = {"msg_period_s": 0.2, "packet_s": 0.1, "loss": loss, "burst": burst}
    cfg = EnvConfig(scenario="random", random={"n_followers": 5}, sensing={"mode": "acoustic", "acoustic": ac}, **CALM)
    batch = FormationBatch(cfg, num_envs=B)
    batch.reset(seed=11)
    got = np.zeros((B, 5, n_bcast), dtype=bool)
    prev_age, prev_valid = batch.obs[..., 16].astype(float), batch.obs[..., 18] == 1
    for _ in range(int(round((n_bcast * 0.2 + 0.2) / DT))):
        _, _, term, trunc, _ = batch.step(np.zeros((B, 5, 3)))
        assert not (term | trunc).any()
        age, valid = batch.obs[..., 16].astype(float), batch.obs[..., 18] == 1
        new = valid & (~prev_valid | (age < prev_age + DT / 2))
        b, j = np.nonzero(new)
        k = np.round((batch.t[b] - age[b, j]) / 0.2).astype(int)
        assert (age[b, j] > 0.1).all() and (age[b, j] < 0.2).all()  # packet + travel, one message at a time
        keep = k < n_bcast
        got[b[keep], j[keep], k[keep]] = True
        prev_age, prev_valid = age, valid
    return got


@pytest.mark.parametrize("loss", [0.1, 0.35])
def test_iid_loss_rate_through_the_env(loss):
    """The fraction of broadcasts lost over 256 envs x 5 followers x 40 broadcasts is ``loss`` within 4 binomial
    standard deviations, and a loss does not make the next one likelier."""
    got = _reception_table(loss, None)
    n = got.size
    rate = 1.0 - got.mean()
    assert abs(rate - loss) < 4.0 * math.sqrt(loss * (1 - loss) / n)
    lost = ~got
    after_loss = lost[..., 1:][lost[..., :-1]]
    assert abs(after_loss.mean() - loss) < 4.0 * math.sqrt(loss * (1 - loss) / after_loss.size)


@pytest.mark.parametrize("loss", [0.1, 0.3])
def test_burst_loss_rate_through_the_env(loss):
    """burst=True (Gilbert-Elliott, stationary start): mean loss ``loss`` (tolerance from the per-channel spread:
    losses are correlated along a channel, independent across channels); P(lost | previous lost) = (1 -
    p_bad_to_good) loss_in_bad = 0.4 with the default channel shape, well above ``loss``."""
    got = _reception_table(loss, True)
    per_channel = 1.0 - got.reshape(-1, got.shape[-1]).mean(-1)
    se = per_channel.std(ddof=1) / math.sqrt(per_channel.size)
    assert abs(per_channel.mean() - loss) < 4.0 * se
    lost = ~got
    after_loss = lost[..., 1:][lost[..., :-1]]
    assert after_loss.mean() == pytest.approx(0.8 * 0.5, abs=0.05)


# ---------------------------------------------------------------------------------------------- global state
def _expected_state(batch):
    V = vehicles(batch.y)
    B, N = V.shape[0], V.shape[1] - 1
    want = np.zeros((B, 12 + 11 * N))
    want[:, 0] = batch.t
    want[:, 1:7] = V[:, 0]
    for b in range(B):
        want[b, 7:12] = batch.scenarios[b].path.reference(batch.t[b])[:5]
        want[b, 12 + 6 * N : 12 + 8 * N] = slot_points(*V[b, 0, :3], slot_array(batch)[b], batch.t[b]).ravel()
    want[:, 12 : 12 + 6 * N] = V[:, 1:].reshape(B, -1)
    want[:, 12 + 8 * N :] = batch.errors.reshape(B, -1)
    return want


def _assert_state(got, want):
    assert got.dtype == np.float32 and got.shape == want.shape
    g = got.astype(float)
    g[:, 9] = want[:, 9] + wrap(g[:, 9] - want[:, 9])  # the path heading: any branch
    np.testing.assert_allclose(g, want, rtol=2e-6, atol=2e-5)


@pytest.mark.parametrize("mode", ["ideal", "scanner+acoustic"])
def test_global_state_against_numpy(mode):
    """Every entry of batch.state() from batch.y, batch.t, the slot points, the path reference and the true
    errors; in state_space; independent of the sensing mode (the state is the truth)."""
    batch = make_batch("random", 4, sensing=mode, random={"n_followers": 3, "time_varying_prob": 0.5})
    space = state_space(3)
    for _ in run(batch, 300):
        s = batch.state()
        _assert_state(s, _expected_state(batch))
        assert all(space.contains(row) for row in s)
        np.testing.assert_array_equal(s[:, 12 + 8 * 3 :], batch.errors.reshape(4, -1).astype(np.float32))


def test_global_state_of_every_view():
    env = auvform_env.parallel_env("F2-five", sensing="scanner")
    env.reset(seed=0)
    for _ in range(50):
        env.step({a: env.action_space(a).sample() for a in env.agents})
    s = env.state()
    assert s.shape == (12 + 11 * 5,) and env.state_space.contains(s)
    _assert_state(s[None], _expected_state(env.batch))

    genv = gym.make("AUVFormation-v0", sensing="acoustic")
    genv.reset(seed=1)
    genv.step(genv.action_space.sample())
    s = genv.unwrapped.state()
    assert s.shape == (23,) and state_space(1).contains(s)
    _assert_state(s[None], _expected_state(genv.unwrapped.batch))

    venv = gym.make_vec("AUVFormation-v0", num_envs=5, vectorization_mode="vector_entry_point", sensing="scanner")
    venv.reset(seed=2)
    for _ in range(20):
        venv.step(venv.action_space.sample())
    s = venv.state()
    assert s.shape == (5, 23) and all(venv.single_state_space.contains(row) for row in s)
    _assert_state(s, _expected_state(venv.batch))
    venv.close()


# ---------------------------------------------------------------------------------------------- determinism
def _record(mode, seed, steps=520, act_seed=5):
    env = auvform_env.parallel_env("random", random={"n_followers": 3}, sensing=mode)
    rng = np.random.default_rng(act_seed)
    obs, _ = env.reset(seed=seed)
    rec = [np.stack(list(obs.values())), env.state()]
    for _ in range(steps):
        if not env.agents:
            obs, _ = env.reset()
            rec += [np.stack(list(obs.values())), env.state()]
            continue
        obs, rew, *_ = env.step({a: rng.uniform(-1.3, 1.3, 3) for a in env.agents})
        rec += [np.stack(list(obs.values())), np.array(list(rew.values())), env.state()]
    return rec


@pytest.mark.parametrize("mode", MODES)
def test_determinism_with_sensing(mode):
    """Same seed and actions: bit-identical observations, rewards and states over 520 steps; another seed differs."""
    a, b, c = _record(mode, 4), _record(mode, 4), _record(mode, 5)
    assert len(a) == len(b) and all(x.tobytes() == y.tobytes() for x, y in zip(a, b))
    assert a[0].tobytes() != c[0].tobytes()
    # batched too: a FormationBatch of 3 envs with auto-reset
    runs = [make_batch("random", 3, sensing=mode) for _ in range(2)]
    for _ in zip(run(runs[0], 500), run(runs[1], 500)):
        assert runs[0].obs.tobytes() == runs[1].obs.tobytes()
        assert runs[0].state().tobytes() == runs[1].state().tobytes()


@pytest.mark.parametrize("mode", MODES[1:])
def test_sensing_does_not_change_the_scenarios_drawn(mode):
    """With the same seed, sensing on draws the same random scenarios (initial state, slots) as ideal sensing, and
    the same actions give the same true trajectory, resets included."""
    ideal, sensed = make_batch("random", 4), make_batch("random", 4, sensing=mode)
    early, t_end = 0, ideal.t
    for m1, m2 in zip(run(ideal, 1600), run(sensed, 1600)):
        np.testing.assert_array_equal(m1, m2)
        assert ideal.y.tobytes() == sensed.y.tobytes()
        if m1.any():
            assert [s.name for s in ideal.scenarios] == [s.name for s in sensed.scenarios]
            np.testing.assert_array_equal(slot_array(ideal), slot_array(sensed))
            early += int((t_end[m1] < 29.0).any())
        t_end = ideal.t.copy()
    assert early > 0  # some envs were reset mid-episode (formation lost), not only at the end
    g1, g2 = (gym.make("AUVFormation-v0", sensing=m) for m in ("ideal", mode))
    i1, i2 = g1.reset(seed=9)[1], g2.reset(seed=9)[1]
    assert i1 == i2 and g1.unwrapped.batch.y.tobytes() == g2.unwrapped.batch.y.tobytes()


@pytest.mark.parametrize("mode", MODES[1:])
def test_pickle_round_trip_with_sensing(mode):
    """A batch pickled mid-run (messages in flight, held scans, partly used noise blocks) continues bit for bit."""
    import pickle

    batch = make_batch("random", 3, sensing=mode, duration=4.0)
    steps = run(batch, 900)
    for _ in range(170):
        next(steps)
    if batch.done.any():
        batch.reset_envs(batch.done)
    clone = pickle.loads(pickle.dumps(batch))
    rng = np.random.default_rng(4)
    for _ in range(500):
        a = rng.uniform(-1, 1, (3, batch.n, 3))
        o1, r1, t1, u1, _ = batch.step(a.copy())
        o2, r2, t2, u2, _ = clone.step(a.copy())
        assert o1.tobytes() == o2.tobytes() and r1.tobytes() == r2.tobytes()
        assert batch.state().tobytes() == clone.state().tobytes()
        if (t1 | u1).any():
            batch.reset_envs(t1 | u1)
            clone.reset_envs(t1 | u1)
            assert batch.obs.tobytes() == clone.obs.tobytes()


@pytest.mark.parametrize("mode", MODES)
def test_parallel_perception_kernel_equals_serial(mode, monkeypatch):
    """The parallel build of the fused perception kernel (true-state errors, sensors, layout 2; chunks of envs, any
    chunk count, any thread count) keeps the same buffers as the serial one that a small batch uses: a regression
    test of the lost writes to NamedTuple arrays inside numba's prange (leader estimates were never held in batches
    of >= 64 envs on 2 threads)."""
    import pickle

    from auvform_env import perceive as P

    def buffers(b):
        recs = (b.perceived, b.seen, b.sensing.out, b.sensing.state, b.sensing.noise)
        return [(type(r).__name__, f, a.tobytes()) for r in recs for f, a in zip(r._fields, r)]

    serial = make_batch("random", 6, sensing=mode, random={"n_followers": 4})
    serial.reset(seed=0)
    twins = {c: pickle.loads(pickle.dumps(serial)) for c in (2, 5)}
    resets = 0
    monkeypatch.setattr(P, "PARALLEL_MIN_ENVS", 1)
    rng = np.random.default_rng(11)
    for k in range(300):
        a = rng.uniform(-1, 1, (serial.num_envs, serial.n, 3))
        with monkeypatch.context() as m:
            m.setattr(P, "PARALLEL_MIN_ENVS", 10**9)  # the serial build
            _, _, term, trunc, _ = serial.step(a.copy())
            ended = term | trunc
            if ended.any():
                serial.reset_envs(ended)
                resets += 1
        for chunks, twin in twins.items():
            monkeypatch.setattr(P, "get_num_threads", lambda c=chunks: c)
            twin.step(a.copy())
            if ended.any():
                twin.reset_envs(ended)
            assert buffers(twin) == buffers(serial), (chunks, k)
    assert resets > 0  # the reset path was compared too


def test_parallel_outcome_equals_serial(monkeypatch):
    """The parallel build of the reward / cost / ends kernel (large batches) returns what the serial one does, step
    by step and through resets, with collisions and near misses (random actions) in the run."""
    import pickle

    from auvform_env import outcome as O

    serial = make_batch("random", 6, random={"n_followers": 4})
    serial.reset(seed=3)
    twins = {c: pickle.loads(pickle.dumps(serial)) for c in (2, 5)}
    monkeypatch.setattr(O, "PARALLEL_MIN_ENVS", 1)
    rng = np.random.default_rng(5)
    ends = costly = 0
    for k in range(400):
        a = rng.uniform(-1, 1, (serial.num_envs, serial.n, 3))
        with monkeypatch.context() as m:
            m.setattr(O, "PARALLEL_MIN_ENVS", 10**9)  # the serial build
            want = serial.step(a.copy())
        ended = want[2] | want[3]
        ends += int(ended.sum())
        costly += int((want[4]["cost"] > 0).sum())
        for chunks, twin in twins.items():
            monkeypatch.setattr(O, "get_num_threads", lambda c=chunks: c)
            got = twin.step(a.copy())
            for x, y in zip(got[1:4], want[1:4]):
                assert np.array_equal(x, y), (chunks, k)
            for key in ("reward_position", "reward_heading", "reward_action", "U2", "cost", "numerical_error",
                        "formation_lost", "collision"):  # fmt: skip
                assert np.array_equal(got[4][key], want[4][key]), (key, chunks, k)
            if ended.any():
                twin.reset_envs(ended)
        if ended.any():
            serial.reset_envs(ended)
    assert ends > 0 and costly > 0  # ends and costs were compared, not only zeros


@pytest.mark.parametrize("mode", ["scanner", "scanner+acoustic"])
def test_noise_block_size_changes_nothing(mode):
    """The batch sizes the sensors' pre-drawn noise blocks by B N^2 (batch.noise_block: 64 scans when small, down to
    2 within NOISE_BUDGET); any size gives the same run bit for bit."""
    from auvform_env.batch import NOISE_BUDGET, noise_block
    from auvform_env.sensing import RESERVE, Sensing

    assert noise_block(1024, 5) == 64 and noise_block(1024, 16) == 10 and noise_block(1024, 64) == RESERVE
    assert 1024 * noise_block(1024, 16) * 3 * 16 * 16 * 8 <= NOISE_BUDGET
    runs = [make_batch("random", 3, sensing=mode, random={"n_followers": 4}) for _ in range(2)]
    assert runs[0].sensing.noise.normal.shape[1] == 64
    b = runs[1]
    b.sensing = Sensing(b.sensing.spec, b.num_envs, b.n, b.config.control_dt, block=RESERVE)
    for _ in zip(run(runs[0], 600), run(runs[1], 600)):
        assert runs[0].obs.tobytes() == runs[1].obs.tobytes()


# ---------------------------------------------------------------------------------------------- bad values
BAD = [("obs_layout", v, ["obs_layout"]) for v in (0, 3, "2", 1.5, True)]
BAD += [("n_neighbours", v, ["n_neighbours"]) for v in (-1, 65, 2.5, "3", True)]
BAD += [("sensing", "sonar", ["sensing", "scanner+acoustic"]), ("sensing", 3, ["sensing"]),
        ("sensing", {"mode": "x"}, ["sensing", "mode"]), ("sensing", {"bogus": 1}, ["sensing", "bogus"]),
        ("sensing", {"scanner": {"rate_hz": -1}}, ["sensing", "rate_hz"])]  # fmt: skip
MAKERS = {
    "EnvConfig": lambda **o: EnvConfig(**o),
    "parallel_env": lambda **o: auvform_env.parallel_env("F1", **o),
    "gym.make": lambda **o: gym.make("AUVFormation-v0", **o),
    "make_vec": lambda **o: gym.make_vec("AUVFormation-v0", num_envs=2, vectorization_mode="vector_entry_point", **o),
}


@pytest.mark.parametrize("maker", MAKERS)
@pytest.mark.parametrize("option,value,words", BAD, ids=[f"{o}={v!r}" for o, v, _ in BAD])
def test_bad_perception_options_name_the_option(option, value, words, maker):
    with pytest.raises(ValueError) as exc:
        MAKERS[maker](**{option: value})
    msg = str(exc.value)
    for w in words:
        assert w in msg, msg
    if not isinstance(value, dict):
        assert repr(value) in msg, msg


# ---------------------------------------------------------------------------------------------- never NaN
@pytest.mark.parametrize("kind", ["forces", "nan", "huge"])
@pytest.mark.parametrize("mode", MODES)
def test_no_nan_in_observations_after_blow_up(mode, kind):
    """A numerical blow-up (force mode, 1e5 N per action unit on a 0.1 s RK4 step; or a NaN or a 1e200 written into
    one follower's state): the observation stays finite and in the observation space, the state finite and in
    state_space, the step is flagged numerical_error (and terminated), and the env resets cleanly."""
    cfg = EnvConfig(scenario="random", random={"n_followers": 3}, action_mode="force", action_scale=(1e5,) * 3,
                    control_dt=0.1, substeps=1, n_neighbours=3, sensing=mode, **CALM)  # fmt: skip
    batch = FormationBatch(cfg, 4)
    batch.reset(seed=0)
    space, sspace = cfg.layout.space(), state_space(3)
    rng = np.random.default_rng(0)
    flagged = np.zeros(4, dtype=bool)
    for k in range(200):
        scale = 1.0 if kind == "forces" else 0.0
        if kind != "forces" and k == 12:  # after the sensors hold a few scans and messages
            batch.y[1:, 6 + 6 * (k % 3)] = np.nan if kind == "nan" else 1e200
        obs, rew, term, trunc, info = batch.step(rng.uniform(-scale, scale, (4, 3, 3)))
        assert np.isfinite(obs).all() and all(space.contains(o) for o in obs.reshape(-1, obs.shape[-1]))
        s = batch.state()
        assert np.isfinite(s).all() and all(sspace.contains(row) for row in s)
        assert np.isfinite(rew).all()
        np.testing.assert_array_equal(info["numerical_error"] & ~term, False)
        flagged |= info["numerical_error"]
        if term.any() or trunc.any():
            batch.reset_envs(term | trunc)
            assert np.isfinite(batch.obs).all() and np.isfinite(batch.state()).all()
        if flagged.all() if kind == "forces" else flagged[1:].all():
            break
    assert flagged.all() if kind == "forces" else (flagged.tolist() == [False, True, True, True])
