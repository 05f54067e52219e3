"""The joint CBF QP (beyond the paper): exactness against a KKT enumeration and OSQP, the compiled
kernel against the numpy definition, feasibility from every safe state, and the sampled loop."""

import itertools

import numpy as np
import pytest

from saar_mj.saar.barrier import SafetyFilter, joint_constraints, safety_filter
from saar_mj.saar.kernel import compiled_safety_filter


def dense_joint_qp(x, A, B, d_s, delta, bound=None):
    """G [k, N m], h [k] of the joint QP, the input bound's rows last (a dense copy of the rows)."""
    N, m = B.shape[0], B.shape[2]
    Ax = np.einsum("nij,nj->ni", A, x)
    con = joint_constraints(x, Ax, B, d_s, np.full((N, N), float(delta)), np.ones((N, N), bool))
    G, h = con.G.toarray(), con.h
    if bound is not None:
        G = np.vstack([G, np.eye(N * m), -np.eye(N * m)])
        h = np.r_[h, np.full(2 * N * m, bound)]
    return G, h, con


def kkt_enumeration(ubar, G, h, tol=1e-9):
    """min ||u - ubar||^2 s.t. G u <= h by enumerating active sets (an independent oracle); None
    when no feasible point is found."""
    k, n_u = G.shape
    best = None
    for size in range(0, min(k, n_u) + 1):
        for act in itertools.combinations(range(k), size):
            act = list(act)
            u = ubar.copy()
            if size:
                Ga = G[act]
                if np.linalg.matrix_rank(Ga) < size:
                    continue
                nu = np.linalg.solve(Ga @ Ga.T, Ga @ ubar - h[act])
                if np.any(nu < -tol):
                    continue
                u = ubar - Ga.T @ nu
            if np.all(G @ u - h <= tol * (1 + np.abs(h))):
                cost = np.sum((u - ubar) ** 2)
                if best is None or cost < best[1] - 1e-12:
                    best = (u, cost)
    return None if best is None else best[0]


def random_swarm(rng, N, m=3, single=False, spread=0.6):
    x = rng.normal(size=(N, 3)) * spread
    if single:
        A, B = np.zeros((N, 3, 3)), np.tile(np.eye(3), (N, 1, 1))
    else:
        A = rng.normal(size=(N, 3, 3)) * 0.5
        B = rng.normal(size=(N, 3, m)) + np.eye(3, m) * 2
    ubar = rng.normal(size=(N, m)) * 3
    return x, ubar, A, B


def all_solvers(x, ubar, A, B, d_s, delta, bound=None, radius=None):
    """(u, active, n_infeasible) of the numpy, OSQP and compiled joint filters."""
    out = [safety_filter(x, ubar, A, B, d_s, delta, solver=s, input_bound=bound, radius=radius, scheme="joint")
           for s in ("exact", "osqp")]
    pairs = None
    if radius is not None:
        from saar_mj.saar.barrier import neighbour_pairs

        pairs = neighbour_pairs(x, radius)
    out.append(compiled_safety_filter(x, ubar, A, B, d_s, delta, pairs=pairs, input_bound=bound, scheme="joint"))
    return out


@pytest.mark.parametrize("seed", range(60))
def test_joint_matches_kkt_enumeration(seed):
    """Random followers (general A_i, B_i, m = 2 or 3), some pairs inside d_s: every solver gives
    the enumerated KKT point, or all three report the relaxation."""
    rng = np.random.default_rng(seed)
    N, m = (3, 2) if seed % 2 else (3, 3)
    x, ubar, A, B = random_swarm(rng, N, m)
    G, h, _ = dense_joint_qp(x, A, B, 0.5, 3.0)
    oracle = kkt_enumeration(ubar.ravel(), G, h)
    (ue, ae, ne), (uo, ao, no), (uc, ac, nc) = all_solvers(x, ubar, A, B, 0.5, 3.0)
    assert ne == no == nc == (oracle is None)
    np.testing.assert_allclose(uo, ue, atol=1e-6)
    np.testing.assert_allclose(uc, ue, rtol=1e-9, atol=1e-9)
    assert np.array_equal(ae, ac) and not np.tril(ae).any()
    if oracle is not None:
        np.testing.assert_allclose(ue.ravel(), oracle, atol=1e-7)
        assert np.all(G @ ue.ravel() - h <= 1e-8 * (1 + np.abs(h)))


