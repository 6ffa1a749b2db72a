"""Numba glue: one copy of every equation, usable from numpy and from compiled kernels.

Equations are written once as plain Python functions on scalar *components* (``u, v, r``
rather than a ``(..., 3)`` array). Called from Python with numpy arrays they broadcast over
any batch shape; decorated with :func:`jitable` they are also inlined into the compiled
integration kernels. So the numpy path and the compiled path run the very same source.
"""

from __future__ import annotations

import os

try:  # numba is a core dependency, but keep the maths importable without it
    from numba import get_num_threads, prange
    from numba import njit as _njit
    from numba.extending import register_jitable as _register_jitable

    HAVE_NUMBA = os.environ.get("AUVFORM_DISABLE_NUMBA", "0") != "1"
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


def kernel(fn):
    """Compile an integration kernel (cached on disk); plain Python when numba is absent."""
    if HAVE_NUMBA:
        return _njit(cache=True, nogil=True)(fn)
    return fn


def parallel_kernel(fn):
    """Compile a kernel whose ``prange`` loop runs on numba's threads (same source as :func:`kernel`)."""
    if HAVE_NUMBA:
        return _njit(cache=True, nogil=True, parallel=True)(fn)
    return fn
