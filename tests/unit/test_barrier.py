"""The CBF QP against an independent KKT enumeration, OSQP, and the paper's backward order."""

import itertools

import numpy as np
import pytest

from saar_mj.saar.barrier import SafetyFilter, OsqpProjector, pair_constraints, project_exact, safety_filter


def kkt_bruteforce(ubar, G, h, tol=1e-9):
    """min ||u - ubar||^2 s.t. G u <= h by enumerating active sets (independent oracle)."""
    k, m = G.shape
    best = None
    for size in range(0, min(k, m) + 1):
        for act in itertools.combinations(range(k), size):
            act = list(act)
            if size:
                Ga = G[act]
                if np.linalg.matrix_rank(Ga) < size:
                    continue
                # u = ubar - Ga^T lam/2 with Ga u = h_a
                lam = 2 * np.linalg.solve(Ga @ Ga.T, Ga @ ubar - h[act])
                u = ubar - Ga.T @ lam / 2
                if np.any(lam < -tol):
                    continue
            else:
                u = ubar.copy()
            if np.all(G @ u - h <= tol * (1 + np.abs(h))):
                cost = np.sum((u - ubar) ** 2)
                if best is None or cost < best[1] - 1e-12:
                    best = (u, cost)
    return None if best is None else best[0]


def random_case(rng, k, m=3):
    return rng.normal(size=m) * 3, rng.normal(size=(k, m)), rng.normal(size=k)


@pytest.mark.parametrize("seed", range(200))
def test_exact_matches_kkt_and_osqp(seed):
    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 6))
    ubar, G, h = random_case(rng, k)
    oracle = kkt_bruteforce(ubar, G, h)
    got = project_exact(ubar, G, h)
    osqp = OsqpProjector(k, 3)(ubar, G, h)
    assert got.infeasible == (oracle is None) == osqp.infeasible
    np.testing.assert_allclose(got.u, osqp.u, atol=1e-6)
    if oracle is not None:
        np.testing.assert_allclose(got.u, oracle, atol=1e-6)
        assert np.all(G @ got.u - h <= 1e-8)
        assert np.all(got.lam >= 0)
        # complementary slackness: inactive constraints carry no multiplier
        assert np.all(got.lam[G @ got.u - h < -1e-6] == 0)


def test_feasible_nominal_is_returned_unchanged():
    ubar = np.array([1.0, 2.0, 3.0])
    G = np.array([[1.0, 0.0, 0.0]])
    res = project_exact(ubar, G, np.array([5.0]))
    assert np.array_equal(res.u, ubar) and not res.lam.any()


def test_parallel_and_duplicate_constraints():
    ubar = np.array([2.0, 0.0, 0.0])
    g = np.array([1.0, 0.0, 0.0])
    for G, h in [(np.stack([g, g]), np.array([1.0, 1.0])),  # duplicate
                 (np.stack([g, 2 * g]), np.array([1.0, 3.0])),  # parallel, second one looser
                 (np.stack([g, g, g]), np.array([1.0, 0.5, 0.8]))]:  # parallel, several levels
        for solve in (project_exact, OsqpProjector(len(h), 3)):
            res = solve(ubar, G, h)
            assert not res.infeasible
            np.testing.assert_allclose(res.u, kkt_bruteforce(ubar, G, h), atol=1e-6)
            assert np.all(G @ res.u - h <= 1e-8)


def test_infeasible_set_uses_counted_slack():
    g = np.array([1.0, 0.0, 0.0])
    G = np.stack([g, -g])
    h = np.array([-1.0, -1.0])  # x <= -1 and x >= 1
    ubar = np.array([0.3, 1.0, -2.0])
    assert kkt_bruteforce(ubar, G, h) is None
    a = project_exact(ubar, G, h)
    b = OsqpProjector(2, 3)(ubar, G, h)
    assert a.infeasible and b.infeasible and a.slack > 0.9
    np.testing.assert_allclose(a.u, b.u, atol=1e-6)
    np.testing.assert_allclose(a.u[1:], ubar[1:], atol=1e-9)  # untouched directions stay as they were