@pytest.mark.parametrize("seed", range(30))
def test_joint_with_input_bound_matches_kkt_enumeration(seed):
    rng = np.random.default_rng(100 + seed)
    x, ubar, A, B = random_swarm(rng, 2, 2)
    bound = 1.5
    G, h, _ = dense_joint_qp(x, A, B, 0.5, 3.0, bound)
    oracle = kkt_enumeration(ubar.ravel(), G, h)
    (ue, _, ne), (uo, _, no), (uc, _, nc) = all_solvers(x, ubar, A, B, 0.5, 3.0, bound)
    assert ne == no == nc == (oracle is None)
    assert np.abs(ue).max() <= bound * (1 + 1e-12) and np.abs(uc).max() <= bound * (1 + 1e-12)
    np.testing.assert_allclose(uo, ue, atol=1e-6)
    np.testing.assert_allclose(uc, ue, rtol=1e-9, atol=1e-9)
    if oracle is not None:
        np.testing.assert_allclose(ue.ravel(), oracle, atol=1e-7)


def test_degenerate_cases():
    """Coincident followers (a zero row), a line of followers closing at once (dependent rows),
    a pair exactly at d_s, a crowded lattice, duplicated nominal inputs: the three solvers agree
    and the answers are feasible or counted."""
    I3 = np.eye(3)
    cases = []
    line = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [1.5, 0, 0]])
    cases.append((line, -np.sign(line - 0.75) * 4.0))  # all heading for the middle
    cases.append((np.array([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]]), np.ones((3, 3))))  # coincident
    cases.append((np.array([[0.0, 0, 0], [0.5, 0, 0]]), np.array([[3.0, 0, 0], [-3.0, 0, 0]])))  # at d_s
    g = np.stack(np.meshgrid(*[np.arange(3) * 0.55] * 3), -1).reshape(-1, 3)
    cases.append((g, -4.0 * (g - g.mean(0))))  # a crowded lattice imploding
    cases.append((g, np.ones_like(g)))  # one common nominal velocity: nothing to filter
    for x, ubar in cases:
        N = len(x)
        A, B = np.zeros((N, 3, 3)), np.tile(I3, (N, 1, 1))
        for bound in (None, 2.0):
            (ue, ae, ne), (uo, ao, no), (uc, ac, nc) = all_solvers(x, ubar, A, B, 0.5, 3.0, bound)
            assert ne == no == nc
            np.testing.assert_allclose(uo, ue, atol=1e-6)
            np.testing.assert_allclose(uc, ue, rtol=1e-9, atol=1e-9)
            if not ne:
                G, h, _ = dense_joint_qp(x, A, B, 0.5, 3.0, bound)
                assert np.all(G @ ue.ravel() - h <= 1e-8 * (1 + np.abs(h)))
    # the common velocity passes unchanged, the coincident pair needs the slack
    assert np.array_equal(safety_filter(g, np.ones_like(g), np.zeros((27, 3, 3)), np.tile(I3, (27, 1, 1)), 0.5, 3.0,
                                        scheme="joint")[0], np.ones_like(g))
    assert safety_filter(cases[1][0], cases[1][1], np.zeros((3, 3, 3)), np.tile(I3, (3, 1, 1)), 0.5, 3.0,
                         scheme="joint")[2] == 1


