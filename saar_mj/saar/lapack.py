"""The LU factorisation and solve of ``scipy.linalg`` (``lu_factor``, ``lu_solve``) without
importing the ``scipy.linalg`` package.

Both are thin wrappers of LAPACK's getrf and getrs.  Importing ``scipy.linalg`` builds SciPy's
array-API layer (which imports numpy.testing, numpy.f2py and numpy.ma), more start-up time than a
paper-scene run spends in Radau; here the same LAPACK routines are called from SciPy's compiled
LAPACK module ``scipy.linalg._flapack``, loaded from its file alone, with the checks and the
messages of SciPy's two functions.  The factors, pivots and solutions are therefore SciPy's bit
for bit (tests/unit/test_lapack.py).  Where that module cannot be loaded so (SciPy moved it), the
two functions are SciPy's own.
"""

from __future__ import annotations

import sys
import warnings

import numpy as np

_PREFIX = {np.dtype(np.float32): "s", np.dtype(np.float64): "d", np.dtype(np.complex64): "c",
           np.dtype(np.complex128): "z"}


def _load_flapack():
    """``scipy.linalg._flapack``: the one already imported, else the extension loaded from its file
    without running ``scipy/linalg/__init__.py``; None where it is not found."""
    name = "scipy.linalg._flapack"
    if name in sys.modules:
        return sys.modules[name]
    import importlib.machinery
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("scipy")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(spec.submodule_search_locations[0]) / "linalg"
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = folder / f"_flapack{suffix}"
        if path.is_file():
            module_spec = importlib.util.spec_from_file_location(name, path)
            module = importlib.util.module_from_spec(module_spec)
            module_spec.loader.exec_module(module)
            return module
    return None


def _routine(name: str, *arrays):
    """LAPACK routine ``name`` for the arrays' common type (double where it is not a LAPACK type), as
    scipy.linalg.get_lapack_funcs picks it."""
    dtype = np.result_type(*arrays)
    return getattr(_FLAPACK, _PREFIX.get(dtype, "z" if dtype.kind == "c" else "d") + name)


def _copied(arr, original) -> bool:
    """Whether ``arr = asarray(original)`` shares no data with ``original`` (SciPy's test)."""
    if arr is original or (not isinstance(original, np.ndarray) and hasattr(original, "__array__")):
        return False
    return arr.base is None


def _lu_factor(a, overwrite_a=False):
    """scipy.linalg.lu_factor (finite entries checked): the LU factors in one array and the pivots."""
    a1 = np.asarray_chkfinite(a)
    if a1.size == 0:
        return np.empty_like(a1), np.arange(0, dtype=np.int32)
    overwrite_a = overwrite_a or _copied(a1, a)
    lu, piv, info = _routine("getrf", a1)(a1, overwrite_a=overwrite_a)
    if info < 0:
        raise ValueError(f"illegal value in {-info}th argument of internal getrf (lu_factor)")
    if info > 0:
        warnings.warn(f"Diagonal number {info} is exactly zero. Singular matrix.", RuntimeWarning, stacklevel=2)
    return lu, piv


def _lu_solve(lu_and_piv, b, overwrite_b=False):
    """scipy.linalg.lu_solve for one matrix (finite entries of b checked): x with lu x = b."""
    lu, piv = lu_and_piv
    b1 = np.asarray_chkfinite(b)
    overwrite_b = overwrite_b or _copied(b1, b)
    if lu.shape[0] != b1.shape[0]:
        raise ValueError(f"Shapes of lu {lu.shape} and b {b1.shape} are incompatible")
    if b1.size == 0:
        return np.empty_like(b1, dtype=np.result_type(lu, b1))
    x, info = _routine("getrs", lu, b1)(lu, piv, b1, trans=0, overwrite_b=overwrite_b)
    if info == 0:
        return x
    raise ValueError(f"illegal value in {-info}th argument of internal gesv|posv")


try:
    _FLAPACK = _load_flapack()
except ImportError:  # pragma: no cover - the extension would not load on its own
    _FLAPACK = None

if _FLAPACK is not None:
    lu_factor, lu_solve = _lu_factor, _lu_solve
else:  # pragma: no cover - a SciPy whose LAPACK module is elsewhere
    from scipy.linalg import lu_factor, lu_solve
