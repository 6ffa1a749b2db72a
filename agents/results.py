"""The file formats of an evaluation run: one CSV row per episode, one ``.npz`` per episode.

A run directory holds::

    episodes.csv                                  one row per episode (ROW_FIELDS; sensing, layout per row)
    eval_meta.json                                the run's settings, versions, policies
    episodes/{controller}__{scenario}__s{seed}.npz  the recorded Trajectory of each episode

:mod:`agents.evaluate` writes them once; :mod:`agents.report` only reads them (it never runs an
env or a controller). An episode file holds plain arrays (``np.savez_compressed``) and a JSON
metadata string stored as uint8 bytes; it is loaded with ``allow_pickle=False``.
"""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np

ROW_FIELDS = (
    "controller", "scenario", "seed", "limits", "action_mode", "sensing", "sensing_options", "obs_layout",
    "n_neighbours", "trained_sensing", "trained_sensing_options", "policy_input", "init_noise", "duration_s", "steps",
    "return", "return_per_follower", "settling_time_s", "steady_rms_m", "steady_rms_mean_m",
    "steady_rms_heading_rad", "peak_force_u", "peak_force_v", "peak_force_r", "rms_force_u", "rms_force_v",
    "rms_force_r", "control_effort", "min_separation_m", "collision", "formation_lost", "numerical_error",
    "terminated_early", "safety_filter", "episode_cost", "cost_rate", "filter_rate", "filter_correction_mps",
    "wall_s",
)  # fmt: skip
OPTIONAL_FIELDS = {"sensing": "ideal", "sensing_options": "", "obs_layout": 1, "n_neighbours": 0,
                   "trained_sensing": "", "trained_sensing_options": "", "policy_input": "", "safety_filter": "none",
                   "episode_cost": math.nan, "cost_rate": math.nan, "filter_rate": 0.0,
                   "filter_correction_mps": 0.0}  # fmt: skip
"""columns an ``episodes.csv`` written before sensing and layout 2 lacks: its rows read as these values (release
0.1 evaluated every controller on layout 1 under ideal sensing)"""
TEXT_FIELDS = ("controller", "scenario", "limits", "action_mode", "sensing", "sensing_options", "trained_sensing",
               "trained_sensing_options", "policy_input", "safety_filter")  # fmt: skip
INT_FIELDS = ("seed", "steps", "obs_layout", "n_neighbours")
FLAG_FIELDS = ("collision", "formation_lost", "numerical_error", "terminated_early")
EPISODE_DIR = "episodes"
EPISODE_ARRAYS = ("t", "poses", "velocities", "commands", "forces", "errors", "lyapunov", "ref", "slots")
EPISODE_FORMAT = 1
_SAFE = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789.-@+=,")


class ResultsError(ValueError):
    """A run directory or one of its files is missing, empty or malformed (a user error)."""


def safe_label(label: str) -> str:
    """``label`` as a file-name part: letters, digits and ``. - @ + = ,`` kept, anything else ``~XX``.

    Injective (``~`` and ``_`` are escaped too), so ``{controller}__{scenario}`` never collides and
    ``/``, spaces or ``..`` can never leave the run directory.
    """
    out = [c if c in _SAFE else "".join(f"~{b:02X}" for b in c.encode()) for c in str(label)]
    s = "".join(out)
    return s if s.strip(".") else s.replace(".", "~2E") or "~"


def episode_path(out_dir: str, controller: str, scenario: str, seed: int) -> str:
    """``OUT/episodes/{controller}__{scenario}__s{seed}.npz`` with both labels sanitised."""
    return os.path.join(out_dir, EPISODE_DIR, f"{safe_label(controller)}__{safe_label(scenario)}__s{int(seed)}.npz")


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def save_episode(traj, path: str, meta: dict | None = None) -> str:
    """Write ``traj`` (a Trajectory) and ``meta`` (JSON-able) to ``path`` (compressed npz, no pickle)."""
    head = {
        "format": EPISODE_FORMAT, "scenario": traj.scenario, "controller": traj.controller, "a": float(traj.a),
        "diverged_time": None if traj.diverged_time is None else float(traj.diverged_time),
        "info": traj.info or {}, "meta": meta or {},
    }  # fmt: skip
    blob = json.dumps(head, default=_json_default, allow_nan=True).encode()
    arrays = {k: np.asarray(getattr(traj, k), dtype=float) for k in EPISODE_ARRAYS}
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, meta=np.frombuffer(blob, dtype=np.uint8), **arrays)
    os.replace(tmp, path)
    return path


