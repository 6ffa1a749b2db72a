"""One scoring function for every controller: :func:`trajectory_metrics` of a recorded run.

The Lyapunov baselines, learned followers and any future controller are all scored by this
function on their :class:`~auvform_env.trajectory.Trajectory`, so a comparison never mixes
two definitions of "settled" or "effort" (safe-control-gym issue #179 is the cautionary tale).

Definitions (vehicle 0 is the leader, 1..N the followers; "position error" is
``Trajectory.position_error()``: the leader's distance to the reference point, a follower's
|e_xy| of Eq. 24, in metres):

settling_time_s
    The time after which the position error stays below ``settle_tol`` (m) until the end of the
    record. Linearly interpolated between the last sample at or above the tolerance and the next
    one; ``0.0`` if the error never reaches the tolerance; ``None`` if the last sample is not
    below it (including runs that end in NaN after divergence).
steady_rms_m
    RMS of the position error over the last third of the recorded time span (finite samples only;
    ``None`` if that window holds none). ``steady_rms_heading_rad``: same for the heading error
    (leader phi - phi_d, follower e_phi).
peak_force, rms_force
    Per component [F_u (N), F_v (N), tau_r (N m)]: max |F| and sqrt(mean F^2) over finite samples.
control_effort
    Integral of the squared force norm, int (F_u^2 + F_v^2 + tau_r^2) dt (trapezoid rule over
    finite samples), in "N^2 s" (the N m of tau_r counted as N, as the paper's Fig. 7 plots them
    on one scale). ``mean_force_norm``: time mean of |F| (N).
min_separation_m
    Minimum over time of the distance between this vehicle's (x, y) and any other vehicle's
    (``None`` for a lone vehicle). The summary's value is the minimum over all pairs.
diverged, diverged_time_s
    The run diverged when the integrator flagged a blow-up (``Trajectory.diverged_time``) or the
    vehicle's recorded pose turns non-finite; the time is the flagged one, else the first
    non-finite sample.

Everything is plain Python floats / bools / None / lists, so ``json.dumps`` takes the result as is.
Pure numpy; NaN-safe (recorded arrays are NaN after a divergence).
"""

from __future__ import annotations

import math

import numpy as np

DEFAULT_SETTLE_TOL = 0.05  # m


def _num(x) -> float | None:
    """Plain float, or None when not finite."""
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(a) -> list | None:
    out = [_num(v) for v in a]
    return None if all(v is None for v in out) else out


def settling_time(t: np.ndarray, err: np.ndarray, tol: float = DEFAULT_SETTLE_TOL) -> float | None:
    """Time after which ``err`` stays below ``tol`` to the end of the record (see module doc)."""
    t = np.asarray(t, float)
    err = np.asarray(err, float)
    if t.size == 0:
        return None
    bad = ~(err < tol)  # NaN counts as not settled
    if bad[-1]:
        return None
    idx = np.flatnonzero(bad)
    if idx.size == 0:
        return float(t[0])
    k = int(idx[-1])
    e0, e1 = err[k], err[k + 1]
    if math.isfinite(e0) and e0 > e1:
        return float(t[k] + (e0 - tol) / (e0 - e1) * (t[k + 1] - t[k]))
    return float(t[k + 1])


def _steady_window(t: np.ndarray) -> np.ndarray:
    """Boolean mask of the last third of the recorded time span."""
    if t.size == 0:
        return np.zeros(0, bool)
    start = t[-1] - (t[-1] - t[0]) / 3.0
    return t >= start


def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def _trapezoid(y: np.ndarray, t: np.ndarray) -> float:
    """Trapezoid integral over the intervals whose two ends are finite."""
    if y.size < 2:
        return 0.0
    seg = 0.5 * (y[1:] + y[:-1]) * np.diff(t)
    return float(np.sum(seg[np.isfinite(seg)]))


def _vehicle_names(n_vehicles: int) -> list[str]:
    return ["leader"] + [f"follower_{i}" for i in range(n_vehicles - 1)]


