"""Numba glue: one copy of every equation, usable from numpy and from compiled kernels.

Equations are written once as plain Python functions on scalar *components* (``u, v, r``
rather than a ``(..., 3)`` array). Called from Python with numpy arrays they broadcast over
any batch shape; decorated with :func:`jitable` they are also inlined into the compiled
integration kernels. So the numpy path and the compiled path run the very same source.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import types
import warnings


def _source_hash() -> str:
    """Hash of every source file the kernels are compiled from (auvform_env and baselines)."""
    root = pathlib.Path(__file__).resolve().parent.parent
    h = hashlib.sha1()
    for pkg in ("auvform_env", "baselines"):
        for f in sorted((root / pkg).glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


try:  # numba is a core dependency, but keep the maths importable without it
    from numba import config as _numba_config
    from numba import get_num_threads, prange
    from numba import njit as _njit
    from numba.core.errors import NumbaIRAssumptionWarning
    from numba.extending import register_jitable as _register_jitable

    HAVE_NUMBA = os.environ.get("AUVFORM_DISABLE_NUMBA", "0") != "1"
    # numba's IR inliner (``inlined`` below) trips its own "pedantic" SSA check on helpers that assign a
    # name in both arms of an if; the compiled kernels are checked against plain-Python RK4 instead
    # (tests/test_env_integrator.py). Only that message is silenced.
    warnings.filterwarnings("ignore", message=r"variable '.*' is not in scope", category=NumbaIRAssumptionWarning)
    # numba's on-disk cache is keyed by the file that defines a kernel, not by the jitable functions it
    # inlines from other modules: an edit to, say, dynamics.py would leave the cached closed-loop kernel
    # stale. One cache directory per hash of all kernel sources makes every edit a fresh compile.
    _base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.join(os.path.expanduser("~"), ".cache")), "auvform", "numba"
    )
    _numba_config.CACHE_DIR = os.path.join(_base, _source_hash())
except ImportError:  # pragma: no cover - exercised only on machines without numba
    HAVE_NUMBA = False
    prange = range

    def get_num_threads():
        return 1


def jitable(fn):
    """Mark a pure scalar-component function as callable from compiled kernels too."""
    if HAVE_NUMBA:
        return _register_jitable(fn)
    return fn


def inlined(fn):
    """:func:`jitable`, inlined into its callers at numba-IR level (for small hot helpers of a kernel)."""
    if HAVE_NUMBA:
        return _register_jitable(inline="always")(fn)
    return fn


def kernel(fn):
    """Compile an integration kernel (cached on disk); plain Python when numba is absent.

    No fastmath: it lets the serial and parallel builds contract or reassociate differently, and
    results must not depend on the thread count.
    """
    if HAVE_NUMBA:
        return _njit(cache=True, nogil=True)(fn)
    return fn


def parallel_kernel(fn):
    """Compile a kernel whose ``prange`` loop runs on numba's threads (same source as :func:`kernel`)."""
    if HAVE_NUMBA:
        return _njit(cache=True, nogil=True, parallel=True)(fn)
    return fn


def renamed(fn, name):
    """The same function under another name: numba's disk cache is keyed by the qualified name, and the
    serial and parallel compilations of one function would otherwise overwrite each other's entry."""
    g = types.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    g.__qualname__ = name
    g.__doc__ = fn.__doc__
    return g