def test_pair_constraint_is_the_cbf_condition():
    rng = np.random.default_rng(3)
    N, n = 3, 3
    A = rng.normal(size=(N, n, n))
    B = rng.normal(size=(N, n, n))
    x = rng.normal(size=(N, n))
    u = rng.normal(size=(N, n))
    Ax = np.einsum("nij,nj->ni", A, x)
    xdot = Ax + np.einsum("nij,nj->ni", B, u)
    d_s, delta = 0.3, np.full(N, 2.0)
    con = pair_constraints(0, np.array([1, 2]), x, Ax, B, xdot[[1, 2]], d_s, delta)
    for row, j in enumerate((1, 2)):
        d = x[0] - x[j]
        hdot = -2 * d @ (xdot[0] - xdot[j])
        h = d_s ** 2 - d @ d
        # G u <= h_rhs  <=>  dh/dt <= -delta h
        assert (con.G[row] @ u[0] - con.h[row]) == pytest.approx(hdot + delta[j] * h)


def crossing_swarm(N=5, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(N, 3)) * 0.4
    ubar = -3 * x + rng.normal(size=(N, 3))  # everyone heads for the origin
    A = np.stack([-np.eye(3) * (1 + 0.1 * i) for i in range(N)])
    B = np.stack([np.eye(3)] * N)
    return x, ubar, A, B


def test_backward_order_is_the_papers():
    x, ubar, A, B = crossing_swarm()
    N = len(x)
    d_s, delta = 0.5, 3.0
    u, active, _ = safety_filter(x, ubar, A, B, d_s, delta)
    assert np.array_equal(u[-1], ubar[-1])  # u_N = ubar_N
    assert active.any()
    assert not np.tril(active).any()  # agent i only carries pairs (i, j) with j > i
    # Each agent solves its own QP against the already filtered higher-index inputs.
    Ax = np.einsum("nij,nj->ni", A, x)
    for i in range(N - 2, -1, -1):
        js = np.arange(i + 1, N)
        xdot = Ax[js] + np.einsum("nij,nj->ni", B[js], u[js])
        con = pair_constraints(i, js, x, Ax, B, xdot, d_s, np.full(N, delta))
        np.testing.assert_allclose(u[i], project_exact(ubar[i], con.G, con.h).u, atol=1e-12)
    # Changing agent 1's nominal input leaves every higher-index agent alone.
    ubar2 = ubar.copy()
    ubar2[0] += 10.0
    u2, _, _ = safety_filter(x, ubar2, A, B, d_s, delta)
    np.testing.assert_array_equal(u2[1:], u[1:])


def test_filter_solvers_agree():
    x, ubar, A, B = crossing_swarm(6, seed=4)
    ue, ae, _ = SafetyFilter(A, B, 0.5, 3.0, "exact")(x, ubar)
    uo, ao, _ = SafetyFilter(A, B, 0.5, 3.0, "osqp")(x, ubar)
    np.testing.assert_allclose(ue, uo, atol=1e-6)
    assert np.array_equal(ae, ao)


def test_neighbourhood_filter():
    from saar_mj.saar.barrier import neighbour_pairs

    x, ubar, A, B = crossing_swarm(8, seed=2)
    full = safety_filter(x, ubar, A, B, 0.5, 3.0)
    wide = safety_filter(x, ubar, A, B, 0.5, 3.0, radius=1e3)  # every pair inside: the paper's scheme
    np.testing.assert_array_equal(full[0], wide[0])
    radius = 0.6
    u, active, _ = safety_filter(x, ubar, A, B, 0.5, 3.0, radius=radius)
    pairs = neighbour_pairs(x, radius)
    assert pairs.sum() < len(x) * (len(x) - 1) // 2
    assert not (active & ~pairs).any()  # only listed pairs can be active
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    assert np.array_equal(pairs, np.triu(d < radius, 1))