@pytest.mark.parametrize("N", [10, 30, 60])
def test_compiled_joint_matches_numpy_on_packed_swarms(N):
    """Packed single-integrator swarms heading for their centre (the bench's states), with and
    without the bound and with a neighbour radius; the compiled kernel (cold: the dual method from
    Hildreth's guess) gives the numpy answer."""
    rng = np.random.default_rng(N)
    x = rng.uniform(-1.0, 1.0, (N, 3)) * 0.6 * N ** (1 / 3)
    ubar = -2.0 * x + rng.normal(size=(N, 3))
    A, B = np.zeros((N, 3, 3)), np.tile(np.eye(3), (N, 1, 1))
    for bound, radius in ((None, None), (1.0, None), (None, 1.0)):
        ue, ae, ne = safety_filter(x, ubar, A, B, 0.3, 5.0, input_bound=bound, radius=radius, scheme="joint")
        (uo, ao, no), (uc, ac, nc) = all_solvers(x, ubar, A, B, 0.3, 5.0, bound, radius)[1:]
        assert ne == nc == no == 0 and ae.any()
        np.testing.assert_allclose(uc, ue, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(uo, ue, atol=1e-6)
        assert np.array_equal(ae, ac)


def safe_states(rng, N, d_s):
    """Random packed positions with every pair at least d_s apart (about 1.3 d_s apart on average:
    rejection sampling in a box that holds N such points)."""
    half = 0.65 * d_s * N ** (1 / 3)
    x = np.empty((0, 3))
    while len(x) < N:
        p = rng.uniform(-half, half, 3)
        if len(x) == 0 or np.min(np.linalg.norm(x - p, axis=1)) >= d_s:
            x = np.vstack([x, p])
    return x


@pytest.mark.parametrize("single", [True, False])
def test_joint_feasible_from_every_safe_state(single):
    """States with all pairs at or beyond d_s, nominal inputs anywhere: the joint QP is never
    infeasible (single integrators, and followers with invertible B_i and no bound), while the
    sequential scheme on the same states is, at some of them."""
    rng = np.random.default_rng(7)
    d_s, N = 0.5, 12
    joint_bad = seq_bad = 0
    for _ in range(40):
        x = safe_states(rng, N, d_s)
        ubar = rng.normal(size=(N, 3)) * 5
        if single:
            A, B = np.zeros((N, 3, 3)), np.tile(np.eye(3), (N, 1, 1))
        else:
            A = rng.normal(size=(N, 3, 3))
            B = rng.normal(size=(N, 3, 3)) + 3 * np.eye(3)
        joint_bad += compiled_safety_filter(x, ubar, A, B, d_s, 4.0, scheme="joint")[2]
        seq_bad += compiled_safety_filter(x, ubar, A, B, d_s, 4.0)[2]
    assert joint_bad == 0
    assert seq_bad > 0


@pytest.mark.parametrize("bounded", [False, True])
def test_ubar_that_meets_every_row(bounded):
    """The compiled filter's test of ubar against every row without building them
    (_ubar_meets_every_row, from the nominal velocities) decides as the built rows and their
    tolerance do, on safe swarms whose nominal inputs meet every row or break a few (some only
    just); where it says so the filter returns ubar, no active pair and an empty hint."""
    from saar_mj.saar import kernel_joint as kj
    from saar_mj.saar.barrier import FEAS_TOL

    rng = np.random.default_rng(41 + bounded)
    N, d_s, delta = 10, 0.5, 3.0
    bound = 2.0 if bounded else np.inf
    decided = {True: 0, False: 0}
    for trial in range(120):
        x = safe_states(rng, N, d_s) * rng.uniform(1.0, 1.6)
        A = rng.normal(size=(N, 3, 3)) * 0.2 * (trial % 2)
        B = rng.normal(size=(N, 3, 3)) * 0.3 + np.eye(3)
        ubar = rng.normal(size=(N, 3)) * rng.choice([0.05, 0.5, 1.5])
        Ax = np.einsum("nij,nj->ni", A, x)
        dl, pairs = np.full((N, N), delta), np.triu(np.ones((N, N)), 1)
        hint = np.zeros((N, N + 6))
        ra, rb, ga, gb, hh, viol, gsum, _, _ = kj._joint_rows(x, Ax, B, ubar, d_s, dl, pairs, hint, bound)
        scale = 1.0 + np.abs(hh) + gsum * (1.0 + np.abs(ubar).max())
        if trial % 3 == 0 and np.any(viol > 0):  # the worst row only just broken, or only just met
            r = int(np.argmax(viol / scale))
            g = np.zeros((N, 3))
            g[ra[r]] += ga[r]
            if rb[r] >= 0:
                g[rb[r]] += gb[r]
            ubar = ubar - (viol[r] - (2.0 if trial % 2 else 0.5) * FEAS_TOL * scale[r]) * g / np.sum(g * g)
            ra, rb, ga, gb, hh, viol, gsum, _, _ = kj._joint_rows(x, Ax, B, ubar, d_s, dl, pairs, hint, bound)
            scale = 1.0 + np.abs(hh) + gsum * (1.0 + np.abs(ubar).max())
        built = not np.any((viol > 0) & (viol / scale > FEAS_TOL))
        assert kj._ubar_meets_every_row(x, Ax, B, ubar, d_s, dl, pairs, bound) == built
        decided[built] += 1
        u, active, hint = np.empty_like(ubar), np.ones((N, N)), np.ones((N, N + 6))
        kj.joint_filter(x, Ax, B, ubar, d_s, dl, pairs, u, active, hint, bound)
        if built:
            assert np.array_equal(u, ubar) and not active.any() and not hint.any()
        else:
            assert not np.array_equal(u, ubar)
    assert min(decided.values()) >= 20


def test_input_bound_and_the_stop_input():
    """Single integrators stop (u = 0) within any bound, so the bounded joint QP stays feasible at
    safe states; a follower whose stop input -B_i^-1 A_i x_i exceeds the bound can make it
    infeasible, and that is counted."""
    rng = np.random.default_rng(3)
    N, d_s = 12, 0.5
    for _ in range(20):
        x = safe_states(rng, N, d_s)
        ubar = rng.normal(size=(N, 3)) * 5
        A, B = np.zeros((N, 3, 3)), np.tile(np.eye(3), (N, 1, 1))
        assert compiled_safety_filter(x, ubar, A, B, d_s, 4.0, input_bound=0.1, scheme="joint")[2] == 0
    # two followers at d_s with a strong drift towards each other and a tight bound
    x = np.array([[0.0, 0, 0], [0.5, 0, 0]])
    A = np.stack([np.eye(3), -10 * np.eye(3)])  # follower 2 drifts at 5 m/s onto follower 1
    B = np.tile(np.eye(3), (2, 1, 1))
    ubar = np.zeros((2, 3))
    assert safety_filter(x, ubar, A, B, d_s, 4.0, scheme="joint")[2] == 0  # unbounded: it can cancel the drift
    u, _, infeasible = safety_filter(x, ubar, A, B, d_s, 4.0, scheme="joint", input_bound=1.0)
    assert infeasible == 1 and np.abs(u).max() <= 1.0 + 1e-12


def crossing_swarm_loop(scheme, N=30, T=0.033, steps=150, d_s=0.3, delta=30.0, bound=1.0, R=1.5):
    """Planar single integrators (A_i = 0, B_i = I, as on ground-robot testbeds) on a circle of
    radius R heading for their antipodes at up to 3 m/s, filtered by the public ``safety_filter``
    with the input bound and applied with a zero-order hold of period T (delta T = 0.99 <= 1).
    Returns the minimum pair distance over the run and the infeasible solves."""
    from scipy.spatial.distance import pdist

    th = 2 * np.pi * np.arange(N) / N + 0.637
    x = R * np.stack([np.cos(th), np.sin(th)], axis=1)
    goal = -x
    assert pdist(x).min() >= d_s  # the argument starts from a safe state
    A, B = np.zeros((N, 2, 2)), np.tile(np.eye(2), (N, 1, 1))
    d_min, infeasible = pdist(x).min(), 0
    for _ in range(steps):
        e = goal - x
        ubar = e * np.minimum(2.0, 3.0 / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9))
        u, _, bad = safety_filter(x, ubar, A, B, d_s, delta, scheme=scheme, input_bound=bound)
        infeasible += bad
        x = x + T * u
        d_min = min(d_min, pdist(x).min())
    return d_min, infeasible


