"""Compiled fixed-grid integrators for the reference layer: extrapolated implicit Euler
(``method = "implicit-euler"``) and BDF2 (``method = "bdf2"``).

The adaptive implicit solvers (Radau, BDF) need the Jacobian of the whole closed loop, a dense
matrix of size N (2n + 2) whose finite-difference estimate and LU factorisation grow as N^3, and
their step-size control stalls where many CBF constraints switch at once.  These schemes keep each
step near the cost of a few right-hand-side evaluations by treating implicitly exactly the stiff
parts of the loop, each of which has a cheap structure:

* the observer layer is linear in zeta for frozen gains, so its consensus term is taken
  implicitly, (I + h diag(g_i) (L + G)) (zeta_{k+1} - zeta_k) = h dzeta(t_{k+1}, zeta_k) with
  g_i = exp(theta_i) (eq: single agent observer dynamics): forward substitution when the digraph
  is acyclic (every generated scene), one N x N solve otherwise;
* the compensator's boundary layer, a gain of exp(rhohat_i) / exp(-c_i t^2) on each follower's
  own error eps_i (eq: compensational signal), is taken implicitly in each follower's state x_i,
  solved by a damped Newton iteration with the analytic n x n Jacobian.  The CBF filter enters
  linearised around its solution at the frozen state: with its active rows (pairs and input
  bound) spanning a subspace, u_i = u_i(k) + Pi_i (ubar_i(x) - ubar_i(k)), Pi_i the projector onto
  the orthogonal complement (eq: optimization problem to get u_i).  In the joint scheme the rows
  of follower i are the active pairs it belongs to, with the other follower's input frozen.

The QP is thus solved once per implicit solve, as a sampled-data controller would; theta_i and
rhohat_i follow from the new states (eq: adaptive gain theta_i dynamics, eq: adaptively tuned
parameter).  "implicit-euler" takes each step whole and as two halves (on two threads) and
combines them by Richardson extrapolation.  "bdf2" solves the two-step BDF formula with the
frozen parts taken at the linear extrapolation of the last two states, one implicit solve per
step; it starts, restarts at every segment and retries every rejected step with the extrapolated
implicit Euler step.  Both are second order and L-stable.  The bench and the tests check the
order, the convergence as the step is tightened tenfold and the agreement with Radau on the
paper scene.
"""

from __future__ import annotations

import numpy as np

from .attacks import EXP_CAP
from .kernel import AVAILABLE, QP_FAILURES
from .layout import NOT_EVALUATED
from ..scenario import BDF2_METHOD

# status codes of fixed_grid_steps (>= 0: steps completed without trouble); the kernel's QP
# failures (QP_FAILURES, -1 and -2) pass through unchanged
NON_FINITE, EXP_CAPPED = -10, -11
MAX_HALVINGS = 10  # the smallest step is the largest / 2^10
# FixedGrid.counts: accepted steps, rejected steps, steps accepted at the smallest size above the
# tolerance (not at a QP switch), implicit solves, steps accepted at the smallest size with a Newton
# miss, steps at which a follower was faster than the neighbourhood scheme's speed bound, closed-loop
# evaluations of the frozen check, steps accepted at the smallest size above the tolerance across a
# switch of a CBF QP's active set
(ACCEPTED, REJECTED, ABOVE_TOL, SOLVES, NEWTON_UNRESOLVED, SPEED_BOUND, CHECKS, QP_SWITCH) = range(8)
EVENT_COUNTS = (ABOVE_TOL, NEWTON_UNRESOLVED, SPEED_BOUND, QP_SWITCH)  # the counts whose first time is kept


