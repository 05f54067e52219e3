"""The exact projection onto a polytope in R^3 that the body certificate's QPs solve.

``min ||a - a0||^2`` over ``{a : G a <= b}`` with unit row normals, by the dual active-set method of Goldfarb and
Idnani (Mathematical Programming 27, 1983) with the identity Hessian: start at ``a0`` (or, where the rows include
a box, at a0's projection onto the box, which is known in closed form), add the most violated row, take primal
and dual steps (dropping rows whose multiplier reaches zero) until every row holds.  In R^3 at most three rows
are active.  The functions allocate nothing (their scratch comes from :func:`_qp_work` or from the
caller's buffers), so the certificate can call them every control period.
"""

from __future__ import annotations

import numpy as np

from ..saar.jit import njit_with
from ..saar.linsolve import solve_pivoted


@njit_with(cache=True)
def _tol(b):
    """Feasibility tolerance of a row with right-hand side b (m/s^2; the rows' normals are unit vectors)."""
    return 1e-9 * (1.0 + abs(b))


@njit_with(cache=True)
def _project(a0, G, b, K, x, work):
    """Exact projection of a0 onto {a : G[:K] a <= b[:K]} in R^3 (unit row normals); False when the set
    is empty; the answer in x (:func:`_project_first` taking every row alike)."""
    return _project_first(a0, G, b, K, 0, x, work)


@njit_with(cache=True)
def _project_first(a0, G, b, K, first, x, work):
    """:func:`_project`, the rows from ``first`` on taken first (a cold start at a0, see :func:`_active_set`)."""
    for k in range(3):  # loops, not slice copies: each of those compiles a formatted shape-mismatch message
        x[k] = a0[k]
    return _active_set(G, b, K, first, x, work, _clear(work))


@njit_with(cache=True)
def _project_boxed(a0, G, b, K, first, box, x, work):
    """:func:`_project_first` where the rows ``box`` to ``box + 5`` are a box: rows ``box + 2k`` and ``box + 2k + 1``
    are ``+e_k`` and ``-e_k`` (e_0, e_1, e_2 orthonormal).  It starts from the box's own projection (:func:`_box_start`), not from a0: the same answer, and the same verdict on an
    empty set, without the active-set steps that would add the box's rows one by one."""
    return _active_set(G, b, K, first, x, work, _box_start(a0, G, b, box, x, work))


@njit_with(cache=True, inline="always")
def _clear(work):
    """Zero the active-set scratch (no row active): returns 0, the number of active rows."""
    M, W, vecs, act = work
    for k in range(3):
        vecs[0, k] = vecs[1, k] = vecs[2, k] = 0.0
        for q in range(3):
            M[k, q] = 0.0
    return 0


@njit_with(cache=True, inline="always")
def _box_start(a0, G, b, box, x, work):
    """The projection x_b of a0 onto the box of :func:`_project_boxed` in closed form: each axis' violated row
    (beyond its tolerance) moved onto, ``x_b = a0 - sum_w (g_w . a0 - b_w) g_w``, that is
    ``c + sum_k e_k clip(e_k . (a0 - c), -sigma_k, sigma_k)`` for the box ``|e_k . (a - c)| <= sigma_k``.  Those
    rows, active, with the multipliers ``u_w = g_w . a0 - b_w > 0`` (the rows are orthonormal, their Gram matrix
    the identity) are a start of the dual active-set method: x_b is the projection of a0 onto them alone.
    Returns the number of active rows (their indices and multipliers in ``work``)."""
    for k in range(3):
        x[k] = a0[k]
    m = _clear(work)
    u, act = work[2][0], work[3]
    for ax in range(3):
        for w in (box + 2 * ax, box + 2 * ax + 1):  # at most one of the two, even where the box is empty
            over = G[w, 0] * a0[0] + G[w, 1] * a0[1] + G[w, 2] * a0[2] - b[w]
            if over > _tol(b[w]):
                for k in range(3):
                    x[k] -= over * G[w, k]
                act[m], u[m] = w, over
                m += 1
                break
    return m