def test_sampled_crossing_swarm():
    """N = 30 single integrators crossing their centre at T = 33 ms under an input bound: with the
    joint scheme no pair comes closer than d_s and no QP is infeasible (u = 0 is always within the
    bound); the sequential scheme in the same loop has infeasible QPs and pairs well inside d_s."""
    d_s = 0.3
    d_joint, bad_joint = crossing_swarm_loop("joint")
    d_seq, bad_seq = crossing_swarm_loop("sequential")
    assert bad_joint == 0 and d_joint >= d_s - 1e-9
    assert bad_seq > 10 and d_seq < 0.9 * d_s


def test_more_tight_rows_than_inputs():
    """A 19-follower hexagonal patch with every neighbour exactly at d_s, all heading for the centre:
    42 rows hold with equality at the answer against 38 inputs (dependent rows).  The compiled
    kernel answers it (no QPFailure) and agrees with the numpy definition and OSQP."""
    d_s = 0.5
    x = np.array([[d_s * (a + 0.5 * b), d_s * np.sqrt(3) / 2 * b]
                  for a in range(-2, 3) for b in range(-2, 3) if abs(a + b) <= 2])
    N = len(x)
    A, B = np.zeros((N, 2, 2)), np.tile(np.eye(2), (N, 1, 1))
    ubar = -3.0 * x
    (ue, ae, ne), (uo, ao, no), (uc, ac, nc) = all_solvers(x, ubar, A, B, d_s, 3.0)
    G, h, _ = dense_joint_qp(x, A, B, d_s, 3.0)
    tight = np.sum(np.abs(G @ ue.ravel() - h) <= 1e-9 * (1 + np.abs(h)))
    assert tight > 2 * N and ne == no == nc == 0
    np.testing.assert_allclose(uc, ue, atol=1e-9)
    np.testing.assert_allclose(uo, ue, atol=1e-6)


