"""The compiled backward scheme of the CBF filter: the followers' QPs solved one after another,
each under the pairs with the followers already decided (the paper's sequential scheme)."""

from __future__ import annotations

import numpy as np

from .barrier import FEAS_TOL
from .jit import AVAILABLE
from .kernel_qp import _project


if AVAILABLE:
    from .jit import njit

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
