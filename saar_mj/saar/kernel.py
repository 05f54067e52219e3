"""Compiled closed loop: the same equations as ``ReferenceSystem``, in one numba kernel.

The plain numpy implementation (``reference.py``, ``observer.py``, ``compensator.py``,
``barrier.py``) is the definition; this kernel is its fast path and is tested against it.  One
kernel call evaluates the whole right-hand side, CBF QPs included, so the Python overhead per
evaluation is a single call.  Parameters travel in one flat float array whose layout both sides
derive from (N, n, m, M) (``layout.py``); ``compiled_reference.py`` is its Python side.
"""

from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency, but keep the plain path usable
    numba = None

from .attacks import EXP_CAP
from .barrier import ACTIVE_RANK_TOL, FEAS_TOL, LDP_TOL, NNLS_LIMIT_MESSAGE, RELAXATION_MESSAGE, SLACK_WEIGHT, QPFailure
from .layout import (P_A, P_A_AMP, P_A_KIND, P_A_OFFSET, P_A_OMEGA, P_A_PHASE, P_A_RATE, P_A_START, P_ALPHA, P_B,
                     P_BTP, P_C, P_C_IM, P_C_RE, P_DELTA, P_H, P_K, P_LAM_IM, P_LAM_RE, P_OL_AMP, P_OL_KIND,
                     P_OL_OFFSET, P_OL_OMEGA, P_OL_PHASE, P_OL_RATE, P_OL_START, P_Q, P_S, P_SCALARS, P_V_IM,
                     P_V_RE)

AVAILABLE = numba is not None
# negative statuses of the compiled CBF filter, and what each means
QP_RELAXATION_FAILED, QP_NNLS_LIMIT = -1, -2
QP_FAILURES = {QP_RELAXATION_FAILED: RELAXATION_MESSAGE, QP_NNLS_LIMIT: NNLS_LIMIT_MESSAGE}


def qp_failure(status: int) -> QPFailure:
    """The QPFailure of a negative status of the compiled filter."""
    return QPFailure(QP_FAILURES.get(int(status), f"the compiled CBF filter failed (status {int(status)})"))
HILDRETH_SWEEPS = 10  # joint scheme: dual coordinate sweeps that guess the active set
ACTIVE_SET_ITERATIONS = 30  # joint scheme: exact active-set iterations from a guess