if AVAILABLE:
    from .jit import njit, njit_with, prange
    from .kernel import _param, closed_loop, exogenous, filtered, inputs, observer, out_views, state_views
    from .layout import P_A, P_ALPHA, P_B, P_BTP, P_C, P_K, P_SCALARS
    from .linsolve import solve_pivoted

    @njit
    def _compensation(e, D, BtP_i, g_rho, layer, w, gh):
        """gammahat_i = exp(rhohat_i) w / (||w|| + layer) with w = B_i^T P_i (e + D), into gh [m]
        (eq: compensational signal); ``g_rho`` = exp(rhohat_i).  Returns ||w||."""
        m, n = BtP_i.shape
        wn2 = 0.0
        for k in range(m):
            acc = 0.0
            for a in range(n):
                acc += BtP_i[k, a] * (e[a] + D[a])
            w[k] = acc
            wn2 += acc * acc
        wn = np.sqrt(wn2)
        g = g_rho / (wn + layer)
        for k in range(m):
            gh[k] = g * w[k]
        return wn

    @njit
    def _compensation_jacobian(w, wn, BtP_i, g_rho, layer, Gam):
        """d gammahat_i / d D [m, n] at the w of the last _compensation call:
        g (I - w w^T / (||w|| (||w|| + layer))) B_i^T P_i with g = exp(rhohat_i) / (||w|| + layer)."""
        m, n = BtP_i.shape
        g = g_rho / (wn + layer)
        beta = g / (wn * (wn + layer)) if wn > 0.0 else 0.0
        for k in range(m):
            for a in range(n):
                acc = g * BtP_i[k, a]
                for l in range(m):
                    acc -= beta * w[k] * w[l] * BtP_i[l, a]
                Gam[k, a] = acc

    @njit
    def _null_projector(G, k, Pi):
        """Pi = I - Q^T Q with Q an orthonormal basis of the first k rows of G (Gram-Schmidt)."""
        m = G.shape[1]
        Q = Pi  # the basis is built in Pi's rows, then Pi is overwritten row by row from a copy
        r = 0
        for j in range(k):
            if r == m:
                break
            norm0 = 0.0
            for a in range(m):
                Q[r, a] = G[j, a]
                norm0 += G[j, a] * G[j, a]
            if norm0 == 0.0:
                continue
            for _ in range(2):  # twice is enough for orthogonality to rounding
                for b in range(r):
                    dot = 0.0
                    for a in range(m):
                        dot += Q[b, a] * Q[r, a]
                    for a in range(m):
                        Q[r, a] -= dot * Q[b, a]
            nv = 0.0
            for a in range(m):
                nv += Q[r, a] * Q[r, a]
            if nv > 1e-18 * norm0:
                nv = np.sqrt(nv)
                for a in range(m):
                    Q[r, a] /= nv
                r += 1
        Q = Q[:r].copy()
        for a in range(m):
            for b in range(m):
                acc = 1.0 if a == b else 0.0
                for c in range(r):
                    acc -= Q[c, a] * Q[c, b]
                Pi[a, b] = acc

    @njit
    def _residual(D, F, e, gh0, dxk, A_i, K_i, BPi, BtP_i, g_rho, layer, h, comp, w, gh):
        """F(D) = D - h (dx_k + A_i D + B_i Pi_i (K_i D - gammahat(e + D) + gammahat(e))) into F;
        returns (max |F|, ||w(e + D)||)."""
        n, m = BPi.shape
        wn = _compensation(e, D, BtP_i, g_rho, layer, w, gh) if comp else 0.0
        res = 0.0
        for a in range(n):
            acc = dxk[a]
            for b in range(n):
                acc += A_i[a, b] * D[b]
            for cc in range(m):
                v = gh0[cc] - gh[cc] if comp else 0.0
                for b in range(n):
                    v += K_i[cc, b] * D[b]
                acc += BPi[a, cc] * v
            F[a] = D[a] - h * acc
            res = max(res, abs(F[a]))
        return res, wn

    @njit
    def _jacobian(w, wn, A_i, K_i, BPi, BtP_i, g_rho, layer, h, comp, Gam, J):
        """dF/dD = I - h (A_i + B_i Pi_i (K_i - d gammahat / d D)) into J."""
        n, m = BPi.shape
        if comp:
            _compensation_jacobian(w, wn, BtP_i, g_rho, layer, Gam)
        for a in range(n):
            for b in range(n):
                acc = A_i[a, b]
                for cc in range(m):
                    acc += BPi[a, cc] * (K_i[cc, b] - (Gam[cc, b] if comp else 0.0))
                J[a, b] = (1.0 if a == b else 0.0) - h * acc

    @njit
    def _follower_newton(D, e, gh0, dxk, A_i, K_i, BPi, BtP_i, rho_i, layer, h, comp, tol, max_it, work, mwork,
                         nwork):
        """Damped Newton on F(D) = 0 from D = 0 (its first step, always taken, is the linearly
        implicit step), at most ``max_it`` steps; the Jacobian is formed only where another step is
        needed.  Returns the number of residual evaluations k, or -k - 1 when |F| did not reach ``tol``."""
        n = len(D)
        F, Fn, step, d_try, w, gh = work[0], work[1], work[2], work[3], work[4], work[5]
        J, Mx = nwork[0], nwork[1]
        Gam = mwork
        g_rho = np.exp(min(rho_i, EXP_CAP))
        D[:] = 0.0
        res = 0.0
        for a in range(n):
            F[a] = -h * dxk[a]
            res = max(res, abs(F[a]))
        wn = _compensation(e, D, BtP_i, g_rho, layer, w, gh) if comp else 0.0
        evals = 0
        for it in range(max_it):
            if res <= tol and it > 0:  # at least one Newton step: BDF2 starts from a close predictor
                return evals
            _jacobian(w, wn, A_i, K_i, BPi, BtP_i, g_rho, layer, h, comp, Gam, J)
            solve_pivoted(J, F, n, step, Mx)  # the Newton step is -step
            lam = 1.0
            for _ in range(30):  # damping: accept the first step that lowers |F|
                for a in range(n):
                    d_try[a] = D[a] - lam * step[a]
                res_try, wn = _residual(d_try, Fn, e, gh0, dxk, A_i, K_i, BPi, BtP_i, g_rho, layer, h, comp, w, gh)
                evals += 1
                if res_try < res or lam < 1e-8:
                    break
                lam *= 0.5
            D[:] = d_try
            F[:] = Fn
            res = res_try
        return evals if res <= tol else -evals - 1

    @njit
    def _zeta_step(h, zeta, theta, czeta, dzeta, fp, off, dims, seg, order):
        """zeta_{k+1} - zeta_k from (I + h diag(g_i) (L + G)) Delta = h dzeta + (czeta - zeta), the
        consensus term implicit with the frozen gains g_i = exp(theta_i) (eq: single agent observer
        dynamics): forward substitution in a topological ``order`` when the digraph is acyclic, else
        one N x N solve."""
        N, n, M = dims[0], dims[1], dims[3]
        sc = _param(fp, off, P_SCALARS)
        c0, resilient = sc[1], sc[2] > 0.5
        adj = seg[2 * N:2 * N + N * N].reshape(N, N)
        pin = seg[2 * N + N * N:2 * N + N * N + N * M].reshape(N, M)
        zeta_step = np.empty((N, n))
        if len(order) == N:
            for ii in range(N):
                i = order[ii]
                g = np.exp(min(theta[i], EXP_CAP)) if resilient else c0
                deg = 0.0
                for r in range(M):
                    deg += pin[i, r]
                for a in range(n):
                    zeta_step[i, a] = h * dzeta[i, a] + (czeta[i, a] - zeta[i, a])
                for j in range(N):
                    a_ij = adj[i, j]
                    if a_ij != 0.0:
                        deg += a_ij
                        for a in range(n):
                            zeta_step[i, a] += h * g * a_ij * zeta_step[j, a]
                for a in range(n):
                    zeta_step[i, a] /= 1.0 + h * g * deg
            return zeta_step
        Lg = np.empty((N, N))
        for i in range(N):
            g = np.exp(min(theta[i], EXP_CAP)) if resilient else c0
            deg = 0.0
            for j in range(N):
                Lg[i, j] = -h * g * adj[i, j]
                deg += adj[i, j]
            for r in range(M):
                deg += pin[i, r]
            Lg[i, i] += 1.0 + h * g * deg
        zeta_step[:, :] = np.linalg.solve(Lg, h * dzeta + (czeta - zeta))
        return zeta_step

    @njit
    def _active_rows(i, x, B_i, active, hint, u, sc, G):
        """The rows of follower i's CBF QP active at the frozen point, into G's first rows: the
        gradient -2 (x_i - x_j)^T B_i of each active pair (in the joint QP the pairs it belongs to,
        from either side) and the unit rows of the input bound it meets.  Returns their number."""
        N, n = x.shape
        m = B_i.shape[1]
        if not sc[4] > 0.5:  # no CBF
            return 0
        joint = sc[7] > 0.5
        n_box = 2 * m if np.isfinite(sc[6]) else 0
        k_act = 0
        for j in range(N):
            if active[i, j] > 0.5 or (joint and active[j, i] > 0.5):
                for cc in range(m):
                    acc = 0.0
                    for a in range(n):
                        acc -= 2.0 * (x[i, a] - x[j, a]) * B_i[a, cc]
                    G[k_act, cc] = acc
                k_act += 1
        for r in range(n_box):
            if i < N - 1 or joint:
                on = hint[i, N + r] > 0.5
            else:  # the last agent's input is ubar clipped to the bound
                on = u[i, r % m] >= sc[6] if r < m else u[i, r % m] <= -sc[6]
            if on:
                G[k_act, :] = 0.0
                G[k_act, r % m] = 1.0
                k_act += 1
        return k_act

    @njit
    def _input_projector(B_i, G, k_act, Pi, BPi):
        """BPi = B_i Pi_i, Pi_i the projector onto the orthogonal complement of the first k_act rows
        of G: the filtered input u_i = u_i(k) + Pi_i (ubar_i(x) - ubar_i(k)) linearised on its active
        rows (eq: optimization problem to get u_i)."""
        n, m = B_i.shape
        if k_act == 0:  # no active row: Pi = I
            BPi[:, :] = B_i
            return
        _null_projector(G, k_act, Pi)
        for a in range(n):
            for cc in range(m):
                acc = 0.0
                for l in range(m):
                    acc += B_i[a, l] * Pi[l, cc]
                BPi[a, cc] = acc

    @njit
    def _follower_steps(t1, h, x, zeta, rho, cx, dx, gammahat, u, active, hint, fp, off, dims, stats, newton, Jf):
        """Each follower implicit in x_i: Newton on F(D) = 0 with D = x_{k+1} - x (x frozen),
        F(D) = D - (y_c,x_i - x_i) - h (dx + A D + B Pi (K D - gammahat(e + D) + gammahat(e))).
        x is updated in place, each follower's dF/dD left in Jf.  Returns the Newton misses."""
        N, n, m = dims[0], dims[1], dims[2]
        A = _param(fp, off, P_A).reshape(N, n, n)
        B = _param(fp, off, P_B).reshape(N, n, m)
        K = _param(fp, off, P_K).reshape(N, m, n)
        BtP = _param(fp, off, P_BTP).reshape(N, m, n)
        c, sc = _param(fp, off, P_C), _param(fp, off, P_SCALARS)
        layer_floor, comp = sc[0], sc[3] > 0.5
        G = np.empty((N + (2 * m if np.isfinite(sc[6]) else 0), m))
        Pi = np.empty((m, m))
        BPi, Gam = np.empty((n, m)), np.empty((m, n))
        work = np.empty((6, max(n, m)))
        nwork = np.empty((3, n, n))
        e, D = np.empty(n), np.empty(n)
        misses = 0
        for i in range(N):
            layer = max(np.exp(-c[i] * t1 * t1), layer_floor)
            _input_projector(B[i], G, _active_rows(i, x, B[i], active, hint, u, sc, G), Pi, BPi)
            scale = 1.0
            for a in range(n):
                e[a] = x[i, a] - zeta[i, a]
                scale = max(scale, abs(x[i, a]))
            tol = newton[0] * scale
            for a in range(n):  # y_c enters F as a constant: F(D) = D - (y_c,i - x_i) - h (...)
                dx[i, a] += (cx[i, a] - x[i, a]) / h
            evals = _follower_newton(D, e, gammahat[i], dx[i], A[i], K[i], BPi, BtP[i], rho[i], layer, h, comp, tol,
                                     int(newton[1]), work, Gam, nwork)
            Jf[i] = nwork[0]
            stats[0] += evals if evals >= 0 else -evals - 1
            if evals < 0:
                stats[1] += 1
                misses += 1
            for a in range(n):
                x[i, a] += D[a]
        return misses

    @njit
    def _rho_step(h, x, zeta, rho, crho, fp, off, dims):
        """rhohat_{k+1} = crho + h alpha_i ||B_i^T P_i eps_{k+1}|| (eq: adaptively tuned parameter)."""
        N, n, m = dims[0], dims[1], dims[2]
        alpha, BtP = _param(fp, off, P_ALPHA), _param(fp, off, P_BTP).reshape(N, m, n)
        for i in range(N):
            wn2 = 0.0
            for k in range(m):
                acc = 0.0
                for a in range(n):
                    acc += BtP[i, k, a] * (x[i, a] - zeta[i, a])
                wn2 += acc * acc
            rho[i] = crho[i] + h * alpha[i] * np.sqrt(wn2)

    @njit
    def _implicit_step(t1, h, y, y_c, fp, off, dims, seg, order, out, hint, stats, newton, Jf, frozen_qp):
        """Solve y_new = y_c + h f(t1, y_new) into y, with the explicit parts of f (the S zeta_i term,
        the gains exp(theta_i) and exp(rhohat_i), the CBF QP's rows) frozen at y's value on entry.
        With y_c = y this is one implicit Euler step (y_c may alias y); BDF2 passes its history
        combination as y_c, the extrapolated state as y, and gamma h as h.  newton = (relative tolerance,
        iteration limit) of the follower Newton solves.  Adds the follower Newton
        solves' residual evaluations to stats[0] and those that hit the iteration limit to
        stats[1], leaves each follower's Newton matrix dF/dD in Jf [N, n, n] and the number of
        infeasible QPs at the frozen point in frozen_qp[0] (their active rows are in hint).  Returns the number
        of follower Newton solves that missed their tolerance (0 when all converged), or the
        negative status of a failed CBF QP."""
        N, n = dims[0], dims[1]
        dx, dzeta, dtheta, drho, leaders, u, ubar, gammahat, gamma_a, gamma_ol, active, xi = out_views(out, dims)
        x, zeta, theta, rho = state_views(y, dims)
        cx, czeta, ctheta, crho = state_views(y_c, dims)
        # 1. observer layer: implicit in zeta's consensus term, with the frozen gains
        exogenous(t1, fp, off, dims, seg, leaders, gamma_a, gamma_ol)
        observer(zeta, theta, leaders, gamma_ol, fp, off, dims, seg, xi, dzeta, dtheta)
        zeta_step = _zeta_step(h, zeta, theta, czeta, dzeta, fp, off, dims, seg, order)
        for i in range(N):
            for a in range(n):
                zeta[i, a] += zeta_step[i, a]
        # 2. theta_{k+1} from xi(zeta_{k+1}) (dtheta does not depend on theta)
        observer(zeta, theta, leaders, gamma_ol, fp, off, dims, seg, xi, dzeta, dtheta)
        for i in range(N):
            theta[i] = ctheta[i] + h * dtheta[i]
        # 3. the inputs at (t_{k+1}, frozen x, zeta_{k+1}): ubar, the CBF filter and its active rows
        inputs(t1, x, zeta, rho, gamma_a, fp, off, dims, gammahat, drho, ubar)
        qp = filtered(x, ubar, fp, off, dims, seg, u, active, hint, dx)
        if qp < 0:
            return qp
        frozen_qp[0] = qp
        # 4. each follower implicit in x_i
        misses = _follower_steps(t1, h, x, zeta, rho, cx, dx, gammahat, u, active, hint, fp, off, dims, stats, newton,
                                 Jf)
        # 5. rhohat_{k+1} from eps_{k+1}
        if _param(fp, off, P_SCALARS)[3] > 0.5:
            _rho_step(h, x, zeta, rho, crho, fp, off, dims)
        return misses

    @njit
    def _frozen_defect(t1, h, y, y_c, fp, off, dims, seg, out, hint, r):
        """r = h f(t1, y) - (y - y_c): the residual of the implicit equation y = y_c + h f(t1, y) that
        _implicit_step solved with the explicit parts frozen, now with f evaluated afresh at its
        answer (the CBF QPs re-solved, the higher-index followers' inputs and the gains taken at the
        new state).  What the frozen parts got wrong over the step, plus the Newton residual.
        Returns the number of infeasible QPs, or a negative status."""
        status = closed_loop(t1, y, fp, off, dims, seg, out, hint)
        for v in range(len(y)):
            r[v] = h * out[v] - (y[v] - y_c[v])
        return status

    @njit
    def _filter_defect(r, Jf, dims):
        """r_x,i <- (dF/dD)_i^-1 r_x,i for every follower: the state error that the defect r causes
        through the follower's own implicit loop (I - h J_i), whose compensator gain damps what
        enters through its input channel (the filtered estimate of stiff solvers, e.g. Hairer and
        Wanner, Solving ODEs II, IV.8).  The observer, theta and rhohat parts stay as they are."""
        N, n = dims[0], dims[1]
        out = np.empty(n)
        Mx = np.empty((n, n))
        for i in range(N):
            solve_pivoted(Jf[i], r[i * n:(i + 1) * n], n, out, Mx)
            for a in range(n):
                r[i * n + a] = out[a]

    @njit
    def _qp_switched(hint, hint_frozen, qp, qp_frozen):
        """Whether the CBF QPs' active rows (hint) or their number of infeasible ones differ between
        the frozen point of an implicit solve and the re-evaluation at its answer: the right-hand
        side is then on another piece of the QP's piecewise-smooth answer at each end of the step."""
        if qp != qp_frozen:
            return True
        for i in range(hint.shape[0]):
            for j in range(hint.shape[1]):
                if hint[i, j] != hint_frozen[i, j]:
                    return True
        return False

    @njit
    def _max_speed2(out, dims):
        """max_i ||dx_i||^2 of an evaluated closed loop (the neighbourhood scheme's speed bound)."""
        N, n = dims[0], dims[1]
        best = 0.0
        for i in range(N):
            acc = 0.0
            for a in range(n):
                acc += out[i * n + a] * out[i * n + a]
            best = max(best, acc)
        return best

    @njit
    def _checked_solve(t1, h, y, y_c, y_entry, fp, off, dims, seg, order, out, hint, hint_fz, stats, newton, Jf, fqp,
                       r):
        """One implicit solve (_implicit_step, y_c may alias y) and the check of its frozen parts: the
        closed loop evaluated afresh at its answer, the residual r of the implicit equation with that f
        (_frozen_defect, against y_entry, the value y_c had on entry) mapped to the state error it causes
        through each follower's own implicit loop (_filter_defect).  Returns (status: >= 0 or the
        negative status of a failed QP, follower Newton misses, whether a QP's active rows switched
        within the solve, max_i ||dx_i||^2 at its answer)."""
        status = _implicit_step(t1, h, y, y_c, fp, off, dims, seg, order, out, hint, stats, newton, Jf, fqp)
        if status < 0:
            return status, 0, False, 0.0
        misses = status
        hint_fz[:, :] = hint
        status = _frozen_defect(t1, h, y, y_entry, fp, off, dims, seg, out, hint, r)
        switched = _qp_switched(hint, hint_fz, status, fqp[0])
        _filter_defect(r, Jf, dims)
        return status, misses, switched, _max_speed2(out, dims)

    @njit
    def _checked_halves(t0, h, y, y_start, y_mid, fp, off, dims, seg, order, out, hint, hint_fz, stats, newton, Jf,
                        fqp, r_1, r_2):
        """The two checked implicit Euler half steps from y = y_start (y_mid: the state between them),
        their results combined as _checked_solve returns them."""
        status, misses, switched, fast = _checked_solve(t0 + 0.5 * h, 0.5 * h, y, y, y_start, fp, off, dims, seg,
                                                        order, out, hint, hint_fz, stats, newton, Jf, fqp, r_1)
        if status < 0:
            return status, misses, switched, fast
        y_mid[:] = y
        status, misses_2, switched_2, fast_2 = _checked_solve(t0 + h, 0.5 * h, y, y, y_mid, fp, off, dims, seg, order,
                                                              out, hint, hint_fz, stats, newton, Jf, fqp, r_2)
        return status, misses + misses_2, switched or switched_2, max(fast, fast_2)

    @njit
    def _frozen_point(y, y_prev, omega, multistep, c_hist, y_tilde):
        """The point a step freezes its explicit parts at, into y_tilde: y itself for an implicit Euler
        step; for the variable-step BDF2 formula y_new = c + gamma h f(y_new) (omega = h / h_prev,
        gamma = (1 + omega) / (1 + 2 omega)) the linear extrapolation y~ = y_n + omega (y_n - y_prev),
        whose O(h^2) error keeps the scheme second order, also into y, and
        c = ((1 + omega)^2 y_n - omega^2 y_prev) / (1 + 2 omega) into c_hist.  Returns the
        denominator of gamma (1 for implicit Euler)."""
        if not multistep:
            y_tilde[:] = y
            return 1.0
        den = 1.0 + 2.0 * omega
        for v in range(len(y)):
            c_hist[v] = ((1.0 + omega) ** 2 * y[v] - omega * omega * y_prev[v]) / den
            y_tilde[v] = y[v] + omega * (y[v] - y_prev[v])
            y[v] = y_tilde[v]
        return den

    @njit
    def _error_ratio(y, y_whole, r_w, r_1, r_2, multistep, h, h_prev, tol):
        """max_v e_v / (tol (1 + |y_v|)) over the curvature and the frozen indicators.  Curvature:
        |y_h/2 - y_h| for the extrapolated implicit Euler, |y_new - y~| h / (2 (h + h_prev)) for BDF2,
        both about h^2 |y''| / 4.  Frozen: the filtered defect |r| for BDF2; for the extrapolated
        implicit Euler 2 |r_1 + r_2| + |r_h|, a bound on what the frozen parts leave in its answer
        2 y_h/2 - y_h (see the comment below)."""
        scale = 1.0
        if multistep:
            scale = h / (2.0 * (h + h_prev))
        err = 0.0
        for v in range(len(y)):
            # The frozen parts leave about r_1 + r_2 in y_h/2 and r_h in y_h, hence 2 (r_1 + r_2) - r_h
            # in the kept state.  That combination cancels only while the frozen error is smooth in
            # the step (each defect ~ h^2: 2 * 2 (h/2)^2 - h^2 = 0); where the boundary layer's gain
            # turns the frozen input's error into far more than its expansion in h, the two parts
            # need not cancel, and the combination can be small while each part is large.  The
            # triangle inequality bounds it without assuming any cancellation.
            frozen = abs(r_w[v]) if multistep else 2.0 * abs(r_1[v] + r_2[v]) + abs(r_w[v])
            err = max(err, max(scale * abs(y[v] - y_whole[v]), frozen) / (tol * (1.0 + abs(y[v]))))
        return err

    @njit
    def _reject(y, y_start, history, counts):
        """Back to the step's start, without history: the same step is taken next in two halves (at
        the smallest size, the same step again)."""
        y[:] = y_start
        history[1] = 0.0
        counts[REJECTED] += 1

    @njit
    def _accept(y, y_whole, y_start, y_prev, history, multistep, h, dims, counts):
        """Keep the step: the Richardson combination 2 y_h/2 - y_h for the extrapolated implicit
        Euler, the BDF2 history moved on.  Returns 0, or NON_FINITE / EXP_CAPPED for a state that
        cannot be continued from."""
        N = dims[0]
        Nn = N * dims[1]
        if not multistep:
            for v in range(len(y)):
                y[v] = 2.0 * y[v] - y_whole[v]
        for v in range(len(y)):
            if not np.isfinite(y[v]):
                return NON_FINITE
        for i in range(N):
            if y[2 * Nn + i] >= EXP_CAP or y[2 * Nn + N + i] >= EXP_CAP:
                return EXP_CAPPED
        y_prev[:] = y_start
        history[0] = h
        history[1] = 1.0
        counts[ACCEPTED] += 1
        return 0

    @njit
    def _count_events(t1, err, newton_miss, fast, switched, speed2, switch_events, aftermath_decay, history, counts,
                      events, switch_worst):
        """Count the kept step's events (EVENT_COUNTS; events[k]: the first one's end time t1).

        QP switches: where a CBF QP's active rows (or its number of infeasible QPs) differ between a
        solve's frozen point and its answer, the right-hand side jumps inside the step, and the
        defect of a step across the jump is about h times the jump: halving shrinks it only in
        proportion, and a large jump (the higher-index followers' inputs carry gains up to 1e6)
        stays above the tolerance at the smallest size.  The halving is then a bisection that
        locates the switch to within the smallest step; with ``switch_events`` such a step is counted
        apart (QP_SWITCH, its indicator in switch_worst[0]) instead of as a step above the
        tolerance, and the BDF2 history restarts after it, as at a segment boundary.

        Its aftermath: the jump can start a transient in a mode faster than the smallest step
        resolves, h |lambda| ~ 1, which leaves the next steps above the tolerance although their QPs
        keep their rows.  Such a mode is damped by every step after it (L-stability), so what it
        leaves in the state dies out with it, as the switch step's own defect does: a step kept at
        the smallest size right after a switch step or one of these, whose indicator is at most
        ``aftermath_decay`` times the last one's, is counted with the switch (switch_worst[1] holds the
        last indicator of the chain, 0 outside one).  A step above the tolerance at the smallest size
        that neither crosses a switch nor decays so is counted as such (ABOVE_TOL)."""
        above = not err <= 1.0
        at_switch = above and switch_events and (switched[0] or switched[1])
        aftermath = above and switch_events and not at_switch and err <= aftermath_decay * switch_worst[1]
        if at_switch or aftermath:
            switch_worst[0] = max(switch_worst[0], err)
            history[1] = 0.0
        switch_worst[1] = err if at_switch or aftermath else 0.0
        flags = (above and not (at_switch or aftermath), newton_miss, max(fast[0], fast[1]) > speed2,
                 at_switch or aftermath)
        for e in range(4):  # events[e] and counts[EVENT_COUNTS[e]]
            if flags[e]:
                if counts[EVENT_COUNTS[e]] == 0:
                    events[e] = t1
                counts[EVENT_COUNTS[e]] += 1

    @njit
    def _workspace(y, hint, dims):
        """fixed_grid_steps' work arrays: y_whole, y_start, y_mid, c_hist, the defects r_w, r_1, r_2,
        and per thread the follower Newton matrices, status, Newton misses, max_i ||dx_i||^2 at the
        solves' answers, whether a solve's QP active rows differ at its two ends, the infeasible QPs at
        the last frozen point and (hint_fz) their active rows."""
        return (np.empty_like(y), np.empty_like(y), np.empty_like(y), np.empty_like(y), np.zeros_like(y),
                np.zeros_like(y), np.zeros_like(y), np.empty((2, dims[0], dims[1], dims[1])),
                np.zeros(2, dtype=np.int64), np.zeros(2, dtype=np.int64), np.zeros(2), np.zeros(2, dtype=np.bool_),
                np.zeros((2, 1), dtype=np.int64), np.empty_like(hint))

    @njit
    def _evaluate_pending(pending, pending_t, Y_out, rec_out, rec_status, fp, off, dims, seg, hint_rec):
        """The closed-loop signals of the stored row pending[0] (if any) into rec_out/rec_status."""
        if pending[0] >= 0:
            rec_status[pending[0]] = closed_loop(pending_t[0], Y_out[pending[0]], fp, off, dims, seg,
                                                 rec_out[pending[0]], hint_rec)
            pending[0] = -1

    @njit_with(cache=True, fastmath=False, error_model="numpy", parallel=True)
    def fixed_grid_steps(ts, y, fp, off, dims, seg, order, keep, Y_out, out, hint, stats, tol, counts,
                         in_segment, rec_out, rec_status, hint_rec, bdf2, y_prev, history, speed2, events,
                         switch_worst, newton_iterations, switch_events, aftermath_decay):
        """Advance y (in place) over the intervals [ts[s-1], ts[s]], storing y into the next row of
        Y_out at every ts[s] with keep[s].  Returns the number of intervals done and a status: 0, or a
        negative code (NON_FINITE, EXP_CAPPED or one of the kernel's QP_FAILURES) for the failing one.
        A step is one checked BDF2 solve (once a step has been kept and h / h_prev <= 2, zero-stable
        up to 1 + sqrt(2)) or a checked extrapolated implicit Euler step, whole and as two halves on
        two threads (out, hint, stats: one copy each).  With _error_ratio above one or a Newton miss it
        is halved (at most MAX_HALVINGS times below the interval; a BDF2 step rejected at the smallest
        size is retried there once without its history); it doubles again once the ratio is below a
        quarter, on the interval's dyadic grid.  counts, events: ACCEPTED ... QP_SWITCH, _count_events;
        y_prev and history = [h_prev, has history] carry BDF2 from one call to the next.  Each stored
        sample s with in_segment[s] has its closed-loop signals put in rec_out/rec_status by the
        thread with time to spare during the next step (rows left out keep their status)."""
        newton = np.array([1e-3 * min(tol, 1e-3), float(newton_iterations)])  # far below the local error
        (y_whole, y_start, y_mid, c_hist, r_w, r_1, r_2, Jf, status, misses, fast, switched, fqp,
         hint_fz) = _workspace(y, hint, dims)
        row, full, level = 0, 1 << MAX_HALVINGS, 0  # the step is interval / 2^level, kept across intervals
        pending, pending_t = np.full(1, -1, dtype=np.int64), np.zeros(1)  # the stored row still to evaluate
        for s in range(1, len(ts)):
            t_a, H, pos = ts[s - 1], ts[s] - ts[s - 1], 0
            while pos < full:
                size = full >> level
                h, t0 = H * size / full, t_a + H * pos / full
                y_start[:] = y
                omega = h / history[0] if history[1] > 0.5 else 0.0
                multistep = bdf2 and 0.0 < omega <= 2.0 + 1e-9
                den = _frozen_point(y, y_prev, omega, multistep, c_hist, y_whole)
                gh = h * (1.0 + omega) / den  # BDF2's gamma h
                for b in prange(2):
                    if b == 0 and multistep:  # y = c + gamma h f(y), frozen at y~
                        res = _checked_solve(t0 + h, gh, y, c_hist, c_hist, fp, off, dims, seg, order, out[0], hint[0],
                                             hint_fz[0], stats[0], newton, Jf[0], fqp[0], r_w)
                    elif b == 0:  # the whole implicit Euler step
                        res = _checked_solve(t0 + h, h, y_whole, y_whole, y_start, fp, off, dims, seg, order, out[0],
                                             hint[0], hint_fz[0], stats[0], newton, Jf[0], fqp[0], r_w)
                    elif not multistep:  # the two halves
                        res = _checked_halves(t0, h, y, y_start, y_mid, fp, off, dims, seg, order, out[1], hint[1],
                                              hint_fz[1], stats[1], newton, Jf[1], fqp[1], r_1, r_2)
                    else:
                        res = (0, 0, False, 0.0)
                    status[b], misses[b], switched[b], fast[b] = res[0], res[1], res[2], res[3]
                    if b == (1 if multistep else 0):  # the thread with time to spare
                        _evaluate_pending(pending, pending_t, Y_out, rec_out, rec_status, fp, off, dims, seg, hint_rec)
                counts[SOLVES] += 1 if multistep else 3
                counts[CHECKS] += 1 if multistep else 3
                if status[0] < 0 or status[1] < 0:
                    return s - 1, min(status[0], status[1])
                err = _error_ratio(y, y_whole, r_w, r_1, r_2, multistep, h, history[0], tol)
                newton_miss = misses[0] + misses[1] > 0
                if (newton_miss or not err <= 1.0) and (level < MAX_HALVINGS or multistep):
                    _reject(y, y_start, history, counts)
                    level = min(level + 1, MAX_HALVINGS)
                    continue
                bad = _accept(y, y_whole, y_start, y_prev, history, multistep, h, dims, counts)
                if bad < 0:
                    return s - 1, bad
                _count_events(t0 + h, err, newton_miss, fast, switched, speed2, switch_events, aftermath_decay, history,
                              counts, events, switch_worst)
                pos += size
                if err < 0.25 and level > 0 and pos % (2 * size) == 0:
                    level -= 1
            if keep[s]:
                Y_out[row, :] = y
                if in_segment[s]:
                    pending[0], pending_t[0] = row, ts[s]
                row += 1
        _evaluate_pending(pending, pending_t, Y_out, rec_out, rec_status, fp, off, dims, seg, hint_rec)
        return len(ts) - 1, 0