def test_compiled_joint_answers_the_unbounded_crossing():
    """The sampled crossing loop without an input bound pins many pairs at d_s at once (more
    active rows than inputs); the compiled filter answers every period, agrees with the numpy
    definition, and keeps d_s."""
    from scipy.spatial.distance import pdist

    N, T, d_s, delta = 30, 0.033, 0.3, 30.0
    th = 2 * np.pi * np.arange(N) / N + 0.637
    x = 1.5 * np.stack([np.cos(th), np.sin(th)], axis=1)
    goal = -x
    A, B = np.zeros((N, 2, 2)), np.tile(np.eye(2), (N, 1, 1))
    d_min = pdist(x).min()
    for _ in range(120):
        e = goal - x
        ubar = e * np.minimum(2.0, 3.0 / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9))
        uc, _, bad = compiled_safety_filter(x, ubar, A, B, d_s, delta, scheme="joint")
        ue, _, _ = safety_filter(x, ubar, A, B, d_s, delta, scheme="joint")
        assert bad == 0
        np.testing.assert_allclose(uc, ue, atol=1e-8)
        x = x + T * uc
        d_min = min(d_min, pdist(x).min())
    assert d_min >= d_s - 1e-9


def simultaneous_active_set(G, h, ubar, rows, iterations):
    """The primal active-set rule that drops every negative multiplier and adds every broken row at
    once, from the working rows ``rows`` ((nearly) dependent rows left out of each projection, in
    index order): ("kkt", u) at the KKT point, ("cycle", period) when a working set comes back,
    ("limit", None) after ``iterations``."""
    work, seen = sorted(int(r) for r in rows), []
    for _ in range(iterations):
        if work in seen:
            return "cycle", len(seen) - seen.index(work)
        seen.append(work)
        kept = []
        for r in work:
            Gk = G[kept + [r]]
            if np.linalg.matrix_rank(Gk, tol=1e-9 * np.abs(Gk).max()) == len(kept) + 1:
                kept.append(r)
        Gw = G[kept]
        nu = np.linalg.solve(Gw @ Gw.T, Gw @ ubar - h[kept]) if kept else np.zeros(0)
        u = ubar - Gw.T @ nu
        if np.any(nu < 0):
            work = [r for r, v in zip(kept, nu) if v >= 0]
            continue
        broken = [r for r in np.flatnonzero(G @ u - h > 1e-9 * (1 + np.abs(h))) if r not in kept]
        if not broken:
            return "kkt", u
        work = sorted(kept + [int(r) for r in broken])
    return "limit", None