@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("size", [1e4, 1e8])
def test_badly_scaled_qps(seed, size):
    """Violations of 1e8 (seen at Radau's trial states) must not break the exact path."""
    from saar_mj.saar.kernel import compiled_safety_filter  # noqa: F401  (compiles the kernel)
    from saar_mj.saar.kernel_qp import _project

    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 6))
    ubar = rng.normal(size=3) * size
    G = rng.normal(size=(k, 3)) * rng.choice([1e-3, 1.0, 1e3], size=(k, 1))
    h = rng.normal(size=k) * size
    oracle = kkt_bruteforce(ubar / size, G, h / size)  # the same QP, rescaled
    got = project_exact(ubar, G, h)
    u, lam = np.empty(3), np.empty(k)
    status = _project(ubar, G, h, k, u, lam, np.zeros(0, dtype=np.int64))
    assert got.infeasible == (oracle is None) == (status == 1)
    np.testing.assert_allclose(u, got.u, rtol=1e-6, atol=1e-6 * size)
    if oracle is not None:
        np.testing.assert_allclose(got.u / size, oracle, atol=1e-6)


@pytest.mark.parametrize("seed", range(6))
def test_input_bound(seed):
    """The bound holds on every agent (the last one included) and costs nothing where it is slack;
    numpy, OSQP and the compiled kernel give the same bounded answer; without the bound the same
    swarm asks for more."""
    from saar_mj.saar.kernel import compiled_safety_filter

    x, ubar, A, B = crossing_swarm(6, seed=seed)
    ubar = ubar * 3.0
    free, _, _ = safety_filter(x, ubar, A, B, 0.5, 3.0)
    bound = 0.5 * np.abs(free).max()
    assert np.abs(free).max() > bound  # both ways: unbounded, the filter exceeds it
    ue, ae, ne = safety_filter(x, ubar, A, B, 0.5, 3.0, input_bound=bound)
    uo, ao, no = safety_filter(x, ubar, A, B, 0.5, 3.0, solver="osqp", input_bound=bound)
    uc, ac, nc = compiled_safety_filter(x, ubar, A, B, 0.5, 3.0, input_bound=bound)
    assert np.abs(ue).max() <= bound * (1 + 1e-9)
    np.testing.assert_allclose(uo, ue, atol=1e-5 * bound)
    np.testing.assert_allclose(uc, ue, rtol=1e-9, atol=1e-9 * bound)
    assert ne == no == nc and np.array_equal(ac, ae)
    np.testing.assert_array_equal(ue[-1], np.clip(ubar[-1], -bound, bound))  # u_N = ubar_N, clipped
    loose, _, _ = safety_filter(x, ubar, A, B, 0.5, 3.0, input_bound=10.0 * np.abs(free).max())
    np.testing.assert_allclose(loose, free, atol=1e-12)


def test_input_bound_stays_hard_when_the_cbf_rows_conflict():
    """Two agents closing head-on inside d_s with a tight bound: the CBF rows need the slack, the
    bound does not move."""
    x = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0]])
    ubar = np.array([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])
    A, B = np.zeros((2, 3, 3)), np.tile(np.eye(3), (2, 1, 1))
    u, _, infeasible = safety_filter(x, ubar, A, B, 0.5, 3.0, input_bound=1.0)
    assert infeasible == 1
    assert np.abs(u).max() <= 1.0 + 1e-9 and u[0, 0] == pytest.approx(-1.0)