STATUS_REASONS = {**QP_FAILURES, NON_FINITE: "the state became non-finite",
                  EXP_CAPPED: "an adaptive gain exponent (theta_i or rhohat_i) reached the overflow cap"}


def step_grid(t_a: float, t_b: float, step: float, sample_period: float) -> tuple[np.ndarray, np.ndarray]:
    """Step times from t_a to t_b (both included) on the global grid of multiples of ``step``,
    and which of them are samples (multiples of ``sample_period``)."""
    ratio = sample_period / step
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        raise ValueError(f"the fixed-grid step {step:g} s must divide the sample period {sample_period:g} s")
    k0, k1 = int(np.floor(t_a / step + 1e-9)) + 1, int(np.ceil(t_b / step - 1e-9))
    ts = np.concatenate([[t_a], np.arange(k0, k1) * step, [t_b]])
    ts = ts[np.concatenate([[True], np.diff(ts) > 1e-12])]
    ratio = ts / sample_period
    keep = np.abs(ratio - np.round(ratio)) < 1e-7
    keep[0] = False
    return ts, keep


def topological_order(adjacency: np.ndarray) -> np.ndarray:
    """Followers ordered so that each comes after every j it listens to (a_ij != 0), or an empty
    array when the digraph has a cycle (Kahn's algorithm)."""
    N = len(adjacency)
    listens = adjacency != 0
    np.fill_diagonal(listens, False)
    waiting = listens.sum(axis=1)
    order = []
    ready = [i for i in range(N) if waiting[i] == 0]
    while ready:
        j = ready.pop()
        order.append(j)
        for i in np.flatnonzero(listens[:, j]):
            waiting[i] -= 1
            if waiting[i] == 0:
                ready.append(int(i))
    return np.array(order if len(order) == N else [], dtype=np.int64)


