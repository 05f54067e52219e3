"""The decorators of every compiled kernel, and numba when it is installed.

``njit`` compiles with the cache, no fast-math and numpy's error model; ``njit_inline`` the same,
inlined into its callers; ``njit_with(**options)`` with the options given (numba's own defaults
for the rest); ``prange`` is numba's parallel range.  Kernel modules take these from here and
never import numba themselves."""

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency, but keep the plain path usable
    numba = None

AVAILABLE = numba is not None


def njit_with(**options):
    """numba's ``njit`` with exactly ``options``."""
    return numba.njit(**options)


if AVAILABLE:
    njit = njit_with(cache=True, fastmath=False, error_model="numpy")
    njit_inline = njit_with(cache=True, fastmath=False, error_model="numpy", inline="always")
    prange = numba.prange