@pytest.mark.parametrize("phi", [1e-2, 1e-3, 1e-4])
def test_thin_wedge_far_answer(phi):
    """Rows (+-cos phi, sin phi, 0) z >= 1: the answer z = (0, 1 / sin phi, 0) is 1 / sin phi times
    the violation.  Both exact paths find it (not the slack relaxation), however small phi."""
    from saar_mj.saar.kernel_qp import _project

    G = -np.array([[np.cos(phi), np.sin(phi), 0.0], [-np.cos(phi), np.sin(phi), 0.0]])
    h = -np.ones(2)
    ubar = np.zeros(3)
    exact = np.array([0.0, 1.0 / np.sin(phi), 0.0])
    got = project_exact(ubar, G, h)
    u, lam = np.empty(3), np.empty(2)
    status = _project(ubar, G, h, 2, u, lam, np.zeros(0, dtype=np.int64))
    assert not got.infeasible and status == 0
    # NNLS on the normal equations: rounding of about eps / phi^2 relative to the answer
    np.testing.assert_allclose(got.u, exact, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(u, exact, rtol=1e-6, atol=1e-6)


def collinear_trio(offset, d, v):
    """Follower 1 between followers 2 and 3 (at -d and d on the x axis), ``offset`` metres off the
    line joining them, both neighbours closing in at v: follower 1 must leave sideways, with an
    input of the order of the violation times d / offset."""
    x = np.array([[0.0, offset, 0.0], [-d, 0.0, 0.0], [d, 0.0, 0.0]])
    ubar = np.array([[0.0, 0.0, 0.0], [v, 0.0, 0.0], [-v, 0.0, 0.0]])
    return x, ubar, np.zeros((3, 3, 3)), np.tile(np.eye(3), (3, 1, 1))


@pytest.mark.parametrize("offset", [1e-2, 1e-5, 3e-6, 1e-6])
@pytest.mark.parametrize("d, v", [(0.31, 0.5), (0.4, 5.0), (1.0, 50.0)])
def test_collinear_trio_same_answer_numpy_and_compiled(offset, d, v):
    """Nearly antiparallel rows: both exact paths give the same, feasible answer, with no slack
    (the feasible set is not empty), however far it lies from ubar."""
    from saar_mj.saar.kernel import compiled_safety_filter

    x, ubar, A, B = collinear_trio(offset, d, v)
    un, an, nn = safety_filter(x, ubar, A, B, 0.3, 5.0)
    uc, ac, nc = compiled_safety_filter(x, ubar, A, B, 0.3, 5.0)
    assert nn == nc == 0
    np.testing.assert_allclose(uc, un, rtol=1e-9, atol=1e-9 * np.abs(un).max())
    assert np.array_equal(an, ac) and an[0, 1] and an[0, 2]
    assert abs(un[0, 1]) > 1e-3 / offset  # far from ubar_1 = 0, sideways
    xdot = np.einsum("nij,nj->ni", B, un)  # both of follower 1's constraints hold (eq: the safety constraints)
    G, h = pair_constraints(0, np.array([1, 2]), x, np.zeros_like(x), B, xdot[[1, 2]], 0.3, np.full(3, 5.0))
    assert np.all(G @ un[0] - h <= 1e-9 * (1 + np.abs(h) + np.abs(G).sum(axis=1) * np.abs(un[0]).max()))


def test_nnls_iteration_limit_is_a_qp_failure(monkeypatch):
    """scipy's NNLS raises RuntimeError at its iteration limit; the filter turns it into a QPFailure
    with a message, as the compiled path does with its own limit."""
    import scipy.optimize

    from saar_mj.saar import barrier
    from saar_mj.saar.kernel import QP_NNLS_LIMIT, qp_failure
    from saar_mj.saar.kernel_qp import _nnls

    def stuck(*args, **kwargs):
        raise RuntimeError("Maximum number of iterations reached.")

    monkeypatch.setattr(scipy.optimize, "nnls", stuck)
    G = -np.array([[1.0, 0.1, 0.0], [-1.0, 0.1, 0.0]])
    with pytest.raises(barrier.QPFailure, match="NNLS reached its iteration limit"):
        project_exact(np.zeros(3), G, -np.ones(2))
    E = np.vstack([np.eye(3), np.ones((1, 3))])
    _, converged = _nnls(E, np.array([1.0, -1.0, 2.0, 0.5]), 1)
    assert not converged  # one iteration is not enough here
    _, converged = _nnls(E, np.array([1.0, -1.0, 2.0, 0.5]), 50)
    assert converged
    err = qp_failure(QP_NNLS_LIMIT)
    assert isinstance(err, barrier.QPFailure) and "iteration limit" in str(err)


def test_nnls_entering_index_with_a_tiny_coefficient_does_not_cycle():
    """An index with a positive gradient whose own least-squares coefficient falls under the
    tolerance would leave at a zero step and be picked again until the iteration limit; by
    Lawson-Hanson's rule it does not enter, and NNLS ends with an answer as good as scipy's."""
    import scipy.optimize

    from saar_mj.saar.kernel_qp import _nnls

    E = np.array([[1e8, 1.0], [0.0, 1.0]])
    f = np.array([1.0, 0.0])
    y, converged = _nnls(E, f, 200)
    assert converged
    ys, _ = scipy.optimize.nnls(E, f)
    assert np.all(y >= 0.0)
    assert np.linalg.norm(E @ y - f) <= np.linalg.norm(E @ ys - f) + 1e-12
