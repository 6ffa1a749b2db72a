"""One packing of scenarios into the compiled kernels' arrays, for the batched env and the closed loop alike.

The kernels read named records (numba compiles attribute access on a NamedTuple to a register or an
array reference; there is no index vector to keep in step across modules):

- :class:`GainsRec`: Table II gains, the leader's Eq. 10 map and heading-recovery threshold, and the
  weight of e_phi^2 in U2 (Eq. 30), one per batch;
- :class:`PlantRec`: the nominal Eq. 2 coefficients (:data:`~auvform_env.scenarios.COEFF_NAMES`);
- :class:`LimitsRec`: force and command limits (inf = none);
- :class:`WorldRec`: per-environment arrays: the compiled path (kind, closed-form parameters, row of the
  piecewise-polynomial table), slots, disturbance and parameter windows, current.

:func:`pack` builds all of them for a list of scenarios; :class:`WorldPacker` keeps them for a batch
whose environments are re-packed one by one at their resets.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .control import RMAPS
from .params import get_limits
from .references import N_PATH_PARAMS, PATH_PPOLY, PP_DEGREE, CompiledPath
from .scenarios import COEFF_NAMES, Scenario

# The leader's heading recovery engages below cos e3 = 0.2 (|e3| > 1.37 rad); Section 6 runs peak at 1.25 rad.
RECOVERY_COS = 0.2
N_PWIN, N_DWIN = 2 + len(COEFF_NAMES), 5  # window row widths: (t0, t1, 9 factors), (t0, t1, F_u, F_v, tau_r)


class GainsRec(NamedTuple):
    """Controller constants of a batch: Eq. 9 (k), Eq. 16 (K), Eqs. 27-31 (gamma), the P-C distance a (m),
    the leader's Eq. 10 map code, its recovery threshold on cos e3 (0 = off) and w_phi = a gamma3 / (2 gamma2)
    (the weight of e_phi^2 in U2, Eq. 30)."""

    k1: float
    k2: float
    k3: float
    K1: float
    K2: float
    K3: float
    g1: float
    g2: float
    g3: float
    a: float
    rmap: int
    recovery_cos: float
    w_phi: float


class PlantRec(NamedTuple):
    """The nominal Eq. 2 coefficients (kg, kg, kg m^2, kg/s, kg/s, kg m^2/s, kg/m, kg/m, kg m^2)."""

    m11: float
    m22: float
    m33: float
    X_u: float
    Y_v: float
    N_r: float
    X_uu: float
    Y_vv: float
    N_rr: float


class LimitsRec(NamedTuple):
    """Force limits (F_u, F_v, tau_r) and command limits (u, v, r); inf where unlimited."""

    force: tuple
    speed: tuple


class WorldRec(NamedTuple):
    """Per-environment arrays of B scenarios (N followers each)."""

    path_kind: np.ndarray  # (B,) int64: PATH_RADIAL, PATH_LISSAJOUS or PATH_PPOLY
    path_params: np.ndarray  # (B, 8) closed-form parameters
    path_row: np.ndarray  # (B,) int64 row of the piecewise-polynomial table (PATH_PPOLY)
    pp_breaks: np.ndarray  # (P, K + 1) break times, padded with +inf
    pp_coefs: np.ndarray  # (P, K, 2, 6) power-basis quintics of x and y
    pp_n: np.ndarray  # (P,) int64 pieces per row
    slots: np.ndarray  # (B, N, 4) rho_d (m), phibar (rad), kappa, omega_s (rad/s)
    pwin: np.ndarray  # (B, W, 11) parameter windows (t0, t1, factors of COEFF_NAMES)
    dwin: np.ndarray  # (B, W', 5) disturbance windows (t0, t1, F_u, F_v, tau_r)
    cur: np.ndarray  # (B, 2) steady current (m/s, earth frame)


def gains_rec(gains, rmap: str = "robust", leader_recovery: bool = False) -> GainsRec:
    """The kernels' :class:`GainsRec` from a :class:`~auvform_env.params.Gains`."""
    if rmap not in RMAPS:
        raise ValueError(f"rmap must be one of {sorted(RMAPS)}, got {rmap!r}")
    g1, g2, g3 = (float(x) for x in gains.gamma)
    a = float(gains.a)
    return GainsRec(*(float(x) for x in gains.k), *(float(x) for x in gains.K), g1, g2, g3, a, RMAPS[rmap],
                    RECOVERY_COS if leader_recovery else 0.0, a * g3 / (2.0 * g2))  # fmt: skip