def test_degenerate_rows_that_cycle_a_simultaneous_rule():
    """Five single integrators, every pair beyond d_s: the ten pair rows are the rigidity matrix of
    K5 in 3D, of rank 9 (one self-stress), a degenerate QP.  The primal iteration that drops every
    negative multiplier and adds every broken row at once cycles on it, from the rows violated at
    ubar, while the enumerated KKT point exists; the compiled filter, whose dual method cannot
    cycle, gives that point (by the dual method itself, not its dense fallback), from no hint and
    from that cycling start alike."""
    from saar_mj.saar import kernel_joint as kj

    rng = np.random.default_rng(926)
    N = int(rng.integers(3, 7))
    x = rng.normal(size=(N, 3)) * 0.45
    ubar = -3.0 * x + rng.normal(size=(N, 3))
    A, B = np.zeros((N, 3, 3)), np.tile(np.eye(3), (N, 1, 1))
    d_s, delta = 0.5, 3.0
    G, h, _ = dense_joint_qp(x, A, B, d_s, delta)
    assert N == 5 and np.linalg.matrix_rank(G) == len(h) - 1
    assert np.min(np.linalg.norm(x[:, None] - x[None], axis=2)[np.triu_indices(N, 1)]) > d_s
    viol = G @ ubar.ravel() - h
    # the simultaneous rule from the violated rows: a cycle, no answer; on four of the followers
    # (six independent rows) the same rule reaches the enumerated KKT point
    assert simultaneous_active_set(G, h, ubar.ravel(), np.flatnonzero(viol > 0), 500)[0] == "cycle"
    G4, h4, _ = dense_joint_qp(x[:4], A[:4], B[:4], d_s, delta)
    assert np.linalg.matrix_rank(G4) == len(h4)
    how, u4 = simultaneous_active_set(G4, h4, ubar[:4].ravel(), np.flatnonzero(G4 @ ubar[:4].ravel() > h4), 500)
    assert how == "kkt" and np.abs(u4 - ubar[:4].ravel()).max() > 0.1
    np.testing.assert_allclose(u4, kkt_enumeration(ubar[:4].ravel(), G4, h4), atol=1e-9)
    ra, rb, ga, gb, hh, viol_k, gsum, _, P = kj._joint_rows(x, np.zeros((N, 3)), B, ubar, d_s, np.full((N, N), delta),
                                                             np.triu(np.ones((N, N)), 1), np.zeros((N, N + 6)), np.inf)
    np.testing.assert_allclose(hh, h, rtol=1e-12)
    np.testing.assert_allclose(viol_k, viol, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gsum, np.abs(ga).sum(1) + np.abs(gb).sum(1), rtol=1e-15)
    oracle = kkt_enumeration(ubar.ravel(), G, h)
    assert oracle is not None
    # the dual method answers it itself (stage 3), not through the dense fallback (stage 4)
    u = ubar.copy()
    assert kj._joint_exact(viol > 0, np.zeros(len(h), dtype=bool), P, ubar, viol, ra, rb, ga, gb, hh, gsum, u,
                           np.zeros(len(h))) == (0, 3)
    np.testing.assert_allclose(u.ravel(), oracle, atol=1e-9)
    uc, _, nc = compiled_safety_filter(x, ubar, A, B, d_s, delta, scheme="joint")
    assert nc == 0
    np.testing.assert_allclose(uc.ravel(), oracle, atol=1e-9)
    # the filter started from the cycling set (as the closed loop's hint): the same answer
    from saar_mj.saar.kernel_joint import joint_filter

    hint = np.zeros((N, N + 6))
    hint[ra[viol > 0], rb[viol > 0]] = 1.0
    u, active = np.empty_like(ubar), np.zeros((N, N))
    assert joint_filter(x, np.zeros((N, 3)), B, ubar, d_s, np.full((N, N), delta), np.triu(np.ones((N, N)), 1), u,
                        active, hint, np.inf) == 0
    np.testing.assert_allclose(u.ravel(), oracle, atol=1e-9)


