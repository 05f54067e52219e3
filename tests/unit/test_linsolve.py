"""The kernels' one dense solve: partial pivoting, the leading block only, singularity reported."""

from __future__ import annotations

import numpy as np
import pytest

from saar_mj.saar.jit import AVAILABLE

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="numba is not installed")


def _solve(M, rhs, n):
    from saar_mj.saar.linsolve import solve_pivoted

    out, work = np.full(len(rhs), np.nan), np.full(M.shape, np.nan)
    M0, rhs0 = M.copy(), rhs.copy()
    smallest = solve_pivoted(M, rhs, n, out, work)
    assert np.array_equal(M, M0) and np.array_equal(rhs, rhs0)  # the inputs are left as they are
    return out, smallest


def test_it_agrees_with_lapack_on_the_leading_block():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 6):
        M = rng.normal(size=(n + 2, n + 2))
        rhs = rng.normal(size=n + 2)
        out, smallest = _solve(M, rhs, n)
        assert np.allclose(out[:n], np.linalg.solve(M[:n, :n], rhs[:n]), rtol=1e-12, atol=1e-12)
        assert np.isnan(out[n:]).all()  # nothing past the block is written
        assert 0.0 < smallest < np.inf


def test_a_zero_on_the_diagonal_needs_the_pivot():
    M = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    out, smallest = _solve(M, np.array([1.0, 2.0, 3.0]), 3)
    assert np.array_equal(out, [2.0, 1.0, 1.5])
    assert smallest == 1.0


def test_a_singular_block_reports_a_zero_pivot():
    M = np.array([[1.0, 2.0], [2.0, 4.0]])
    out, smallest = _solve(M, np.array([1.0, 1.0]), 2)
    assert smallest == 0.0
    assert not np.isfinite(out).all()


def test_a_literal_size_compiles_no_second_solve():
    """numba compiles a callee once per argument type, and a count that starts at a literal
    (``m = 0``) is typed Literal[int] before it is typed int64: a plain compiled callee gets a
    variant for each.  solve_pivoted passes the size on as an int64, so its solve has one."""
    from numba import types

    from saar_mj.saar import jit, linsolve

    numba = jit.load()  # the kernels' dispatchers in place, for this test's own compiled functions to call

    @numba.njit
    def probe(n):
        return n + 1

    @numba.njit
    def counted(M, rhs, out, work):
        m = 0
        probe(m)
        smallest = linsolve.solve_pivoted(M, rhs, m, out, work)
        for _ in range(2):
            m += 1
            probe(m)
            smallest = min(smallest, linsolve.solve_pivoted(M, rhs, m, out, work))
        return smallest

    M = np.array([[2.0, 1.0], [1.0, 3.0]])
    assert counted(M, np.ones(2), np.empty(2), np.empty((2, 2))) > 0
    assert any(isinstance(sig[0], types.Literal) for sig in probe.signatures)  # the premise
    sizes = {sig[2] for sig in linsolve._solve_pivoted.signatures}
    assert sizes == {types.int64}
