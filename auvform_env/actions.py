"""The one action check of every view (ParallelEnv, single and vector env, SB3 adapter, FormationBatch).

:func:`check_actions` turns what a policy returned into a float64 array of the expected shape, or
raises ``ValueError`` naming who gave it (``"action of follower_1"``, ``"actions"``), the expected
shape and dtype, and what was wrong: a bool, complex, string or object dtype (bools are not
numbers, alone or beside floats), a wrong shape, a ragged nesting, NaN or inf. Out-of-range
values are not an error: the batch clips them to [-1, 1] and reports ``info["action_clipped"]``.
"""

from __future__ import annotations

import numpy as np


def _has_bool(x) -> bool:
    """A Python/numpy bool anywhere in a (nested) list or tuple (np.asarray would cast it silently)."""
    if isinstance(x, (bool, np.bool_)):
        return True
    if isinstance(x, (list, tuple)):
        return any(_has_bool(e) for e in x)
    return False


def check_actions(actions, shape: tuple, who: str = "actions") -> np.ndarray:
    """``actions`` as a new float64 array of ``shape`` (real, finite), else a ValueError naming ``who``."""
    if type(actions) is np.ndarray and actions.dtype.kind == "f" and actions.shape == shape:  # the common case
        a = actions.astype(np.float64)
        if np.isfinite(a).all():
            return a
    expected = f"a real (float) array of shape {shape}"
    if actions is None or isinstance(actions, (str, bytes, dict)):
        raise ValueError(f"{who} must be {expected}, got {type(actions).__name__} {actions!r:.80}")
    if isinstance(actions, (list, tuple)) and _has_bool(actions):
        raise ValueError(f"{who} must be {expected}; bools are not actions, got {actions!r:.80}")
    try:
        a = np.asarray(actions)
    except (ValueError, TypeError) as exc:  # ragged nesting
        raise ValueError(f"{who} must be {expected}, got a ragged or unconvertible value ({exc})") from None
    kind = a.dtype.kind
    if kind not in "iuf":
        what = {"b": "bool", "c": "complex", "U": "strings", "S": "bytes", "O": "objects"}.get(kind, str(a.dtype))
        raise ValueError(f"{who} must be {expected} of real numbers, got dtype {a.dtype} ({what})")
    if a.shape != tuple(shape):
        raise ValueError(f"{who} must be {expected}, got shape {a.shape}")
    a = a.astype(np.float64)  # always a copy: the batch clips it in place
    if not np.isfinite(a).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise ValueError(f"{who} must be finite (got NaN or inf: {a[bad]} at index {bad})")
    return a
