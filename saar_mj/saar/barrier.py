"""CBF safety filter: the pairwise QP and the paper's sequential backward scheme.

For a pair (i, j), j > i, the CBF h_ij = d_s^2 - ||x_i - x_j||^2 (eq: CBF) must satisfy
dh_ij/dt <= -delta_ij h_ij (eq: the safety constraints).  With d = x_i - x_j this is linear in u_i:

    -2 d^T B_i u_i  <=  -delta_ij h_ij + 2 d^T A_i x_i - 2 d^T (A_j x_j + B_j u_j)

Agent i solves  min ||u_i - ubar_i||^2  subject to these constraints for all j > i
(eq: optimization problem to get u_i), using the already filtered u_j.  The highest-index agent
keeps u_N = ubar_N, then N-1, ..., 1 follow.

Two solvers answer the same projection QP:

* ``exact``: zero or one violated constraint in closed form; otherwise the least-distance
  programme solved through NNLS (Lawson and Hanson, "Solving Least Squares Problems", ch. 23),
  which is an exact active-set method.
* ``osqp``: OSQP with tight tolerances and polishing, one persistent solver per agent, updated
  in place.

When the constraints are infeasible, both solve the relaxation ``G u - s <= h, s >= 0`` with the
cost ``||u - ubar||^2 + w s^2`` (one shared slack, heavy weight ``w``) and the event is counted.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

SLACK_WEIGHT = 1e4  # weight w of the infeasibility slack (cost w s^2)
FEAS_TOL = 1e-10  # relative tolerance on constraint satisfaction


class QPFailure(ArithmeticError):
    """A CBF QP could not be solved (non-finite data or a solver failure)."""


class Constraints(NamedTuple):
    """Linear constraints ``G u <= h`` on one agent's input (G [k, m], h [k])."""

    G: np.ndarray
    h: np.ndarray


class Projection(NamedTuple):
    """Answer of ``min ||u - ubar||^2 s.t. G u <= h``."""

    u: np.ndarray  # [m]
    lam: np.ndarray  # [k] Lagrange multipliers (>= 0); positive where a constraint is active
    infeasible: bool  # the relaxation with a slack was needed
    slack: float  # value of the slack s (0 when feasible)


def pair_constraints(i: int, js: np.ndarray, x: np.ndarray, Ax: np.ndarray, B: np.ndarray,
                     xdot_j: np.ndarray, d_s: float, delta_i: np.ndarray) -> Constraints:
    """Constraints of agent i against agents ``js`` (eq: the safety constraints).

    x, Ax [N, n]: states and drift A_k x_k; B [N, n, m]; xdot_j [len(js), n] = A_j x_j + B_j u_j
    with the already filtered u_j; delta_i [N] the gains delta_ij.
    """
    d = x[i] - x[js]  # [k, n]
    h_ij = d_s * d_s - np.einsum("kn,kn->k", d, d)
    G = -2.0 * d @ B[i]
    h = -delta_i[js] * h_ij + 2.0 * d @ Ax[i] - 2.0 * np.einsum("kn,kn->k", d, xdot_j)
    return Constraints(G, h)


