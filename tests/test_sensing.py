"""Sensing models (auvform_env/sensing.py): noise statistics, scanner hold and masks, acoustic delay and loss,
Gilbert-Elliott bursts, determinism, validation of every option."""

import math

import numpy as np
import pytest

from auvform_env.sensing import (
    RESERVE,
    TIME_TOL,
    AcousticParams,
    GilbertElliott,
    ScannerParams,
    Sensing,
    SensingSpec,
)

DT = 0.02


def make(mode, B, N, scanner=None, acoustic=None, seed=0, block=16, dt=DT):
    """Sensors of B envs (the modem without its launch sync, the default, unless asked)."""
    acoustic = acoustic or {}
    spec = SensingSpec.from_options({"mode": mode, "scanner": scanner or {}, "acoustic": acoustic})
    s = Sensing(spec, B, N, dt, block=block)
    ss = np.random.SeedSequence(seed)
    s.seed([np.random.default_rng(c) for c in ss.spawn(B)])
    return s


def state(B, N, leader=(0.0, 0.0, 0.0), followers=()):
    """(B, 6 + 6N) with the leader pose and follower poses (x, y, phi) given (broadcast over B)."""
    y = np.zeros((B, 6 + 6 * N))
    y[:, 0:3] = leader
    for j, f in enumerate(followers):
        y[:, 6 + 6 * j : 9 + 6 * j] = f
    return y


def moving(B, N, k, seed=1):
    """A deterministic, env-dependent moving formation at step k (leader on a circle, followers around it)."""
    rng = np.random.default_rng(seed)
    off = rng.uniform(-8, 8, size=(B, N, 2))
    t = k * DT
    y = np.zeros((B, 6 + 6 * N))
    y[:, 0], y[:, 1], y[:, 2] = 10 * np.cos(0.1 * t), 10 * np.sin(0.1 * t), 0.1 * t + np.pi / 2
    y[:, 3], y[:, 5] = 1.0, 0.1
    for j in range(N):
        y[:, 6 + 6 * j] = y[:, 0] + off[:, j, 0] + 0.3 * np.sin(t + j)
        y[:, 7 + 6 * j] = y[:, 1] + off[:, j, 1]
        y[:, 8 + 6 * j] = 0.1 * t + 0.2 * j
    return y


def snapshot(s):
    return {f: getattr(s.out, f).copy() for f in s.out._fields}


# ---------------------------------------------------------------------------------------------- noise
@pytest.mark.parametrize("d", [2.0, 25.0])
def test_scanner_noise_statistics(d):
    """Range error ~ N(0, 0.05 + 0.01 d), bearing ~ N(0, 1 deg), heading ~ N(0, sigma_heading): >= 1e5 samples."""
    B, N, n_scans = 10000, 2, 5
    p = ScannerParams()
    s = make("scanner", B, N, scanner={"rate_hz": 1.0 / DT})
    ph = math.pi / 3  # follower heading; the leader straight ahead at d, heading 0
    fol = [(-d * math.cos(ph), -d * math.sin(ph), ph)] * N
    y = state(B, N, followers=fol)
    t = np.zeros(B)
    rs, bs, hs = [], [], []
    s.reset(t, y)
    for _ in range(n_scans):
        t += DT
        s.step(t, y)
        assert s.out.leader_valid.all()
        rs.append(s.out.leader[..., 0].ravel() - d)
        bs.append(s.out.leader[..., 1].ravel())
        hs.append(s.out.leader[..., 2].ravel() + ph)  # true relative heading 0 - ph
    n = B * N * n_scans
    assert n >= 1e5
    for err, sigma in (
        (np.concatenate(rs), p.sigma_range_m + p.sigma_range_frac * d),
        (np.concatenate(bs), p.sigma_bearing_rad),
        (np.concatenate(hs), p.sigma_heading_rad),
    ):
        assert abs(err.mean()) < 4 * sigma / math.sqrt(n)
        assert abs(err.std() / sigma - 1) < 0.05
    # the position in the follower frame is the polar point of the noisy range and bearing
    ld = s.out.leader
    np.testing.assert_allclose(ld[..., 3], ld[..., 0] * np.cos(ld[..., 1]), atol=1e-12)
    np.testing.assert_allclose(ld[..., 4], ld[..., 0] * np.sin(ld[..., 1]), atol=1e-12)


