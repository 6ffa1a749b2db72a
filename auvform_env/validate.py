"""Field checks of every options record, written once: ``FIELD must be ..., got VALUE``.

Every record's ``__post_init__`` (EnvConfig, RandomSpec, Slot, Disturbance, ParamChange, Scenario,
VehicleParams, Gains, Limits) calls these helpers; each raises ``ValueError`` whose message starts
with the field's label (``Slot.rho_d``; EnvConfig's options are named bare, as they are passed) and
states the violated condition, e.g. ``Slot.rho_d must be > 0 (m), got -1.0``. Rules:

- a number is an int or float (numpy's too), never a bool; an ``integer`` field takes ints only;
- a lower bound is checked first (so NaN fails it), then finiteness, then the upper bound;
- huge Python ints are compared exactly (no OverflowError from float conversion);
- a vector is a list, tuple or 1-d array of numbers of the stated length (never a string).

Why a module and not pydantic/attrs (measured, Python 3.11): constructing one Slot costs 1.1 us as a
bare dataclass, 1.2 us with these checks, 1.6 us as a strict pydantic 2.14 dataclass, 2.0-3.6 us with
attrs validators; speed does not decide it. Pydantic's messages are multi-line, name a positional
field by its index ("0", not "rho_d"), and its lax mode takes True and "2.0" for floats; it would be
a new compiled core dependency (pydantic-core, ~10 MB installed) wrapped anyway to keep the one-line
``FIELD must be ..., got VALUE`` form that scenario files map to their lines. A random-family reset
(Scenario + N Slots) costs 60-70 us for N = 3 with these checks against 55 us without.
"""

from __future__ import annotations

import math

import numpy as np

_NUM = (int, float, np.integer, np.floating)
_BOOL = (bool, np.bool_)
_SEQ = (list, tuple, np.ndarray)
_NWORDS = {1: "one", 2: "two", 3: "three"}


def label(obj, name: str) -> str:
    """``Record.field``; a record with ``_label_prefix`` (EnvConfig: ``""``) uses that prefix instead."""
    prefix = getattr(type(obj), "_label_prefix", None)
    return f"{type(obj).__name__}.{name}" if prefix is None else f"{prefix}{name}"


