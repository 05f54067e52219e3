"""CBF safety filter: the pairwise QP, the paper's sequential backward scheme and a joint QP.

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

The joint scheme (beyond the paper)
-----------------------------------
``scheme="joint"`` solves one QP over the stacked inputs u = (u_1, ..., u_N):

    min sum_i ||u_i - ubar_i||^2   s.t.  -2 d^T B_i u_i + 2 d^T B_j u_j <= -delta_ij h_ij + 2 d^T (A_i x_i - A_j x_j)

for every listed pair i < j (d = x_i - x_j; the same h_ij and safety condition, with u_j free
instead of fixed), plus the input bound where one is set.

*Feasibility.*  Suppose every listed pair is at or beyond d_s, so h_ij <= 0, and there is an input
u^0 with A_i x_i + B_i u^0_i = 0 for every i (u^0 = 0 for single integrators; u^0_i =
-B_i^{-1} A_i x_i for the paper's followers, whose B_i are invertible).  At u^0 the left-hand side
minus the drift term is -2 d^T (dx_i - dx_j) = 0, so each row reads 0 <= -delta_ij h_ij, which
holds.  The joint QP is therefore feasible at every such state, whatever the nominal inputs and
however many constraints meet; more generally any u giving all followers one common velocity
works.  The sequential scheme has no such point: with u_j already fixed, agent i must cancel
every higher-index neighbour's velocity at once, and two neighbours moving apart in different
directions leave it contradictory halfspaces.  Since the rows hold with equality only where
dh_ij/dt = -delta_ij h_ij, h_ij <= 0 is forward invariant in continuous time.

*Input bound.*  The bound |u_ik| <= b keeps the argument only where u^0 itself is within the
bound: always for single integrators (u^0 = 0), and for the paper's followers where
||B_i^{-1} A_i x_i||_inf <= b.  Elsewhere the joint QP can be infeasible; the slack then relaxes
the CBF rows (the bound stays hard) and the solve is counted as infeasible, as in the
sequential scheme.

*Sampled use.*  For single integrators (A_i = 0, B_i = I) applied with a zero-order hold of period
T, d_{k+1} = d_k + T dd with dd = u_i - u_j, and

    ||d_{k+1}||^2 = ||d_k||^2 + 2 T d^T dd + T^2 ||dd||^2 >= ||d_k||^2 + 2 T d^T dd.

The constraint is 2 d^T dd >= -delta_ij h_ij = delta_ij (||d||^2 - d_s^2), so ||d_{k+1}||^2 - d_s^2
>= (1 - delta_ij T) (||d_k||^2 - d_s^2) >= 0 whenever delta_ij T <= 1: a pair at or beyond d_s
stays there from sample to sample as long as the QP is feasible, which the joint scheme
guarantees.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

SLACK_WEIGHT = 1e4  # weight w of the infeasibility slack (cost w s^2)
FEAS_TOL = 1e-10  # relative tolerance on constraint satisfaction
LDP_TOL = 1e-9  # NNLS answer check: allowed shortfall per unit row, relative to 1 + the answer's norm
ACTIVE_RANK_TOL = 1e-10  # an active row whose part orthogonal to the others is smaller (relative) is dependent
RELAXATION_MESSAGE = "the slack relaxation of a CBF QP could not be solved"
NNLS_LIMIT_MESSAGE = "NNLS reached its iteration limit on a CBF QP"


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


class JointConstraints(NamedTuple):
    """Rows ``G u <= h`` of the joint QP over the stacked inputs u [N m]: one per listed pair
    (I[p], J[p]), I < J; G is sparse [P, N m] with 2 m entries per row."""

    G: sp.csr_matrix
    h: np.ndarray
    I: np.ndarray  # [P]
    J: np.ndarray  # [P]


def joint_constraints(x: np.ndarray, Ax: np.ndarray, B: np.ndarray, d_s: float, delta: np.ndarray,
                      pairs: np.ndarray) -> JointConstraints:
    """The safety constraints (eq: the safety constraints) of all listed pairs with both inputs free.

    x, Ax [N, n]; B [N, n, m]; delta [N, N]; pairs [N, N] bool, upper triangular.  Row p is
    -2 d^T B_i u_i + 2 d^T B_j u_j <= -delta_ij h_ij + 2 d^T (A_i x_i - A_j x_j), d = x_i - x_j."""
    N, m = B.shape[0], B.shape[2]
    I, J = np.nonzero(np.triu(pairs, 1))
    d = x[I] - x[J]
    h_ij = d_s * d_s - np.einsum("pn,pn->p", d, d)
    gi = -2.0 * np.einsum("pn,pnm->pm", d, B[I])
    gj = 2.0 * np.einsum("pn,pnm->pm", d, B[J])
    h = -delta[I, J] * h_ij + 2.0 * np.einsum("pn,pn->p", d, Ax[I] - Ax[J])
    G = _joint_matrix(np.concatenate([gi, gj], axis=1), I, J, N, m)
    return JointConstraints(G, h, I, J)


def _joint_matrix(values: np.ndarray, I: np.ndarray, J: np.ndarray, N: int, m: int) -> sp.csr_matrix:
    """[P, N m] with row p's entries ``values[p]`` [2 m] in the columns of u_I[p], then u_J[p]."""
    import scipy.sparse as sp

    P = len(I)
    cols = np.concatenate([I[:, None] * m + np.arange(m), J[:, None] * m + np.arange(m)], axis=1)
    return sp.csr_matrix((values.ravel(), (np.repeat(np.arange(P), 2 * m), cols.ravel())), shape=(P, N * m))