def test_neighbour_noise_is_the_same_model():
    B, N = 20000, 3
    s = make("scanner", B, N, scanner={"rate_hz": 1.0 / DT, "n_neighbours": 2})
    y = state(B, N, followers=[(0.0, -5.0, 0.0), (10.0, -5.0, 0.0), (0.0, 15.0, 0.0)])
    s.reset(np.zeros(B), y)
    nb, ok, ids = s.out.nbr[:, 0], s.out.nbr_valid[:, 0], s.out.nbr_id[:, 0]  # follower 0's neighbours
    assert ok.all() and (ids[:, 0] == 1).all() and (ids[:, 1] == 2).all()  # 10 m and 20.6 m: never swapped
    sig = 0.05 + 0.01 * 10.0
    assert abs((nb[:, 0, 0] - 10).std() / sig - 1) < 0.05 and abs((nb[:, 0, 0] - 10).mean()) < 4 * sig / math.sqrt(B)
    assert abs(nb[:, 0, 1].std() / ScannerParams().sigma_bearing_rad - 1) < 0.05


# ---------------------------------------------------------------------------------------------- scanner
@pytest.mark.parametrize("fov", [2.0 * math.pi, math.radians(130.0)])
def test_scan_against_numpy(fov):
    """One scan of every follower (leader and the K nearest neighbours by measured range) equals a numpy
    computation from the true poses and the same pre-drawn normals, bit for bit: all round (visibility by range
    alone, the bearing computed only for what the scan reports) and through a 130 deg sector."""
    B, N, K, rng_max = 64, 6, 3, 9.0
    s = make("scanner", B, N, scanner={"rate_hz": 1.0 / DT, "n_neighbours": K, "fov_rad": fov, "max_range_m": rng_max})
    y = moving(B, N, 3)
    t = np.zeros(B)
    s.refill()
    g = s.noise.normal[np.arange(B), s.noise.scan_cur].reshape(B, N, N, 3)  # (follower, target, axis)
    s.reset(t, y)
    p, wrap = s.spec.scanner, lambda a: a + 2.0 * np.pi * np.floor((np.pi - a) / (2.0 * np.pi))
    pose = np.stack([y[:, 0:3]] + [y[:, 6 + 6 * k : 9 + 6 * k] for k in range(N)], axis=1)  # leader first
    n_seen = n_hidden = 0
    for j in range(N):
        xj, yj, pj = pose[:, j + 1, 0], pose[:, j + 1, 1], pose[:, j + 1, 2]
        c, sn = np.cos(pj), np.sin(pj)
        others = [0] + [1 + k for k in range(N) if k != j]  # the noise rows: leader, then followers in order
        meas = []
        for q, m in enumerate(others):
            dx, dy = pose[:, m, 0] - xj, pose[:, m, 1] - yj
            rx, ry = c * dx + sn * dy, -sn * dx + c * dy
            rho, beta = np.sqrt(rx * rx + ry * ry), np.arctan2(ry, rx)
            ok = (rho <= rng_max) & (np.abs(beta) <= 0.5 * fov)
            rm = np.maximum(rho + (p.sigma_range_m + p.sigma_range_frac * rho) * g[:, j, q, 0], 0.0)
            bm = wrap(beta + p.sigma_bearing_rad * g[:, j, q, 1])
            hm = wrap(pose[:, m, 2] - pj + p.sigma_heading_rad * g[:, j, q, 2])
            meas.append((ok, np.stack([rm, bm, hm, rm * np.cos(bm), rm * np.sin(bm)], axis=1)))
        ok0, m0 = meas[0]
        np.testing.assert_array_equal(s.out.leader_valid[:, j], ok0)
        np.testing.assert_array_equal(s.out.leader[:, j], np.where(ok0[:, None], m0, 0.0))
        for b in range(B):
            cand = sorted((meas[q][1][b, 0], q) for q in range(1, N) if meas[q][0][b])[:K]  # ties: lowest index
            for sl in range(K):
                if sl < len(cand):
                    q = cand[sl][1]
                    assert s.out.nbr_valid[b, j, sl] and s.out.nbr_id[b, j, sl] == others[q] - 1
                    np.testing.assert_array_equal(s.out.nbr[b, j, sl], meas[q][1][b])
                else:
                    assert not s.out.nbr_valid[b, j, sl] and s.out.nbr_id[b, j, sl] == -1
            n_seen += len(cand)
            n_hidden += sum(not meas[q][0][b] for q in range(1, N))
    assert n_seen > 0.3 * B * N * K and n_hidden > 0.05 * B * N * (N - 1)  # both branches exercised


