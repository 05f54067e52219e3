"""The paper's standing assumptions on a scene, as tests on its matrices: the leaders' spectrum
(Assumption 2), each follower's controllability (Assumption 3) and regulator equation, and a
directed path from a leader to every follower (Assumption 1)."""

from __future__ import annotations

import numpy as np

# Tolerances of the structural checks (relative to the size of the matrices involved).
REGULATOR_TOL = 1e-9
RANK_TOL = 1e-9
IMAG_AXIS_TOL = 1e-9


def controllable(A: np.ndarray, B: np.ndarray) -> bool:
    """Kalman rank test rank [B, AB, ..., A^(n-1) B] = n (Assumption 3)."""
    n = A.shape[0]
    blocks, AkB = [], B
    for _ in range(n):
        blocks.append(AkB)
        AkB = A @ AkB
    ctrb = np.hstack(blocks)
    sv = np.linalg.svd(ctrb, compute_uv=False)
    return bool(sv[-1] > RANK_TOL * max(1.0, sv[0])) if len(sv) >= n else False


def regulator_residual(A: np.ndarray, B: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares Pi_i of S = A_i + B_i Pi_i (eq: solution for tracking) and its residual."""
    Pi, *_ = np.linalg.lstsq(B, S - A, rcond=None)
    return Pi, float(np.linalg.norm(A + B @ Pi - S))


def reachable_followers(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """Boolean mask: followers with a directed path from at least one leader (Assumption 1)."""
    reached = pinning.sum(axis=1) > 0
    while True:
        new = reached | ((adjacency > 0) & reached[None, :]).any(axis=1)
        if (new == reached).all():
            return reached
        reached = new


def spectrum_meets_assumption2(S: np.ndarray) -> tuple[bool, str]:
    """Assumption 2: Re(lambda) <= 0, and eigenvalues on the imaginary axis are not repeated."""
    lam = np.linalg.eigvals(S)
    scale = max(1.0, float(np.abs(lam).max()))
    if np.any(lam.real > IMAG_AXIS_TOL * scale):
        return False, f"has eigenvalues with positive real part: {np.round(lam, 6).tolist()}"
    axis = lam[np.abs(lam.real) <= IMAG_AXIS_TOL * scale]
    for a in range(len(axis)):
        for b in range(a + 1, len(axis)):
            if abs(axis[a] - axis[b]) <= 1e-7 * scale:
                return False, f"has a repeated eigenvalue on the imaginary axis: {axis[a]:.6g}"
    return True, ""


def _is_symmetric_pd(M: np.ndarray) -> bool:
    if not np.allclose(M, M.T, atol=1e-12 * max(1.0, np.abs(M).max())):
        return False
    return bool(np.linalg.eigvalsh(M).min() > 0)