def load_episode(path: str):
    """The Trajectory saved by :func:`save_episode`; its ``info["meta"]`` holds the saved metadata."""
    from auvform_env.trajectory import Trajectory

    try:
        with np.load(path, allow_pickle=False) as z:
            head = json.loads(z["meta"].tobytes().decode())
            arrays = {k: np.array(z[k]) for k in EPISODE_ARRAYS}
    except (OSError, KeyError, ValueError) as exc:
        raise ResultsError(f"{path}: not a readable episode file ({exc})") from exc
    info = dict(head.get("info") or {})
    info["meta"] = head.get("meta") or {}
    return Trajectory(scenario=head["scenario"], controller=head["controller"], a=float(head["a"]),
                      diverged_time=head.get("diverged_time"), info=info, **arrays)  # fmt: skip


def write_rows(rows, path: str) -> str:
    """``rows`` (dicts) as CSV with the ROW_FIELDS columns (extra keys ignored)."""
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=ROW_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(r)
    return path


def _float(v: str) -> float:
    if v in ("", "None", "nan", "NaN"):
        return float("nan")
    x = float(v)
    if math.isnan(x):
        return float("nan")
    return x


def read_rows(path: str) -> list[dict]:
    """The rows of an ``episodes.csv``, typed; :class:`ResultsError` if missing, empty, truncated or malformed."""
    if not os.path.isfile(path):
        raise ResultsError(f"{path}: no such file (run `auvform evaluate --out DIR` first)")
    out = []
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames
            if not header:
                raise ResultsError(f"{path}: empty file (no header)")
            missing = [k for k in ROW_FIELDS if k not in header and k not in OPTIONAL_FIELDS]
            if missing:
                raise ResultsError(f"{path}: not an episodes.csv (missing columns {', '.join(missing)})")
            for line, r in enumerate(reader, start=2):
                if None in r or any(v is None for v in r.values()):
                    raise ResultsError(f"{path}: line {line} has {'too many' if None in r else 'too few'} fields "
                                       f"(truncated or corrupt file)")  # fmt: skip
                row = {k: v for k, v in OPTIONAL_FIELDS.items() if k not in header}
                for k, v in r.items():
                    if k in TEXT_FIELDS:
                        row[k] = v
                    elif k in FLAG_FIELDS:
                        if v not in ("True", "False"):
                            raise ValueError(f"{k}={v!r} is not True/False")
                        row[k] = v == "True"
                    elif k in INT_FIELDS:
                        row[k] = int(v)
                    else:
                        row[k] = _float(v)
                out.append(row)
    except ResultsError:
        raise
    except (ValueError, csv.Error, UnicodeDecodeError) as exc:
        raise ResultsError(f"{path}: malformed ({exc})") from exc
    if not out:
        raise ResultsError(f"{path}: no episodes (header only)")
    return out


def read_meta(run_dir: str) -> dict:
    """``run_dir/eval_meta.json`` ({} when absent); :class:`ResultsError` when it is not a JSON object."""
    path = os.path.join(run_dir, "eval_meta.json")
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as fh:
            meta = json.load(fh)
    except (OSError, ValueError) as exc:
        raise ResultsError(f"{path}: malformed ({exc})") from exc
    if not isinstance(meta, dict):
        raise ResultsError(f"{path}: not a JSON object")
    return meta


__all__ = ["ROW_FIELDS", "ResultsError", "episode_path", "load_episode", "read_meta", "read_rows", "safe_label",
           "save_episode", "write_rows"]  # fmt: skip