@pytest.mark.parametrize("rate", [5.0, 3.0, 50.0, 100.0])
def test_scanner_zero_order_hold(rate):
    """The held scan changes only at the first control step >= each k / rate_hz, and then always."""
    B, N, steps = 2, 3, 120
    s = make("scanner", B, N, scanner={"rate_hz": rate})
    t = np.zeros(B)
    s.reset(t, moving(B, N, 0))
    prev = snapshot(s)
    scans = [0]
    for k in range(1, steps + 1):
        t += DT
        s.step(t, moving(B, N, k))
        cur = snapshot(s)
        changed = not np.array_equal(cur["leader"], prev["leader"])
        assert changed == (not np.array_equal(cur["scan_t"], prev["scan_t"]))
        if changed:
            scans.append(k)
            np.testing.assert_array_equal(s.out.scan_t, t[:, None] * np.ones((1, N)))
        prev = cur
    period = 1.0 / rate
    expected, m = [], 0
    for k in range(steps + 1):  # the first step at or after each due time (the same tolerance as the kernel)
        if k * DT >= m * period - TIME_TOL:
            expected.append(k)
            while m * period <= k * DT + TIME_TOL:
                m += 1
    assert scans == expected
    if rate == 5.0:
        assert scans[:4] == [0, 10, 20, 30]


def test_range_and_field_of_view_masks():
    fov = np.deg2rad(130)
    zero = {"sigma_range_m": 0.0, "sigma_range_frac": 0.0, "sigma_bearing_rad": 0.0, "sigma_heading_rad": 0.0}
    s = make("scanner", 1, 5, scanner={**zero, "fov_rad": fov, "max_range_m": 30.0, "n_neighbours": 4})

    def at(r, bearing_deg):  # a follower (heading 0) that sees the leader (origin) at range r, bearing b
        b = np.deg2rad(bearing_deg)
        return (-r * np.cos(b), -r * np.sin(b), 0.0)

    fol = [at(29.0, 60.0), at(10.0, 70.0), at(31.0, 0.0), at(5.0, 180.0), at(30.0, -64.0)]
    s.reset(np.zeros(1), state(1, 5, followers=fol))
    np.testing.assert_array_equal(s.out.leader_valid[0], [True, False, False, False, True])
    np.testing.assert_allclose(s.out.leader[0, 0, :2], [29.0, np.deg2rad(60.0)], atol=1e-12)
    np.testing.assert_allclose(s.out.leader[0, 4, :2], [30.0, np.deg2rad(-64.0)], atol=1e-12)
    assert (s.out.leader[0, 1:4] == 0).all()
    # neighbours: the same masks; sorted by range; slots beyond the visible ones are empty (-1)
    for j in range(5):
        xj, yj, _ = fol[j]
        vis = []
        for k in range(5):
            if k != j:
                dx, dy = fol[k][0] - xj, fol[k][1] - yj
                r, b = math.hypot(dx, dy), math.atan2(dy, dx)
                if r <= 30.0 and abs(b) <= fov / 2:
                    vis.append((r, k))
        vis.sort()
        ids = s.out.nbr_id[0, j]
        assert list(ids[: len(vis)]) == [k for _, k in vis] and (ids[len(vis) :] == -1).all()
        assert list(s.out.nbr_valid[0, j]) == [True] * len(vis) + [False] * (4 - len(vis))
        np.testing.assert_allclose(s.out.nbr[0, j, : len(vis), 0], [r for r, _ in vis], atol=1e-12)


