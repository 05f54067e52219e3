"""The certificate's exact QP started from the slew box: the box's projection in closed form as the dual
active-set method's first point gives the cold start's answer and its verdict on an empty set."""

from __future__ import annotations

import numpy as np

from saar_mj.sim.projection import _active_set, _box_start, _project_boxed, _project_first, _qp_work


def _boxed_polytopes(rng, count):
    """Random QPs laid out as the certificate's: K - 6 rows of random unit normals (barrier rows, facets), then a
    box ``|e_k . (a - c)| <= sigma_k`` about a random orthonormal frame as rows ``+e_k, -e_k``; a0 inside the box
    or outside it, the rows' set sometimes empty, the box tiny or wide.  Yields (a0, G, b, K, first, box)."""
    for _ in range(count):
        n = int(rng.integers(0, 35))
        Gr = rng.normal(size=(n, 3))
        Gr /= np.linalg.norm(Gr, axis=1, keepdims=True)
        centre = rng.normal(size=3)
        E = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        sigma = rng.choice([0.13, 1.0, 3.0]) * rng.uniform(0.2, 1.0, size=3)
        c = centre + rng.uniform(0.0, 1.0) * rng.normal(size=3)
        G = np.vstack([Gr, np.repeat(E.T, 2, axis=0) * np.tile([1.0, -1.0], 3)[:, None]])
        b = np.concatenate([Gr @ centre + rng.uniform(-0.1, 1.5, size=n),
                            np.repeat(E.T @ c, 2) * np.tile([1.0, -1.0], 3) + np.repeat(sigma, 2)])
        a0 = c + rng.choice([0.05, 1.0, 4.0]) * rng.normal(size=3)
        yield a0, G, b, n + 6, int(rng.integers(0, n + 1)), n


def _disagreements(solve, cases):
    """Cases in which ``solve(a0, G, b, K, first, box, x, work)`` gives another verdict than the cold start
    (:func:`_project_first`, the same rows first) or an answer more than 1e-12 away; and the counts of the
    cases answered, of those with an empty set, and of those in which the box's projection was the answer."""
    wrong = answered = empty = at_box = 0
    for a0, G, b, K, first, box in cases:
        want, out, xb = np.empty(3), np.empty(3), np.empty(3)
        ok = _project_first(a0, G, b, K, first, want, _qp_work())
        got = solve(a0, G, b, K, first, box, out, _qp_work())
        wrong += got != ok or (ok and np.abs(out - want).max() > 1e-12)
        answered += ok
        empty += not ok
        _box_start(a0, G, b, box, xb, _qp_work())
        at_box += ok and np.abs(xb - want).max() <= 1e-12
    return wrong, answered, empty, at_box


def test_the_box_start_gives_the_cold_starts_answer_and_verdict():
    """On 3000 random QPs with a box, _project_boxed answers as the cold start does (to 1e-12) and finds the
    same sets empty; answered cases, empty ones and ones answered at the box's projection all met."""
    cases = list(_boxed_polytopes(np.random.default_rng(21), 3000))
    wrong, answered, empty, at_box = _disagreements(_project_boxed, cases)
    print(f"{answered} answered ({at_box} at the box's projection), {empty} empty")
    assert wrong == 0
    assert answered > 1000 and empty > 300 and 100 < at_box < answered


def test_a_wrong_box_start_is_found_out():
    """The comparison can fail: the box start with its multipliers' signs turned, or taking the box's projection as
    the answer without checking the other rows, disagrees with the cold start on many of the same QPs."""
    cases = list(_boxed_polytopes(np.random.default_rng(21), 3000))

    def turned(a0, G, b, K, first, box, x, work):
        m = _box_start(a0, G, b, box, x, work)
        work[0][0][:m] *= -1.0
        return _active_set(G, b, K, first, x, work, m)

    def unchecked(a0, G, b, K, first, box, x, work):
        _box_start(a0, G, b, box, x, work)
        return True

    for solve in (turned, unchecked):
        assert _disagreements(solve, cases)[0] > 300