if AVAILABLE:
    njit = numba.njit(cache=True, fastmath=False, error_model="numpy")
    njit_inline = numba.njit(cache=True, fastmath=False, error_model="numpy", inline="always")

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
        orthogonalised; LAPACK's lstsq when the columns are (nearly) dependent."""
        p, k = E.shape
        if k > p:
            return np.linalg.lstsq(E, f)[0]
        Q = E.copy()
        R = np.zeros((k, k))
        for j in range(k):
            norm0 = np.sqrt((Q[:, j] * Q[:, j]).sum())
            for _ in range(2):
                for i in range(j):
                    r = (Q[:, i] * Q[:, j]).sum()
                    R[i, j] += r
                    Q[:, j] -= r * Q[:, i]
            nj = np.sqrt((Q[:, j] * Q[:, j]).sum())
            if not nj > 1e-10 * norm0:
                return np.linalg.lstsq(E, f)[0]
            R[j, j] = nj
            Q[:, j] /= nj
        z = np.empty(k)
        for j in range(k - 1, -1, -1):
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
                    x[idx] = zp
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
                En[j] = E[j] / nj
                fn[j] = f[j] / nj
                scale = max(scale, abs(fn[j]))
        fn /= scale
        Ebig = np.empty((m + 1, k))
        Ebig[:m, :] = En.T
        Ebig[m, :] = fn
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

    @njit_inline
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
            Q[a] = G[guess[a]]
            norm0 = np.sqrt(_dot(Q[a], Q[a]))
            for _ in range(2):
                for b in range(a):
                    d = _dot(Q[b], Q[a])
                    R[b, a] += d
                    Q[a] -= d * Q[b]
            nrm = np.sqrt(_dot(Q[a], Q[a]))
            if not nrm > ACTIVE_RANK_TOL * norm0:  # (nearly) dependent rows: the general path decides
                return False
            R[a, a] = nrm
            Q[a] /= nrm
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
        u_out[:] = u
        lam_out[:] = 0.0
        for a in range(r):
            lam_out[guess[a]] = 2.0 * nu[a]
        return True

    @njit_inline
    def _project(ubar, G, h, n_soft, u_out, lam_out, guess):
        """Exact projection of ubar onto {G u <= h} (same algorithm as barrier.project_exact),
        first trying the active set ``guess`` (the previous answer's) through its KKT check.  The
        slack of the relaxation acts on the first ``n_soft`` rows only."""
        k, m = G.shape
        lam_out[:] = 0.0
        u_out[:] = ubar
        if k == 0 or _feasible(G, h, ubar):
            return 0
        if _project_on(ubar, G, h, guess, u_out, lam_out):
            return 0
        u_out[:] = ubar
        viol = _mv(G, ubar) - h
        order = np.argsort(-viol)
        for jj in range(k):
            j = order[jj]
            if viol[j] <= 0:
                break
            gg = _dot(G[j], G[j])
            if gg <= 0.0:
                continue
            u = ubar - (viol[j] / gg) * G[j]
            if _feasible(G, h, u):
                u_out[:] = u
                lam_out[j] = viol[j] / gg * 2.0
                return 0
        ok, z, mu = _ldp(-G, viol)  # (an unverified iterate at NNLS's limit goes on to the relaxation)
        if ok > 0:
            u_out[:] = ubar + z
            lam_out[:] = 2.0 * mu
            # polish on the active set NNLS found (its normal equations square the rounding)
            _project_on(ubar, G, h, np.flatnonzero(mu > 0.0), u_out, lam_out)
            return 0
        sw = np.sqrt(SLACK_WEIGHT)
        E = np.zeros((k + 1, m + 1))
        E[:k, :m] = -G
        E[:n_soft, m] = 1.0 / sw
        E[k, m] = 1.0
        f = np.zeros(k + 1)
        f[:k] = viol
        ok, z, mu = _ldp(E, f)
        if ok <= 0:
            u_out[:] = np.nan
            return ok if ok < 0 else QP_RELAXATION_FAILED
        u_out[:] = ubar + z[:m]
        lam_out[:] = 2.0 * mu[:k]
        return 1

    @njit
    def _attack(kind, amp, rate, omega, phase, start, offset, on, t, out):
        N, d = amp.shape
        for i in range(N):
            if not on[i]:
                out[i, :] = 0.0
                continue
            kd = int(kind[i])
            for k in range(d):
                if kd == 0:
                    out[i, k] = amp[i, k] * np.exp(min(rate[i, k] * (t - offset[i]), EXP_CAP))
                elif kd == 1:
                    out[i, k] = amp[i, k]
                elif kd == 2:
                    out[i, k] = amp[i, k] * np.sin(omega[i, k] * (t - start[i]) + phase[i, k])
                else:
                    out[i, k] = amp[i, k] + rate[i, k] * (t - start[i])

    @njit
    def _velocity(Ax, B, u, out):
        """out_i = A_i x_i + B_i u_i (eq: follower dynamics), from Ax [N, n]."""
        N, n = Ax.shape
        m = u.shape[1]
        for i in range(N):
            for a in range(n):
                acc = Ax[i, a]
                for c in range(m):
                    acc += B[i, a, c] * u[i, c]
                out[i, a] = acc

    @njit
    def backward_filter(x, Ax, B, ubar, d_s, delta, pairs, u, active, hint, bound):
        """The sequential backward CBF scheme (same as barrier.SafetyFilter), filling u and active.

        ``hint`` [N, N + 2m] holds the active rows of the previous call (pairs, then the input
        bound's rows u_ik <= bound and -u_ik <= bound) and is updated to this call's: each agent's
        QP first tries that active set (exact when its KKT check passes), which saves the general
        active-set solve while the active set does not change.  ``bound`` = inf: no input bound.
        Returns the number of infeasible QPs, or a negative status of QP_FAILURES.
        """
        N, n = x.shape
        m = ubar.shape[1]
        u[:, :] = ubar
        n_box = 2 * m if np.isfinite(bound) else 0
        if n_box:
            for c in range(m):
                u[N - 1, c] = min(max(u[N - 1, c], -bound), bound)
        infeasible = 0
        xdot = np.empty((N, n))
        _velocity(Ax, B, u, xdot)
        u_i = np.empty(m)
        js = np.empty(N, dtype=np.int64)
        d_buf = np.empty((N, n))
        h_all = np.empty(N)
        viol = np.empty(N)
        cand = np.zeros(N, dtype=np.bool_)
        prev_active = np.zeros(N, dtype=np.bool_)
        prev_box = np.zeros(max(n_box, 1), dtype=np.bool_)
        rows = np.empty(N + n_box, dtype=np.int64)  # candidate pair positions jj (then -1 for the bound)
        G_buf = np.empty((N + n_box, m))
        h_buf = np.empty(N + n_box)
        lam_buf = np.empty(N + n_box)
        guess_buf = np.empty(N + n_box, dtype=np.int64)
        Bub = np.empty(n)
        for i in range(N - 2, -1, -1):  # u_N = ubar_N, then N-1, ..., 1
            k = 0
            for j in range(i + 1, N):
                if pairs[i, j] > 0.5:
                    js[k] = j
                    k += 1
            # eq: the safety constraints G_j u_i <= h_j, G_j = -2 d_j^T B_i, for every listed pair;
            # viol_j = G_j ubar_i - h_j.  Only candidate rows (violated at ubar_i, or active last
            # time) enter the QP; the others are checked against its answer (screening below).
            for a in range(n):
                acc = 0.0
                for c in range(m):
                    acc += B[i, a, c] * ubar[i, c]
                Bub[a] = acc
            for jj in range(k):
                j = js[jj]
                dd = 0.0
                dAx = 0.0
                dxd = 0.0
                dBu = 0.0
                for a in range(n):
                    da = x[i, a] - x[j, a]
                    d_buf[jj, a] = da
                    dd += da * da
                    dAx += da * Ax[i, a]
                    dxd += da * xdot[j, a]
                    dBu += da * Bub[a]
                h_all[jj] = -delta[i, j] * (d_s * d_s - dd) + 2.0 * dAx - 2.0 * dxd
                viol[jj] = -2.0 * dBu - h_all[jj]
                cand[jj] = viol[jj] > 0.0 or hint[i, j] > 0.5
                prev_active[jj] = False
            first_pass = True
            while True:
                kc = 0
                n_guess = 0
                for jj in range(k):
                    if cand[jj]:
                        for c in range(m):
                            acc = 0.0
                            for a in range(n):
                                acc -= 2.0 * d_buf[jj, a] * B[i, a, c]
                            G_buf[kc, c] = acc
                        h_buf[kc] = h_all[jj]
                        rows[kc] = jj
                        if prev_active[jj] or (first_pass and hint[i, js[jj]] > 0.5):
                            guess_buf[n_guess] = kc
                            n_guess += 1
                        kc += 1
                for r in range(n_box):  # the input bound, [I; -I] u_i <= bound
                    for c in range(m):
                        G_buf[kc + r, c] = 0.0
                    G_buf[kc + r, r % m] = 1.0 if r < m else -1.0
                    h_buf[kc + r] = bound
                    rows[kc + r] = -1
                    if (prev_box[r] if not first_pass else hint[i, N + r] > 0.5):
                        guess_buf[n_guess] = kc + r
                        n_guess += 1
                G, h, lam = G_buf[:kc + n_box], h_buf[:kc + n_box], lam_buf[:kc + n_box]
                status = _project(ubar[i], G, h, kc, u_i, lam, guess_buf[:n_guess])
                if status < 0:
                    return status
                first_pass = False  # a further pass starts from this pass's active set
                for r in range(kc):
                    prev_active[rows[r]] = lam[r] > 1e-9
                for r in range(n_box):
                    prev_box[r] = lam[kc + r] > 1e-9
                # Screening: the left-out rows are checked at the answer, G_j u_i - h_j =
                # -2 d_j^T B_i u_i - h_j, with the same relative tolerance as _feasible; when they all
                # hold, the candidate QP's answer meets the full QP's constraints and is therefore its
                # (unique) answer.  Otherwise the violated rows join and the QP is solved again.
                umax = 0.0
                for c in range(m):
                    umax = max(umax, abs(u_i[c]))
                for a in range(n):
                    acc = 0.0
                    for c in range(m):
                        acc += B[i, a, c] * u_i[c]
                    Bub[a] = acc
                grew = False
                for jj in range(k):
                    if cand[jj]:
                        continue
                    gu = 0.0
                    for a in range(n):
                        gu -= 2.0 * d_buf[jj, a] * Bub[a]
                    if gu - h_all[jj] <= 0.0:
                        continue
                    gsum = 0.0
                    for c in range(m):
                        acc = 0.0
                        for a in range(n):
                            acc -= 2.0 * d_buf[jj, a] * B[i, a, c]
                        gsum += abs(acc)
                    if (gu - h_all[jj]) / (1.0 + abs(h_all[jj]) + gsum * (1.0 + umax)) > FEAS_TOL:
                        cand[jj] = True
                        grew = True
                if not grew:
                    break
            infeasible += status
            for c in range(m):
                u[i, c] = u_i[c]
            for a in range(n):
                acc = Ax[i, a]
                for c in range(m):
                    acc += B[i, a, c] * u_i[c]
                xdot[i, a] = acc
            for jj in range(k):
                active[i, js[jj]] = 0.0
                hint[i, js[jj]] = 0.0
            for r in range(kc):
                on = 1.0 if lam[r] > 1e-9 else 0.0
                active[i, js[rows[r]]] = on
                hint[i, js[rows[r]]] = on
            for r in range(n_box):
                hint[i, N + r] = 1.0 if lam[kc + r] > 1e-9 else 0.0
        return infeasible

    # ---- the joint scheme (beyond the paper): one QP over the stacked inputs ------------------
    # A row r of the joint QP is g_r . u <= hh_r with g_r nonzero in at most two agents' inputs:
    # ga[r] on agent ra[r] and gb[r] on agent rb[r] (rb = -1 for a row of the input bound).

    # (Index loops, not row views: a view costs reference counting per call, and these helpers run
    # once per row and sweep.)
    @njit_inline
    def _row_dot(r, s, ra, rb, ga, gb):
        """g_r . g_s."""
        m = ga.shape[1]
        acc = 0.0
        if ra[r] == ra[s]:
            for c in range(m):
                acc += ga[r, c] * ga[s, c]
        if rb[s] >= 0 and ra[r] == rb[s]:
            for c in range(m):
                acc += ga[r, c] * gb[s, c]
        if rb[r] >= 0:
            if rb[r] == ra[s]:
                for c in range(m):
                    acc += gb[r, c] * ga[s, c]
            if rb[s] >= 0 and rb[r] == rb[s]:
                for c in range(m):
                    acc += gb[r, c] * gb[s, c]
        return acc

    @njit_inline
    def _row_apply(r, v, ra, rb, ga, gb):
        """g_r . v for v [N, m]."""
        m = ga.shape[1]
        i, j = ra[r], rb[r]
        acc = 0.0
        for c in range(m):
            acc += ga[r, c] * v[i, c]
        if j >= 0:
            for c in range(m):
                acc += gb[r, c] * v[j, c]
        return acc

    @njit_inline
    def _row_add(r, coef, v, ra, rb, ga, gb):
        """v += coef g_r."""
        m = ga.shape[1]
        i, j = ra[r], rb[r]
        for c in range(m):
            v[i, c] += coef * ga[r, c]
        if j >= 0:
            for c in range(m):
                v[j, c] += coef * gb[r, c]

    @njit_inline
    def _row_holds(r, u, slack, ra, rb, ga, gb, hh, gsum, umax):
        """g_r . u - slack <= hh_r within the relative tolerance of barrier._violation (umax: the
        largest |u_ik| over all inputs, as there)."""
        excess = _row_apply(r, u, ra, rb, ga, gb) - hh[r] - slack
        return excess <= 0.0 or excess / (1.0 + abs(hh[r]) + gsum[r] * (1.0 + umax)) <= FEAS_TOL

    @njit_inline
    def _abs_max(v):
        """max |v_ik| over an [N, m] array."""
        out = 0.0
        for i in range(v.shape[0]):
            for c in range(v.shape[1]):
                out = max(out, abs(v[i, c]))
        return out

    @njit
    def _cholesky_append(L, p, col, diag):
        """Extend the Cholesky factor L[:p, :p] by one row with the new column ``col`` [p] and
        diagonal ``diag``; returns False when the new column is (nearly) dependent."""
        for a in range(p):
            acc = col[a]
            for c in range(a):
                acc -= L[p, c] * L[a, c]
            L[p, a] = acc / L[a, a]
        acc = diag
        for c in range(p):
            acc -= L[p, c] * L[p, c]
        if not acc > 1e-13 * diag:
            return False
        L[p, p] = np.sqrt(acc)
        return True

    @njit
    def _cholesky_delete(L, p, a):
        """Remove row and column ``a`` from the matrix L L^T (L p x p lower triangular) in place:
        the rows below move up, and Givens rotations of neighbouring columns make L triangular
        again (its last column becomes zero)."""
        for b in range(a, p - 1):
            for c in range(b + 2):
                L[b, c] = L[b + 1, c]
        for c in range(a, p - 1):
            x, y = L[c, c], L[c, c + 1]
            r = np.hypot(x, y)
            if r == 0.0:
                continue
            cs, sn = x / r, y / r
            for b in range(c, p - 1):
                x, y = L[b, c], L[b, c + 1]
                L[b, c] = cs * x + sn * y
                L[b, c + 1] = -sn * x + cs * y
            if L[c, c] < 0.0:  # keep a positive diagonal
                for b in range(c, p - 1):
                    L[b, c] = -L[b, c]
        for b in range(p):
            L[b, p - 1] = 0.0
        for c in range(p):
            L[p - 1, c] = 0.0

    @njit
    def _cholesky_solve(L, p, b, out):
        """out = (L L^T)^-1 b on the leading p x p block."""
        for a in range(p):
            acc = b[a]
            for c in range(a):
                acc -= L[a, c] * out[c]
            out[a] = acc / L[a, a]
        for a in range(p - 1, -1, -1):
            acc = out[a]
            for c in range(a + 1, p):
                acc -= L[c, a] * out[c]
            out[a] = acc / L[a, a]

    @njit
    def _joint_hildreth(cl, ra, rb, ga, gb, hh, u, nu, sweeps):
        """Dual coordinate ascent (Hildreth's method) on the candidate rows: nu_r <- max(0, nu_r +
        (g_r . u - hh_r) / ||g_r||^2), u <- u - (change of nu_r) g_r, from the nu and
        u = ubar - sum nu_r g_r given.  Cheap sweeps that find the active set; the answer itself is
        then computed and checked exactly (_joint_active_set)."""
        k = len(cl)
        gg = np.empty(k)
        for t in range(k):
            gg[t] = _row_dot(cl[t], cl[t], ra, rb, ga, gb)
        for sweep in range(sweeps):
            change = 0.0
            size = 1.0
            for t in range(k):
                r = cl[t]
                if gg[t] <= 0.0:
                    continue
                new = max(0.0, nu[r] + (_row_apply(r, u, ra, rb, ga, gb) - hh[r]) / gg[t])
                dn = new - nu[r]
                if dn != 0.0:
                    _row_add(r, -dn, u, ra, rb, ga, gb)
                    nu[r] = new
                    change = max(change, abs(dn) * np.sqrt(gg[t]))
                size = max(size, abs(hh[r]))
            if change <= 1e-9 * size:
                return sweep + 1
        return sweeps

    @njit
    def _rows_by_agent(W, p, ra, rb, N, start, members):
        """For the working rows W[:p]: members[start[a]:start[a + 1]] are the positions t (into W)
        of the rows that involve agent a."""
        start[:] = 0
        for t in range(p):
            start[ra[W[t]] + 1] += 1
            if rb[W[t]] >= 0:
                start[rb[W[t]] + 1] += 1
        for a in range(N):
            start[a + 1] += start[a]
        fill = start[:N].copy()
        for t in range(p):
            members[fill[ra[W[t]]]] = t
            fill[ra[W[t]]] += 1
            if rb[W[t]] >= 0:
                members[fill[rb[W[t]]]] = t
                fill[rb[W[t]]] += 1

    @njit
    def _reverse_cuthill_mckee(W, p, ra, rb, start, members, order):
        """A reverse Cuthill-McKee order of the working rows W[:p] (rows are neighbours when they
        share an agent): breadth first from a row of least degree, neighbours by increasing degree,
        reversed.  It keeps the envelope of the rows' Gram matrix narrow."""
        deg = np.empty(p, dtype=np.int64)
        for t in range(p):
            r = W[t]
            deg[t] = start[ra[r] + 1] - start[ra[r]] - 1
            if rb[r] >= 0:
                deg[t] += start[rb[r] + 1] - start[rb[r]] - 1
        seen = np.zeros(p, dtype=np.bool_)
        by_degree = np.argsort(deg)
        q = 0
        head = 0
        nxt = 0
        while q < p:
            while seen[by_degree[nxt]]:  # a new component starts at its least connected row
                nxt += 1
            s = by_degree[nxt]
            seen[s] = True
            order[q] = s
            q += 1
            while head < q:
                t = order[head]
                head += 1
                first = q
                for side in range(2):
                    a = ra[W[t]] if side == 0 else rb[W[t]]
                    if a < 0:
                        continue
                    for e in range(start[a], start[a + 1]):
                        t2 = members[e]
                        if not seen[t2]:
                            seen[t2] = True
                            order[q] = t2
                            q += 1
                for e in range(first + 1, q):  # by increasing degree (insertion sort, short lists)
                    v = order[e]
                    f = e - 1
                    while f >= first and deg[order[f]] > deg[v]:
                        order[f + 1] = order[f]
                        f -= 1
                    order[f + 1] = v
        for e in range(p // 2):
            order[e], order[p - 1 - e] = order[p - 1 - e], order[e]

    @njit
    def _envelope_cholesky(W, p, ra, rb, ga, gb, start, members, order, n_max, fl, frow, lo, off, env,
                           scratch):
        """Cholesky factor L of the Gram matrix of the working rows W[:p] taken in ``order``, in
        envelope storage: row k of L holds columns lo[k]..k at env[off[k]:off[k + 1]].  The Gram
        matrix is sparse (rows interact only through a shared agent), and in a reverse Cuthill-McKee
        order so is the envelope, which Cholesky fills no further.  A row (nearly) dependent on the
        rows before it is left out (fl[t] = -1); at most ``n_max`` rows (the number of inputs) can be
        independent.  Returns the number of rows factored; frow[k] is the position t in W of
        factor row k, fl[t] its factor row."""
        fl[:p] = -1
        q = 0
        off[0] = 0
        for e in range(p):
            t = order[e]
            r = W[t]
            if q == n_max:
                continue
            low = q
            for side in range(2):
                a = ra[r] if side == 0 else rb[r]
                if a < 0:
                    continue
                for s in range(start[a], start[a + 1]):
                    k2 = fl[members[s]]
                    if k2 >= 0 and k2 < low:
                        low = k2
            for c in range(low, q):
                scratch[c] = 0.0
            for side in range(2):
                a = ra[r] if side == 0 else rb[r]
                if a < 0:
                    continue
                for s in range(start[a], start[a + 1]):
                    t2 = members[s]
                    k2 = fl[t2]
                    if k2 >= 0 and t2 != t:
                        scratch[k2] = _row_dot(r, W[t2], ra, rb, ga, gb)
            diag = _row_dot(r, r, ra, rb, ga, gb)
            if not diag > 0.0:
                continue
            base = off[q] - low
            for c in range(low, q):  # forward substitution along the envelope
                acc = scratch[c]
                c0 = max(low, lo[c])
                basec = off[c] - lo[c]
                for b in range(c0, c):
                    acc -= env[base + b] * env[basec + b]
                env[base + c] = acc / env[basec + c]
            acc = diag
            for c in range(low, q):
                acc -= env[base + c] * env[base + c]
            if not acc > 1e-13 * diag:
                continue  # (nearly) dependent on the rows factored before it
            env[base + q] = np.sqrt(acc)
            lo[q] = low
            off[q + 1] = off[q] + q - low + 1
            fl[t] = q
            frow[q] = t
            q += 1
        return q

    @njit
    def _envelope_solve(q, lo, off, env, b, out):
        """out = (L L^T)^-1 b for the envelope factor of _envelope_cholesky (q rows)."""
        for k in range(q):
            acc = b[k]
            base = off[k] - lo[k]
            for c in range(lo[k], k):
                acc -= env[base + c] * out[c]
            out[k] = acc / env[base + k]
        for k in range(q - 1, -1, -1):
            base = off[k] - lo[k]
            out[k] /= env[base + k]
            for c in range(lo[k], k):
                out[c] -= env[base + c] * out[k]

    @njit
    def _joint_active_set(inset, R, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu, max_iter):
        """Primal active-set iterations from the rows ``inset``: solve the equality-constrained
        projection on them (the sparse Cholesky factor of their Gram matrix in a reverse
        Cuthill-McKee order), drop the rows with negative multipliers, add the rows (of all R) it
        breaks; returns the number of iterations once neither happens (the KKT conditions of the
        whole QP hold: the answer is exact), 0 when the iteration limit is reached or a row the
        answer breaks is (nearly) dependent on the working rows.  Dependent working rows are left
        out of the factor; the answer must then meet them like any other row."""
        N, m = ubar.shape
        n_u = N * m
        W = np.empty(R, dtype=np.int64)
        start = np.empty(N + 1, dtype=np.int64)
        members = np.empty(2 * R, dtype=np.int64)
        order = np.empty(R, dtype=np.int64)
        fl = np.empty(R, dtype=np.int64)
        frow = np.empty(n_u, dtype=np.int64)
        lo = np.empty(n_u, dtype=np.int64)
        off = np.empty(n_u + 1, dtype=np.int64)
        env = np.empty(n_u * (n_u + 1) // 2)
        scratch = np.empty(n_u)
        rhs = np.empty(n_u)
        sol = np.empty(n_u)
        dependent = np.zeros(R, dtype=np.bool_)
        for it in range(max_iter):
            p = 0
            for r in range(R):
                dependent[r] = False
                if inset[r]:
                    W[p] = r
                    p += 1
            _rows_by_agent(W, p, ra, rb, N, start, members)
            _reverse_cuthill_mckee(W, p, ra, rb, start, members, order)
            q = _envelope_cholesky(W, p, ra, rb, ga, gb, start, members, order, n_u, fl, frow, lo, off, env,
                                   scratch)
            for t in range(p):
                if fl[t] < 0:
                    inset[W[t]] = False
                    dependent[W[t]] = True
            for k in range(q):
                rhs[k] = viol[W[frow[k]]]
            _envelope_solve(q, lo, off, env, rhs, sol)
            u[:, :] = ubar
            for k in range(q):
                _row_add(W[frow[k]], -sol[k], u, ra, rb, ga, gb)
            dropped = False
            for k in range(q):
                if sol[k] < 0.0:
                    inset[W[frow[k]]] = False
                    dropped = True
            if dropped:
                continue
            added = False
            umax = _abs_max(u)
            for r in range(R):
                if not inset[r] and not _row_holds(r, u, 0.0, ra, rb, ga, gb, hh, gsum, umax):
                    if dependent[r]:
                        return 0
                    inset[r] = True
                    added = True
            if not added:
                nu[:] = 0.0
                for k in range(q):
                    nu[W[frow[k]]] = sol[k]
                return it + 1
        return 0

    @njit
    def _joint_ldp(cl, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu, n_var):
        """The least-distance programme of the candidate rows ``cl`` through Lawson-Hanson NNLS in
        Gram form: the NNLS of barrier._ldp, min ||Ebig y - e|| with Ebig = [E^T; f^T] (rows of E the
        unit-scaled -g_r, f their scaled violations), run on Ebig^T Ebig = E E^T + f f^T, whose
        entries need only the rows sharing an agent.  The factor of the passive set grows by one row
        per added column and loses one by Givens rotations per dropped column; a column (nearly)
        dependent on the passive ones, or whose own coefficient is not positive, does not enter.
        Returns 0 (solved, u and nu filled), 1 (infeasible), 2 (rounding trouble), 3 (iteration
        limit) or 4 (u and nu filled but not verified: a row broken beyond the tolerance, the
        normal equations' rounding)."""
        k = len(cl)
        N, m = ubar.shape
        norm = np.empty(k)
        fn = np.empty(k)
        scale = 1.0
        for t in range(k):
            norm[t] = np.sqrt(_row_dot(cl[t], cl[t], ra, rb, ga, gb))
            if norm[t] <= 1e-300:
                return 2
            fn[t] = viol[cl[t]] / norm[t]
            scale = max(scale, abs(fn[t]))
        for t in range(k):
            fn[t] /= scale
        cap = min(k, n_var + 1)
        L = np.zeros((cap, cap))
        P = np.empty(cap, dtype=np.int64)  # passive positions t (into cl), in factor order
        p = 0
        passive = np.zeros(k, dtype=np.bool_)
        y = np.zeros(k)
        vz = np.zeros((N, m))  # sum_t (y_t / norm_t) g_t, so E^T y = -vz
        col = np.empty(cap)
        rhs = np.empty(cap)
        zp = np.empty(cap)
        tol = 10.0 * 2.220446049250313e-16 * k * (np.sqrt(2.0 * m) + 1.0) * max(n_var + 1, k)
        rejected = np.zeros(k, dtype=np.bool_)  # no entry until y changes (Lawson-Hanson, ch. 23)
        it = 0
        maxiter = 50 * (k + n_var + 1)
        while True:
            if it >= maxiter:
                return 3
            fy = 0.0
            for t in range(k):
                fy += fn[t] * y[t]
            j = -1
            best = tol
            for t in range(k):  # w = Ebig^T (e - Ebig y) = f - E E^T y - f (f^T y)
                if not passive[t] and not rejected[t]:
                    w = fn[t] - _row_apply(cl[t], vz, ra, rb, ga, gb) / norm[t] - fn[t] * fy
                    if w > best:
                        best = w
                        j = t
            if j < 0 or p == cap:  # optimal (p == cap: the passive columns span the whole space)
                break
            for a in range(p):
                col[a] = _row_dot(cl[P[a]], cl[j], ra, rb, ga, gb) / (norm[P[a]] * norm[j]) + fn[P[a]] * fn[j]
            if not _cholesky_append(L, p, col, 1.0 + fn[j] * fn[j]):
                rejected[j] = True  # (nearly) dependent on the passive columns: its w is rounding
                continue
            P[p] = j
            p += 1
            passive[j] = True
            entering = True
            while True:
                it += 1
                for a in range(p):
                    rhs[a] = fn[P[a]]
                _cholesky_solve(L, p, rhs, zp)
                if entering:
                    entering = False
                    # Lawson-Hanson's entering rule: a column whose own coefficient in the least
                    # squares with it is not positive (rounding) does not enter; else it would leave
                    # at a zero step and be picked again, a cycle up to the iteration limit.
                    # Coefficients are tested against 0: a true coefficient under the gradient
                    # tolerance ``tol`` is part of the answer, not a zero.
                    if zp[p - 1] <= 0.0:
                        p -= 1
                        passive[j] = False
                        rejected[j] = True
                        break
                ok = True
                for a in range(p):
                    if zp[a] <= 0.0:
                        ok = False
                if ok:
                    for a in range(p):
                        y[P[a]] = zp[a]
                    rejected[:] = False
                    break
                step = np.inf
                for a in range(p):
                    if zp[a] <= 0.0:
                        denom = y[P[a]] - zp[a]
                        if denom > 0:
                            step = min(step, y[P[a]] / denom)
                if not np.isfinite(step):
                    step = 0.0
                for a in range(p):
                    y[P[a]] += step * (zp[a] - y[P[a]])
                for a in range(p - 1, -1, -1):  # the positions that reached zero leave the factor
                    if y[P[a]] <= tol:
                        y[P[a]] = 0.0
                        passive[P[a]] = False
                        _cholesky_delete(L, p, a)
                        for c in range(a, p - 1):
                            P[c] = P[c + 1]
                        p -= 1
                rejected[:] = False
                if p == 0 or it >= maxiter:
                    break
            vz[:, :] = 0.0
            for a in range(p):
                _row_add(cl[P[a]], y[P[a]] / norm[P[a]], vz, ra, rb, ga, gb)
        fy = 0.0
        for t in range(k):
            fy += fn[t] * y[t]
        r_last = fy - 1.0
        r2 = r_last * r_last
        for i in range(N):
            for c in range(m):
                r2 += vz[i, c] * vz[i, c]
        if np.sqrt(r2) <= 1e-12 or r_last >= -1e-12:
            return 1
        u[:, :] = ubar
        nu[:] = 0.0
        for t in range(k):
            if y[t] > 0.0:
                nu[cl[t]] = scale * y[t] / (norm[t] * -r_last)
                _row_add(cl[t], -nu[cl[t]], u, ra, rb, ga, gb)
        umax = _abs_max(u)
        for t in range(k):
            if not _row_holds(cl[t], u, 0.0, ra, rb, ga, gb, hh, gsum, umax):
                return 4  # u and nu filled, but a row is broken beyond the tolerance (rounding)
        return 0

    @njit
    def _joint_dense(cl, n_soft, ubar, ra, rb, ga, gb, hh, u, nu):
        """The candidate rows' QP as a dense problem over the inputs of the agents they involve,
        solved by _project (which also takes the slack relaxation).  Returns its status and the slack."""
        N, m = ubar.shape
        pos = np.full(N, -1, dtype=np.int64)
        agents = np.empty(N, dtype=np.int64)
        na = 0
        for t in range(len(cl)):
            for a in (ra[cl[t]], rb[cl[t]]):
                if a >= 0 and pos[a] < 0:
                    pos[a] = na
                    agents[na] = a
                    na += 1
        kc = len(cl)
        Gd = np.zeros((kc, na * m))
        hd = np.empty(kc)
        ub = np.empty(na * m)
        for t in range(kc):
            r = cl[t]
            for c in range(m):
                Gd[t, pos[ra[r]] * m + c] = ga[r, c]
                if rb[r] >= 0:
                    Gd[t, pos[rb[r]] * m + c] = gb[r, c]
            hd[t] = hh[r]
        for a in range(na):
            for c in range(m):
                ub[a * m + c] = ubar[agents[a], c]
        uc = np.empty(na * m)
        lam = np.empty(kc)
        status = _project(ub, Gd, hd, n_soft, uc, lam, np.zeros(0, dtype=np.int64))
        u[:, :] = ubar
        for a in range(na):
            for c in range(m):
                u[agents[a], c] = uc[a * m + c]
        nu[:] = 0.0
        slack = 0.0
        for t in range(kc):
            nu[cl[t]] = 0.5 * lam[t]
            if status == 1 and t < n_soft:
                slack = max(slack, _row_apply(cl[t], u, ra, rb, ga, gb) - hh[cl[t]])
        return status, slack

    @njit
    def joint_filter(x, Ax, B, ubar, d_s, delta, pairs, u, active, hint, bound):
        """The joint CBF QP (same as barrier.SafetyFilter with scheme "joint"), filling u and active
        (active[i, j], i < j: pair (i, j) active).  Arguments as backward_filter's; ``hint`` holds
        the previous call's active pairs hint[i, j] and bound rows hint[i, N + r] for every agent.
        Active-set iterations start from those rows (in a closed loop they rarely change), else
        from the rows that Hildreth sweeps find active; each ends only at the KKT point of the
        whole QP.  Where neither ends, Lawson-Hanson NNLS and the dense path solve the rows
        violated at ubar, and the others are checked at the answer and join when it breaks one.
        Returns 1 when the slack relaxation was needed, 0 otherwise, -1 on failure."""
        N, n = x.shape
        m = ubar.shape[1]
        n_box = 2 * m if np.isfinite(bound) else 0
        P = 0
        for i in range(N):
            for j in range(i + 1, N):
                if pairs[i, j] > 0.5:
                    P += 1
        R = P + N * n_box
        ra = np.empty(R, dtype=np.int64)
        rb = np.empty(R, dtype=np.int64)
        ga = np.zeros((R, m))
        gb = np.zeros((R, m))
        hh = np.empty(R)
        viol = np.empty(R)
        gsum = np.empty(R)
        cand = np.zeros(R, dtype=np.bool_)
        hinted = np.zeros(R, dtype=np.bool_)
        r = 0
        for i in range(N):  # eq: the safety constraints, u_i and u_j both free
            for j in range(i + 1, N):
                if pairs[i, j] > 0.5:
                    dd = 0.0
                    dA = 0.0
                    for a in range(n):
                        da = x[i, a] - x[j, a]
                        dd += da * da
                        dA += da * (Ax[i, a] - Ax[j, a])
                        for c in range(m):
                            ga[r, c] -= 2.0 * da * B[i, a, c]
                            gb[r, c] += 2.0 * da * B[j, a, c]
                    hh[r] = -delta[i, j] * (d_s * d_s - dd) + 2.0 * dA
                    ra[r] = i
                    rb[r] = j
                    hinted[r] = hint[i, j] > 0.5
                    r += 1
        for i in range(N):  # the input bound, [I; -I] u_i <= bound
            for q in range(n_box):
                ra[r] = i
                rb[r] = -1
                ga[r, q % m] = 1.0 if q < m else -1.0
                hh[r] = bound
                hinted[r] = hint[i, N + q] > 0.5
                r += 1
        for r in range(R):
            viol[r] = _row_apply(r, ubar, ra, rb, ga, gb) - hh[r]
            s = 0.0
            for c in range(m):
                s += abs(ga[r, c]) + abs(gb[r, c])
            gsum[r] = s
            cand[r] = viol[r] > 0.0 or hinted[r]
        nu = np.zeros(R)
        status = 0
        slack = 0.0
        u[:, :] = ubar
        clean = True
        umax = _abs_max(ubar)
        for r in range(R):
            if cand[r] and not _row_holds(r, ubar, 0.0, ra, rb, ga, gb, hh, gsum, umax):
                clean = False
                break
        if clean:  # ubar meets every row
            solved = True
        else:
            # 1. active-set iterations from the previous call's active rows (exact when they end)
            inset = hinted.copy()
            solved = inset.any() and _joint_active_set(inset, R, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu,
                                                       ACTIVE_SET_ITERATIONS) > 0
            if not solved:  # 2. from the active set that Hildreth sweeps over the violated rows find
                cl = np.flatnonzero(cand)
                nu[:] = 0.0
                u[:, :] = ubar
                for _ in range(4):  # sweeps over the violated rows; rows they break join
                    _joint_hildreth(cl, ra, rb, ga, gb, hh, u, nu, HILDRETH_SWEEPS)
                    grew = False
                    umax = _abs_max(u)
                    for r in range(R):
                        if not cand[r] and not _row_holds(r, u, 0.0, ra, rb, ga, gb, hh, gsum, umax):
                            cand[r] = True
                            grew = True
                    if not grew:
                        break
                    cl = np.flatnonzero(cand)
                inset = nu > 0.0
                solved = _joint_active_set(inset, R, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu,
                                           ACTIVE_SET_ITERATIONS) > 0
        while not solved:  # 3. Lawson-Hanson on the candidate rows, then the dense path (which relaxes)
            cl = np.flatnonzero(cand)
            code = _joint_ldp(cl, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu, N * m)
            if code == 0 or code == 4:  # polish: exact active-set iterations from its support
                inset = nu > 0.0
                u_ldp = u.copy()
                nu_ldp = nu.copy()
                if _joint_active_set(inset, R, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu,
                                     ACTIVE_SET_ITERATIONS) > 0:
                    break  # the KKT conditions of the whole QP hold
                u[:, :] = u_ldp
                nu[:] = nu_ldp
            if code != 0:
                n_soft = 0
                for t in range(len(cl)):
                    if cl[t] < P:
                        n_soft += 1
                status, slack = _joint_dense(cl, n_soft, ubar, ra, rb, ga, gb, hh, u, nu)
                if status < 0:
                    return -1
            solved = True  # screening: the rows left out are checked at the answer
            umax = _abs_max(u)
            for r in range(R):
                if not cand[r] and not _row_holds(r, u, slack if r < P else 0.0, ra, rb, ga, gb, hh, gsum, umax):
                    cand[r] = True
                    solved = False
        for i in range(N):
            for j in range(N):
                active[i, j] = 0.0
                hint[i, j] = 0.0
        for r in range(R):
            on = 1.0 if nu[r] > 5e-10 else 0.0
            if r < P:
                active[ra[r], rb[r]] = on
                hint[ra[r], rb[r]] = on
            else:
                hint[ra[r], N + (r - P) % n_box] = on
        return status

    @njit_inline
    def _param(fp, off, k):
        return fp[off[k]:off[k + 1]]

    @njit
    def exogenous(t, fp, off, dims, seg, leaders, gamma_a, gamma_ol):
        """The leaders x_r(t) = Re(V e^{lam t} c) (eq: leader dynamics) and both attack signals."""
        N, n, m, M = dims[0], dims[1], dims[2], dims[3]
        lam_re, lam_im = _param(fp, off, P_LAM_RE), _param(fp, off, P_LAM_IM)
        V_re, V_im = _param(fp, off, P_V_RE).reshape(n, n), _param(fp, off, P_V_IM).reshape(n, n)
        c_re, c_im = _param(fp, off, P_C_RE).reshape(n, M), _param(fp, off, P_C_IM).reshape(n, M)
        wr = np.empty(n)
        wi = np.empty(n)
        for b in range(n):  # e^{lam_b t}
            er = np.exp(lam_re[b] * t)
            wr[b] = er * np.cos(lam_im[b] * t)
            wi[b] = er * np.sin(lam_im[b] * t)
        for r in range(M):
            for a in range(n):
                acc = 0.0
                for b in range(n):
                    zr = wr[b] * c_re[b, r] - wi[b] * c_im[b, r]
                    zi = wr[b] * c_im[b, r] + wi[b] * c_re[b, r]
                    acc += V_re[a, b] * zr - V_im[a, b] * zi
                leaders[r, a] = acc
        on_a, on_ol = seg[0:N] > 0.5, seg[N:2 * N] > 0.5
        _attack(_param(fp, off, P_A_KIND), _param(fp, off, P_A_AMP).reshape(N, m),
                _param(fp, off, P_A_RATE).reshape(N, m), _param(fp, off, P_A_OMEGA).reshape(N, m),
                _param(fp, off, P_A_PHASE).reshape(N, m), _param(fp, off, P_A_START), _param(fp, off, P_A_OFFSET),
                on_a, t, gamma_a)
        _attack(_param(fp, off, P_OL_KIND), _param(fp, off, P_OL_AMP).reshape(N, n),
                _param(fp, off, P_OL_RATE).reshape(N, n), _param(fp, off, P_OL_OMEGA).reshape(N, n),
                _param(fp, off, P_OL_PHASE).reshape(N, n), _param(fp, off, P_OL_START), _param(fp, off, P_OL_OFFSET),
                on_ol, t, gamma_ol)

    @njit
    def observer(zeta, theta, leaders, gamma_ol, fp, off, dims, seg, xi, dzeta, dtheta):
        """xi_i (eq: containment information), dzeta_i (eq: single agent observer dynamics) and
        dtheta_i (eq: adaptive gain theta_i dynamics)."""
        N, n, M = dims[0], dims[1], dims[3]
        S = _param(fp, off, P_S).reshape(n, n)
        q = _param(fp, off, P_Q)
        sc = _param(fp, off, P_SCALARS)
        c0, resilient = sc[1], sc[2] > 0.5
        adj = seg[2 * N:2 * N + N * N].reshape(N, N)
        pin = seg[2 * N + N * N:2 * N + N * N + N * M].reshape(N, M)
        for i in range(N):
            xi[i, :] = 0.0
            for j in range(N):
                a_ij = adj[i, j]
                if a_ij != 0.0:
                    for a in range(n):
                        xi[i, a] += a_ij * (zeta[j, a] - zeta[i, a])
            for r in range(M):
                g_ir = pin[i, r]
                if g_ir != 0.0:
                    for a in range(n):
                        xi[i, a] += g_ir * (leaders[r, a] - zeta[i, a])
            gain = np.exp(min(theta[i], EXP_CAP)) if resilient else c0
            dtheta[i] = q[i] * _dot(xi[i], xi[i]) if resilient else 0.0
            for a in range(n):
                dzeta[i, a] = _dot(S[a], zeta[i]) + gain * xi[i, a] + gamma_ol[i, a]

    @njit
    def inputs(t, x, zeta, rho, gamma_a, fp, off, dims, gammahat, drho, ubar):
        """gammahat_i (eq: compensational signal), drhohat_i (eq: adaptively tuned parameter) and
        the corrupted input ubar_i = u^c_i - gammahat_i + gamma^a_i (eq: control input), with
        u^c_i = K_i x_i + H_i zeta_i (eq: conventional control input)."""
        N, n, m = dims[0], dims[1], dims[2]
        K = _param(fp, off, P_K).reshape(N, m, n)
        H = _param(fp, off, P_H).reshape(N, m, n)
        BtP = _param(fp, off, P_BTP).reshape(N, m, n)
        alpha, c = _param(fp, off, P_ALPHA), _param(fp, off, P_C)
        sc = _param(fp, off, P_SCALARS)
        layer_floor, comp = sc[0], sc[3] > 0.5
        w = np.empty(m)
        for i in range(N):
            wn2 = 0.0
            for k in range(m):  # w = B_i^T P_i eps_i, eps_i = x_i - zeta_i
                acc = 0.0
                for a in range(n):
                    acc += BtP[i, k, a] * (x[i, a] - zeta[i, a])
                w[k] = acc
                wn2 += acc * acc
            wn = np.sqrt(wn2)
            if comp:
                layer = max(np.exp(-c[i] * t * t), layer_floor)
                scale = np.exp(min(rho[i], EXP_CAP)) / (wn + layer)
                for k in range(m):
                    gammahat[i, k] = w[k] * scale
                drho[i] = alpha[i] * wn
            else:
                gammahat[i, :] = 0.0
                drho[i] = 0.0
            for k in range(m):
                uc = 0.0
                for a in range(n):
                    uc += K[i, k, a] * x[i, a] + H[i, k, a] * zeta[i, a]
                ubar[i, k] = uc - gammahat[i, k] + gamma_a[i, k]

    @njit_inline
    def _filtered_by(solve, x, ubar, fp, off, dims, seg, u, active, hint, dx):
        """The CBF filter's u (or ubar when it is off) and dx_i = A_i x_i + B_i u_i
        (eq: follower dynamics), with ``solve`` the scheme's QP filter (backward_filter or
        joint_filter): a kernel that names one compiles that scheme's QP code alone.  Returns the
        number of infeasible QPs (negative: QP_FAILURES)."""
        N, n, m, M = dims[0], dims[1], dims[2], dims[3]
        A = _param(fp, off, P_A).reshape(N, n, n)
        B = _param(fp, off, P_B).reshape(N, n, m)
        sc = _param(fp, off, P_SCALARS)
        cbf, d_s, bound = sc[4] > 0.5, sc[5], sc[6]
        active[:, :] = 0.0
        Ax = np.empty((N, n))
        for i in range(N):
            for a in range(n):
                acc = 0.0
                for b in range(n):
                    acc += A[i, a, b] * x[i, b]
                Ax[i, a] = acc
        infeasible = 0
        if cbf:
            pairs = seg[2 * N + N * N + N * M:2 * N + 2 * N * N + N * M].reshape(N, N)
            delta = _param(fp, off, P_DELTA).reshape(N, N)
            infeasible = solve(x, Ax, B, ubar, d_s, delta, pairs, u, active, hint, bound)
            if infeasible < 0:
                return infeasible
        else:
            u[:, :] = ubar
        _velocity(Ax, B, u, dx)
        return infeasible

    @njit_inline
    def _joint(fp, off):
        return _param(fp, off, P_SCALARS)[7] > 0.5

    @njit_inline
    def filtered(x, ubar, fp, off, dims, seg, u, active, hint, dx):
        """_filtered_by with the scheme the packed scalars name (both schemes compiled)."""
        if _joint(fp, off):
            return _filtered_by(joint_filter, x, ubar, fp, off, dims, seg, u, active, hint, dx)
        return _filtered_by(backward_filter, x, ubar, fp, off, dims, seg, u, active, hint, dx)

    @njit_inline
    def out_views(out, dims):
        """Views of ``out`` = [dx, dzeta, dtheta, drhohat, leaders, u, ubar, gammahat, gamma_a,
        gamma_ol, active, xi]."""
        N, n, m, M = dims[0], dims[1], dims[2], dims[3]
        p = 0
        dx = out[p:p + N * n].reshape(N, n); p += N * n
        dzeta = out[p:p + N * n].reshape(N, n); p += N * n
        dtheta = out[p:p + N]; p += N
        drho = out[p:p + N]; p += N
        leaders = out[p:p + M * n].reshape(M, n); p += M * n
        u = out[p:p + N * m].reshape(N, m); p += N * m
        ubar = out[p:p + N * m].reshape(N, m); p += N * m
        gammahat = out[p:p + N * m].reshape(N, m); p += N * m
        gamma_a = out[p:p + N * m].reshape(N, m); p += N * m
        gamma_ol = out[p:p + N * n].reshape(N, n); p += N * n
        active = out[p:p + N * N].reshape(N, N); p += N * N
        xi = out[p:p + N * n].reshape(N, n)
        return dx, dzeta, dtheta, drho, leaders, u, ubar, gammahat, gamma_a, gamma_ol, active, xi

    @njit_inline
    def state_views(y, dims):
        N, n = dims[0], dims[1]
        return (y[:N * n].reshape(N, n), y[N * n:2 * N * n].reshape(N, n), y[2 * N * n:2 * N * n + N],
                y[2 * N * n + N:2 * N * n + 2 * N])

    @njit_inline
    def _closed_loop_by(solve, t, y, fp, off, dims, seg, out, hint):
        """Evaluate all signals into ``out`` (see out_views) with the QP filter ``solve``; returns
        the number of infeasible QPs (negative: QP_FAILURES).  seg = [on_a (N), on_ol (N), adjacency (N*N),
        pinning (N*M), CBF pairs (N*N)]."""
        dx, dzeta, dtheta, drho, leaders, u, ubar, gammahat, gamma_a, gamma_ol, active, xi = out_views(out, dims)
        x, zeta, theta, rho = state_views(y, dims)
        exogenous(t, fp, off, dims, seg, leaders, gamma_a, gamma_ol)
        observer(zeta, theta, leaders, gamma_ol, fp, off, dims, seg, xi, dzeta, dtheta)
        inputs(t, x, zeta, rho, gamma_a, fp, off, dims, gammahat, drho, ubar)
        return _filtered_by(solve, x, ubar, fp, off, dims, seg, u, active, hint, dx)

    @njit
    def closed_loop(t, y, fp, off, dims, seg, out, hint):
        """_closed_loop_by with the scheme the packed scalars name (the fixed-grid stepper's)."""
        if _joint(fp, off):
            return _closed_loop_by(joint_filter, t, y, fp, off, dims, seg, out, hint)
        return _closed_loop_by(backward_filter, t, y, fp, off, dims, seg, out, hint)

    @njit_inline
    def _batch_by(solve, ts, Y, fp, off, dims, seg, out, hint):
        status = np.empty(len(ts), dtype=np.int64)
        for k in range(len(ts)):
            status[k] = _closed_loop_by(solve, ts[k], Y[k], fp, off, dims, seg, out[k], hint)
        return status

    # The reference layer's entry points, one per CBF scheme, so that a run compiles (and loads)
    # only its own scheme's QP code: the joint scheme's is about half of the kernel's compile.
    @njit
    def closed_loop_batch(ts, Y, fp, off, dims, seg, out, hint):
        """The signals at samples (ts[k], Y[k]) into out[k], sequential scheme (or no CBF);
        returns per-sample statuses."""
        return _batch_by(backward_filter, ts, Y, fp, off, dims, seg, out, hint)

    @njit
    def closed_loop_batch_joint(ts, Y, fp, off, dims, seg, out, hint):
        """closed_loop_batch with the joint scheme."""
        return _batch_by(joint_filter, ts, Y, fp, off, dims, seg, out, hint)


def compiled_safety_filter(x, ubar, A, B, d_s, delta, pairs=None, input_bound=None, scheme="sequential"):
    """The compiled filter with the signature of :func:`barrier.safety_filter`'s core:
    positions x [N, n], nominal inputs ubar [N, m], A [N, n, n], B [N, n, m] -> (u, active, n_infeasible).
    ``pairs`` [N, N] bool restricts the constraints (None: all pairs); ``input_bound`` and
    ``scheme`` ("sequential" or "joint") as in :class:`barrier.SafetyFilter`."""
    from .barrier import SCHEMES

    if scheme not in SCHEMES:
        raise ValueError(f"unknown CBF scheme {scheme!r}; choose {' or '.join(SCHEMES)}")
    x = np.ascontiguousarray(x, float)
    ubar = np.ascontiguousarray(ubar, float)
    N = len(x)
    Ax = np.einsum("nij,nj->ni", A, x)
    delta = np.ascontiguousarray(np.broadcast_to(np.asarray(delta, float), (N, N)))
    mask = np.triu(np.ones((N, N)), 1) if pairs is None else np.asarray(pairs, float)
    u = np.empty_like(ubar)
    active = np.zeros((N, N))
    m = ubar.shape[1]
    solve = joint_filter if scheme == "joint" else backward_filter
    status = solve(x, Ax, np.ascontiguousarray(B, float), ubar, float(d_s), delta, mask, u, active,
                   np.zeros((N, N + 2 * m)), np.inf if input_bound is None else float(input_bound))
    if status < 0:
        raise qp_failure(status)
    return u, active.astype(bool), int(status)
