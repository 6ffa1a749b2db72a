"""Sensing models: what a follower measures of the leader and its neighbours (option ``sensing``).

The paper assumes every follower knows the leader's exact pose and velocities (``"ideal"``, the default:
the observation is computed from the true state, nothing here runs). The other modes replace that with

- ``"scanner"``: an on-board imaging sonar gives range, bearing and relative heading of the leader and of
  the K nearest other followers (:class:`ScannerParams`): Gaussian noise, a maximum range, a field of view
  and a scan rate; between scans the last scan is held (zero-order hold). The leader's velocities are not
  measured.
- ``"acoustic"``: the leader broadcasts its state (x, y, phi, u, v, r) by acoustic modem
  (:class:`AcousticParams`) every ``msg_period_s``; a follower receives a message ``range / sound_speed +
  packet_s`` after it was sent (range at the send time) unless it is lost (i.i.d. with probability ``loss``,
  or bursty by a Gilbert-Elliott channel, :class:`GilbertElliott`). The follower holds the last message
  received and its age.
- ``"scanner+acoustic"``: both.

Timing. Everything happens on the control grid: :func:`step_sensing` is called once per control period with
the true state after the world step. A scan or a broadcast due at time T happens at the first control step
with t >= T (scans every 1 / rate_hz, broadcasts every msg_period_s, from the env's reset time); a message
due at T_a = t_send + range / c + packet_s is delivered at the first control step with t >= T_a. Times within
:data:`TIME_TOL` after a step count as at it (this absorbs the rounding of t accumulated by ``t += dt``).

Records (NamedTuples of arrays, like :mod:`auvform_env.pack`): :class:`SensingRec` (parameters, floats),
:class:`SensingState` (per env/follower buffers, the in-flight message ring), :class:`SensingNoise`
(pre-drawn random numbers), :class:`Sensed` (the outputs). :class:`Sensing` drives them for a batch.

Randomness. All noise and loss come from per-env numpy Generators, drawn *outside* the kernels into per-env
blocks of ``block`` events (scans or broadcasts) and refilled in Python only for the envs whose block runs low
(about once every ``block`` scans: no per-step Python loop over envs). Each event consumes one row of its
env's block; a refill keeps the unused rows and draws only the rest, so the numbers an env consumes are
exactly its generator's stream in order, whatever the block size, the batch size or which other envs share
the batch: reruns are bit-identical per seed. :meth:`Sensing.seed` spawns two children of each env's
generator (scanner, acoustic; ``Generator.spawn`` does not advance the parent), so turning sensing on does
not change the scenarios the env draws from its own generator, and the scanner's noise does not depend on
the acoustic settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np

from ._jit import get_num_threads, inlined, jitable, kernel, parallel_kernel, prange, renamed
from .dynamics import jit_wrap_angle

MODES = ("ideal", "scanner", "acoustic", "scanner+acoustic")
TIME_TOL = 1e-7  # s: an event due within this after a control step happens at that step
PARALLEL_MIN_ENVS = 64  # as observe.PARALLEL_MIN_ENVS: below this, thread start-up costs more than it saves
SCAN_FIELDS = ("range", "bearing", "rel_heading", "x_rel", "y_rel")  # last axis of Sensed.leader / Sensed.nbr
MSG_FIELDS = ("x", "y", "phi", "u", "v", "r")  # last axis of Sensed.msg: the leader's state when sent
N_UNIFORM = 2  # uniforms per follower per broadcast: channel-state transition, loss
RESERVE = 2  # rows one call may consume at most per block (a reset: initial channel state + first broadcast)


# ---------------------------------------------------------------------------------------------- validation
def _number(obj, name, unit, lo=None, hi=None, lo_open=False, hi_open=False):
    """A finite real (bools are not numbers) in the stated interval, else ValueError naming the field."""
    v = getattr(obj, name)
    cond = []
    if lo is not None:
        cond.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        cond.append(f"{'<' if hi_open else '<='} {hi:g}")
    what = f"{type(obj).__name__}.{name} must be a finite number {' and '.join(cond)} ({unit})"
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise ValueError(f"{what}, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ValueError(f"{what}, got {v!r}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise ValueError(f"{what}, got {v!r}")
    object.__setattr__(obj, name, float(v))


def _unknown(cls, d, where):
    allowed = [f.name for f in fields(cls)]
    for key in d:
        if key not in allowed:
            raise ValueError(f"unknown {where} option {key!r}; allowed: {allowed}")


# ---------------------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class ScannerParams:
    """An imaging sonar on each follower: range, bearing and relative heading of the vehicles it sees.

    sigma_range_m + sigma_range_frac * range (m): range noise standard deviation. 0.05 m + 1 % of range is the
        issue's figure; current forward-looking multibeam imaging sonars resolve range to millimetres to a few
        centimetres (manufacturers' data sheets, e.g. Blueprint Subsea Oculus, Teledyne BlueView), so the
        floor stands for where on a ~2 m hull the return is segmented, the 1 % for sound-speed error and
        beam spreading. (Check the data sheets before quoting.)
    sigma_bearing_rad (rad): bearing noise, 1 deg, about one horizontal beam width of such sonars (~0.5-1 deg).
    sigma_heading_rad (rad): noise of the scanned hull's heading relative to the follower's, 5 deg. Our
        assumption, no source: the heading comes from the orientation of the elongated return of a 2 m hull
        spanning a few beams at 5-30 m, much coarser than the bearing.
    max_range_m (m): 30 m, about twice the widest formation here (Formation 2's 16 m spread, F2-2's 20 m far
        start); imaging sonars reach ~100 m at low frequency, with coarser images.
    fov_rad (rad): horizontal field of view, centred on the follower's bow; 2 pi (all round) by default, because
        Formations 4 and 5 put followers beside and *ahead of* the leader, where a forward sector (e.g.
        130 deg, deg2rad(130), typical of forward-looking sonars) would never see it. Visible when
        |bearing| <= fov_rad / 2.
    rate_hz (Hz): scan (ping) rate, 5 Hz, with zero-order hold between scans. Two-way travel to 30 m takes
        40 ms, so 5 Hz is well below the acoustic limit and in the range of forward-looking sonar ping rates.
    n_neighbours: K, the number of nearest other followers reported (by measured range), 3.

    Detection (range and field of view) is decided on the true geometry, every scan; no missed detections
    or occlusion. The leader is assumed identified (e.g. by a marker); neighbours are not identified.
    """

    sigma_range_m: float = 0.05
    sigma_range_frac: float = 0.01
    sigma_bearing_rad: float = float(np.deg2rad(1.0))
    sigma_heading_rad: float = float(np.deg2rad(5.0))
    max_range_m: float = 30.0
    fov_rad: float = 2.0 * math.pi
    rate_hz: float = 5.0
    n_neighbours: int = 3

    def __post_init__(self):
        _number(self, "sigma_range_m", "m", lo=0.0)
        _number(self, "sigma_range_frac", "fraction of range", lo=0.0, hi=1.0)
        _number(self, "sigma_bearing_rad", "rad", lo=0.0, hi=math.pi)
        _number(self, "sigma_heading_rad", "rad", lo=0.0, hi=math.pi)
        _number(self, "max_range_m", "m", lo=0.0, lo_open=True)
        _number(self, "fov_rad", "rad", lo=0.0, hi=2.0 * math.pi, lo_open=True)
        _number(self, "rate_hz", "Hz", lo=0.0, lo_open=True)
        k = self.n_neighbours
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"ScannerParams.n_neighbours must be an int >= 0, got {k!r}")
        object.__setattr__(self, "n_neighbours", int(k))


@dataclass(frozen=True)
class GilbertElliott:
    """A two-state (good/bad) Markov channel, stepped once per broadcast, per follower (Gilbert 1960,
    Elliott 1963). Per broadcast: the state moves good -> bad with ``p_good_to_bad`` and bad -> good with
    ``p_bad_to_good``, then the message is lost with ``loss_in_good`` or ``loss_in_bad``.

    Mean loss = pi_bad loss_in_bad + (1 - pi_bad) loss_in_good, pi_bad = p_gb / (p_gb + p_bg). The defaults
    (0.05, 0.2, 0.5, 0.0) give pi_bad = 0.2 and a mean loss of exactly 0.1 (:class:`AcousticParams`'s
    default ``loss``), with bad spells of 1 / 0.2 = 5 broadcasts (10 s at 2 s) on average: our choice, of the
    order of the multipath/noise fades reported for shallow-water modems; not a measured channel.
    """

    p_good_to_bad: float = 0.05
    p_bad_to_good: float = 0.2
    loss_in_bad: float = 0.5
    loss_in_good: float = 0.0

    def __post_init__(self):
        for name in ("p_good_to_bad", "p_bad_to_good", "loss_in_bad", "loss_in_good"):
            _number(self, name, "probability", lo=0.0, hi=1.0)
        if self.p_good_to_bad + self.p_bad_to_good <= 0.0:
            raise ValueError(
                "GilbertElliott.p_bad_to_good: p_good_to_bad + p_bad_to_good must be > 0 "
                f"(a stationary channel), got {self.p_good_to_bad!r} and {self.p_bad_to_good!r}"
            )

    @property
    def pi_bad(self) -> float:
        """Stationary probability of the bad state."""
        return self.p_good_to_bad / (self.p_good_to_bad + self.p_bad_to_good)

    @property
    def mean_loss(self) -> float:
        return self.pi_bad * self.loss_in_bad + (1.0 - self.pi_bad) * self.loss_in_good

    @classmethod
    def for_mean_loss(cls, loss: float, p_bad_to_good: float = 0.2, loss_in_bad: float = 0.5,
                      loss_in_good: float = 0.0) -> GilbertElliott:  # fmt: skip
        """The channel of the given bad-state shape whose mean loss is ``loss`` (solves for p_good_to_bad)."""
        if isinstance(loss, bool) or not isinstance(loss, (int, float)) or not (loss_in_good <= loss < loss_in_bad):
            raise ValueError(f"AcousticParams.loss must be a number in [{loss_in_good:g}, {loss_in_bad:g}) for the "
                             f"default bursty channel (loss_in_good <= loss < loss_in_bad), got {loss!r}; "
                             "give burst as a GilbertElliott or a dict of its fields instead")  # fmt: skip
        p_gb = p_bad_to_good * (loss - loss_in_good) / (loss_in_bad - loss)
        if p_gb > 1.0:
            raise ValueError(
                f"AcousticParams.loss={loss!r} needs p_good_to_bad = {p_gb:g} > 1 with p_bad_to_good="
                f"{p_bad_to_good:g}; give burst as a GilbertElliott or a dict of its fields instead"
            )
        return cls(p_gb, p_bad_to_good, loss_in_bad, loss_in_good)


@dataclass(frozen=True)
class AcousticParams:
    """The leader's state broadcast by acoustic modem; each follower holds the last message it received.

    msg_period_s (s): a broadcast every 2 s (the issue's default), from the env's reset. Must be >= packet_s:
        a half-duplex modem cannot start a packet before the last one has left.
    packet_s (s): packet (transmit) time, 1 s (the issue's default). A WHOI Micro-Modem packet takes about
        3 s at its 80-5400 bit/s rates (Freitag et al., "The WHOI Micro-Modem", OCEANS 2005); 1 s stands for
        a short state packet (6 floats) at the faster PSK rates. Set packet_s=3, msg_period_s>=3 for the
        slow FSK rate. 0 is allowed (an idealised instantaneous packet).
    latency_s (s): further send-to-receive latency on top of the packet and travel times (queueing,
        processing, a relay), 0 by default; the degradation study sweeps the total delay with it.
    sound_speed (m/s): 1500 m/s, the nominal speed of sound in sea water (1450-1550 m/s with temperature,
        salinity and depth).
    max_range_m (m): beyond it a message is lost; 3000 m, the order of the Micro-Modem's reported ranges
        (a few km). It also bounds the in-flight ring buffer.
    loss: probability that a message is lost, per follower, independently (0.1, the issue's default).
    burst: None (i.i.d. losses) or a :class:`GilbertElliott` channel (one per follower); its mean loss must
        equal ``loss`` (:meth:`SensingSpec.from_options` fills ``loss`` from it, or builds the channel from
        ``loss`` when given ``burst=True``).

    sync_at_start: with True every follower starts the episode holding the leader's state at the reset time
        (age 0), as if synchronised at the surface before the dive. Off by default: a follower knows nothing
        of the leader until the first message arrives (~1 s). Neither start saves the three-input law under
        "acoustic" alone on F1/F4 (measured, seeds 0-5, realistic limits: collisions in 5/6 and 6/6 seeds
        without the sync, 5/6 and 6/6 with it; on F4 the sync makes it worse, collisions at 0.9 s instead
        of 4.5 s, because the followers ahead of the leader wait at the rest pose the sync gave them while
        the leader accelerates into them).

    Delay: a message sent at t_s to a follower at (true) range d is delivered at the first control step
    t >= t_s + d / sound_speed + packet_s + latency_s; the range is taken at the send time (at 1500 m/s the
    vehicles move millimetres meanwhile). The message holds the leader's true state at t_s (no navigation error).
    """

    msg_period_s: float = 2.0
    packet_s: float = 1.0
    latency_s: float = 0.0
    sound_speed: float = 1500.0
    max_range_m: float = 3000.0
    loss: float = 0.1
    burst: GilbertElliott | None = None
    sync_at_start: bool = False

    def __post_init__(self):
        _number(self, "packet_s", "s", lo=0.0)
        _number(self, "latency_s", "s", lo=0.0)
        _number(self, "msg_period_s", "s", lo=0.0, lo_open=True)
        if self.msg_period_s < self.packet_s:
            raise ValueError(f"AcousticParams.msg_period_s must be >= packet_s ({self.packet_s:g} s): a modem sends "
                             f"one packet at a time, got {self.msg_period_s!r}")  # fmt: skip
        _number(self, "sound_speed", "m/s", lo=0.0, lo_open=True)
        _number(self, "max_range_m", "m", lo=0.0, lo_open=True)
        _number(self, "loss", "probability", lo=0.0, hi=1.0)
        if not isinstance(self.sync_at_start, (bool, np.bool_)):
            raise ValueError(f"AcousticParams.sync_at_start must be True or False, got {self.sync_at_start!r}")
        object.__setattr__(self, "sync_at_start", bool(self.sync_at_start))
        if self.burst is not None:
            if not isinstance(self.burst, GilbertElliott):
                raise ValueError(f"AcousticParams.burst must be None or a GilbertElliott, got {self.burst!r}")
            if abs(self.burst.mean_loss - self.loss) > 1e-9:
                raise ValueError(f"AcousticParams.loss must equal burst.mean_loss ({self.burst.mean_loss:.6g}) when "
                                 f"burst is set, got {self.loss!r}")  # fmt: skip


@dataclass(frozen=True)
class SensingSpec:
    """The ``sensing`` option: a mode of :data:`MODES` and the parameters of the scanner and the modem."""

    mode: str = "ideal"
    scanner: ScannerParams = field(default_factory=ScannerParams)
    acoustic: AcousticParams = field(default_factory=AcousticParams)

    def __post_init__(self):
        if not isinstance(self.mode, str) or self.mode not in MODES:
            raise ValueError(f"SensingSpec.mode must be one of {list(MODES)}, got {self.mode!r}")
        if not isinstance(self.scanner, ScannerParams):
            raise ValueError(f"SensingSpec.scanner must be a ScannerParams, got {type(self.scanner).__name__}")
        if not isinstance(self.acoustic, AcousticParams):
            raise ValueError(f"SensingSpec.acoustic must be an AcousticParams, got {type(self.acoustic).__name__}")

    @property
    def scanner_on(self) -> bool:
        return self.mode in ("scanner", "scanner+acoustic")

    @property
    def acoustic_on(self) -> bool:
        return self.mode in ("acoustic", "scanner+acoustic")

    @classmethod
    def from_options(cls, value=None) -> SensingSpec:
        """None -> ideal; a mode string; a SensingSpec; or a dict ``{"mode": ..., "scanner": {...},
        "acoustic": {...}}`` whose parts are dicts of the records' fields (or the records). In ``acoustic``,
        ``burst`` may be True (the default channel shape scaled to ``loss``, :meth:`GilbertElliott.for_mean_loss`),
        False/None, a dict of :class:`GilbertElliott` fields or one; given a channel and no ``loss``, ``loss`` is
        the channel's mean."""
        if value is None:
            return cls()
        if isinstance(value, SensingSpec):
            return value
        if isinstance(value, str):
            return cls(mode=value)
        if not isinstance(value, dict):
            raise ValueError(f"sensing must be one of {list(MODES)}, a dict or a SensingSpec, got {value!r}")
        _unknown(cls, value, "sensing")
        opts = dict(value)
        sc = opts.get("scanner")
        if isinstance(sc, dict):
            _unknown(ScannerParams, sc, "sensing.scanner")
            opts["scanner"] = ScannerParams(**sc)
        ac = opts.get("acoustic")
        if isinstance(ac, dict):
            _unknown(AcousticParams, ac, "sensing.acoustic")
            ac = dict(ac)
            burst = ac.get("burst")
            if burst is True:
                ac["burst"] = GilbertElliott.for_mean_loss(ac.get("loss", AcousticParams.loss))
            elif burst is False:
                ac["burst"] = None
            elif isinstance(burst, dict):
                _unknown(GilbertElliott, burst, "sensing.acoustic.burst")
                ac["burst"] = GilbertElliott(**burst)
            if isinstance(ac.get("burst"), GilbertElliott) and "loss" not in ac:
                ac["loss"] = ac["burst"].mean_loss
            opts["acoustic"] = AcousticParams(**ac)
        return cls(**opts)


# ---------------------------------------------------------------------------------------------- records
class SensingRec(NamedTuple):
    """The kernel's parameters (floats; SI units as in the dataclasses)."""

    scan_on: bool
    sig_r0: float  # m
    sig_rf: float  # fraction of range
    sig_b: float  # rad
    sig_h: float  # rad
    scan_range: float  # m
    half_fov: float  # rad
    scan_period: float  # s
    ac_on: bool
    msg_period: float  # s
    packet_s: float  # s: packet time + latency
    sound_speed: float  # m/s
    ac_range: float  # m
    loss: float
    burst_on: bool
    p_gb: float
    p_bg: float
    loss_bad: float
    loss_good: float
    pi_bad: float
    sync: bool  # a message of the leader's state at reset, held from the start


def sensing_rec(spec: SensingSpec) -> SensingRec:
    s, a = spec.scanner, spec.acoustic
    ge = a.burst if a.burst is not None else GilbertElliott()
    return SensingRec(spec.scanner_on, s.sigma_range_m, s.sigma_range_frac, s.sigma_bearing_rad, s.sigma_heading_rad,
                      s.max_range_m, 0.5 * s.fov_rad, 1.0 / s.rate_hz, spec.acoustic_on, a.msg_period_s,
                      a.packet_s + a.latency_s,
                      a.sound_speed, a.max_range_m, a.loss, a.burst is not None, ge.p_good_to_bad, ge.p_bad_to_good,
                      ge.loss_in_bad, ge.loss_in_good, ge.pi_bad, a.sync_at_start)  # fmt: skip


class SensingState(NamedTuple):
    """Per-env buffers (B envs, N followers, M in-flight slots per follower)."""

    t0: np.ndarray  # (B,) reset time (s): scans at t0 + k / rate_hz, broadcasts at t0 + k msg_period_s
    n_scans: np.ndarray  # (B,) int64 scans done since reset
    n_sends: np.ndarray  # (B,) int64 broadcasts done since reset
    bad: np.ndarray  # (B, N) bool: Gilbert-Elliott channel state to each follower
    fl_arr: np.ndarray  # (B, N, M) arrival time of each in-flight message (s); inf = free slot
    fl_sent: np.ndarray  # (B, N, M) its send time (s)
    fl_msg: np.ndarray  # (B, N, M, 6) the leader's (x, y, phi, u, v, r) at the send time
    n_sent: np.ndarray  # (B, N) int64 broadcasts since reset (counters for diagnostics and tests)
    n_lost: np.ndarray  # (B, N) int64 of which lost (channel, out of range or ring full)
    n_recv: np.ndarray  # (B, N) int64 messages delivered
    n_full: np.ndarray  # (B, N) int64 of the lost ones, lost because the ring was full (never, by its size)
    work: np.ndarray  # (B, N, 5) scratch: measured range, body-frame offset (2), valid, true bearing (or NaN)


class SensingNoise(NamedTuple):
    """Pre-drawn random numbers, ``S`` events per env; ``*_cur`` is the next unused row of each env's block."""

    normal: np.ndarray  # (B, S, 3 N N) standard normals per scan: (follower j, target q, (range, bearing, heading))
    scan_cur: np.ndarray  # (B,) int64
    uniform: np.ndarray  # (B, S, 2 N) uniforms in [0, 1) per broadcast: (follower j, (transition, loss))
    msg_cur: np.ndarray  # (B,) int64


class Sensed(NamedTuple):
    """What the followers sensed (held between events). Frames: the follower's body frame (x_rel ahead)."""

    leader: np.ndarray  # (B, N, 5) SCAN_FIELDS of the leader: range (m), bearing (rad), rel heading (rad), x, y (m)
    leader_valid: np.ndarray  # (B, N) bool: in range and field of view at the last scan
    nbr: np.ndarray  # (B, N, K, 5) SCAN_FIELDS of the K nearest visible other followers, by measured range
    nbr_valid: np.ndarray  # (B, N, K) bool
    nbr_id: np.ndarray  # (B, N, K) int64 true follower index of each neighbour, -1 if none (tests, diagnostics)
    scan_t: np.ndarray  # (B, N) time of the last scan (s)
    msg: np.ndarray  # (B, N, 6) MSG_FIELDS of the last message received (earth frame; m, rad, m/s, rad/s)
    msg_sent_t: np.ndarray  # (B, N) its send time (s)
    msg_age: np.ndarray  # (B, N) t - send time (s); 0 while no message
    have_msg: np.ndarray  # (B, N) bool: a message has been received since reset


def ring_size(acoustic: AcousticParams, control_dt: float) -> int:
    """In-flight slots per follower (3 with the defaults): a message holds one from its send until the step at
    which it arrives, at most packet_s + max_range_m / sound_speed + control_dt later; broadcasts fall on
    distinct control steps at least max(control_dt, msg_period_s - control_dt) apart."""
    span = acoustic.packet_s + acoustic.latency_s + acoustic.max_range_m / acoustic.sound_speed + 2.0 * control_dt
    return int(math.ceil(span / max(control_dt, acoustic.msg_period_s - control_dt))) + 1


def sensing_state(B: int, N: int, M: int) -> SensingState:
    z = lambda *s: np.zeros(s, dtype=np.int64)  # noqa: E731
    return SensingState(np.zeros(B), z(B), z(B), np.zeros((B, N), dtype=bool), np.full((B, N, M), np.inf),
                        np.zeros((B, N, M)), np.zeros((B, N, M, 6)), z(B, N), z(B, N), z(B, N), z(B, N),
                        np.zeros((B, N, 5)))  # fmt: skip


def sensed_buffers(B: int, N: int, K: int) -> Sensed:
    return Sensed(np.zeros((B, N, 5)), np.zeros((B, N), dtype=bool), np.zeros((B, N, K, 5)),
                  np.zeros((B, N, K), dtype=bool), np.full((B, N, K), -1, dtype=np.int64), np.zeros((B, N)),
                  np.zeros((B, N, 6)), np.zeros((B, N)), np.zeros((B, N)), np.zeros((B, N), dtype=bool))  # fmt: skip


def noise_buffers(B: int, N: int, block: int, scanner: bool = True, acoustic: bool = True) -> SensingNoise:
    """Empty blocks (every cursor at the end: the first :func:`refill_noise` draws them whole)."""
    S = int(block)
    ns, nu = (3 * N * N if scanner else 0), (N_UNIFORM * N if acoustic else 0)
    return SensingNoise(np.zeros((B, S if ns else 1, ns)), np.full(B, S if ns else 1, dtype=np.int64),
                        np.zeros((B, S if nu else 1, nu)), np.full(B, S if nu else 1, dtype=np.int64))  # fmt: skip


def _refill(buf, cur, rngs, normal: bool, need: int) -> None:
    S = buf.shape[1]
    if buf.shape[2] == 0:
        return
    for b in np.flatnonzero(cur > S - need):
        c = int(cur[b])
        rem = S - c
        row = buf[b]
        if rem:
            row[:rem] = row[c:].copy()
        if normal:
            rngs[b].standard_normal(out=row[rem:])
        else:
            rngs[b].random(out=row[rem:])
        cur[b] = 0


def refill_noise(noise: SensingNoise, scan_rngs, msg_rngs, need: int = RESERVE) -> None:
    """Top up every env's blocks that have fewer than ``need`` unused rows (Python loop over those envs only).

    The unused rows move to the front and the rest is drawn from the env's generator, so an env's consumed
    numbers are its generator's stream in order, independent of the block size and of the other envs.
    """
    _refill(noise.normal, noise.scan_cur, scan_rngs, True, need)
    _refill(noise.uniform, noise.msg_cur, msg_rngs, False, need)


# ---------------------------------------------------------------------------------------------- kernels
@inlined
def _scan_range(dx, dy, c, s, n1, sig_r0, sig_rf, rng, half_fov):
    """A target at earth offset (dx, dy) seen from a follower of heading (cos, sin) = (c, s): whether it is
    visible (true range <= rng and |true bearing| <= half_fov), its noisy range, its body-frame offset (rx, ry)
    and its true bearing (NaN when not computed). An all-round scanner (half_fov >= pi) needs no bearing to
    decide visibility (|atan2| <= pi always), and :func:`_scan_angles` computes it only for the targets the
    scan reports (the leader and K of the N - 1 others): a third of a scan's time at N = 16, the same bits."""
    rx = c * dx + s * dy
    ry = -s * dx + c * dy
    rho = np.sqrt(rx * rx + ry * ry)
    if half_fov >= math.pi:
        beta = np.nan
        ok = rho <= rng
    else:
        beta = np.arctan2(ry, rx)
        ok = (rho <= rng) and (np.abs(beta) <= half_fov)
    return ok, max(rho + (sig_r0 + sig_rf * rho) * n1, 0.0), rx, ry, beta


@inlined
def _scan_angles(rx, ry, beta, dphi, n2, n3, sig_b, sig_h):
    """The noisy bearing and relative heading of a target :func:`_scan_range` measured (bearing computed here
    when it did not)."""
    if np.isnan(beta):
        beta = np.arctan2(ry, rx)
    return jit_wrap_angle(beta + sig_b * n2), jit_wrap_angle(dphi + sig_h * n3)


@inlined
def _reset_sensors(b, tb, n, K, M, y, P, st, nz, out):
    """Env b starts over at tb: no scan or message held, nothing in flight, the counters at 0; under the launch
    sync every follower holds the leader's state at tb (age 0, not a broadcast), and a bursty channel starts in
    its stationary state."""
    st.t0[b] = tb
    st.n_scans[b] = 0
    st.n_sends[b] = 0
    for j in range(n):
        for m in range(M):
            st.fl_arr[b, j, m] = np.inf
        st.n_sent[b, j] = st.n_lost[b, j] = st.n_recv[b, j] = st.n_full[b, j] = 0
        out.have_msg[b, j] = False
        out.msg_age[b, j] = 0.0
        out.msg_sent_t[b, j] = 0.0
        for q in range(6):
            out.msg[b, j, q] = 0.0
        out.leader_valid[b, j] = False
        out.scan_t[b, j] = tb
        for q in range(5):
            out.leader[b, j, q] = 0.0
        for k in range(K):
            out.nbr_valid[b, j, k] = False
            out.nbr_id[b, j, k] = -1
            for q in range(5):
                out.nbr[b, j, k, q] = 0.0
    if P.ac_on and P.sync:  # the launch sync: the leader's state at reset, age 0 (not a broadcast)
        for j in range(n):
            out.have_msg[b, j] = True
            out.msg_sent_t[b, j] = tb
            for q in range(6):
                out.msg[b, j, q] = y[b, q]
    if P.ac_on and P.burst_on:  # stationary initial channel states
        row = nz.msg_cur[b]
        nz.msg_cur[b] = row + 1
        for j in range(n):
            st.bad[b, j] = nz.uniform[b, row, 2 * j] < P.pi_bad


@inlined
def _scan_follower(b, j, n, K, tb, xl, yl, pl, y, g, P, st, out):
    """Follower j's scan of env b at tb (the leader at (xl, yl, pl)) with the scan's normals g (3 N^2: target q's
    range, bearing, heading at 3 n j + 3 q, the leader first): the leader and the K nearest other followers by
    measured range."""
    o = 6 + 6 * j
    xj, yj, pj = y[b, o], y[b, o + 1], y[b, o + 2]
    c, s = np.cos(pj), np.sin(pj)
    base = 3 * n * j
    ok, rm, rx, ry, beta = _scan_range(xl - xj, yl - yj, c, s, g[base], P.sig_r0, P.sig_rf,
                                       P.scan_range, P.half_fov)  # fmt: skip
    ld = out.leader[b, j]
    if ok:
        bm, hm = _scan_angles(rx, ry, beta, pl - pj, g[base + 1], g[base + 2], P.sig_b, P.sig_h)
        ld[0], ld[1], ld[2], ld[3], ld[4] = rm, bm, hm, rm * np.cos(bm), rm * np.sin(bm)
    else:
        ld[0] = ld[1] = ld[2] = ld[3] = ld[4] = 0.0
    out.leader_valid[b, j] = ok
    out.scan_t[b, j] = tb
    w = st.work[b]
    for k in range(n):
        if k == j:
            w[k, 3] = 0.0
            continue
        ok, rm, rx, ry, beta = _scan_range(y[b, 6 + 6 * k] - xj, y[b, 7 + 6 * k] - yj, c, s,
                                           g[base + 3 * (k + 1 if k < j else k)], P.sig_r0, P.sig_rf,
                                           P.scan_range, P.half_fov)  # fmt: skip
        w[k, 0], w[k, 1], w[k, 2], w[k, 3], w[k, 4] = rm, rx, ry, 1.0 if ok else 0.0, beta
    for sl in range(K):  # the K smallest measured ranges (lowest index on ties)
        best = -1
        for k in range(n):
            if w[k, 3] > 0.0 and (best < 0 or w[k, 0] < w[best, 0]):
                best = k
        nb = out.nbr[b, j, sl]
        if best >= 0:
            q = base + 3 * (best + 1 if best < j else best)
            rm = w[best, 0]
            bm, hm = _scan_angles(w[best, 1], w[best, 2], w[best, 4], y[b, 8 + 6 * best] - pj, g[q + 1],
                                  g[q + 2], P.sig_b, P.sig_h)  # fmt: skip
            nb[0], nb[1], nb[2], nb[3], nb[4] = rm, bm, hm, rm * np.cos(bm), rm * np.sin(bm)
            w[best, 3] = 0.0
            out.nbr_valid[b, j, sl] = True
            out.nbr_id[b, j, sl] = best
        else:
            nb[0] = nb[1] = nb[2] = nb[3] = nb[4] = 0.0
            out.nbr_valid[b, j, sl] = False
            out.nbr_id[b, j, sl] = -1


@jitable
def _modem_envs(envs, lo, hi, t, y, P, st, nz, out):
    """The acoustic modem of envs[lo:hi] at their times t: deliver what is due (the newest send time wins),
    broadcast when a period has passed (each follower's copy lost with its channel's probability, or beyond
    range, or with its in-flight ring full), then the held messages' ages. The env loop is inside because, called
    per env as an inlined helper with the four records, this body cost 0.55 us per env and step at any N: numba
    counts a reference for every record field the inlined call binds, and over this body's branches its pruning
    pass cannot remove them. With the loop inside it costs 0.05 us."""
    n = y.shape[1] // 6 - 1
    M = st.fl_arr.shape[2]
    for i in range(lo, hi):
        b = envs[i]
        tb = t[b]
        xl, yl = y[b, 0], y[b, 1]
        for j in range(n):  # deliver what is due (the newest send time wins)
            for m in range(M):
                if st.fl_arr[b, j, m] <= tb + TIME_TOL:
                    st.fl_arr[b, j, m] = np.inf
                    st.n_recv[b, j] += 1
                    if not out.have_msg[b, j] or st.fl_sent[b, j, m] > out.msg_sent_t[b, j]:
                        out.have_msg[b, j] = True
                        out.msg_sent_t[b, j] = st.fl_sent[b, j, m]
                        for q in range(6):
                            out.msg[b, j, q] = st.fl_msg[b, j, m, q]
        if tb >= st.t0[b] + st.n_sends[b] * P.msg_period - TIME_TOL:
            row = nz.msg_cur[b]
            nz.msg_cur[b] = row + 1
            while st.t0[b] + st.n_sends[b] * P.msg_period <= tb + TIME_TOL:
                st.n_sends[b] += 1
            for j in range(n):
                o = 6 + 6 * j
                st.n_sent[b, j] += 1
                u_tr, u_loss = nz.uniform[b, row, 2 * j], nz.uniform[b, row, 2 * j + 1]
                if P.burst_on:
                    if st.bad[b, j]:
                        st.bad[b, j] = not (u_tr < P.p_bg)
                    else:
                        st.bad[b, j] = u_tr < P.p_gb
                    p_loss = P.loss_bad if st.bad[b, j] else P.loss_good
                else:
                    p_loss = P.loss
                d = np.sqrt((y[b, o] - xl) ** 2 + (y[b, o + 1] - yl) ** 2)
                if u_loss < p_loss or not (d <= P.ac_range):
                    st.n_lost[b, j] += 1
                    continue
                free = -1
                for m in range(M):
                    if st.fl_arr[b, j, m] == np.inf:
                        free = m
                        break
                if free < 0:
                    st.n_lost[b, j] += 1
                    st.n_full[b, j] += 1
                    continue
                st.fl_arr[b, j, free] = tb + d / P.sound_speed + P.packet_s
                st.fl_sent[b, j, free] = tb
                for q in range(6):
                    st.fl_msg[b, j, free, q] = y[b, q]
        for j in range(n):
            out.msg_age[b, j] = tb - out.msg_sent_t[b, j] if out.have_msg[b, j] else 0.0


@jitable
def _scan_envs(envs, lo, hi, t, y, P, st, nz, out):
    """The scans due in envs[lo:hi] at their times t (:func:`_scan_follower`)."""
    n = y.shape[1] // 6 - 1
    K = out.nbr.shape[2]
    for i in range(lo, hi):
        b = envs[i]
        tb = t[b]
        if tb >= st.t0[b] + st.n_scans[b] * P.scan_period - TIME_TOL:
            row = nz.scan_cur[b]
            nz.scan_cur[b] = row + 1
            while st.t0[b] + st.n_scans[b] * P.scan_period <= tb + TIME_TOL:
                st.n_scans[b] += 1
            g = nz.normal[b, row]
            xl, yl, pl = y[b, 0], y[b, 1], y[b, 2]
            for j in range(n):
                _scan_follower(b, j, n, K, tb, xl, yl, pl, y, g, P, st, out)


@jitable
def _reset_envs(envs, lo, hi, t, y, P, st, nz, out):
    """Start envs[lo:hi] over at their times t (:func:`_reset_sensors`)."""
    n = y.shape[1] // 6 - 1
    K = out.nbr.shape[2]
    M = st.fl_arr.shape[2]
    for i in range(lo, hi):
        b = envs[i]
        _reset_sensors(b, t[b], n, K, M, y, P, st, nz, out)


@jitable
def run_sensors(envs, lo, hi, t, y, reset, P, st, nz, out):
    """One control step of the sensors of envs[lo:hi] (a compiled function of its own, called once per thread's
    chunk: numba's parfor pass takes forever over this body inside a prange loop, and one call per env costs
    more than the work, by the reference counting of the ~30 arrays of the records). Each stage runs over the
    envs in turn (reset, scanner, modem): an env's own order is that of one pass, and envs share nothing."""
    if reset:
        _reset_envs(envs, lo, hi, t, y, P, st, nz, out)
    if P.scan_on:
        _scan_envs(envs, lo, hi, t, y, P, st, nz, out)
    if P.ac_on:
        _modem_envs(envs, lo, hi, t, y, P, st, nz, out)


def _step_sensing(t, y, envs, reset, P, st, nz, out, n_chunks):
    """One control step of the sensors of the envs in ``envs`` at times t (B,), true state y (B, 6 + 6N).

    ``reset``: start over at t (clear the ring and the held values, draw the initial channel states, then scan
    and broadcast at once). Order within a step: scan; deliver due messages; broadcast.
    """
    n_envs = envs.shape[0]
    for c in prange(n_chunks):
        run_sensors(envs, c * n_envs // n_chunks, (c + 1) * n_envs // n_chunks, t, y, reset, P, st, nz, out)


_step_serial = kernel(_step_sensing)
_step_parallel = parallel_kernel(renamed(_step_sensing, "_step_sensing_parallel"))


def step_sensing(t, y, envs, reset, P: SensingRec, st: SensingState, nz: SensingNoise, out: Sensed) -> None:
    """:func:`_step_sensing` on the listed envs (int64 array); large batches on every numba thread (same result).

    Precondition: every listed env has >= :data:`RESERVE` unused rows in each block it uses
    (:func:`refill_noise`)."""
    threads = get_num_threads() if len(envs) >= PARALLEL_MIN_ENVS else 1
    (_step_parallel if threads > 1 else _step_serial)(t, y, envs, bool(reset), P, st, nz, out, threads)


# ---------------------------------------------------------------------------------------------- driver
class Sensing:
    """The sensors of a batch of B envs with N followers: state, pre-drawn noise and outputs (:attr:`out`).

    ``seed(rngs)`` once per env seeding (before the first reset), ``reset(t, y, envs)`` at every env reset,
    ``step(t, y)`` after every world step, then read :attr:`out`. In ``"ideal"`` mode every call is a no-op.
    """

    def __init__(self, spec: SensingSpec, num_envs: int, n_followers: int, control_dt: float, block: int = 16):
        self.spec = SensingSpec.from_options(spec)
        if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < RESERVE:
            raise ValueError(f"block must be an int >= {RESERVE}, got {block!r}")
        B, N = int(num_envs), int(n_followers)
        self.num_envs, self.n = B, N
        self.rec = sensing_rec(self.spec)
        self.state = sensing_state(B, N, ring_size(self.spec.acoustic, control_dt))
        self.noise = noise_buffers(B, N, block, self.spec.scanner_on, self.spec.acoustic_on)
        self.out = sensed_buffers(B, N, self.spec.scanner.n_neighbours)
        self._all = np.arange(B, dtype=np.int64)
        self._scan_rngs = self._msg_rngs = None

    @property
    def active(self) -> bool:
        return self.spec.mode != "ideal"

    def seed(self, rngs, spawn: bool = True) -> None:
        """Use the envs' generators: two spawned children of each (scanner, acoustic), or with ``spawn=False``
        the given generators themselves (a list of B, or of B pairs). Discards the drawn blocks."""
        rngs = list(rngs)
        if len(rngs) != self.num_envs:
            raise ValueError(f"seed: {self.num_envs} generators needed, got {len(rngs)}")
        if spawn:
            pairs = [r.spawn(2) for r in rngs]
        else:
            pairs = [tuple(r) if isinstance(r, (tuple, list)) else (r, r) for r in rngs]
        self._scan_rngs = [p[0] for p in pairs]
        self._msg_rngs = [p[1] for p in pairs]
        nz = self.noise
        nz.scan_cur[:] = nz.normal.shape[1]
        nz.msg_cur[:] = nz.uniform.shape[1]

    def refill(self) -> None:
        """Top up the noise blocks (:func:`refill_noise`): the precondition of a step of the kernel."""
        if self._scan_rngs is None:
            raise RuntimeError("Sensing.seed(rngs) must be called before reset/step")
        refill_noise(self.noise, self._scan_rngs, self._msg_rngs)

    def _run(self, t, y, envs, reset):
        if not self.active:
            return
        self.refill()
        step_sensing(t, y, envs, reset, self.rec, self.state, self.noise, self.out)

    def reset(self, t, y, envs=None) -> None:
        """Start over in the listed envs (default all) at their times t[b]: clear, scan and broadcast."""
        envs = self._all if envs is None else np.asarray(envs, dtype=np.int64).reshape(-1)
        self._run(t, y, envs, True)

    def step(self, t, y, envs=None) -> None:
        """One control step at times t (B,) with the true state y (B, 6 + 6N), after the world step."""
        self._run(t, y, self._all if envs is None else np.asarray(envs, dtype=np.int64).reshape(-1), False)


__all__ = ["MODES", "TIME_TOL", "SCAN_FIELDS", "MSG_FIELDS", "ScannerParams", "GilbertElliott", "AcousticParams",
           "SensingSpec", "SensingRec", "SensingState", "SensingNoise", "Sensed", "sensing_rec", "sensing_state",
           "sensed_buffers", "noise_buffers", "refill_noise", "ring_size", "step_sensing", "Sensing"]  # fmt: skip
