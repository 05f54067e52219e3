"""saar-mj: safety-aware and attack-resilient (SAAR) containment control on MuJoCo bodies."""

import os as _os

# Every matrix here is small (3 x 3 up to N x N), so a threaded BLAS only adds worker threads that
# spin against the compiled kernel's two, and its thread count changes results in the eighth
# digit.  One BLAS thread unless the caller chose otherwise (it must be set before numpy loads).
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

# numba's OpenMP threads (the fixed-grid stepper's, the threaded body certificate's) sleep when they have nothing
# to do instead of spinning: between two control periods MuJoCo steps on one thread, and a spinning thread takes
# the second of two cores from it or from another process.  Unless the caller chose (read when OpenMP starts).
if "GOMP_SPINCOUNT" not in _os.environ:
    _os.environ.setdefault("OMP_WAIT_POLICY", "passive")

from .compiled import configure_cache as _configure_cache

# numba caches compiled kernels beside the sources; a read-only install caches them elsewhere.
_configure_cache()

__version__ = "0.1.0"