def plant_rec(vehicle) -> PlantRec:
    return PlantRec(*(float(x) for x in vehicle.coefficients()))


def limits_rec(limits: str) -> LimitsRec:
    lim = get_limits(limits)
    return LimitsRec(tuple(float(x) for x in lim.force_array()), tuple(float(x) for x in lim.speed_array()))


def slot_rows(s: Scenario) -> np.ndarray:
    """(N, 4): rho_d, phibar, kappa, omega_s of each slot."""
    return np.array([(sl.rho_d, sl.phibar, sl.kappa, sl.omega_s) for sl in s.slots], dtype=float)


def window_rows(s: Scenario, n_p: int, n_d: int):
    """(n_p, 11) parameter and (n_d, 5) disturbance window rows; unused rows are empty windows [0, 0)."""
    pw = np.zeros((n_p, N_PWIN))
    pw[:, 2:] = 1.0
    for w, pc in enumerate(s.param_changes):
        pw[w] = pc.row()
    dw = np.zeros((n_d, N_DWIN))
    for w, d in enumerate(s.disturbances):
        dw[w] = d.row()
    return pw, dw


def initial_state(s: Scenario) -> np.ndarray:
    """(6 + 6 N,) leader then followers, (x, y, phi, u, v, r) each."""
    return np.array((s.leader0, *s.followers0), dtype=float).reshape(-1)


_COMPILED: dict = {}  # (id(path), t_end) -> (path, CompiledPath); the path is held so its id stays unique
_COMPILED_MAX = 256


def compiled_path(path, t_end: float) -> CompiledPath:
    """``path.compile(t_end)``, cached: a fitted user path is fitted once, not at every reset."""
    key = (id(path), float(t_end))
    hit = _COMPILED.get(key)
    if hit is not None and hit[0] is path:
        return hit[1]
    cp = path.compile(float(t_end))
    if len(_COMPILED) >= _COMPILED_MAX:
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = (path, cp)
    return cp


class Packed(NamedTuple):
    """Everything a kernel needs for a list of scenarios."""

    world: WorldRec
    gains: GainsRec
    plant: PlantRec
    limits: LimitsRec
    y0: np.ndarray  # (B, 6 + 6 N)


