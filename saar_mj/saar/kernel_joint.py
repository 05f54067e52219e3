"""The compiled joint CBF QP (beyond the paper): one QP over all followers' inputs, its rows
touching at most two followers.  Goldfarb and Idnani's dual method, which cannot cycle, started at
the projection on the previous call's active rows (or, cold, on the rows Hildreth sweeps find
active); it ends only at the KKT point of the whole QP."""

from __future__ import annotations

import numpy as np

from .barrier import FEAS_TOL
from .jit import AVAILABLE
from .kernel_qp import _project

HILDRETH_SWEEPS = 10  # joint scheme: dual coordinate sweeps that guess the active set on a cold start


if AVAILABLE:
    from .jit import njit, njit_inline

    # ---- the joint scheme (beyond the paper): one QP over the stacked inputs ------------------
    # A row r of the joint QP is g_r . u <= hh_r with g_r nonzero in at most two agents' inputs:
    # ga[r] on agent ra[r] and gb[r] on agent rb[r] (rb = -1 for a row of the input bound).
    # A counter handed to a compiled callee starts as np.int64, not as a literal 0 or -1: numba
    # types the call while the counter's type is still Literal[int] and would compile the callee
    # once more for it.

    @njit_inline
    def _abs_max(v):
        """max |v_ik| over an [N, m] array."""
        out = 0.0
        for i in range(v.shape[0]):
            for c in range(v.shape[1]):
                out = max(out, abs(v[i, c]))
        return out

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

    @njit_inline
    def _factor_solve(L, lo, p, b, out):
        """out = (L L^T)^-1 b for the dense factor of the working rows (p rows, row k zero left of
        column lo[k])."""
        for k in range(p):
            acc = b[k]
            for c in range(lo[k], k):
                acc -= L[k, c] * out[c]
            out[k] = acc / L[k, k]
        for k in range(p - 1, -1, -1):  # by rows of L
            out[k] /= L[k, k]
            for c in range(lo[k], k):
                out[c] -= L[k, c] * out[k]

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

    @njit
    def _cholesky_delete(L, lo, p, a):
        """Remove row and column ``a`` from the matrix L L^T (L p x p lower triangular) in place:
        the rows below move up, and Givens rotations of neighbouring columns (c, c + 1), c >= a,
        make L triangular again (its last row and column become zero).  Row by row: rotation c is
        found on row c, after the rotations before it, and applied to the rows below.  Row k of L
        is zero left of column lo[k]; a row that moves up keeps its lo, or lo - 1 where that is
        beyond a (the rotations shift its entries one column left), and rotations of two zeros are
        skipped."""
        for b in range(a, p - 1):
            for c in range(b + 2):
                L[b, c] = L[b + 1, c]
            lo[b] = lo[b + 1] if lo[b + 1] <= a else lo[b + 1] - 1
        cs = np.ones(p)
        sn = np.zeros(p)
        for b in range(a, p - 1):
            for c in range(max(a, lo[b]), b):
                x, y = L[b, c], L[b, c + 1]
                L[b, c] = cs[c] * x + sn[c] * y
                L[b, c + 1] = -sn[c] * x + cs[c] * y
            x, y = L[b, b], L[b, b + 1]
            r = np.hypot(x, y)
            if r > 0.0:  # the rotated diagonal is r, positive
                cs[b], sn[b] = x / r, y / r
                L[b, b], L[b, b + 1] = r, 0.0
        for b in range(p):
            L[b, p - 1] = 0.0
        for c in range(p):
            L[p - 1, c] = 0.0

    @njit
    def _joint_hildreth(cl, ra, rb, ga, gb, hh, u, nu, sweeps):
        """Dual coordinate ascent (Hildreth's method) on the candidate rows: nu_r <- max(0, nu_r +
        (g_r . u - hh_r) / ||g_r||^2), u <- u - (change of nu_r) g_r, from the nu and
        u = ubar - sum nu_r g_r given.  Cheap sweeps that find the active set; the answer itself is
        then computed and checked exactly (_joint_exact)."""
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
    def _project_working(inset, ubar, viol, ra, rb, ga, gb, u, Wf, sol, L, lo):
        """The projection of ubar on the rows ``inset`` held with equality, u = ubar - sum_k sol_k
        g_{Wf[k]}, sol = (G G^T)^-1 (G ubar - hh) over the factored rows Wf[:q]: the sparse Cholesky
        factor of their Gram matrix in a reverse Cuthill-McKee order.  Rows (nearly) dependent on
        the rows factored before them leave ``inset``.  The factor is also written into L as a dense
        lower triangle (the dual method's form), row k zero left of column lo[k].  Returns q."""
        N, m = ubar.shape
        n_u = N * m
        W = np.flatnonzero(inset)
        p = len(W)
        start = np.empty(N + 1, dtype=np.int64)
        members = np.empty(2 * p, dtype=np.int64)
        order = np.empty(p, dtype=np.int64)
        fl = np.empty(p, dtype=np.int64)
        frow = np.empty(n_u, dtype=np.int64)
        off = np.empty(n_u + 1, dtype=np.int64)
        env = np.empty(n_u * (n_u + 1) // 2)
        scratch = np.empty(n_u)
        rhs = np.empty(n_u)
        _rows_by_agent(W, p, ra, rb, N, start, members)
        _reverse_cuthill_mckee(W, p, ra, rb, start, members, order)
        q = _envelope_cholesky(W, p, ra, rb, ga, gb, start, members, order, n_u, fl, frow, lo, off, env, scratch)
        for t in range(p):
            if fl[t] < 0:
                inset[W[t]] = False
        for k in range(q):
            Wf[k] = W[frow[k]]
            rhs[k] = viol[Wf[k]]
        _envelope_solve(q, lo, off, env, rhs, sol)
        u[:, :] = ubar
        for k in range(q):
            _row_add(Wf[k], -sol[k], u, ra, rb, ga, gb)
        for k in range(q):
            base = off[k] - lo[k]
            for c in range(k + 1):
                L[k, c] = env[base + c] if c >= lo[k] else 0.0
        return q

    @njit_inline
    def _drop_negative(sol, q, W, inset):
        """The working rows W[:q] whose multiplier sol[k] is negative leave ``inset``; whether any did."""
        dropped = False
        for k in range(q):
            if sol[k] < 0.0:
                inset[W[k]] = False
                dropped = True
        return dropped

    @njit
    def _dual_start(inset, ubar, viol, ra, rb, ga, gb, u, nu, W, L, lo, work):
        """The dual method's start at the projection on the rows ``inset`` (a warm start from the
        previous call's active rows, or a guess): rows with a negative multiplier leave (their rows
        and columns of the factor by Givens rotations) and the projection is solved again until
        none is negative (each round shrinks the set, so this ends); rows dependent on the others
        leave too.  Then nu >= 0 on the working rows W[:p], which u = ubar - G_W^T nu_W meets with
        equality, and L is the Cholesky factor of their Gram matrix (row k zero left of column
        lo[k]): a dual feasible point of the whole QP, which is all _joint_dual needs.  Returns p."""
        sol = np.empty(L.shape[0] - 1)
        rhs = np.empty(L.shape[0] - 1)
        p = _project_working(inset, ubar, viol, ra, rb, ga, gb, u, W, sol, L, lo)
        while _drop_negative(sol, p, W, inset):
            for k in range(p - 1, -1, -1):  # the rows leave the factor by Givens rotations
                if sol[k] < 0.0:
                    _cholesky_delete(L, lo, p, k)
                    for c in range(k, p - 1):
                        W[c] = W[c + 1]
                    p -= 1
            for k in range(p):
                rhs[k] = viol[W[k]]
            _factor_solve(L, lo, p, rhs, sol)
            u[:, :] = ubar
            for k in range(p):
                _row_add(W[k], -sol[k], u, ra, rb, ga, gb)
        nu[:] = 0.0
        work[:] = False
        for k in range(p):
            nu[W[k]] = sol[k]
            work[W[k]] = True
        return p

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
    def _bound_rows(r, N, n_box, bound, hint, ubar, ra, rb, ga, gb, hh, viol, gsum, hinted):
        """The input bound's rows [I; -I] u_i <= bound of every agent, from row r on (see _joint_rows)."""
        m = ga.shape[1]
        for i in range(N):
            for q in range(n_box):
                ra[r] = i
                rb[r] = -1
                for c in range(m):
                    ga[r, c] = 0.0
                    gb[r, c] = 0.0
                ga[r, q % m] = 1.0 if q < m else -1.0
                hh[r] = bound
                viol[r] = ga[r, q % m] * ubar[i, q % m] - bound
                gsum[r] = 1.0
                hinted[r] = hint[i, N + q] > 0.5
                r += 1

    @njit_inline
    def _gap_and_rate(x, w, i, j):
        """||d||^2 and d^T (w_i - w_j) for the pair's gap d = x_i - x_j."""
        dd = 0.0
        dw = 0.0
        for a in range(x.shape[1]):
            da = x[i, a] - x[j, a]
            dd += da * da
            dw += da * (w[i, a] - w[j, a])
        return dd, dw

    @njit_inline
    def _pair_row(r, i, j, x, Ax, B, ubar, d_s, delta, ga, gb, hh, viol, gsum):
        """Row r of the joint QP for the pair i < j (see _joint_rows): ga[r], gb[r], hh[r], viol[r],
        gsum[r]."""
        n, m = x.shape[1], B.shape[2]
        dd, dA = _gap_and_rate(x, Ax, i, j)
        hh[r] = -delta[i, j] * (d_s * d_s - dd) + 2.0 * dA
        gu = 0.0
        s = 0.0
        for c in range(m):
            acc_i = 0.0
            acc_j = 0.0
            for a in range(n):
                da = x[i, a] - x[j, a]
                acc_i += da * B[i, a, c]
                acc_j += da * B[j, a, c]
            ga[r, c] = -2.0 * acc_i
            gb[r, c] = 2.0 * acc_j
            gu += ga[r, c] * ubar[i, c]
            s += abs(ga[r, c]) + abs(gb[r, c])
        for c in range(m):
            gu += gb[r, c] * ubar[j, c]
        viol[r] = gu - hh[r]
        gsum[r] = s

    @njit
    def _ubar_meets_every_row(x, Ax, B, ubar, d_s, delta, pairs, bound):
        """Whether ubar meets every row of the joint QP (as _joint_solve decides), without building
        them: a pair row's violation at ubar is delta_ij (d_s^2 - ||d||^2) - 2 d^T (v_i - v_j) with
        the nominal velocities v = A x + B ubar, and only a pair where that is positive has its row
        built (_pair_row) and tested with its tolerance."""
        N, n = x.shape
        m = B.shape[2]
        umax = _abs_max(ubar)
        if np.isfinite(bound):
            for i in range(N):
                for c in range(m):
                    excess = abs(ubar[i, c]) - bound
                    if excess > 0.0 and excess / (2.0 + abs(bound) + umax) > FEAS_TOL:
                        return False
        v = Ax.copy()
        for i in range(N):
            for a in range(n):
                for c in range(m):
                    v[i, a] += B[i, a, c] * ubar[i, c]
        ga, gb = np.empty((1, m)), np.empty((1, m))
        hh, viol, gsum = np.empty(1), np.empty(1), np.empty(1)
        for i in range(N):
            for j in range(i + 1, N):
                if pairs[i, j] <= 0.5:
                    continue
                dd, dv = _gap_and_rate(x, v, i, j)
                if delta[i, j] * (d_s * d_s - dd) - 2.0 * dv > 0.0:
                    _pair_row(np.int64(0), i, j, x, Ax, B, ubar, d_s, delta, ga, gb, hh, viol, gsum)
                    if viol[0] > 0.0 and viol[0] / (1.0 + abs(hh[0]) + gsum[0] * (1.0 + umax)) > FEAS_TOL:
                        return False
        return True

    @njit
    def _joint_rows(x, Ax, B, ubar, d_s, delta, pairs, hint, bound):
        """The rows g_r . u <= hh_r of the joint QP: one per listed pair i < j (eq: the safety
        constraints, u_i and u_j both free: g_r = (-2 B_i^T d, 2 B_j^T d), d = x_i - x_j), then the
        input bound's [I; -I] u_i <= bound for every agent, each with what the solver needs of it at
        ubar: viol_r = g_r . ubar - hh_r (summed as _row_apply does) and the scale of its tolerance,
        gsum_r = sum |g_r|.  Returns (ra, rb, ga, gb, hh, viol, gsum, hinted, P): hinted[r] when
        the previous call's answer (``hint``) had row r active; P pair rows come first."""
        N, n = x.shape
        m = B.shape[2]
        n_box = 2 * m if np.isfinite(bound) else 0
        P = 0
        for i in range(N):
            for j in range(i + 1, N):
                if pairs[i, j] > 0.5:
                    P += 1
        R = P + N * n_box
        ra, rb = np.empty(R, dtype=np.int64), np.empty(R, dtype=np.int64)
        ga, gb = np.empty((R, m)), np.empty((R, m))
        hh, viol, gsum = np.empty(R), np.empty(R), np.empty(R)
        hinted = np.empty(R, dtype=np.bool_)
        r = np.int64(0)
        for i in range(N):
            for j in range(i + 1, N):
                if pairs[i, j] <= 0.5:
                    continue
                _pair_row(r, i, j, x, Ax, B, ubar, d_s, delta, ga, gb, hh, viol, gsum)
                ra[r] = i
                rb[r] = j
                hinted[r] = hint[i, j] > 0.5
                r += 1
        _bound_rows(r, N, n_box, bound, hint, ubar, ra, rb, ga, gb, hh, viol, gsum, hinted)
        return ra, rb, ga, gb, hh, viol, gsum, hinted, P

    @njit
    def _violated_rows(cl, work, u, ra, rb, ga, gb, hh, gsum, queue, score):
        """The candidate rows (of ``cl``, not in the working set) that u breaks, broken as _row_holds
        decides, into queue[:k], the most broken per unit row (excess / ||g_r||) first.  Returns k
        and the umax of the tolerance."""
        k = 0
        umax = _abs_max(u)
        for t in range(len(cl)):
            s = cl[t]
            if not work[s]:
                excess = _row_apply(s, u, ra, rb, ga, gb) - hh[s]
                if excess > 0.0 and excess / (1.0 + abs(hh[s]) + gsum[s] * (1.0 + umax)) > FEAS_TOL:
                    queue[k] = s
                    score[k] = -excess / np.sqrt(_row_dot(s, s, ra, rb, ga, gb))
                    k += 1
        queue[:k] = queue[:k][np.argsort(score[:k])]
        return k, umax

    @njit_inline
    def _factor_row(j, gg, W, p, L, lo, r, ra, rb, ga, gb):
        """For row j entering the working rows W[:p]: the factor's next row L[p, :p] = L^-1 G_W g_j
        (lo[p] its first nonzero column), r = L^-T L[p, :p] = (G_W G_W^T)^-1 G_W g_j, and
        ||z||^2 = gg - ||L[p, :p]||^2 (returned) for the part z of g_j orthogonal to the working
        rows.  The loops leave out the zeros left of each row's lo and before the first nonzero
        entry, so the sums are those of the dense products."""
        first = p
        for a in range(p):
            acc = _row_dot(W[a], j, ra, rb, ga, gb)
            for c in range(max(lo[a], first), a):
                acc -= L[p, c] * L[a, c]
            if first == p and acc == 0.0:
                L[p, a] = 0.0
                continue
            first = min(first, a)
            L[p, a] = acc / L[a, a]
        lo[p] = first
        zz = gg
        for c in range(first, p):
            zz -= L[p, c] * L[p, c]
        for a in range(p):
            r[a] = L[p, a]
        for a in range(p - 1, -1, -1):  # by rows of L (its columns are strided)
            if r[a] != 0.0:
                r[a] /= L[a, a]
                for c in range(lo[a], a):
                    r[c] -= L[a, c] * r[a]
        return zz

    @njit
    def _joint_dual(cl, ra, rb, ga, gb, hh, gsum, u, nu, W, L, lo, p, work, steps, max_steps):
        """The dual active-set method of Goldfarb and Idnani ("A numerically stable dual method for
        solving strictly convex quadratic programs", 1983) on the candidate rows ``cl``, with the
        joint QP's Hessian I, from the state given (u = ubar - G_W^T nu_W with nu_W >= 0 on the
        working rows W[:p], work[r] for r in W, L the Cholesky factor of their Gram matrix, row k
        zero left of column lo[k]; u = ubar and p = 0 to start): a candidate row j that u breaks
        enters; a step along the primal direction z = g_j - G_W^T r, r = (G_W G_W^T)^-1 G_W g_j,
        raises nu_j and lowers nu_W by step r, the step the smaller of the full one (row j met with
        equality: j joins W) and the partial one (a working multiplier reaches zero: that row
        leaves).  Each full step raises the dual objective, so the method cannot cycle, and rows can
        join ``cl`` between calls.  The rows that one scan of the candidates finds broken enter in
        turn, the most broken per unit row first, each while u still breaks it; the next scan comes
        when they are used up, and a scan that finds none ends the method.  L grows by one row per
        entry and loses one by Givens rotations per exit.  Returns the number p of working rows
        (every candidate row holds), -1 when the candidates are infeasible (a violated row and no
        step), -2 once steps[0], which counts the steps taken, passes ``max_steps``."""
        n_var = L.shape[0] - 1
        r = np.empty(n_var + 1)
        queue, score = np.empty(len(cl), dtype=np.int64), np.empty(len(cl))
        nq, head, umax = 0, 0, 0.0
        while True:
            if head == nq:
                nq, umax = _violated_rows(cl, work, u, ra, rb, ga, gb, hh, gsum, queue, score)
                head = 0
                if nq == 0:
                    return p
            j = queue[head]
            head += 1
            if work[j] or _row_holds(j, u, 0.0, ra, rb, ga, gb, hh, gsum, umax):
                continue  # met since the scan
            gg = _row_dot(j, j, ra, rb, ga, gb)
            while True:
                steps[0] += 1
                if steps[0] > max_steps:
                    return -2
                zz = _factor_row(j, gg, W, p, L, lo, r, ra, rb, ga, gb)  # g_j . z = ||z||^2
                full = np.inf
                if zz > 1e-13 * gg and p < n_var:
                    full = (_row_apply(j, u, ra, rb, ga, gb) - hh[j]) / zz
                part = np.inf
                leave = np.int64(-1)
                for a in range(p):
                    if r[a] > 0.0 and nu[W[a]] / r[a] < part:
                        part = nu[W[a]] / r[a]
                        leave = a
                if not np.isfinite(full) and leave < 0:
                    return -1  # row j cannot be met without breaking the working rows: infeasible
                step = min(full, part)
                _row_add(j, -step, u, ra, rb, ga, gb)  # u -= step z, nu_W -= step r, nu_j += step
                for a in range(p):
                    if r[a] != 0.0:
                        _row_add(W[a], step * r[a], u, ra, rb, ga, gb)
                        nu[W[a]] = max(0.0, nu[W[a]] - step * r[a])
                nu[j] += step
                if full <= part:  # j joins the working rows
                    L[p, p] = np.sqrt(zz)
                    W[p] = j
                    work[j] = True
                    p += 1
                    break
                nu[W[leave]] = 0.0  # the blocking row leaves
                work[W[leave]] = False
                _cholesky_delete(L, lo, p, leave)
                for c in range(leave, p - 1):
                    W[c] = W[c + 1]
                p -= 1

    @njit
    def _screen(cand, P, u, slack, ra, rb, ga, gb, hh, gsum):
        """Screening: the rows left out of the candidates are checked at the answer u (the pair rows
        relaxed by ``slack``); those it breaks join.  Returns whether any did."""
        grew = False
        umax = _abs_max(u)
        for r in range(len(hh)):
            if not cand[r] and not _row_holds(r, u, slack if r < P else 0.0, ra, rb, ga, gb, hh, gsum, umax):
                cand[r] = True
                grew = True
        return grew

    @njit
    def _joint_exact(cand, inset, P, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu):
        """The joint QP by the dual method over the candidate rows, started at the projection on the
        rows ``inset`` (_dual_start; none: at ubar), continued while the rows left out that its
        answer breaks join them.  Where the candidates are infeasible (or the method stalls) the dense
        path on them takes the slack relaxation.  Returns (status, stage): status 1 when the slack
        was needed, 0 otherwise, -1 on failure; stage 2 (the start was the answer), 3 (the dual
        method's steps) or 4 (dense)."""
        N, m = ubar.shape
        R = len(hh)
        W = np.empty(N * m, dtype=np.int64)
        L = np.empty((N * m + 1, N * m + 1))
        lo = np.empty(N * m + 1, dtype=np.int64)
        work = np.zeros(R, dtype=np.bool_)
        u[:, :] = ubar
        nu[:] = 0.0
        p = _dual_start(inset, ubar, viol, ra, rb, ga, gb, u, nu, W, L, lo, work) if inset.any() else 0
        steps = np.zeros(1, dtype=np.int64)
        while p >= 0:
            p = _joint_dual(np.flatnonzero(cand), ra, rb, ga, gb, hh, gsum, u, nu, W, L, lo, p, work, steps,
                            20 * (N * m + 1))
            if p >= 0 and not _screen(cand, P, u, 0.0, ra, rb, ga, gb, hh, gsum):
                return 0, (3 if steps[0] > 0 else 2)
        while True:
            cl = np.flatnonzero(cand)
            n_soft = np.searchsorted(cl, P)  # the pair rows (first in cl) are the soft ones
            status, slack = _joint_dense(cl, n_soft, ubar, ra, rb, ga, gb, hh, u, nu)
            if status < 0 or not _screen(cand, P, u, slack, ra, rb, ga, gb, hh, gsum):
                return status, 4

    @njit
    def _joint_guess(cand, ra, rb, ga, gb, hh, gsum, u, nu):
        """Hildreth sweeps over the candidate rows from ubar (u in, u and nu out); the rows their
        answer breaks become candidates and the sweeps go on, up to four rounds.  Returns the
        guessed active set nu > 0."""
        R = len(hh)
        cl = np.flatnonzero(cand)
        nu[:] = 0.0
        for _ in range(4):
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
        return nu > 0.0

    @njit
    def _joint_solve(ubar, ra, rb, ga, gb, hh, viol, gsum, hinted, P, u, nu, stats):
        """The joint QP on the rows of _joint_rows into u and the multipliers nu: the dual method
        (_joint_exact) warm-started at the projection on the hinted rows (the previous call's
        active rows: in a closed loop they rarely change), or, cold, on the rows that Hildreth
        sweeps find active; it ends only at the KKT point of the whole QP.  Returns 1 when the
        slack relaxation was needed, 0 otherwise, -1 on failure.  stats[0] += 1 and stats[stage]
        += 1 for the stage that answered (1 ubar meets every row, 2 the projection on the start
        rows, 3 the dual method's steps from there, 4 dense), and stats[5] += 1 for a cold start."""
        R = len(hh)
        cand = np.empty(R, dtype=np.bool_)
        for r in range(R):
            cand[r] = viol[r] > 0.0 or hinted[r]
        stats[0] += 1
        u[:, :] = ubar
        nu[:] = 0.0
        umax = _abs_max(ubar)
        clean = True
        for r in range(R):  # does ubar break row r (as _row_holds decides)?
            if viol[r] > 0.0 and viol[r] / (1.0 + abs(hh[r]) + gsum[r] * (1.0 + umax)) > FEAS_TOL:
                clean = False
                break
        if clean:  # ubar meets every row
            stats[1] += 1
            return 0
        inset = hinted.copy()
        if not inset.any():  # a cold start: from the rows that Hildreth sweeps find active
            stats[5] += 1
            inset = _joint_guess(cand, ra, rb, ga, gb, hh, gsum, u, nu)
        status, stage = _joint_exact(cand, inset, P, ubar, viol, ra, rb, ga, gb, hh, gsum, u, nu)
        stats[stage] += 1
        return status

    @njit
    def _joint_report(nu, ra, rb, P, n_box, active, hint):
        """active[i, j] (pair rows) and hint (pairs, then hint[i, N + q] for bound row q of agent i)
        from the rows with a positive multiplier; the rest zero."""
        N = active.shape[0]
        for i in range(N):
            for j in range(N):
                active[i, j] = 0.0
                hint[i, j] = 0.0
        for r in range(len(nu)):
            on = 1.0 if nu[r] > 5e-10 else 0.0
            if r < P:
                active[ra[r], rb[r]] = on
                hint[ra[r], rb[r]] = on
            else:
                hint[ra[r], N + (r - P) % n_box] = on

    @njit
    def joint_filter(x, Ax, B, ubar, d_s, delta, pairs, u, active, hint, bound):
        """The joint CBF QP (same as barrier.SafetyFilter with scheme "joint"), filling u and active
        (active[i, j], i < j: pair (i, j) active).  Arguments as backward_filter's; ``hint`` holds
        the previous call's active pairs hint[i, j] and bound rows hint[i, N + r] for every agent,
        and receives this call's.  Returns 1 when the slack relaxation was needed, 0 otherwise, -1
        on failure."""
        if _ubar_meets_every_row(x, Ax, B, ubar, d_s, delta, pairs, bound):  # (stage 1 of _joint_solve)
            u[:, :] = ubar
            active[:, :] = 0.0
            hint[:, :] = 0.0
            return 0
        ra, rb, ga, gb, hh, viol, gsum, hinted, P = _joint_rows(x, Ax, B, ubar, d_s, delta, pairs, hint, bound)
        nu = np.zeros(len(hh))
        status = _joint_solve(ubar, ra, rb, ga, gb, hh, viol, gsum, hinted, P, u, nu, np.zeros(6, dtype=np.int64))
        if status >= 0:
            _joint_report(nu, ra, rb, P, 2 * B.shape[2] if np.isfinite(bound) else 0, active, hint)
        return status