def test_more_neighbour_slots_than_neighbours_and_none():
    s = make("scanner", 1, 2, scanner={"n_neighbours": 3})
    s.reset(np.zeros(1), state(1, 2, followers=[(-3.0, 0.0, 0.0), (-6.0, 0.0, 0.0)]))
    assert list(s.out.nbr_valid[0, 0]) == [True, False, False] and list(s.out.nbr_id[0, 0]) == [1, -1, -1]
    s0 = make("scanner", 1, 2, scanner={"n_neighbours": 0})
    s0.reset(np.zeros(1), state(1, 2, followers=[(-3.0, 0.0, 0.0), (-6.0, 0.0, 0.0)]))
    assert s0.out.nbr.shape == (1, 2, 0, 5) and s0.out.leader_valid.all()


# ---------------------------------------------------------------------------------------------- acoustic
@pytest.mark.parametrize("packet,period", [(1.0, 2.0), (3.0, 4.0), (0.37, 0.5)])
def test_message_arrives_range_over_c_plus_packet_after_sending(packet, period):
    """Delivered at the first control step >= t_send + d / c + packet_s, for several ranges (exactly)."""
    ranges = [0.0, 10.0, 750.0, 1500.0, 2999.0, 3000.0, 3001.0]
    N, c = len(ranges), 1500.0
    s = make("acoustic", 1, N, acoustic={"loss": 0.0, "packet_s": packet, "msg_period_s": period})
    y = state(1, N, followers=[(0.0, d, 0.0) for d in ranges])
    t = np.zeros(1)
    s.reset(t, y)
    steps = int(round(3.5 * period / DT)) + 300
    got = {j: [] for j in range(N)}  # (step, send time) of each new message
    last = np.full(N, -1.0)
    for k in range(1, steps + 1):
        t += DT
        s.step(t, y)
        for j in range(N):
            if s.out.have_msg[0, j] and s.out.msg_sent_t[0, j] != last[j]:
                last[j] = s.out.msg_sent_t[0, j]
                got[j].append((k, last[j]))
            if s.out.have_msg[0, j]:
                assert s.out.msg_age[0, j] == t[0] - s.out.msg_sent_t[0, j]
                np.testing.assert_array_equal(s.out.msg[0, j], y[0, :6])
            else:
                assert s.out.msg_age[0, j] == 0.0
    for j, d in enumerate(ranges):
        if d > AcousticParams().max_range_m:
            assert got[j] == [] and s.state.n_lost[0, j] == s.state.n_sent[0, j]
            continue
        assert len(got[j]) >= 3
        for m, (k, sent) in enumerate(got[j][:3]):
            k_send = math.ceil(m * period / DT - 1e-6)  # broadcasts on the control grid
            assert abs(sent - k_send * DT) < 1e-9
            due = sent + d / c + packet
            k_exp = next(i for i in range(k_send, steps + 1) if i * DT >= due - TIME_TOL)
            assert k == k_exp, (d, m, k, k_exp)
    assert (s.state.n_full == 0).all()


def broadcast_every_step(mode_acoustic, B, N, steps, seed=0):
    """Run with one broadcast per control step; return the (steps, B, N) lost indicator of each broadcast."""
    ac = {"packet_s": 0.01, "msg_period_s": DT, **mode_acoustic}
    s = make("acoustic", B, N, acoustic=ac, seed=seed)
    y = state(B, N, followers=[(3.0 * (j + 1), 0.0, 0.0) for j in range(N)])
    t = np.zeros(B)
    s.reset(t, y)
    lost = [s.state.n_lost.copy()]
    for _ in range(steps):
        t += DT
        s.step(t, y)
        lost.append(s.state.n_lost.copy())
        assert (s.state.n_sent == len(lost)).all()
    assert (s.state.n_full == 0).all()
    lost = np.diff(np.stack(lost), axis=0, prepend=0)
    in_flight = np.isfinite(s.state.fl_arr).sum(axis=2)  # the last broadcast, due 0.01 s + d / c after it
    assert (in_flight <= 1).all() and (s.state.n_recv + in_flight == s.state.n_sent - s.state.n_lost).all()
    return lost