def _fmt(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def fail(where: str, what: str, value):
    raise ValueError(f"{where} must be {what}, got {value!r}")


def is_number(v) -> bool:
    return isinstance(v, _NUM) and not isinstance(v, _BOOL)


def check_number(where, v, lo=None, hi=None, lo_open=False, hi_open=False, integer=False, unit="", allow_none=False,
                 mag=None):
    """The checked value (a Python float, or int for ``integer``) of the number ``v`` at ``where``.

    ``lo``/``hi``: bounds (``lo_open``/``hi_open``: strict); ``mag``: |v| <= mag (a finite angle, state...).
    """
    u = f" ({unit})" if unit else ""
    if v is None and allow_none:
        return None
    if integer:
        if not (isinstance(v, (int, np.integer)) and not isinstance(v, _BOOL)):
            fail(where, f"an int{_range_words(lo, hi, lo_open, hi_open)}{u}", v)
        v = int(v)
    elif not is_number(v):
        fail(where, f"a number{_range_words(lo, hi, lo_open, hi_open)}{u}" + (" or None" if allow_none else ""), v)
    if lo is not None and not (v > lo if lo_open else v >= lo):
        fail(where, f"{'>' if lo_open else '>='} {_fmt(lo)}{u}", v)
    if not integer:
        if isinstance(v, (int, np.integer)) and not -(2**1000) < v < 2**1000:  # beyond any float bound
            fail(where, f"{'<' if hi_open else '<='} {_fmt(hi)}{u}" if hi is not None else f"finite{u}", v)
        if not math.isfinite(v):
            fail(where, f"finite{u}", v)
        v = float(v) + 0.0  # -0.0 -> 0.0: numpy's samplers refuse a range (0, -0.0)
        if mag is not None and not abs(v) <= mag:
            fail(where, f"finite with |x| <= {_fmt(mag)}{u}", v)
    if hi is not None and not (v < hi if hi_open else v <= hi):
        fail(where, f"{'<' if hi_open else '<='} {_fmt(hi)}{u}", v)
    return v


def _range_words(lo, hi, lo_open, hi_open) -> str:
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f" {'>' if lo_open else '>='} {_fmt(lo)}"
    if lo is None:
        return f" {'<' if hi_open else '<='} {_fmt(hi)}"
    return f" in {'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if hi_open else ']'}"


def number(obj, name, lo=None, hi=None, lo_open=False, hi_open=False, integer=False, unit="", allow_none=False,
           mag=None):
    """Check field ``name`` of record ``obj`` (see :func:`check_number`) and store the normalised value."""
    v = getattr(obj, name)
    if type(v) is float and not integer:  # the fast path: a float within its bounds
        if (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or (v < hi if hi_open else v <= hi)):
            if v - v == 0.0 and (mag is None or abs(v) <= mag) and v != 0.0:
                return v
    out = check_number(label(obj, name), v, lo, hi, lo_open, hi_open, integer, unit, allow_none, mag)
    if type(out) is not type(v) or out == 0.0:  # normalised (int -> float, -0.0 -> 0.0): store it
        object.__setattr__(obj, name, out)
    return out


def check_vector(where, v, n, lo=None, hi=None, lo_open=False, meaning="", allow_none=False):
    """A tuple of ``n`` finite floats within [lo, hi] (``lo_open``: > lo) from the sequence ``v``."""
    fast = type(v) is tuple and len(v) == n and all(type(x) is float for x in v) and 0.0 not in v
    if fast:  # floats within bounds (NaN fails it; a zero takes the slow path, which turns -0.0 into 0.0)
        lo_ = -math.inf if lo is None else lo
        hi_ = math.inf if hi is None else hi
        if (lo_open or lo is None) and all(lo_ < x <= hi_ and x < math.inf for x in v):
            return v  # Python floats within bounds are kept as given
        if not (lo_open or lo is None) and all(lo_ <= x <= hi_ and x < math.inf for x in v):
            return v
    if v is None and allow_none:
        return None

    def bad():
        words = f"{_NWORDS.get(n, n)} finite numbers"
        if meaning:
            words += f" ({meaning})"
        fail(where, words + _range_words(lo, hi, lo_open, False) + (" or None" if allow_none else ""), v)

    if not isinstance(v, _SEQ) or (isinstance(v, np.ndarray) and v.ndim != 1) or len(v) != n:
        bad()
    out = []
    for x in v:
        if not is_number(x) or (isinstance(x, int) and not (-(2**1000) < x < 2**1000)):
            bad()
        x = float(x) + 0.0  # -0.0 -> 0.0 (numpy samplers refuse a range ending at -0.0)
        if not math.isfinite(x) or (lo is not None and not (x > lo if lo_open else x >= lo)) or (
            hi is not None and x > hi
        ):
            bad()
        out.append(x)
    return tuple(out)


def vector(obj, name, n, **kw):
    """Check the vector field ``name`` of ``obj`` (see :func:`check_vector`); stores it as a tuple of floats."""
    v = getattr(obj, name)
    out = check_vector(label(obj, name), v, n, **kw)
    if out is not v and out is not None:
        object.__setattr__(obj, name, out)
    return out


def value_range(obj, name, lo=0.0, hi=None, lo_open=False, unit=""):
    """A (lo, hi) pair with ``lo <= first <= second <= hi`` (``lo_open``: first > lo), stored as floats."""
    v = getattr(obj, name)
    u = f" ({unit})" if unit else ""
    where = label(obj, name)
    words = f"a (lo, hi) pair with {_fmt(lo)} {'<' if lo_open else '<='} lo <= hi" + (f" <= {_fmt(hi)}" if hi else "")
    try:
        out = check_vector(where, v, 2, lo=lo, hi=hi, lo_open=lo_open)
    except ValueError:
        out = None
    if out is None or out[0] > out[1]:
        fail(where, words + u, v)
    if out is not v:
        object.__setattr__(obj, name, out)
    return out


def choice(obj, name, allowed, allow_none=False, what=None):
    """A string field whose value is one of ``allowed`` (None too with ``allow_none``)."""
    v = getattr(obj, name)
    if v is None and allow_none:
        return v
    if not isinstance(v, str) or v not in allowed:
        fail(label(obj, name), f"one of {what or sorted(allowed)}" + (" or None" if allow_none else ""), v)
    return v


def flag(obj, name):
    """A bool field (True or False; numpy's bool is stored as a Python bool)."""
    v = getattr(obj, name)
    if not isinstance(v, _BOOL):
        fail(label(obj, name), "True or False", v)
    if type(v) is not bool:
        object.__setattr__(obj, name, bool(v))
    return v


def text(obj, name):
    v = getattr(obj, name)
    if not isinstance(v, str):
        fail(label(obj, name), "a string", v)
    return v


def instance(obj, name, cls, what=None):
    v = getattr(obj, name)
    if not isinstance(v, cls):
        fail(label(obj, name), what or f"a {cls.__name__}", v)
    return v


def records(obj, name, cls, min_len=0):
    """A tuple of ``cls`` records (a list is stored as a tuple)."""
    v = getattr(obj, name)
    if type(v) is tuple and len(v) >= min_len and all(type(x) is cls for x in v):
        return v  # the fast path
    if not isinstance(v, (list, tuple)) or len(v) < min_len or not all(isinstance(x, cls) for x in v):
        many = f"at least {min_len} " if min_len else ""
        fail(label(obj, name), f"a tuple of {many}{cls.__name__} records", v)
    if type(v) is not tuple:
        object.__setattr__(obj, name, tuple(v))
    return v


__all__ = ["check_number", "check_vector", "number", "vector", "value_range", "choice", "flag", "text",
           "instance", "records", "is_number", "fail", "label"]  # fmt: skip
