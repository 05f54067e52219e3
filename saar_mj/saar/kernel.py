"""Compiled closed loop: the same equations as ``ReferenceSystem``, in one numba kernel.

The plain numpy implementation (``reference.py``, ``observer.py``, ``compensator.py``,
``barrier.py``) is the definition; this kernel is its fast path and is tested against it.  One
kernel call evaluates the whole right-hand side, CBF QPs included, so the Python overhead per
evaluation is a single call.  Parameters travel in one flat float array whose layout both sides
derive from (N, n, m, M) (``layout.py``); ``compiled_reference.py`` is its Python side.
"""

from __future__ import annotations

import numpy as np

from .attacks import EXP_CAP
from .barrier import NNLS_LIMIT_MESSAGE, RELAXATION_MESSAGE, QPFailure
from .jit import AVAILABLE
from .layout import (P_A, P_A_AMP, P_A_KIND, P_A_OFFSET, P_A_OMEGA, P_A_PHASE, P_A_RATE, P_A_START, P_ALPHA,
                     P_B, P_BTP, P_C, P_C_IM, P_C_RE, P_DELTA, P_H, P_K, P_LAM_IM, P_LAM_RE, P_OL_AMP,
                     P_OL_KIND, P_OL_OFFSET, P_OL_OMEGA, P_OL_PHASE, P_OL_RATE, P_OL_START, P_Q, P_S,
                     P_SCALARS, P_V_IM, P_V_RE)
from .kernel_backward import _velocity, backward_filter
from .kernel_joint import joint_filter
from .kernel_qp import QP_NNLS_LIMIT, QP_RELAXATION_FAILED, _dot

# what each negative status of the compiled CBF filter means
QP_FAILURES = {QP_RELAXATION_FAILED: RELAXATION_MESSAGE, QP_NNLS_LIMIT: NNLS_LIMIT_MESSAGE}


def qp_failure(status: int) -> QPFailure:
    """The QPFailure of a negative status of the compiled filter."""
    return QPFailure(QP_FAILURES.get(int(status), f"the compiled CBF filter failed (status {int(status)})"))


if AVAILABLE:
    from .jit import njit, njit_inline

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
            for i in range(N):  # (a loop: see kernel_qp on slice assignment)
                for k in range(m):
                    u[i, k] = ubar[i, k]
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