def run_lengths(lost):
    """Mean length of runs of consecutive losses, over every (env, follower) sequence."""
    seq = lost.reshape(lost.shape[0], -1).T
    runs = []
    for row in seq:
        edges = np.diff(np.concatenate([[0], row, [0]]))
        runs.append(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))
    return np.concatenate(runs).mean()


@pytest.mark.parametrize("loss", [0.1, 0.3])
def test_iid_loss_rate(loss):
    lost = broadcast_every_step({"loss": loss}, 500, 5, 200)
    n = lost.size
    assert abs(lost.mean() - loss) < 4 * math.sqrt(loss * (1 - loss) / n)
    assert abs(run_lengths(lost) - 1 / (1 - loss)) < 0.02  # geometric runs


def test_gilbert_elliott_mean_loss_and_bursts():
    ge = GilbertElliott()
    assert ge.mean_loss == pytest.approx(0.1, abs=1e-15) and ge.pi_bad == pytest.approx(0.2)
    lost = broadcast_every_step({"burst": True}, 500, 5, 400)
    assert abs(lost.mean() - 0.1) < 0.005
    iid = broadcast_every_step({"loss": 0.1}, 500, 5, 400)
    # P(lost | previous lost): 0.1 i.i.d.; about 0.8 * 0.5 + 0.2 * (0.2 * 0.5) = 0.42 for the default channel
    cond = lambda x: (x[1:] & x[:-1]).sum() / x[:-1].sum()  # noqa: E731
    assert abs(cond(iid) - 0.1) < 0.01 and cond(lost) > 0.35
    assert run_lengths(lost) > 1.4 > 1.15 > run_lengths(iid)
    # a channel built for another mean
    g2 = GilbertElliott.for_mean_loss(0.3, p_bad_to_good=0.1, loss_in_bad=0.9, loss_in_good=0.05)
    assert g2.mean_loss == pytest.approx(0.3, abs=1e-12)
    lost2 = broadcast_every_step({"burst": {"p_good_to_bad": g2.p_good_to_bad, "p_bad_to_good": 0.1,
                                            "loss_in_bad": 0.9, "loss_in_good": 0.05}}, 500, 5, 400)  # fmt: skip
    assert abs(lost2.mean() - 0.3) < 0.02


# ---------------------------------------------------------------------------------------------- determinism
def run_moving(s, steps, resets=()):
    B, N = s.num_envs, s.n
    t = np.zeros(B)
    s.reset(t, moving(B, N, 0))
    outs = []
    for k in range(1, steps + 1):
        t += DT
        s.step(t, moving(B, N, k))
        for kr, envs in resets:
            if kr == k:
                t[envs] = 0.0
                s.reset(t, moving(B, N, k), envs)
        outs.append(snapshot(s))
    return outs