@njit_with(cache=True)
def _active_set(G, b, K, first, x, work, m):
    """The dual active-set method of Goldfarb and Idnani (Math. Programming 27, 1983) with the identity Hessian,
    from x with the m rows ``work[3][:m]`` active and multipliers ``work[2][0][:m] >= 0`` (x the projection of a0 onto
    those rows alone: a0 itself with none): add the most violated row, take primal and dual steps (dropping
    rows whose multiplier reaches zero) until it holds; at most three rows are active in R^3.  Any violated row
    may be the next one added, the answer is the same: here the most violated of the rows from ``first`` on
    while one of them is, then of all (a QP's facets of U and slew box first, where its answer mostly lies:
    fewer passes over its barrier rows).  ``work`` (:func:`_qp_work`) holds its small arrays, so that a call
    allocates none.  Returns False when the rows cannot all hold."""
    M, W, vecs, act = work  # the active rows' Gram matrix, the solve's scratch, four vectors, the active rows
    u, rhs, r, z = vecs[0], vecs[1], vecs[2], vecs[3]
    for _ in range(4 * K + 16):
        p, first = _next_row(G, b, K, first, x)  # none: x is the answer
        if p < 0:
            return True
        for w in range(m):
            if act[w] == p:
                return False  # numerically stuck on an active row
        up = 0.0
        added = False
        for _inner in range(16):
            # with n = -g: r = (N^T N)^-1 N^T n_p, z = n_p - N r (n_p projected off the active normals)
            for x1 in range(m):
                rhs[x1] = G[act[x1], 0] * G[p, 0] + G[act[x1], 1] * G[p, 1] + G[act[x1], 2] * G[p, 2]
                for y1 in range(m):
                    M[x1, y1] = (G[act[x1], 0] * G[act[y1], 0] + G[act[x1], 1] * G[act[y1], 1]
                                 + G[act[x1], 2] * G[act[y1], 2])
            if m > 0 and solve_pivoted(M, rhs, m, r, W) < 1e-12:  # a (nearly) dependent active row
                return False
            for k in range(3):
                z[k] = -G[p, k]
                for w in range(m):
                    z[k] += r[w] * G[act[w], k]
            zz = z[0] * z[0] + z[1] * z[1] + z[2] * z[2]
            t1, kdrop = np.inf, -1  # dual step: the largest t keeping every multiplier >= 0
            for w in range(m):
                if r[w] > 0 and u[w] / r[w] < t1:
                    t1, kdrop = u[w] / r[w], w
            slack = b[p] - (G[p, 0] * x[0] + G[p, 1] * x[1] + G[p, 2] * x[2])  # < 0 while p is violated
            t2 = -slack / zz if zz > 1e-14 else np.inf
            t = min(t1, t2)
            if t == np.inf:
                return False  # the rows cannot all hold
            if t2 < np.inf:
                for k in range(3):
                    x[k] += t * z[k]
            for w in range(m):
                u[w] -= t * r[w]
            up += t
            if t == t2:
                if m == 3:
                    return False
                act[m], u[m] = p, up
                m += 1
                added = True
                break
            for w in range(kdrop, m - 1):  # drop the row whose multiplier reached zero
                act[w], u[w] = act[w + 1], u[w + 1]
            m -= 1
        if not added:
            return False
    return False


@njit_with(cache=True)
def _next_row(G, b, K, first, x):
    """The row :func:`_project_first` adds next, -1 where none is violated, and the ``first`` to go on with: the
    most violated of the rows from ``first`` on while one of them is (then 0: every row)."""
    if first > 0:
        p = _most_violated(G[first:], b[first:], K - first, x)
        if p >= 0:
            return p + first, first
    return _most_violated(G, b, K, x), 0


@njit_with(cache=True)
def _most_violated(G, b, K, x):
    """The first of the rows violated most at x (largest g . x - b beyond its tolerance), -1 where none is.
    Four rows at a time, each of the four with its own running maximum (one chain of comparisons would
    wait on each), then the largest of the four, the first row among equal ones: the row a scan in order
    would find."""
    x0, x1, x2 = x[0], x[1], x[2]
    w0 = w1 = w2 = w3 = 0.0
    p0 = p1 = p2 = p3 = -1
    k = 0
    while k + 4 <= K:
        w0, p0 = _keep_worse(G, b, k, x0, x1, x2, w0, p0)
        w1, p1 = _keep_worse(G, b, k + 1, x0, x1, x2, w1, p1)
        w2, p2 = _keep_worse(G, b, k + 2, x0, x1, x2, w2, p2)
        w3, p3 = _keep_worse(G, b, k + 3, x0, x1, x2, w3, p3)
        k += 4
    while k < K:
        w0, p0 = _keep_worse(G, b, k, x0, x1, x2, w0, p0)
        k += 1
    best, p = w0, p0
    for w, q in ((w1, p1), (w2, p2), (w3, p3)):
        if q >= 0 and (p < 0 or w > best or (w == best and q < p)):
            best, p = w, q
    return p


@njit_with(cache=True, inline="always")
def _keep_worse(G, b, k, x0, x1, x2, worst, p):
    """Row k against a running maximum (worst, p) of the violations beyond tolerance (a later equal one
    does not replace it)."""
    e = G[k, 0] * x0 + G[k, 1] * x1 + G[k, 2] * x2 - b[k]
    up = e > _tol(b[k]) and e > worst
    return (e if up else worst), (k if up else p)


@njit_with(cache=True)
def _qp_work():
    """The scratch of :func:`_project` (the certificate's own lies in its buffers, see _views): the Gram matrix
    and the solve's [3, 3] each, u, rhs, r, z [4, 3], the active rows [3]."""
    return np.empty((3, 3)), np.empty((3, 3)), np.empty((4, 3)), np.empty(3, dtype=np.int64)