# ---- the warm start: the dual method from the previous call's active rows -----------------------


def joint_call(x, ubar, A, B, d_s, delta, hint, bound=np.inf):
    """One compiled joint QP over all pairs from ``hint`` (pairs, then each agent's bound rows):
    (u, status, stats of kernel_joint._joint_solve, this call's hint, the rows as a dense G, h and
    the hinted rows)."""
    from saar_mj.saar import kernel_joint as kj

    N, m = ubar.shape
    Ax = np.einsum("nij,nj->ni", A, x)
    ra, rb, ga, gb, hh, viol, gsum, hinted, P = kj._joint_rows(x, Ax, B, ubar, d_s, np.full((N, N), float(delta)),
                                                               np.triu(np.ones((N, N)), 1), hint, bound)
    u, nu, stats = np.empty_like(ubar), np.zeros(len(hh)), np.zeros(6, dtype=np.int64)
    status = kj._joint_solve(ubar, ra, rb, ga, gb, hh, viol, gsum, hinted, P, u, nu, stats)
    new_hint = np.zeros_like(hint)
    kj._joint_report(nu, ra, rb, P, 2 * m if np.isfinite(bound) else 0, np.zeros((N, N)), new_hint)
    G = np.zeros((len(hh), N * m))
    for r in range(len(hh)):
        G[r, ra[r] * m:(ra[r] + 1) * m] = ga[r]
        if rb[r] >= 0:
            G[r, rb[r] * m:(rb[r] + 1) * m] = gb[r]
    return u, status, stats, new_hint, G, hh, hinted


def projection_on(ubar, G, h, rows):
    """ubar projected on the rows ``rows`` held with equality (least squares where they are
    dependent): what a warm start that trusted its hint would answer."""
    Gr = G[rows]
    nu = np.linalg.lstsq(Gr @ Gr.T, Gr @ ubar.ravel() - h[rows], rcond=None)[0]
    return (ubar.ravel() - Gr.T @ nu).reshape(ubar.shape)


@pytest.mark.parametrize("seed", range(24))
def test_warm_start_gives_the_cold_answer(seed):
    """Random followers (general A_i, B_i, m = 2 or 3, with and without the bound): the joint QP
    warm-started from its own active rows, from the active rows of a nearby state and from random
    rows gives the cold answer and the numpy definition's.  Its own rows are answered by the start
    projection alone; random rows are not the answer (the projection on them is off), so the
    dual method's steps are what finds it."""
    rng = np.random.default_rng(700 + seed)
    N, m = 8, (2 if seed % 2 else 3)
    bound = 2.0 if seed % 3 == 0 else np.inf
    x, ubar, A, B = random_swarm(rng, N, m, spread=0.35)
    zero = np.zeros((N, N + 2 * m))
    u0, s0, st0, h0, G, h, _ = joint_call(x, ubar, A, B, 0.5, 3.0, zero, bound)
    ue, _, ne = safety_filter(x, ubar, A, B, 0.5, 3.0, input_bound=None if np.isinf(bound) else bound, scheme="joint")
    assert s0 == ne and st0[1] == 0 and st0[5] == 1  # a cold start (ubar breaks some row)
    np.testing.assert_allclose(u0, ue, rtol=1e-9, atol=1e-9)
    u1, s1, st1, h1, *_ = joint_call(x, ubar, A, B, 0.5, 3.0, h0, bound)
    assert s1 == s0 and st1[5] == 0
    if s0 == 0:
        assert st1[2] == 1 and np.array_equal(h1, h0)  # the projection on its own rows is the answer
    np.testing.assert_allclose(u1, u0, rtol=1e-9, atol=1e-9)
    xn, ubn = x + 0.03 * rng.normal(size=x.shape), ubar + 0.3 * rng.normal(size=ubar.shape)
    hn = joint_call(xn, ubn, A, B, 0.5, 3.0, zero, bound)[3]
    un, sn, stn, *_ = joint_call(x, ubar, A, B, 0.5, 3.0, hn, bound)
    assert sn == s0
    np.testing.assert_allclose(un, u0, rtol=1e-9, atol=1e-9)
    off = 0.0
    for _ in range(6):
        hr = (rng.random(zero.shape) < 0.3).astype(float)
        ur, sr, str_, _, G, h, hinted = joint_call(x, ubar, A, B, 0.5, 3.0, hr, bound)
        assert sr == s0 and str_[5] == 0
        np.testing.assert_allclose(ur, u0, rtol=1e-9, atol=1e-9)
        off = max(off, np.abs(projection_on(ubar, G, h, np.flatnonzero(hinted)) - u0).max())
    if s0 == 0:
        assert off > 1e-3  # the hints were wrong: trusting them would fail this test