def same(a, b):
    return all(all(np.array_equal(x[f], y[f]) for f in x) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("burst", [False, True])
def test_determinism_and_independence_of_block_and_batch(burst):
    mode, B, N, steps = "scanner+acoustic", 4, 3, 400
    ac = {"burst": burst, "loss": 0.3} if not burst else {"burst": True}
    resets = ((150, np.array([1])), (260, np.array([0, 3])))
    a = run_moving(make(mode, B, N, acoustic=ac, seed=7), steps, resets)
    b = run_moving(make(mode, B, N, acoustic=ac, seed=7), steps, resets)
    assert same(a, b)
    c = run_moving(make(mode, B, N, acoustic=ac, seed=8), steps, resets)
    assert not np.array_equal(a[-1]["leader"], c[-1]["leader"])
    assert not all(np.array_equal(x["have_msg"], y["have_msg"]) for x, y in zip(a, c))
    # another block size: the same numbers (no draw is discarded at a refill)
    d = run_moving(make(mode, B, N, acoustic=ac, seed=7, block=RESERVE + 1), steps, resets)
    assert same(a, d)


def test_parallel_batch_equals_single_env_runs():
    """B = 64 (the threaded kernel) gives bit for bit what each env gives alone with its own generator."""
    mode, B, N, steps = "scanner+acoustic", 64, 3, 120
    spec = {"mode": mode, "acoustic": {"burst": True}}
    rngs = [np.random.default_rng(c) for c in np.random.SeedSequence(3).spawn(B)]
    big = Sensing(spec, B, N, DT)
    big.seed(rngs)
    outs = run_moving(big, steps)
    ys = [moving(B, N, k) for k in range(steps + 1)]
    rngs = [np.random.default_rng(c) for c in np.random.SeedSequence(3).spawn(B)]
    for b in range(0, B, 9):
        one = Sensing(spec, 1, N, DT, block=5)
        one.seed([rngs[b]])
        t = np.zeros(1)
        one.reset(t, ys[0][b : b + 1])
        for k in range(1, steps + 1):
            t += DT
            one.step(t, ys[k][b : b + 1])
            for f in one.out._fields:
                assert np.array_equal(getattr(one.out, f)[0], outs[k - 1][f][b]), (b, k, f)


def test_with_the_world_bit_identical_and_scenarios_untouched():
    from auvform_env.batch import FormationBatch
    from auvform_env.config import EnvConfig

    def run(seed):
        cfg = EnvConfig.from_options(scenario="random", random={"n_followers": 3}, duration=4.0)
        w = FormationBatch(cfg, 3)
        w.reset(seed=seed)
        before = [r.bit_generator.state for r in w._rngs]
        s = Sensing("scanner+acoustic", 3, 3, cfg.control_dt)
        s.seed(w._rngs)
        assert [r.bit_generator.state for r in w._rngs] == before  # spawning does not draw
        s.reset(w.t, w.y)
        acts = np.random.default_rng(0).uniform(-1, 1, (150, 3, 3, 3))
        out = []
        for a in acts:
            _, _, term, trunc, _ = w.step(a)
            s.step(w.t, w.y)
            if (term | trunc).any():
                w.reset_envs(term | trunc)
                s.reset(w.t, w.y, np.flatnonzero(term | trunc))
            out.append(snapshot(s))
        return out

    assert same(run(5), run(5))
    assert not same(run(5), run(6))


def test_ideal_is_a_no_op_and_seed_is_required():
    s = Sensing("ideal", 2, 2, DT)
    s.reset(np.zeros(2), state(2, 2))  # no generators needed
    assert not s.out.leader_valid.any() and not s.out.have_msg.any()
    s2 = Sensing("scanner", 2, 2, DT)
    with pytest.raises(RuntimeError, match="seed"):
        s2.reset(np.zeros(2), state(2, 2))


# ---------------------------------------------------------------------------------------------- validation
BAD_NUMBERS = [True, "1", None, math.nan, math.inf, -math.inf]
FIELDS = {
    ScannerParams: {"sigma_range_m": [-0.1], "sigma_range_frac": [-0.01, 1.5], "sigma_bearing_rad": [-1e-3, 4.0],
                    "sigma_heading_rad": [-1.0, 3.5], "max_range_m": [0.0, -1.0], "fov_rad": [0.0, 7.0, -1.0],
                    "rate_hz": [0.0, -5.0]},
    AcousticParams: {"msg_period_s": [0.0, -2.0, 0.5], "packet_s": [-1.0], "latency_s": [-0.5],
                     "sound_speed": [0.0, -1500.0], "max_range_m": [0.0, -1.0], "loss": [-0.1, 1.1]},
    GilbertElliott: {"p_good_to_bad": [-0.1, 1.5], "p_bad_to_good": [-0.1, 1.5], "loss_in_bad": [-0.5, 2.0],
                     "loss_in_good": [-0.5, 2.0]},
}  # fmt: skip
CASES = [(cls, name, v) for cls, fs in FIELDS.items() for name, vals in fs.items() for v in BAD_NUMBERS + vals]


@pytest.mark.parametrize("cls,name,value", CASES, ids=[f"{c.__name__}.{n}={v!r}" for c, n, v in CASES])
def test_bad_values_name_the_field(cls, name, value):
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}\b"):
        cls(**{name: value})