def trajectory_metrics(traj, settle_tol: float = DEFAULT_SETTLE_TOL) -> dict:
    """Score a recorded run; keys ``leader``, ``follower_0`` ... ``follower_{N-1}`` and ``summary``.

    See the module docstring for every definition. Deterministic: the same trajectory gives the
    same dict.
    """
    if not (math.isfinite(settle_tol) and settle_tol > 0):
        raise ValueError(f"settle_tol must be > 0 (m), got {settle_tol!r}")
    t = np.asarray(traj.t, float)
    poses = np.asarray(traj.poses, float)  # (T, V, 3)
    forces = np.asarray(traj.forces, float)  # (T, V, 3)
    errors = np.asarray(traj.errors, float)  # (T, V, 3)
    n_veh = poses.shape[1]
    pos_err = np.hypot(errors[..., 0], errors[..., 1])  # (T, V), as Trajectory.position_error()
    steady = _steady_window(t)

    # pairwise distances (T, V, V); NaN-safe minimum over time
    xy = poses[..., :2]
    dist = np.linalg.norm(xy[:, :, None, :] - xy[:, None, :, :], axis=-1)
    dist[:, np.arange(n_veh), np.arange(n_veh)] = np.inf
    dist = np.where(np.isfinite(dist), dist, np.inf)
    min_pair = dist.min(axis=0) if t.size else np.full((n_veh, n_veh), np.inf)  # (V, V)

    flagged = traj.diverged_time is not None and math.isfinite(float(traj.diverged_time))
    out: dict = {}
    for v, name in enumerate(_vehicle_names(n_veh)):
        f = forces[:, v, :]
        fin = np.isfinite(f)
        absf = np.where(fin, np.abs(f), -np.inf)
        peak = absf.max(axis=0) if t.size else np.full(3, -np.inf)
        rms = [_rms(f[:, k]) for k in range(3)]
        rms = None if all(x is None for x in rms) else rms
        f2 = np.sum(f * f, axis=1)
        fnorm = np.sqrt(f2)
        nonfinite = ~np.all(np.isfinite(poses[:, v, :]), axis=1)
        if flagged:
            dtime = float(traj.diverged_time)
        elif nonfinite.any():
            dtime = float(t[np.flatnonzero(nonfinite)[0]])
        else:
            dtime = None
        sep = float(min_pair[v].min()) if n_veh > 1 else math.inf
        out[name] = {
            "settling_time_s": settling_time(t, pos_err[:, v], settle_tol),
            "steady_rms_m": _rms(pos_err[steady, v]),
            "steady_rms_heading_rad": _rms(errors[steady, v, 2]),
            "peak_position_error_m": _num(np.nanmax(pos_err[:, v])) if np.isfinite(pos_err[:, v]).any() else None,
            "peak_force": _vec(peak),
            "rms_force": rms,
            "control_effort": _trapezoid(f2, t),
            "mean_force_norm": _num(np.mean(fnorm[np.isfinite(fnorm)])) if np.isfinite(fnorm).any() else None,
            "min_separation_m": _num(sep),
            "diverged": bool(dtime is not None),
            "diverged_time_s": dtime,
        }

    names = _vehicle_names(n_veh)
    per = [out[n] for n in names]
    settle = [p["settling_time_s"] for p in per]
    rmss = [p["steady_rms_m"] for p in per]
    div_times = [p["diverged_time_s"] for p in per if p["diverged_time_s"] is not None]
    seps = [p["min_separation_m"] for p in per if p["min_separation_m"] is not None]

    def _max_components(key, vehicles):
        rows = [out[n][key] for n in vehicles if out[n][key] is not None]
        if not rows:
            return None
        arr = np.array([[np.nan if x is None else x for x in r] for r in rows], float)
        return [_num(np.nanmax(arr[:, k])) if np.isfinite(arr[:, k]).any() else None for k in range(3)]

    followers = names[1:]
    out["summary"] = {
        "settle_tol_m": float(settle_tol),
        "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
        "n_followers": n_veh - 1,
        "max_settling_time_s": None if any(s is None for s in settle) else float(max(settle)),
        "max_steady_rms_m": None if any(r is None for r in rmss) else float(max(rmss)),
        "min_separation_m": float(min(seps)) if seps else None,
        "leader_peak_force": out["leader"]["peak_force"],
        "leader_rms_force": out["leader"]["rms_force"],
        "max_follower_peak_force": _max_components("peak_force", followers),
        "max_follower_rms_force": _max_components("rms_force", followers),
        "total_control_effort": float(sum(p["control_effort"] for p in per)),
        "diverged": bool(div_times),
        "diverged_time_s": float(min(div_times)) if div_times else None,
    }
    return out


__all__ = ["trajectory_metrics", "settling_time", "DEFAULT_SETTLE_TOL"]