def test_warm_start_on_degenerate_rows():
    """Hints that hold dependent rows: the ten rows of five followers in 3D (rank 9), all 56 rows
    of the hexagonal patch of 19 followers at d_s (38 inputs), a coincident pair (a zero row, the
    slack needed) and a pair exactly at d_s: the warm start drops what it cannot factor and gives
    the cold answer and the numpy definition's."""
    rng = np.random.default_rng(926)
    N5 = int(rng.integers(3, 7))
    x5 = rng.normal(size=(N5, 3)) * 0.45
    cases = [(x5, -3.0 * x5 + rng.normal(size=(N5, 3)), 0.5)]
    d_s = 0.5
    hexa = np.array([[d_s * (a + 0.5 * b), d_s * np.sqrt(3) / 2 * b]
                     for a in range(-2, 3) for b in range(-2, 3) if abs(a + b) <= 2])
    cases.append((hexa, -3.0 * hexa, d_s))
    cases.append((np.array([[0.0, 0, 0], [0.0, 0, 0], [1.0, 0, 0]]), np.ones((3, 3)), 0.5))
    cases.append((np.array([[0.0, 0, 0], [0.5, 0, 0]]), np.array([[3.0, 0, 0], [-3.0, 0, 0]]), 0.5))
    for x, ubar, ds in cases:
        N, n = x.shape
        A, B = np.zeros((N, n, n)), np.tile(np.eye(n), (N, 1, 1))
        ue, _, ne = safety_filter(x, ubar, A, B, ds, 3.0, scheme="joint")
        every = np.zeros((N, N + 2 * n))
        every[:, :N] = np.triu(np.ones((N, N)), 1)
        for hint in (np.zeros_like(every), every, joint_call(x, ubar, A, B, ds, 3.0, every)[3]):
            u, status, stats, *_ = joint_call(x, ubar, A, B, ds, 3.0, hint)
            assert status == ne and stats[5] == (not hint.any())
            np.testing.assert_allclose(u, ue, rtol=1e-9, atol=1e-9)


def test_warm_start_in_the_sampled_loop():
    """The unbounded crossing loop with each period's QP started from the previous period's
    active rows (as the closed loop does): every answer is the numpy definition's, and after the
    first contact the previous rows answer most periods by the start projection alone."""
    from scipy.spatial.distance import pdist

    N, T, d_s, delta = 30, 0.033, 0.3, 30.0
    th = 2 * np.pi * np.arange(N) / N + 0.637
    x = 1.5 * np.stack([np.cos(th), np.sin(th)], axis=1)
    goal = -x
    A, B = np.zeros((N, 2, 2)), np.tile(np.eye(2), (N, 1, 1))
    hint = np.zeros((N, N + 4))
    total = np.zeros(6, dtype=np.int64)
    d_min = pdist(x).min()
    for _ in range(120):
        e = goal - x
        ubar = e * np.minimum(2.0, 3.0 / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9))
        u, status, stats, hint, *_ = joint_call(x, ubar, A, B, d_s, delta, hint)
        ue, _, ne = safety_filter(x, ubar, A, B, d_s, delta, scheme="joint")
        assert status == ne == 0
        np.testing.assert_allclose(u, ue, atol=1e-8)
        total += stats
        x = x + T * u
        d_min = min(d_min, pdist(x).min())
    assert d_min >= d_s - 1e-9
    filtered = total[0] - total[1]
    assert filtered > 60 and total[5] <= 3 and total[2] > filtered / 2
