import numpy as np
import pytest

from saar_mj.design import care_residual, design
from saar_mj.scenario import PAPER_SCENE, load_scene


@pytest.fixture(scope="module")
def paper():
    sc = load_scene(PAPER_SCENE)
    return sc, design(sc)


def test_care_residual_and_hurwitz(paper):
    sc, dz = paper
    for i in range(sc.N):
        assert dz.care_residual[i] < 1e-9
        assert care_residual(sc.A[i], sc.B[i], sc.Q[i], sc.U[i], dz.P[i]) < 1e-9
        assert np.all(np.linalg.eigvalsh(dz.P[i]) > 0)
        closed = sc.A[i] + sc.B[i] @ dz.K[i]
        assert np.linalg.eigvals(closed).real.max() < 0


def test_regulator_equation(paper):
    sc, dz = paper
    for i in range(sc.N):
        np.testing.assert_allclose(sc.A[i] + sc.B[i] @ dz.Pi[i], sc.S, atol=1e-12, rtol=0)
        np.testing.assert_allclose(dz.H[i], dz.Pi[i] - dz.K[i])


def test_scalar_lqr_closed_form():
    # a x + b u, cost q x^2 + r u^2: P = r (a + sqrt(a^2 + b^2 q / r)) / b^2
    import scipy.linalg

    a, b, q, r = -2.0, 0.5, 3.0, 2.0
    P = scipy.linalg.solve_continuous_are(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
    assert P[0, 0] == pytest.approx(r * (a + np.sqrt(a * a + b * b * q / r)) / b ** 2, rel=1e-12)


def test_containment_weights_are_convex(paper):
    sc, dz = paper
    assert np.all(dz.W >= 0)
    np.testing.assert_allclose(dz.W.sum(axis=1), 1.0, atol=1e-12)