def _ldp(E: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Least-distance programme min ||z|| s.t. E z >= f, via NNLS; None when infeasible.

    Returns z and the multipliers mu >= 0 of the KKT condition z = E^T mu.  Rows are scaled to
    unit norm and the right-hand side to at most one before NNLS (the feasible set does not
    change), so that its tolerances hold for inputs of any size; the answer is then checked
    against the unscaled constraints and rejected (None) if it does not meet them.
    """
    k, m = E.shape
    norm = np.sqrt(np.einsum("km,km->k", E, E))
    zero = norm <= 1e-300
    if np.any(f[zero] > 0):
        return None  # 0 >= f_j > 0 cannot hold
    norm[zero] = 1.0
    En, fn = E / norm[:, None], np.where(zero, 0.0, f / norm)
    scale = max(1.0, float(np.abs(fn).max()))
    fn = fn / scale
    Ebig = np.vstack([En.T, fn[None, :]])  # [m+1, k]
    rhs = np.zeros(m + 1)
    rhs[m] = 1.0
    import scipy.optimize  # here: the compiled kernel's runs never need it

    y, _ = scipy.optimize.nnls(Ebig, rhs, maxiter=50 * (k + m + 1))
    r = Ebig @ y - rhs
    if np.linalg.norm(r) <= 1e-12 or r[m] >= -1e-12:
        return None
    zn = -r[:m] / r[m]
    if np.any(En @ zn - fn < -1e-9):
        return None
    return scale * zn, np.where(zero, 0.0, scale * y / (-r[m]) / norm)


def _violation(G: np.ndarray, h: np.ndarray, u: np.ndarray) -> np.ndarray:
    scale = 1.0 + np.abs(h) + np.abs(G).sum(axis=1) * (1.0 + np.abs(u).max())
    return (G @ u - h) / scale


def project_exact(ubar: np.ndarray, G: np.ndarray, h: np.ndarray, n_soft: int | None = None) -> Projection:
    """Exact projection of ubar onto {u : G u <= h}, with the slack relaxation if empty.

    Only the first ``n_soft`` rows (default: all) get the slack; the others (the input bound)
    stay hard in the relaxation."""
    k = len(h)
    n_soft = k if n_soft is None else n_soft
    lam = np.zeros(k)
    if k == 0:
        return Projection(ubar.copy(), lam, False, 0.0)
    viol = G @ ubar - h
    if np.all(_violation(G, h, ubar) <= FEAS_TOL):
        return Projection(ubar.copy(), lam, False, 0.0)
    # One constraint active: closed-form projection onto its half-space, accepted if feasible.
    for j in np.argsort(-viol):
        if viol[j] <= 0:
            break
        gg = G[j] @ G[j]
        if gg <= 0.0:
            continue
        u = ubar - (viol[j] / gg) * G[j]
        if np.all(_violation(G, h, u) <= FEAS_TOL):
            lam[j] = viol[j] / gg * 2.0  # stationarity of ||u-ubar||^2: 2(u-ubar) + lam G_j = 0
            return Projection(u, lam, False, 0.0)
    # General case: z = u - ubar solves min ||z|| s.t. -G z >= G ubar - h.
    sol = _ldp(-G, viol)
    if sol is not None:
        z, mu = sol
        return Projection(ubar + z, 2.0 * mu, False, 0.0)
    # Infeasible: variables (z, s~) with s = s~ / sqrt(w), constraints -G z + s~/sqrt(w) >= viol, s~ >= 0.
    sw = np.sqrt(SLACK_WEIGHT)
    m = G.shape[1]
    E = np.zeros((k + 1, m + 1))
    E[:k, :m] = -G
    E[:n_soft, m] = 1.0 / sw
    E[k, m] = 1.0
    f = np.concatenate([viol, [0.0]])
    sol = _ldp(E, f)
    if sol is None:  # cannot happen: the relaxation is always feasible
        raise QPFailure("the slack relaxation of a CBF QP could not be solved")
    z, mu = sol
    return Projection(ubar + z[:m], 2.0 * mu[:k], True, float(z[m] / sw))


class OsqpProjector:
    """Persistent OSQP solvers for one agent's projection QP with k constraints.

    The hard problem has variable u, cost ||u - ubar||^2 and constraints G u <= h.  When OSQP
    reports it primal infeasible, the relaxation with variable [u, s], cost ||u - ubar||^2 + w s^2
    and constraints G u - s <= h, s >= 0 is solved instead.  Sparsity patterns are fixed, so every
    call only updates q, the values of A and the upper bounds.
    """

    def __init__(self, k: int, m: int, n_hard: int = 0, eps: float = 1e-9):
        """k CBF rows, followed by ``n_hard`` rows (the input bound) that the slack does not relax."""
        import osqp
        import scipy.sparse as sp

        k_soft = k
        k = k + n_hard
        self.k, self.m, self.k_soft = k, m, k_soft
        settings = dict(eps_abs=eps, eps_rel=eps, polishing=True, polish_refine_iter=10, verbose=False,
                        max_iter=100000)
        self._hard_pattern = sp.csc_matrix(np.ones((k, m)))
        self.hard = osqp.OSQP()
        self.hard.setup(sp.diags(np.full(m, 2.0)).tocsc(), np.zeros(m), self._hard_pattern,
                        np.full(k, -np.inf), np.zeros(k), **settings)
        soft = np.zeros((k + 1, m + 1))
        soft[:k, :m] = 1.0
        soft[:k_soft, m] = -1.0
        soft[k, m] = 1.0
        self._soft_pattern = sp.csc_matrix(soft)
        self.soft = osqp.OSQP()
        self.soft.setup(sp.diags(np.r_[np.full(m, 2.0), 2.0 * SLACK_WEIGHT]).tocsc(), np.zeros(m + 1),
                        self._soft_pattern, np.r_[np.full(k, -np.inf), 0.0], np.r_[np.zeros(k), np.inf],
                        **settings)

    def __call__(self, ubar: np.ndarray, G: np.ndarray, h: np.ndarray) -> Projection:
        k, m = self.k, self.m
        if np.all(_violation(G, h, ubar) <= FEAS_TOL):  # nothing to filter (and OSQP stays quiet)
            return Projection(ubar.copy(), np.zeros(k), False, 0.0)
        self.hard.update(q=-2.0 * ubar, Ax=_csc_values(G, self._hard_pattern), u=h)
        res = self.hard.solve(raise_error=False)
        status = str(res.info.status).lower()
        if "infeasible" not in status:
            if "solved" not in status:
                raise QPFailure(f"OSQP failed on a CBF QP: {res.info.status}")
            return Projection(res.x.copy(), np.maximum(res.y, 0.0), False, 0.0)
        soft = np.zeros((k + 1, m + 1))
        soft[:k, :m] = G
        soft[:self.k_soft, m] = -1.0
        soft[k, m] = 1.0
        self.soft.update(q=np.r_[-2.0 * ubar, 0.0], Ax=_csc_values(soft, self._soft_pattern), u=np.r_[h, np.inf])
        res = self.soft.solve(raise_error=False)
        if "solved" not in str(res.info.status).lower():
            raise QPFailure(f"OSQP failed on a relaxed CBF QP: {res.info.status}")
        return Projection(res.x[:m].copy(), np.maximum(res.y[:k], 0.0), True, max(float(res.x[m]), 0.0))


def _csc_values(dense: np.ndarray, pattern: sp.csc_matrix) -> np.ndarray:
    """Values of ``dense`` in the column-major order of the sparsity pattern."""
    rows = pattern.indices
    cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
    return dense[rows, cols]


def input_bound_rows(m: int, bound: float | None) -> Constraints:
    """The input bound |u_ik| <= bound as rows [I; -I] u <= bound (none when ``bound`` is None)."""
    if bound is None:
        return Constraints(np.zeros((0, m)), np.zeros(0))
    return Constraints(np.vstack([np.eye(m), -np.eye(m)]), np.full(2 * m, float(bound)))


class SafetyFilter:
    """The paper's sequential backward scheme over all pairs (i, j), j > i.

    ``solver`` is "exact" or "osqp".  Calls return the filtered inputs, the active-constraint
    matrix ``active[i, j]`` (pair (i, j) active in agent i's QP) and the number of infeasible QPs.

    ``input_bound`` (a deviation from the paper, after Wang, Ames and Egerstedt 2017) adds the hard
    constraints |u_ik| <= input_bound to every agent's QP, the last one included; the infeasibility
    slack relaxes only the CBF rows.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, d_s: float, delta: np.ndarray, solver: str = "exact",
                 input_bound: float | None = None):
        if solver not in ("exact", "osqp"):
            raise ValueError(f"unknown QP solver {solver!r}; choose exact or osqp")
        self.A, self.B, self.d_s = A, B, float(d_s)
        self.delta = np.broadcast_to(np.asarray(delta, dtype=float), (A.shape[0], A.shape[0]))
        self.solver = solver
        N, m = A.shape[0], B.shape[2]
        self.box = input_bound_rows(m, input_bound)
        nb = len(self.box.h)
        self._osqp = [OsqpProjector(N - 1 - i, m, nb) for i in range(N - 1)] if solver == "osqp" else None

    def __call__(self, x: np.ndarray, ubar: np.ndarray, pairs: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, int]:
        """``pairs`` [N, N] bool restricts agent i's constraints to j with pairs[i, j] (None: all)."""
        A, B = self.A, self.B
        N = x.shape[0]
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(ubar))):
            raise QPFailure("the CBF QP received a non-finite state or input")
        Ax = np.einsum("nij,nj->ni", A, x)
        u = ubar.copy()
        xdot = Ax + np.einsum("nij,nj->ni", B, u)
        active = np.zeros((N, N), dtype=bool)
        infeasible = 0
        box = self.box
        if len(box.h):  # the last agent has no pair constraint, only the bound
            u[N - 1] = np.clip(u[N - 1], -box.h[0], box.h[0])
            xdot[N - 1] = Ax[N - 1] + B[N - 1] @ u[N - 1]
        for i in range(N - 2, -1, -1):  # u_N = ubar_N; then N-1, ..., 1
            js = np.arange(i + 1, N) if pairs is None else np.flatnonzero(pairs[i, i + 1:]) + i + 1
            con = pair_constraints(i, js, x, Ax, B, xdot[js], self.d_s, self.delta[i])
            G, h = np.vstack([con.G, box.G]), np.concatenate([con.h, box.h])
            if self._osqp is None or len(js) != N - 1 - i:
                res = project_exact(ubar[i], G, h, len(js))
            else:
                res = self._osqp[i](ubar[i], G, h)
            u[i] = res.u
            xdot[i] = Ax[i] + B[i] @ res.u
            active[i, js] = res.lam[:len(js)] > 1e-9
            infeasible += int(res.infeasible)
        return u, active, infeasible