class FixedGrid:
    """Drives :func:`fixed_grid_steps` for a compiled reference system over its segments
    (``method`` "implicit-euler" or "bdf2")."""

    newton_iterations = 50  # the follower Newton solves' iteration limit
    switch_events = True  # a step kept above the tolerance across a QP switch is an event (QP_SWITCH)
    # and so is each step after it kept above the tolerance with at most this fraction of the last one's
    # indicator (its decaying aftermath, _count_events; measured: threefold per step on the packed swarm)
    aftermath_decay = 0.5

    def __init__(self, system, method: str):
        if not AVAILABLE or not hasattr(system, "fp"):
            raise ImportError(f'integration.method = "{method}" needs the compiled kernel (numba)')
        self.system = system
        self.out = np.empty((2, system.n_out))
        self.hint = np.zeros((2, *system.hint.shape))
        self.hint_rec = np.zeros(system.hint.shape)
        self.stats = np.zeros((2, 2), dtype=np.int64)  # Newton residual evaluations, Newton misses
        self.counts = np.zeros(8, dtype=np.int64)  # see ACCEPTED ... QP_SWITCH
        self.events = np.full(len(EVENT_COUNTS), np.nan)  # first times of the counts EVENT_COUNTS
        # the largest error indicator / tolerance of a QP_SWITCH step, and the last one of a switch's chain
        self.switch_worst = np.zeros(2)
        safety = system.sc.safety
        self.speed2 = safety.speed_bound ** 2 if system.neighbourhood else np.inf
        self.tol = float(system.sc.integration.step_tol)
        self.bdf2 = method == BDF2_METHOD
        self.y_prev = np.empty(system.N * (2 * system.n + 2))
        self.history = np.zeros(2)  # [h_prev, has history]
        self._order: tuple | None = None
        self._orders: dict[bytes, np.ndarray] = {}  # adjacency -> its topological order

    def restart(self) -> None:
        """Forget the multistep history (the right-hand side may jump here)."""
        self.history[1] = 0.0

    def advance(self, ts: np.ndarray, keep: np.ndarray, y: np.ndarray, segment_end: float):
        """Step y over ts within the current segment (which ends at ``segment_end``).  Returns (states
        at the kept steps, their closed-loop rows and statuses, new state, time reached, failure
        reason or None); rows with status NOT_EVALUATED are left to the caller."""
        sysm = self.system
        seg = sysm._segment_seg
        if self._order is None or self._order[0] is not seg:
            N = sysm.N
            adjacency = seg[2 * N:2 * N + N * N]
            key = adjacency.tobytes()
            if key not in self._orders:
                self._orders[key] = topological_order(adjacency.reshape(N, N))
            self._order = (seg, self._orders[key])
        y = np.array(y, dtype=float)
        K = int(keep.sum())
        Y = np.empty((K, len(y)))
        rec_out = np.empty((K, sysm.n_out))
        rec_status = np.full(K, NOT_EVALUATED, dtype=np.int64)
        in_segment = ts < segment_end - 1e-12  # a sample on the segment's end takes the next switches
        before = int(self.counts[SOLVES] + self.counts[CHECKS])
        done, status = fixed_grid_steps(np.ascontiguousarray(ts, dtype=float), y, sysm.fp, sysm.off, sysm.dims, seg,
                                        self._order[1], keep, Y, self.out, self.hint, self.stats, self.tol,
                                        self.counts, in_segment, rec_out, rec_status, self.hint_rec, self.bdf2,
                                        self.y_prev, self.history, self.speed2, self.events, self.switch_worst,
                                        self.newton_iterations, self.switch_events, self.aftermath_decay)
        # closed-loop evaluations: one per implicit solve and one per frozen check
        sysm.n_rhs += int(self.counts[SOLVES] + self.counts[CHECKS]) - before
        kept = int(keep[1:done + 1].sum())
        return Y[:kept], rec_out[:kept], rec_status[:kept], y, float(ts[done]), STATUS_REASONS.get(int(status))