def _ldp(E: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Least-distance programme min ||z|| s.t. E z >= f, via NNLS; None when infeasible.

    Returns z and the multipliers mu >= 0 of the KKT condition z = E^T mu.  Rows are scaled to
    unit norm and the right-hand side to at most one before NNLS (the feasible set does not
    change), so that its tolerances hold for inputs of any size; the answer is then checked
    against the scaled constraints with a tolerance relative to its own size (z comes from a
    residual divided by a small number, so its rounding grows with ||z||) and rejected (None) if it
    does not meet them.  Raises QPFailure when NNLS does not converge.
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

    try:
        y, _ = scipy.optimize.nnls(Ebig, rhs, maxiter=50 * (k + m + 1))
    except RuntimeError as exc:  # scipy: "Maximum number of iterations reached."
        raise QPFailure(f"{NNLS_LIMIT_MESSAGE} ({exc})") from None
    r = Ebig @ y - rhs
    if np.linalg.norm(r) <= 1e-12 or r[m] >= -1e-12:
        return None
    zn = -r[:m] / r[m]
    if np.any(En @ zn - fn < -LDP_TOL * (1.0 + np.linalg.norm(zn))):
        return None
    return scale * zn, np.where(zero, 0.0, scale * y / (-r[m]) / norm)


def _project_on(ubar: np.ndarray, G: np.ndarray, h: np.ndarray, act: np.ndarray) -> Projection | None:
    """The projection of ubar onto {G_a u = h_a} for the rows ``act``, when it is the answer of the
    whole QP (multipliers >= 0, every row met), else None.  Solved by QR of G_a^T, so that its
    rounding grows with cond(G_a) and not with the Gram matrix's cond(G_a)^2: the polish of the
    NNLS answer (NNLS works on the normal equations), which matters for nearly parallel rows."""
    r, m = len(act), G.shape[1]
    if r == 0 or r > m:
        return None
    Ga = G[act]
    Q, R = np.linalg.qr(Ga.T)  # Ga^T = Q R
    diag = np.abs(np.diag(R))
    if np.any(diag <= ACTIVE_RANK_TOL * np.linalg.norm(Ga, axis=1)):
        return None
    import scipy.linalg  # here, as scipy.optimize in _ldp

    w = scipy.linalg.solve_triangular(R, Ga @ ubar - h[act], trans="T")
    nu = scipy.linalg.solve_triangular(R, w)
    u = ubar - Q @ w
    if np.any(nu < 0.0) or not np.all(_violation(G, h, u) <= FEAS_TOL):
        return None
    lam = np.zeros(len(h))
    lam[act] = 2.0 * nu
    return Projection(u, lam, False, 0.0)


def _violation(G: np.ndarray | sp.spmatrix, h: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(G u - h) relative to the size of the row's terms; rows with h = +inf (left out) give -1."""
    gsum = np.asarray(abs(G).sum(axis=1)).ravel()
    out = np.full(len(h), -1.0)
    on = np.isfinite(h)
    scale = 1.0 + np.abs(h[on]) + gsum[on] * (1.0 + (np.abs(u).max() if len(u) else 0.0))
    out[on] = (G @ u)[on] - h[on]
    out[on] /= scale
    return out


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
        polished = _project_on(ubar, G, h, np.flatnonzero(mu > 0.0))
        return polished if polished is not None else Projection(ubar + z, 2.0 * mu, False, 0.0)
    # Infeasible: variables (z, s~) with s = s~ / sqrt(w), constraints -G z + s~/sqrt(w) >= viol, s~ >= 0.
    sw = np.sqrt(SLACK_WEIGHT)
    m = G.shape[1]
    E = np.zeros((k + 1, m + 1))
    E[:k, :m] = -G
    E[:n_soft, m] = 1.0 / sw
    E[k, m] = 1.0
    f = np.concatenate([viol, [0.0]])
    sol = _ldp(E, f)
    if sol is None:  # the relaxation is always feasible: only rounding gets here
        raise QPFailure(RELAXATION_MESSAGE)
    z, mu = sol
    return Projection(ubar + z[:m], 2.0 * mu[:k], True, float(z[m] / sw))


class OsqpProjector:
    """Persistent OSQP solvers for one agent's projection QP with k constraints.

    The hard problem has variable u, cost ||u - ubar||^2 and constraints G u <= h.  When OSQP
    reports it primal infeasible, the relaxation with variable [u, s], cost ||u - ubar||^2 + w s^2
    and constraints G u - s <= h, s >= 0 is solved instead.  Sparsity patterns are fixed, so every
    call only updates q, the values of A and the upper bounds.
    """

    def __init__(self, k: int, m: int, n_hard: int = 0, eps: float = 1e-9, pattern: sp.spmatrix | None = None):
        """k CBF rows, followed by ``n_hard`` rows (the input bound) that the slack does not relax.
        ``pattern`` [k + n_hard, m] is the sparsity of G (default dense); G is then passed as a
        sparse matrix with exactly that pattern."""
        import osqp
        import scipy.sparse as sp

        k_soft = k
        k = k + n_hard
        self.k, self.m, self.k_soft = k, m, k_soft
        settings = dict(eps_abs=eps, eps_rel=eps, polishing=True, polish_refine_iter=10, verbose=False,
                        max_iter=100000)
        pattern = sp.coo_matrix(np.ones((k, m)) if pattern is None else pattern)
        self._hard_pattern = sp.csc_matrix((np.ones(pattern.nnz), (pattern.row, pattern.col)), shape=(k, m))
        self.hard = osqp.OSQP()
        self.hard.setup(sp.diags(np.full(m, 2.0)).tocsc(), np.zeros(m), self._hard_pattern,
                        np.full(k, -np.inf), np.zeros(k), **settings)
        slack_col = sp.csc_matrix((np.r_[-np.ones(k_soft), 1.0], (np.r_[np.arange(k_soft), k], np.zeros(k_soft + 1))),
                                  shape=(k + 1, 1))
        self._soft_pattern = sp.hstack([sp.vstack([self._hard_pattern, sp.csc_matrix((1, m))]), slack_col]).tocsc()
        self.soft = osqp.OSQP()
        self.soft.setup(sp.diags(np.r_[np.full(m, 2.0), 2.0 * SLACK_WEIGHT]).tocsc(), np.zeros(m + 1),
                        self._soft_pattern, np.r_[np.full(k, -np.inf), 0.0], np.r_[np.zeros(k), np.inf],
                        **settings)

    def __call__(self, ubar: np.ndarray, G: np.ndarray | sp.spmatrix, h: np.ndarray) -> Projection:
        """``h`` may hold +inf for rows that are left out this time (the pattern stays fixed)."""
        k, m = self.k, self.m
        if np.all(_violation(G, h, ubar) <= FEAS_TOL):  # nothing to filter (and OSQP stays quiet)
            return Projection(ubar.copy(), np.zeros(k), False, 0.0)
        values = _csc_values(G, self._hard_pattern)
        self.hard.update(q=-2.0 * ubar, Ax=values, u=h)
        res = self.hard.solve(raise_error=False)
        status = str(res.info.status).lower()
        if "infeasible" not in status:
            if "solved" not in status:
                raise QPFailure(f"OSQP failed on a CBF QP: {res.info.status}")
            return Projection(res.x.copy(), np.maximum(res.y, 0.0), False, 0.0)
        # the soft pattern's columns are the hard one's, then the slack column (-1 on the CBF rows,
        # +1 on the row s >= 0)
        self.soft.update(q=np.r_[-2.0 * ubar, 0.0], Ax=np.r_[values, -np.ones(self.k_soft), 1.0],
                         u=np.r_[h, np.inf])
        res = self.soft.solve(raise_error=False)
        if "solved" not in str(res.info.status).lower():
            raise QPFailure(f"OSQP failed on a relaxed CBF QP: {res.info.status}")
        return Projection(res.x[:m].copy(), np.maximum(res.y[:k], 0.0), True, max(float(res.x[m]), 0.0))


def _csc_values(G: np.ndarray | sp.spmatrix, pattern: sp.csc_matrix) -> np.ndarray:
    """Values of G (dense, or sparse within the pattern) in the column-major order of the pattern."""
    rows = pattern.indices
    cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
    if not isinstance(G, np.ndarray):  # a scipy sparse matrix
        C = G.tocsc()
        C.sort_indices()
        if np.array_equal(C.indptr, pattern.indptr) and np.array_equal(C.indices, pattern.indices):
            return C.data
        return np.asarray(G.tocsr()[rows, cols]).ravel()
    return G[rows, cols]


def input_bound_rows(m: int, bound: float | None) -> Constraints:
    """The input bound |u_ik| <= bound as rows [I; -I] u <= bound (none when ``bound`` is None)."""
    if bound is None:
        return Constraints(np.zeros((0, m)), np.zeros(0))
    return Constraints(np.vstack([np.eye(m), -np.eye(m)]), np.full(2 * m, float(bound)))


SCHEMES = ("sequential", "joint")


class SafetyFilter:
    """The CBF filter over all pairs (i, j), j > i: the paper's sequential backward scheme
    (``scheme="sequential"``) or the joint QP (``scheme="joint"``, beyond the paper; see the module
    docstring).

    ``solver`` is "exact" or "osqp".  Calls return the filtered inputs, the active-constraint
    matrix ``active[i, j]`` (sequential: pair (i, j) active in agent i's QP; joint: pair (i, j),
    i < j, active in the joint QP) and the number of infeasible QPs (joint: 0 or 1).

    ``input_bound`` (a deviation from the paper, after Wang, Ames and Egerstedt 2017) adds the hard
    constraints |u_ik| <= input_bound to every agent's QP, the last one included; the infeasibility
    slack relaxes only the CBF rows.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, d_s: float, delta: np.ndarray, solver: str = "exact",
                 input_bound: float | None = None, scheme: str = "sequential"):
        if solver not in ("exact", "osqp"):
            raise ValueError(f"unknown QP solver {solver!r}; choose exact or osqp")
        if scheme not in SCHEMES:
            raise ValueError(f"unknown CBF scheme {scheme!r}; choose {' or '.join(SCHEMES)}")
        self.A, self.B, self.d_s = A, B, float(d_s)
        self.delta = np.broadcast_to(np.asarray(delta, dtype=float), (A.shape[0], A.shape[0]))
        self.solver, self.scheme = solver, scheme
        N, m = A.shape[0], B.shape[2]
        self.box = input_bound_rows(m, input_bound)
        self.input_bound = input_bound
        nb = len(self.box.h)
        self._osqp = None
        if solver == "osqp" and scheme == "sequential":
            self._osqp = [OsqpProjector(N - 1 - i, m, nb) for i in range(N - 1)]
        elif solver == "osqp":  # one solver over the pattern of every pair (left-out rows get h = +inf)
            import scipy.sparse as sp

            I, J = np.triu_indices(N, 1)
            box = [sp.eye(N * m)] * 2 if nb else []
            pattern = sp.vstack([_joint_matrix(np.ones((len(I), 2 * m)), I, J, N, m), *box])
            self._osqp = OsqpProjector(len(I), N * m, 2 * N * m if nb else 0, pattern=pattern)

    def __call__(self, x: np.ndarray, ubar: np.ndarray, pairs: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, int]:
        """``pairs`` [N, N] bool restricts the constraints to pairs (i, j) with pairs[i, j] (None: all)."""
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(ubar))):
            raise QPFailure("the CBF QP received a non-finite state or input")
        if self.scheme == "joint":
            return self._joint(x, ubar, pairs)
        A, B = self.A, self.B
        N = x.shape[0]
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

    def _joint(self, x: np.ndarray, ubar: np.ndarray, pairs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, int]:
        """One QP over the stacked inputs (eq: the safety constraints for every listed pair, both
        inputs free; cost sum_i ||u_i - ubar_i||^2)."""
        N, m = ubar.shape
        Ax = np.einsum("nij,nj->ni", self.A, x)
        listed = np.triu(np.ones((N, N), bool) if pairs is None else np.asarray(pairs, bool), 1)
        ub = ubar.ravel()
        active = np.zeros((N, N), dtype=bool)
        if self._osqp is not None:  # every pair's row, the left-out ones with h = +inf
            con = joint_constraints(x, Ax, self.B, self.d_s, self.delta, np.ones((N, N), bool))
            h = np.where(listed[con.I, con.J], con.h, np.inf)
            G, h = self._with_bound(con.G, h)
            res = self._osqp(ub, G, h)
            P = len(con.I)
            active[con.I, con.J] = (res.lam[:P] > 1e-9) & np.isfinite(h[:P])
            return res.u.reshape(N, m), active, int(res.infeasible)
        con = joint_constraints(x, Ax, self.B, self.d_s, self.delta, listed)
        G, h = self._with_bound(con.G, con.h)
        G = G.tocsr()
        P = len(con.h)
        # Screening (exact): solve with the rows violated at ubar, check the others at the answer,
        # add those it breaks and solve again.  An answer that meets every row is the full QP's.
        cand = _violation(G, h, ub) > 0.0
        u, s, lam = ub.copy(), 0.0, np.zeros(len(h))
        infeasible = False
        while True:
            rows = np.flatnonzero(cand)
            if len(rows) == 0:
                break
            Gc = G[rows]
            cols = np.flatnonzero(np.asarray(abs(Gc).sum(axis=0)).ravel() > 0)
            cols = np.unique(cols // m)[:, None] * m + np.arange(m)  # whole inputs of the agents involved
            cols = cols.ravel()
            res = project_exact(ub[cols], Gc[:, cols].toarray(), h[rows], int((rows < P).sum()))
            u = ub.copy()
            u[cols] = res.u
            lam = np.zeros(len(h))
            lam[rows] = res.lam
            s, infeasible = res.slack, res.infeasible
            viol = _violation(G, h + np.r_[np.full(P, s), np.zeros(len(h) - P)], u)
            new = ~cand & (viol > FEAS_TOL)
            if not new.any():
                break
            cand |= new
        active[con.I, con.J] = lam[:P] > 1e-9
        return u.reshape(N, m), active, int(infeasible)

    def _with_bound(self, G: sp.spmatrix, h: np.ndarray) -> tuple[sp.spmatrix, np.ndarray]:
        """Append the input bound's rows u_ik <= b (all i, k), then -u_ik <= b."""
        if self.input_bound is None:
            return G, h
        import scipy.sparse as sp

        n_u = G.shape[1]
        eye = sp.eye(n_u, format="csr")
        return sp.vstack([G, eye, -eye], format="csr"), np.r_[h, np.full(2 * n_u, float(self.input_bound))]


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
                  input_bound: float | None = None, scheme: str = "sequential") -> tuple[np.ndarray, np.ndarray, int]:
    """Filter nominal inputs ``ubar`` [N, m] at positions ``x`` [N, n] (public one-shot form).

    ``scheme`` is "sequential" (the paper's backward scheme) or "joint" (one QP over all inputs,
    feasible from every state with all pairs at or beyond d_s; see the module docstring, also for
    its use in a sampled loop).  With ``radius`` only pairs closer than it are constrained
    (neighbourhood scheme, after Wang, Ames and Egerstedt 2017); otherwise all pairs.
    ``input_bound`` adds |u_ik| <= input_bound to every QP (see :class:`SafetyFilter`).  Returns
    ``(u, active, n_infeasible)``; see :class:`SafetyFilter`.
    """
    x = np.asarray(x, float)
    pairs = None if radius is None else neighbour_pairs(x, radius)
    return SafetyFilter(np.asarray(A, float), np.asarray(B, float), d_s, delta, solver, input_bound, scheme)(
        x, np.asarray(ubar, float), pairs)
