"""One compiled dense linear solve for the small systems inside the kernels: the Newton steps of the
implicit integrators (n x n).  (The body certificate's active-set steps, at most 3 x 3, are solved in closed
form in :mod:`saar_mj.sim.projection`.)

Gaussian elimination with partial pivoting, written out so that it allocates nothing and runs
inside other compiled functions; the caller judges singularity from the smallest pivot returned."""

from __future__ import annotations

import numpy as np

from .jit import AVAILABLE

if AVAILABLE:
    from .jit import njit, njit_inline

    @njit_inline
    def solve_pivoted(M, rhs, n, out, work):
        """out[:n] = M[:n, :n]^-1 rhs[:n] by Gaussian elimination with partial pivoting; ``work`` is
        scratch of at least n x n (M and rhs are left as they are).  Returns the smallest |pivot|
        met (inf when n = 0): 0, and non-finite entries in out, when the leading block is singular.

        The size is passed on as an int64: a caller whose count starts at a literal (``m = 0``) would
        otherwise have the solve compiled a second time, for the literal's type."""
        return _solve_pivoted(M, rhs, np.int64(n), out, work)

    @njit
    def _solve_pivoted(M, rhs, n, out, work):
        for r in range(n):
            out[r] = rhs[r]
            for c in range(n):
                work[r, c] = M[r, c]
        smallest = np.inf
        for c in range(n):
            piv = c
            for r in range(c + 1, n):
                if abs(work[r, c]) > abs(work[piv, c]):
                    piv = r
            smallest = min(smallest, abs(work[piv, c]))
            if piv != c:
                for k in range(n):
                    work[c, k], work[piv, k] = work[piv, k], work[c, k]
                out[c], out[piv] = out[piv], out[c]
            for r in range(c + 1, n):
                f = work[r, c] / work[c, c]
                for k in range(c, n):
                    work[r, k] -= f * work[c, k]
                out[r] -= f * out[c]
        for c in range(n - 1, -1, -1):
            acc = out[c]
            for k in range(c + 1, n):
                acc -= work[c, k] * out[k]
            out[c] = acc / work[c, c]
        return smallest
