"""The compiled backward scheme of the CBF filter: the followers' QPs solved one after another,
each under the pairs with the followers already decided (the paper's sequential scheme).

Agent i's QP is min ||u_i - ubar_i||^2 under its pairs' constraints (eq: the safety
constraints) G_j u_i <= h_j, G_j = -2 d_j^T B_i, d_j = x_i - x_j, and, with an input bound, the
rows [I; -I] u_i <= bound.  Only candidate pair rows enter it: those violated at ubar_i or active
in the previous call (``hint``); the others are screened at its answer and join when violated.
"""

from __future__ import annotations

import numpy as np

from .barrier import FEAS_TOL
from .jit import AVAILABLE
from .kernel_qp import _project


if AVAILABLE:
    from .jit import njit, njit_inline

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

    @njit_inline
    def _pair_rows(i, x, Ax, B, ubar, xdot, d_s, delta, pairs, hint, js, d_buf, h_all, cand, Bub):
        """Agent i's listed pairs j > i into js, their d_j into d_buf and h_j into h_all, and the
        candidate rows (violated at ubar_i, viol_j = G_j ubar_i - h_j > 0, or active last time)
        into cand; returns how many pairs there are."""
        N, n = x.shape
        m = ubar.shape[1]
        for a in range(n):
            acc = 0.0
            for c in range(m):
                acc += B[i, a, c] * ubar[i, c]
            Bub[a] = acc
        k = 0
        for j in range(i + 1, N):
            if pairs[i, j] <= 0.5:
                continue
            js[k] = j
            dd = dAx = dxd = dBu = 0.0
            for a in range(n):
                da = x[i, a] - x[j, a]
                d_buf[k, a] = da
                dd += da * da
                dAx += da * Ax[i, a]
                dxd += da * xdot[j, a]
                dBu += da * Bub[a]
            h_all[k] = -delta[i, j] * (d_s * d_s - dd) + 2.0 * dAx - 2.0 * dxd
            cand[k] = -2.0 * dBu - h_all[k] > 0.0 or hint[i, j] > 0.5
            k += 1
        return k

    @njit_inline
    def _candidate_qp(i, k, js, d_buf, h_all, cand, B, bound, n_box, guess_active, guess_box, G_buf, h_buf,
                      rows, guess_buf):
        """Agent i's QP over its candidate rows (then the input bound's n_box rows) into G_buf and
        h_buf, the pair position of each row into rows (-1 for the bound), and the rows of the
        active-set guess (``guess_active`` per pair, ``guess_box`` per bound row) into guess_buf;
        returns (candidate rows, guessed rows)."""
        m = B.shape[2]
        n = B.shape[1]
        kc = np.int64(0)  # not the literal 0: numba would compile _project for Literal[int](0) too
        n_guess = 0
        for jj in range(k):
            if not cand[jj]:
                continue
            for c in range(m):
                acc = 0.0
                for a in range(n):
                    acc -= 2.0 * d_buf[jj, a] * B[i, a, c]
                G_buf[kc, c] = acc
            h_buf[kc] = h_all[jj]
            rows[kc] = jj
            if guess_active[jj]:
                guess_buf[n_guess] = kc
                n_guess += 1
            kc += 1
        for r in range(n_box):  # the input bound, [I; -I] u_i <= bound
            for c in range(m):
                G_buf[kc + r, c] = 0.0
            G_buf[kc + r, r % m] = 1.0 if r < m else -1.0
            h_buf[kc + r] = bound
            rows[kc + r] = -1
            if guess_box[r]:
                guess_buf[n_guess] = kc + r
                n_guess += 1
        return kc, n_guess

    @njit_inline
    def _screen(i, k, d_buf, h_all, cand, B, u_i, Bu):
        """The left-out rows checked at the QP's answer u_i, G_j u_i - h_j = -2 d_j^T B_i u_i - h_j,
        with the relative tolerance of kernel_qp._feasible; violated rows become candidates.
        Returns whether any did (when none does, the candidate QP's answer meets the full QP's
        constraints and is therefore its unique answer)."""
        n = B.shape[1]
        m = B.shape[2]
        umax = 0.0
        for c in range(m):
            umax = max(umax, abs(u_i[c]))
        for a in range(n):
            acc = 0.0
            for c in range(m):
                acc += B[i, a, c] * u_i[c]
            Bu[a] = acc
        grew = False
        for jj in range(k):
            if cand[jj]:
                continue
            gu = 0.0
            for a in range(n):
                gu -= 2.0 * d_buf[jj, a] * Bu[a]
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
        return grew

    @njit_inline
    def _record(i, k, kc, n_box, js, rows, lam, u_i, Ax, B, u, xdot, active, hint):
        """Agent i's answer into u and xdot, its active pairs into active and hint, and its active
        bound rows into hint."""
        N, n = Ax.shape
        m = u.shape[1]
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
        for i in range(N):
            for c in range(m):
                u[i, c] = ubar[i, c]
        n_box = 2 * m if np.isfinite(bound) else 0
        if n_box:
            for c in range(m):
                u[N - 1, c] = min(max(u[N - 1, c], -bound), bound)
        xdot = np.empty((N, n))
        _velocity(Ax, B, u, xdot)
        u_i = np.empty(m)
        Bu = np.empty(n)  # B_i ubar_i, then B_i u_i
        js = np.empty(N, dtype=np.int64)
        d_buf = np.empty((N, n))
        h_all = np.empty(N)
        cand = np.zeros(N, dtype=np.bool_)
        guess_active = np.zeros(N, dtype=np.bool_)
        guess_box = np.zeros(max(n_box, 1), dtype=np.bool_)
        rows = np.empty(N + n_box, dtype=np.int64)
        G_buf = np.empty((N + n_box, m))
        h_buf = np.empty(N + n_box)
        lam_buf = np.empty(N + n_box)
        guess_buf = np.empty(N + n_box, dtype=np.int64)
        infeasible = 0
        for i in range(N - 2, -1, -1):  # u_N = ubar_N, then N-1, ..., 1
            k = _pair_rows(i, x, Ax, B, ubar, xdot, d_s, delta, pairs, hint, js, d_buf, h_all, cand, Bu)
            for jj in range(k):  # the first pass guesses the previous call's active set
                guess_active[jj] = hint[i, js[jj]] > 0.5
            for r in range(n_box):
                guess_box[r] = hint[i, N + r] > 0.5
            while True:
                kc, n_guess = _candidate_qp(i, k, js, d_buf, h_all, cand, B, bound, n_box, guess_active,
                                            guess_box, G_buf, h_buf, rows, guess_buf)
                lam = lam_buf[:kc + n_box]
                status = _project(ubar[i], G_buf[:kc + n_box], h_buf[:kc + n_box], kc, u_i, lam,
                                  guess_buf[:n_guess])
                if status < 0:
                    return status
                for jj in range(k):  # a further pass starts from this pass's active set
                    guess_active[jj] = False
                for r in range(kc):
                    guess_active[rows[r]] = lam[r] > 1e-9
                for r in range(n_box):
                    guess_box[r] = lam[kc + r] > 1e-9
                if not _screen(i, k, d_buf, h_all, cand, B, u_i, Bu):
                    break
            infeasible += status
            _record(i, k, kc, n_box, js, rows, lam, u_i, Ax, B, u, xdot, active, hint)
        return infeasible
