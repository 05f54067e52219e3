"""The CARE solutions kept on disk: SciPy's bits, solved once per set of matrices and SciPy."""

from __future__ import annotations

from saar_mj import riccati  # first: importing saar_mj sets one BLAS thread before scipy loads OpenBLAS

import numpy as np
import pytest
import scipy.linalg
from saar_mj.scenario import PAPER_SCENE, load_scene


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A fresh folder for the stored solutions, and a count of the CARE solves."""
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    solves = []
    solve = riccati._solve
    monkeypatch.setattr(riccati, "_solve", lambda *m: (solves.append(1), solve(*m))[1])
    return tmp_path / "riccati", solves


def test_stored_solutions_are_scipys_bit_for_bit(store):
    folder, solves = store
    sc = load_scene(PAPER_SCENE)
    for A, B, Q, U in zip(sc.A, sc.B, sc.Q, sc.U):
        expected = scipy.linalg.solve_continuous_are(A, B, Q, U)
        first = riccati.care_solution(A, B, Q, U)
        again = riccati.care_solution(A, B, Q, U)
        assert first.tobytes() == expected.tobytes() and again.tobytes() == expected.tobytes()
    assert len(solves) == sc.N and len(list(folder.glob("*.npy"))) == sc.N  # each solved once


def test_other_matrices_or_another_scipy_solve_again(store, monkeypatch):
    folder, solves = store
    A, B, Q, U = np.array([[0.0, 1.0], [-1.0, 0.0]]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1)
    P = riccati.care_solution(A, B, Q, U)
    P2 = riccati.care_solution(A, B, 2 * Q, U)
    assert len(solves) == 2 and not np.array_equal(P, P2)
    assert P2.tobytes() == scipy.linalg.solve_continuous_are(A, B, 2 * Q, U).tobytes()
    monkeypatch.setattr(riccati, "_solver_stamp", lambda: b"another scipy")
    riccati.care_solution(A, B, Q, U)
    assert len(solves) == 3


def test_a_damaged_store_or_none_at_all_solves(store, monkeypatch):
    folder, solves = store
    A, B, Q, U = np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]])
    riccati.care_solution(A, B, Q, U)
    (path,) = folder.glob("*.npy")
    path.write_bytes(b"not an array")
    assert riccati.care_solution(A, B, Q, U)[0, 0] == pytest.approx(1 + np.sqrt(2), rel=1e-12)
    np.save(path, np.full((1, 1), np.nan))
    riccati.care_solution(A, B, Q, U)
    assert len(solves) == 3
    monkeypatch.delenv("NUMBA_CACHE_DIR")  # nowhere to keep them
    riccati.care_solution(A, B, Q, U)
    riccati.care_solution(A, B, Q, U)
    assert len(solves) == 5


def test_the_store_keeps_the_newest(store, monkeypatch):
    folder, solves = store
    monkeypatch.setattr(riccati, "KEEP", 3)
    for k in range(5):
        riccati.care_solution(np.array([[float(k)]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]))
    assert len(list(folder.glob("*.npy"))) == 3
    riccati.care_solution(np.array([[4.0]]), np.array([[1.0]]), np.array([[1.0]]), np.array([[1.0]]))
    assert len(solves) == 5  # the newest is still there