def test_bad_values_other_options():
    for v in (True, 1.5, -1, "3", None):
        with pytest.raises(ValueError, match=r"ScannerParams\.n_neighbours"):
            ScannerParams(n_neighbours=v)
    with pytest.raises(ValueError, match=r"GilbertElliott\.p_bad_to_good"):
        GilbertElliott(p_good_to_bad=0.0, p_bad_to_good=0.0)
    with pytest.raises(ValueError, match=r"AcousticParams\.burst"):
        AcousticParams(burst={"p_good_to_bad": 0.1})
    with pytest.raises(ValueError, match=r"AcousticParams\.loss"):
        AcousticParams(loss=0.2, burst=GilbertElliott())  # inconsistent mean
    with pytest.raises(ValueError, match=r"AcousticParams\.loss"):
        SensingSpec.from_options({"mode": "acoustic", "acoustic": {"loss": 0.6, "burst": True}})
    for mode in ("scan", "", None, 3, "Ideal"):
        with pytest.raises(ValueError, match=r"SensingSpec\.mode"):
            SensingSpec(mode=mode)
    with pytest.raises(ValueError, match=r"SensingSpec\.scanner"):
        SensingSpec(scanner={"rate_hz": 5})
    with pytest.raises(ValueError, match=r"SensingSpec\.acoustic"):
        SensingSpec(acoustic=3)
    with pytest.raises(ValueError, match="sensing"):
        SensingSpec.from_options(3)
    with pytest.raises(ValueError, match=r"SensingSpec\.mode"):
        SensingSpec.from_options("sonar")
    for opts, where in (({"mode": "scanner", "rate": 5}, "sensing option 'rate'"),
                        ({"scanner": {"hz": 5}}, "sensing.scanner option 'hz'"),
                        ({"acoustic": {"period": 5}}, "sensing.acoustic option 'period'"),
                        ({"acoustic": {"burst": {"p": 0.1}}}, "sensing.acoustic.burst option 'p'")):  # fmt: skip
        with pytest.raises(ValueError, match=where):
            SensingSpec.from_options(opts)
    with pytest.raises(ValueError, match=r"ScannerParams\.rate_hz"):
        SensingSpec.from_options({"mode": "scanner", "scanner": {"rate_hz": -1}})
    with pytest.raises(ValueError, match="block"):
        Sensing("scanner", 1, 1, DT, block=1)


def test_from_options_forms():
    assert SensingSpec.from_options(None) == SensingSpec() and SensingSpec().mode == "ideal"
    assert SensingSpec.from_options("acoustic").acoustic_on and not SensingSpec.from_options("acoustic").scanner_on
    sp = SensingSpec.from_options({"mode": "scanner+acoustic", "acoustic": {"burst": {"p_good_to_bad": 0.1}}})
    assert sp.acoustic.loss == pytest.approx(sp.acoustic.burst.mean_loss) and sp.scanner_on
    assert SensingSpec.from_options({"acoustic": {"burst": True, "loss": 0.2}}).acoustic.burst.mean_loss == (
        pytest.approx(0.2)
    )
    assert SensingSpec.from_options({"acoustic": {"burst": False}}).acoustic.burst is None
    assert SensingSpec.from_options(sp) is sp


def test_launch_sync_holds_the_leader_state_at_reset():
    s = make("acoustic", 2, 3, acoustic={"sync_at_start": True})
    y = moving(2, 3, 0)
    t = np.full(2, 4.0)
    s.reset(t, y)
    assert s.out.have_msg.all() and np.all(s.out.msg_sent_t == 4.0) and np.all(s.out.msg_age == 0.0)
    assert np.array_equal(s.out.msg, np.broadcast_to(y[:, None, :6], (2, 3, 6)))
    assert np.all(s.state.n_recv == 0)  # not a broadcast: the counters count the modem's messages only
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match=r"AcousticParams\.sync_at_start"):
            AcousticParams(sync_at_start=bad)
