"""One follower's CBF QP solved exactly on the compiled path: min ||u - ubar||^2 under a few
half-spaces, as least-distance programming through Lawson-Hanson NNLS, with its small dense
linear algebra written as loops (numba's ``@`` calls BLAS, whose overhead dominates at 3x3).

Arrays are copied element by element (:func:`_copy`), not by slice assignment (``a[:] = b``):
numba compiles a shape-mismatch message for every slice assignment from an array, and with it
much of its string library, which took about a sixth of the reference layer's first compile;
the sort of the violated rows is a loop, and the least squares of NNLS a QR without LAPACK's
fallback, for the same reason (numba's quicksort and lstsq compile slowly)."""

from __future__ import annotations

import numpy as np

from .barrier import ACTIVE_RANK_TOL, FEAS_TOL, LDP_TOL, SLACK_WEIGHT
from .jit import AVAILABLE

# negative statuses of the compiled CBF filter (their messages: kernel.QP_FAILURES)
QP_RELAXATION_FAILED, QP_NNLS_LIMIT = -1, -2

if AVAILABLE:
    from .jit import njit, njit_inline

    @njit_inline
    def _copy(dst, src):
        """dst[k] = src[k] (1-D; see the module's note on slice assignment)."""
        for k in range(src.shape[0]):
            dst[k] = src[k]

    # Small dense products as plain loops: numba's ``@`` calls BLAS, whose per-call overhead
    # dominates at these sizes (3x3).
    @njit_inline
    def _dot(a, b):
        acc = 0.0
        for k in range(a.shape[0]):
            acc += a[k] * b[k]
        return acc

    @njit_inline
    def _mv(M, v):
        out = np.empty(M.shape[0])
        for r in range(M.shape[0]):
            acc = 0.0
            for k in range(M.shape[1]):
                acc += M[r, k] * v[k]
            out[r] = acc
        return out

    @njit_inline
    def _mtv(M, v):
        """M^T v as plain loops."""
        out = np.zeros(M.shape[1])
        for r in range(M.shape[0]):
            for k in range(M.shape[1]):
                out[k] += M[r, k] * v[r]
        return out

    @njit_inline
    def _lstsq(E, f):
        """min ||E z - f|| for the small tall systems of NNLS: modified Gram-Schmidt QR, twice
        orthogonalised.  A column (nearly) dependent on the kept ones before it gets the
        coefficient 0, a basic least-squares answer: Lawson-Hanson keeps its passive columns
        independent, so only rounding gets here, and a zero coefficient takes the column out of
        the passive set (an entering one is rejected)."""
        p, k = E.shape
        Q = E.copy()
        R = np.zeros((k, k))
        keep = np.zeros(k, dtype=np.bool_)
        for j in range(k):
            norm0 = np.sqrt((Q[:, j] * Q[:, j]).sum())
            for _ in range(2):
                for i in range(j):
                    if keep[i]:
                        r = (Q[:, i] * Q[:, j]).sum()
                        R[i, j] += r
                        for a in range(p):
                            Q[a, j] -= r * Q[a, i]
            nj = np.sqrt((Q[:, j] * Q[:, j]).sum())
            if nj > 1e-10 * norm0:
                keep[j] = True
                R[j, j] = nj
                for a in range(p):
                    Q[a, j] /= nj
        z = np.zeros(k)
        for j in range(k - 1, -1, -1):
            if keep[j]:
                acc = (Q[:, j] * f).sum()
                for i in range(j + 1, k):
                    acc -= R[j, i] * z[i]
                z[j] = acc / R[j, j]
        return z

    @njit_inline
    def _nnls(E, f, maxiter):
        """Lawson-Hanson NNLS: min ||E y - f|| subject to y >= 0.  Returns (y, converged); converged
        is False when the iteration limit was reached (the answer is then not to be used)."""
        p, k = E.shape
        x = np.zeros(k)
        passive = np.zeros(k, dtype=np.bool_)
        tol = 10.0 * 2.220446049250313e-16 * np.abs(E).sum() * max(p, k)
        w = _mtv(E, f - _mv(E, x))
        it = 0
        while it < maxiter:
            j = -1
            best = tol
            for i in range(k):
                if not passive[i] and w[i] > best:
                    best = w[i]
                    j = i
            if j < 0:
                break
            passive[j] = True
            entering = True
            rejected = False
            while it < maxiter:
                it += 1
                idx = np.flatnonzero(passive)
                if len(idx) == 0:  # rounding dropped every index: stop, the caller checks the answer
                    return x, True
                Ep = np.ascontiguousarray(E[:, idx])
                zp = _lstsq(Ep, f)
                if entering:
                    entering = False
                    # Lawson-Hanson: an index whose own coefficient is not positive in the least
                    # squares with it (rounding) does not enter (w_j = 0, pick the next); else it
                    # would leave at a zero step and be picked again, a cycle to the limit.
                    # Coefficients are tested against 0, not against tol (a bound on gradients
                    # w, in other units): a true coefficient under tol is an answer, not a zero.
                    if zp[np.searchsorted(idx, j)] <= 0.0:
                        passive[j] = False
                        w[j] = 0.0
                        rejected = True
                        break
                if np.all(zp > 0.0):
                    x[:] = 0.0
                    for a in range(len(idx)):
                        x[idx[a]] = zp[a]
                    break
                step = np.inf
                for a in range(len(idx)):
                    if zp[a] <= 0.0:
                        denom = x[idx[a]] - zp[a]
                        if denom > 0:
                            step = min(step, x[idx[a]] / denom)
                if not np.isfinite(step):
                    step = 0.0
                for a in range(len(idx)):
                    x[idx[a]] += step * (zp[a] - x[idx[a]])
                for a in range(len(idx)):
                    if x[idx[a]] <= tol:
                        x[idx[a]] = 0.0
                        passive[idx[a]] = False
            if not rejected:
                w = _mtv(E, f - _mv(E, x))
        return x, it < maxiter

    @njit
    def _ldp(E, f):
        """min ||z|| s.t. E z >= f; returns (status, z, mu) with status 1 (solved), 0 (infeasible) or
        QP_NNLS_LIMIT.  Same scaling and checks as barrier._ldp."""
        k, m = E.shape
        norm = np.empty(k)
        En = np.empty((k, m))
        fn = np.empty(k)
        scale = 1.0
        for j in range(k):
            nj = np.sqrt((E[j] * E[j]).sum())
            if nj <= 1e-300:
                if f[j] > 0:
                    return 0, np.zeros(m), np.zeros(k)
                norm[j] = 0.0
                En[j] = 0.0
                fn[j] = 0.0
            else:
                norm[j] = nj
                for c in range(m):
                    En[j, c] = E[j, c] / nj
                fn[j] = f[j] / nj
                scale = max(scale, abs(fn[j]))
        fn /= scale
        Ebig = np.empty((m + 1, k))
        for j in range(k):
            for c in range(m):
                Ebig[c, j] = En[j, c]
            Ebig[m, j] = fn[j]
        rhs = np.zeros(m + 1)
        rhs[m] = 1.0
        y, converged = _nnls(Ebig, rhs, 50 * (k + m + 1))
        # at the iteration limit the iterate is still checked below (feasible: used; otherwise it
        # proves nothing, so the limit is reported instead of infeasibility)
        r = _mv(Ebig, y) - rhs
        failed = 0 if converged else QP_NNLS_LIMIT
        if np.sqrt((r * r).sum()) <= 1e-12 or r[m] >= -1e-12:
            return failed, np.zeros(m), np.zeros(k)
        zn = -r[:m] / r[m]
        # feasibility relative to the size of the answer (rows have unit norm, |fn| <= 1)
        slack = LDP_TOL * (1.0 + np.sqrt((zn * zn).sum()))
        if np.any(_mv(En, zn) - fn < -slack):
            return failed, np.zeros(m), np.zeros(k)
        mu = np.zeros(k)
        for j in range(k):
            if norm[j] > 0:
                mu[j] = scale * y[j] / (-r[m]) / norm[j]
        return 1, scale * zn, mu

    @njit
    def _feasible(G, h, u):
        k, m = G.shape
        umax = 0.0
        for c in range(m):
            umax = max(umax, abs(u[c]))
        for j in range(k):
            gsum = 0.0
            gu = 0.0
            for c in range(m):
                gsum += abs(G[j, c])
                gu += G[j, c] * u[c]
            if (gu - h[j]) / (1.0 + abs(h[j]) + gsum * (1.0 + umax)) > FEAS_TOL:
                return False
        return True

    @njit
    def _project_on(ubar, G, h, guess, u_out, lam_out):
        """Try the active set ``guess`` (indices into the rows of G, at most m of them): the
        projection onto {G_a u = h_a} is the answer of min ||u - ubar||^2 s.t. G u <= h exactly
        when its multipliers are non-negative and it meets every constraint (KKT conditions of a
        strictly convex programme).  Same algorithm as barrier._project_on (QR of G_a^T by
        Gram-Schmidt, twice orthogonalised: rounding of eps cond(G_a), not the Gram matrix's
        eps cond(G_a)^2).  Returns whether it did."""
        k, m = G.shape
        r = len(guess)
        if r == 0 or r > m:
            return False
        Q = np.empty((r, m))  # rows: orthonormal basis of the rows G_a
        R = np.zeros((r, r))  # G_a^T = Q^T R
        for a in range(r):
            _copy(Q[a], G[guess[a]])
            norm0 = np.sqrt(_dot(Q[a], Q[a]))
            for _ in range(2):
                for b in range(a):
                    d = _dot(Q[b], Q[a])
                    R[b, a] += d
                    for c in range(m):
                        Q[a, c] -= d * Q[b, c]
            nrm = np.sqrt(_dot(Q[a], Q[a]))
            if not nrm > ACTIVE_RANK_TOL * norm0:  # (nearly) dependent rows: the general path decides
                return False
            R[a, a] = nrm
            for c in range(m):
                Q[a, c] /= nrm
        w = np.empty(r)  # R^T w = G_a ubar - h_a; then u = ubar - Q^T w and nu = R^-1 w
        for a in range(r):
            acc = _dot(G[guess[a]], ubar) - h[guess[a]]
            for c in range(a):
                acc -= R[c, a] * w[c]
            w[a] = acc / R[a, a]
        nu = np.empty(r)
        for a in range(r - 1, -1, -1):
            acc = w[a]
            for c in range(a + 1, r):
                acc -= R[a, c] * nu[c]
            nu[a] = acc / R[a, a]
        for a in range(r):
            if nu[a] < 0.0:
                return False
        u = ubar.copy()
        for a in range(r):
            u -= w[a] * Q[a]
        if not _feasible(G, h, u):
            return False
        _copy(u_out, u)
        lam_out[:] = 0.0
        for a in range(r):
            lam_out[guess[a]] = 2.0 * nu[a]
        return True

    @njit_inline
    def _project_single(ubar, G, h, viol, u_out, lam_out):
        """The projection onto one violated half-space, the most violated first, when it meets
        every constraint (then it is the QP's answer: the feasible set lies inside that
        half-space); returns whether one did."""
        k, m = G.shape
        tried = np.zeros(k, dtype=np.bool_)
        u = np.empty(m)
        for _ in range(k):
            j = -1
            for r in range(k):  # the most violated row not tried yet
                if not tried[r] and viol[r] > 0 and (j < 0 or viol[r] > viol[j]):
                    j = r
            if j < 0:
                return False
            tried[j] = True
            gg = _dot(G[j], G[j])
            if gg <= 0.0:
                continue
            for c in range(m):
                u[c] = ubar[c] - (viol[j] / gg) * G[j, c]
            if _feasible(G, h, u):
                _copy(u_out, u)
                lam_out[j] = viol[j] / gg * 2.0
                return True
        return False

    @njit
    def _project(ubar, G, h, n_soft, u_out, lam_out, guess):
        """Exact projection of ubar onto {G u <= h} (same algorithm as barrier.project_exact),
        first trying the active set ``guess`` (the previous answer's) through its KKT check.  The
        slack of the relaxation acts on the first ``n_soft`` rows only."""
        k, m = G.shape
        lam_out[:] = 0.0
        _copy(u_out, ubar)
        if k == 0 or _feasible(G, h, ubar):
            return 0
        if _project_on(ubar, G, h, guess, u_out, lam_out):
            return 0
        _copy(u_out, ubar)
        viol = _mv(G, ubar) - h
        if _project_single(ubar, G, h, viol, u_out, lam_out):
            return 0
        ok, z, mu = _ldp(-G, viol)  # (an unverified iterate at NNLS's limit goes on to the relaxation)
        if ok > 0:
            for c in range(m):
                u_out[c] = ubar[c] + z[c]
            for j in range(k):
                lam_out[j] = 2.0 * mu[j]
            # polish on the active set NNLS found (its normal equations square the rounding)
            _project_on(ubar, G, h, np.flatnonzero(mu > 0.0), u_out, lam_out)
            return 0
        sw = np.sqrt(SLACK_WEIGHT)
        E = np.zeros((k + 1, m + 1))
        f = np.zeros(k + 1)
        for j in range(k):
            for c in range(m):
                E[j, c] = -G[j, c]
            f[j] = viol[j]
        E[:n_soft, m] = 1.0 / sw
        E[k, m] = 1.0
        ok, z, mu = _ldp(E, f)
        if ok <= 0:
            u_out[:] = np.nan
            return ok if ok < 0 else QP_RELAXATION_FAILED
        for c in range(m):
            u_out[c] = ubar[c] + z[c]
        for j in range(k):
            lam_out[j] = 2.0 * mu[j]
        return 1