class WorldPacker:
    """The :class:`WorldRec` of B environments, re-packed per environment; grows its window and path tables."""

    def __init__(self, num_envs: int, n_followers: int):
        B, N = num_envs, n_followers
        self.world = WorldRec(
            path_kind=np.zeros(B, dtype=np.int64), path_params=np.zeros((B, N_PATH_PARAMS)),
            path_row=np.zeros(B, dtype=np.int64), pp_breaks=np.full((1, 2), np.inf),
            pp_coefs=np.zeros((1, 1, 2, PP_DEGREE + 1)), pp_n=np.ones(1, dtype=np.int64),
            slots=np.zeros((B, N, 4)), pwin=window_rows_empty(B, 1, N_PWIN), dwin=np.zeros((B, 1, N_DWIN)),
            cur=np.zeros((B, 2)),
        )  # fmt: skip
        self.paths: list = [None] * B  # the Path object of each env
        self._rows: dict = {}  # id(CompiledPath) -> (CompiledPath, row)

    def _grow_windows(self, n_p, n_d):
        w = self.world
        B = w.slots.shape[0]
        if n_p > w.pwin.shape[1]:
            w = w._replace(pwin=np.concatenate([w.pwin, window_rows_empty(B, n_p - w.pwin.shape[1], N_PWIN)], 1))
        if n_d > w.dwin.shape[1]:
            w = w._replace(dwin=np.concatenate([w.dwin, np.zeros((B, n_d - w.dwin.shape[1], N_DWIN))], 1))
        self.world = w

    def _ppoly_row(self, cp: CompiledPath) -> int:
        hit = self._rows.get(id(cp))
        if hit is not None and hit[0] is cp:
            return hit[1]
        w = self.world
        row = len(self._rows)
        P, K = max(row + 1, w.pp_breaks.shape[0]), max(cp.n_pieces, w.pp_coefs.shape[1])
        breaks = np.full((P, K + 1), np.inf)
        coefs = np.zeros((P, K, 2, PP_DEGREE + 1))
        n = np.ones(P, dtype=np.int64)
        if row:
            k0 = w.pp_coefs.shape[1]
            breaks[:row, : k0 + 1] = w.pp_breaks[:row]
            coefs[:row, :k0] = w.pp_coefs[:row]
            n[:row] = w.pp_n[:row]
        breaks[row, : cp.n_pieces + 1] = cp.breaks
        coefs[row, : cp.n_pieces] = cp.coefs
        n[row] = cp.n_pieces
        self.world = w._replace(pp_breaks=breaks, pp_coefs=coefs, pp_n=n)
        self._rows[id(cp)] = (cp, row)
        return row

    def pack_env(self, b: int, s: Scenario, t_end: float | None = None):
        """Write scenario ``s`` into env b's rows (the path compiled for [0, t_end], default its duration)."""
        self._grow_windows(max(1, len(s.param_changes)), max(1, len(s.disturbances)))
        w = self.world
        cp = compiled_path(s.path, s.duration if t_end is None else t_end)
        w.path_kind[b] = cp.kind
        w.path_params[b] = cp.params
        w.path_row[b] = self._ppoly_row(cp) if cp.kind == PATH_PPOLY else 0
        w.slots[b] = slot_rows(s)
        w.pwin[b], w.dwin[b] = window_rows(s, w.pwin.shape[1], w.dwin.shape[1])
        w.cur[b] = s.current
        self.paths[b] = s.path


def window_rows_empty(B, W, width):
    """(B, W, width) rows of empty windows: [0, 0) with unit factors (parameter windows) or zero force."""
    out = np.zeros((B, W, width))
    if width == N_PWIN:
        out[:, :, 2:] = 1.0
    return out


def check_uniform(scenarios, same=("limits", "gains", "vehicle")) -> None:
    """One set of follower count, limits, gains and vehicle parameters per batch (the kernels take them once)."""
    if not scenarios:
        return
    s0 = scenarios[0]
    for s in scenarios:
        if s.n_followers != s0.n_followers:
            raise ValueError(f"scenario {s.name!r} has {s.n_followers} followers, the batch has {s0.n_followers}: "
                             "every scenario of one batch must have the same number of followers")  # fmt: skip
        for f in same:
            a, b = getattr(s, f), getattr(s0, f)
            if a is not b and a != b:  # identity first: the random family shares one record of each
                raise ValueError(f"scenario {s.name!r}: {f} must be the same for every env of a batch")


def pack(scenarios, rmap: str = "robust", limits: str | None = None, leader_recovery: bool = False,
         t_end: float | None = None) -> Packed:  # fmt: skip
    """:class:`Packed` for a list of scenarios (same follower count, gains, vehicle and limits).

    ``limits`` overrides the scenarios' own; ``t_end`` the interval paths are compiled for (default
    each scenario's duration).
    """
    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("pack: at least one scenario is needed")
    check_uniform(scenarios, ("gains", "vehicle") if limits is not None else ("limits", "gains", "vehicle"))
    packer = WorldPacker(len(scenarios), scenarios[0].n_followers)
    for b, s in enumerate(scenarios):
        packer.pack_env(b, s, t_end)
    s0 = scenarios[0]
    return Packed(packer.world, gains_rec(s0.gains, rmap, leader_recovery), plant_rec(s0.vehicle),
                  limits_rec(s0.limits if limits is None else limits),
                  np.stack([initial_state(s) for s in scenarios]))  # fmt: skip
