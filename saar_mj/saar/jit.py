"""numba when it is installed, and the two ways every kernel is compiled: ``njit`` (cached beside the
sources, no fast-math, numpy's error model) and ``njit_inline`` (the same, inlined into its callers)."""

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency, but keep the plain path usable
    numba = None

AVAILABLE = numba is not None

if AVAILABLE:
    njit = numba.njit(cache=True, fastmath=False, error_model="numpy")
    njit_inline = numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")