def neighbour_pairs(x: np.ndarray, radius: float) -> np.ndarray:
    """[N, N] bool: pairs (i, j), i < j, closer than ``radius`` (the neighbourhood scheme's list)."""
    from scipy.spatial.distance import pdist

    N = len(x)
    out = np.zeros((N, N), dtype=bool)
    i, j = np.triu_indices(N, 1)
    close = pdist(x, "sqeuclidean") < radius * radius
    out[i[close], j[close]] = True
    return out


def safety_filter(x: np.ndarray, ubar: np.ndarray, A: np.ndarray, B: np.ndarray, d_s: float,
                  delta: float | np.ndarray, solver: str = "exact", radius: float | None = None,
                  input_bound: float | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Filter nominal inputs ``ubar`` [N, m] at positions ``x`` [N, n] (public one-shot form).

    With ``radius`` only pairs closer than it are constrained (neighbourhood scheme, after Wang,
    Ames and Egerstedt 2017); otherwise all pairs (the paper's scheme).  ``input_bound`` adds
    |u_ik| <= input_bound to every QP (see :class:`SafetyFilter`).  Returns
    ``(u, active, n_infeasible)``; see :class:`SafetyFilter`.
    """
    x = np.asarray(x, float)
    pairs = None if radius is None else neighbour_pairs(x, radius)
    return SafetyFilter(np.asarray(A, float), np.asarray(B, float), d_s, delta, solver, input_bound)(
        x, np.asarray(ubar, float), pairs)
