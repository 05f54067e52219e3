"""The LU factorisation and solve Radau uses, against scipy.linalg's: bit for bit, errors included,
and without importing the scipy.linalg package."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

from saar_mj.saar import lapack  # first: importing saar_mj sets one BLAS thread before scipy loads OpenBLAS

import numpy as np
import pytest
import scipy.linalg


@pytest.mark.parametrize("dtype", [np.float64, np.complex128])
def test_factors_pivots_and_solutions_are_scipys_bit_for_bit(dtype):
    rng = np.random.default_rng(7)
    for n in (1, 3, 8, 32, 70):
        A = rng.normal(size=(n, n)).astype(dtype)
        if dtype is np.complex128:
            A = A + 1j * rng.normal(size=(n, n))
        b = rng.normal(size=n).astype(dtype)
        ours, theirs = lapack.lu_factor(A.copy(), overwrite_a=True), scipy.linalg.lu_factor(A.copy(), overwrite_a=True)
        assert ours[0].tobytes() == theirs[0].tobytes() and np.array_equal(ours[1], theirs[1])
        assert ours[1].dtype == theirs[1].dtype
        x, y = lapack.lu_solve(ours, b.copy(), overwrite_b=True), scipy.linalg.lu_solve(theirs, b.copy(), overwrite_b=True)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes()
        assert np.allclose(A @ x, b, atol=1e-9 * n)


def test_a_real_factor_solves_a_complex_right_hand_side_as_scipy_does():
    A = np.array([[4.0, 1.0], [2.0, 3.0]])
    b = np.array([1.0 + 2.0j, -1.0j])
    x = lapack.lu_solve(lapack.lu_factor(A), b)
    assert x.tobytes() == scipy.linalg.lu_solve(scipy.linalg.lu_factor(A), b).tobytes()


def test_bad_input_is_refused_as_scipy_refuses_it():
    with pytest.raises(ValueError, match="infs or NaNs"):
        lapack.lu_factor(np.array([[1.0, np.nan], [0.0, 1.0]]))
    LU = lapack.lu_factor(np.eye(2))
    with pytest.raises(ValueError, match="infs or NaNs"):
        lapack.lu_solve(LU, np.array([np.inf, 0.0]))
    with pytest.raises(ValueError, match="incompatible"):
        lapack.lu_solve(LU, np.ones(3))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        lapack.lu_factor(np.array([[1.0, 2.0], [2.0, 4.0]]))
    assert any("exactly zero. Singular matrix" in str(w.message) for w in caught)
    assert not any("Singular" in str(w.message) for w in caught if not issubclass(w.category, RuntimeWarning))


def test_it_loads_without_the_scipy_linalg_package_and_leaves_it_importable():
    """In a fresh process: the LAPACK module is loaded from its file (scipy.linalg not imported),
    gives scipy.linalg's answers bit for bit, and scipy.linalg imports and works after it."""
    code = """
import sys, json
import numpy as np
from saar_mj.saar import lapack
rng = np.random.default_rng(5)
cases = [rng.normal(size=(n, n)) + 1j * k * rng.normal(size=(n, n)) for n in (2, 9, 40) for k in (0, 1)]
cases = [A.real if not A.imag.any() else A for A in cases]
ours = [(lapack.lu_factor(A.copy()), lapack.lu_solve(lapack.lu_factor(A.copy()), np.ones(len(A)))) for A in cases]
before = "scipy.linalg" in sys.modules
import scipy.linalg
theirs = [(scipy.linalg.lu_factor(A.copy()), scipy.linalg.lu_solve(scipy.linalg.lu_factor(A.copy()), np.ones(len(A))))
          for A in cases]
same = [o[0][0].tobytes() == t[0][0].tobytes() and o[0][1].tobytes() == t[0][1].tobytes()
        and o[1].tobytes() == t[1].tobytes() for o, t in zip(ours, theirs)]
print(json.dumps([before, same]))"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    before, same = json.loads(proc.stdout.strip().splitlines()[-1])
    assert before is False and same == [True] * 6
