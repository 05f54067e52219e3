"""saar-mj: safety-aware and attack-resilient (SAAR) containment control on MuJoCo bodies."""

import os as _os

# Every matrix here is small (3 x 3 up to N x N), so a threaded BLAS only adds worker threads that
# spin against the compiled kernel's two, and its thread count changes results in the eighth
# digit.  One BLAS thread unless the caller chose otherwise (it must be set before numpy loads).
for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

# numba's OpenMP threads (the fixed-grid stepper's, the threaded body certificate's) spin only briefly when they
# have nothing to do, then sleep: GNU OpenMP's default spin outlasts MuJoCo's step between two control periods,
# and a spinning thread takes the second of two cores from it or from another process.  Unless the caller chose
# (read when OpenMP starts; GNU OpenMP only).
if "OMP_WAIT_POLICY" not in _os.environ:
    _os.environ.setdefault("GOMP_SPINCOUNT", "30000")

from .compiled import configure_cache as _configure_cache

# numba caches compiled kernels beside the sources; a read-only install caches them elsewhere.
_configure_cache()

__version__ = "0.1.0"
