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


@njit_with(cache=True, inline="always")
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
    are ``+e_k`` and ``-e_k`` (e_0, e_1, e_2 orthonormal).  It starts from the box's own projection
    (:func:`_box_start`), not from a0: the same answer, and the same verdict on an empty set, without the
    active-set steps that would add the box's rows one by one."""
    return _active_set(G, b, K, first, x, work, _box_start(a0, G, b, box, x, work))


@njit_with(cache=True, inline="always")
def _clear(work):
    """Zero the active-set scratch (no row active): returns 0, the number of active rows."""
    vecs = work[0]
    for k in range(3):
        vecs[0, k] = vecs[1, k] = vecs[2, k] = 0.0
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
    u, act = work[0][0], work[1]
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


@njit_with(cache=True, inline="always")
def _active_set(G, b, K, first, x, work, m):
    """The dual active-set method of Goldfarb and Idnani (Math. Programming 27, 1983) with the identity Hessian,
    from x with the m rows ``work[1][:m]`` active and multipliers ``work[0][0][:m] >= 0`` (x the projection of a0 onto
    those rows alone: a0 itself with none): add the most violated row, take primal and dual steps (dropping
    rows whose multiplier reaches zero) until it holds; at most three rows are active in R^3.  Any violated row
    may be the next one added, the answer is the same: here the most violated of the rows from ``first`` on
    while one of them is, then of all (a QP's facets of U and slew box first, where its answer mostly lies:
    fewer passes over its barrier rows).  ``work`` (:func:`_qp_work`) holds its small arrays, so that a call
    allocates none.  Returns False when the rows cannot all hold."""
    vecs, act = work  # the multipliers u, the step directions r and z; the active rows
    u, r, z = vecs[0], vecs[1], vecs[2]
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
            zz = _directions(G, act, m, p, r, z)
            if zz < 0:  # a (nearly) dependent active row
                return False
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
            if t == t2:  # never with three rows active (then z = 0, t2 = inf)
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


@njit_with(cache=True, inline="always")
def _directions(G, act, m, p, r, z):
    """The directions of :func:`_active_set`'s steps for row p with the m rows ``act[:m]`` active, in closed form
    (no Gram matrix to solve): ``r[:m]`` the coefficients of g_p's projection onto the active normals' span,
    ``r = (N^T N)^-1 N^T g_p`` with N = [g_act] (N^-1 g_p from cross products where m = 3), and the primal step
    ``z = N r - g_p``, minus g_p's part off that span (0 where m = 3).  Returns |z|^2, or -1 where the active
    normals are (nearly) dependent: the last one's squared distance from the others' span below 1e-12."""
    g0, g1, g2 = G[p, 0], G[p, 1], G[p, 2]
    if m == 3:
        a, c, e = G[act[0]], G[act[1]], G[act[2]]
        ac0, ac1, ac2 = a[1] * c[2] - a[2] * c[1], a[2] * c[0] - a[0] * c[2], a[0] * c[1] - a[1] * c[0]
        det = ac0 * e[0] + ac1 * e[1] + ac2 * e[2]  # a . (c x e)
        if det * det < 1e-12 * (ac0 * ac0 + ac1 * ac1 + ac2 * ac2):
            return -1.0
        r[0] = (g0 * (c[1] * e[2] - c[2] * e[1]) + g1 * (c[2] * e[0] - c[0] * e[2])
                + g2 * (c[0] * e[1] - c[1] * e[0])) / det  # g_p . (c x e) / det
        r[1] = (g0 * (e[1] * a[2] - e[2] * a[1]) + g1 * (e[2] * a[0] - e[0] * a[2])
                + g2 * (e[0] * a[1] - e[1] * a[0])) / det  # g_p . (e x a) / det
        r[2] = (g0 * ac0 + g1 * ac1 + g2 * ac2) / det  # g_p . (a x c) / det
        z[0] = z[1] = z[2] = 0.0
        return 0.0
    z[0], z[1], z[2] = -g0, -g1, -g2
    if m == 1:
        a = G[act[0]]
        r[0] = (a[0] * g0 + a[1] * g1 + a[2] * g2) / (a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
        for k in range(3):
            z[k] += r[0] * a[k]
    elif m == 2:
        a, c = G[act[0]], G[act[1]]
        aa = a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
        ac = a[0] * c[0] + a[1] * c[1] + a[2] * c[2]
        cc = c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
        det = aa * cc - ac * ac  # the Gram matrix's; r by Cramer's rule
        if det < 1e-12 * aa:
            return -1.0
        ag, cg = a[0] * g0 + a[1] * g1 + a[2] * g2, c[0] * g0 + c[1] * g1 + c[2] * g2
        r[0], r[1] = (cc * ag - ac * cg) / det, (aa * cg - ac * ag) / det
        for k in range(3):
            z[k] += r[0] * a[k] + r[1] * c[k]
    return z[0] * z[0] + z[1] * z[1] + z[2] * z[2]


@njit_with(cache=True, inline="always")
def _next_row(G, b, K, first, x):
    """The row :func:`_project_first` adds next, -1 where none is violated, and the ``first`` to go on with: the
    most violated of the rows from ``first`` on while one of them is (then 0: every row)."""
    if first > 0:
        p = _most_violated(G[first:], b[first:], K - first, x)
        if p >= 0:
            return p + first, first
    return _most_violated(G, b, K, x), 0


@njit_with(cache=True, inline="always")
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
    """The scratch of :func:`_project` (the certificate's own lies in its buffers, see _views): u, r, z [3, 3], the
    active rows [3]."""
    return np.empty((3, 3)), np.empty(3, dtype=np.int64)
