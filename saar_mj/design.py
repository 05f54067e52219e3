"""Controller design: Pi_i, P_i, K_i, H_i for every follower (Section IV).

* Pi_i solves S = A_i + B_i Pi_i            (eq: solution for tracking)
* P_i solves the CARE with Q_i, U_i         (eq: Riccati equation)
* K_i = -U_i^{-1} B_i^T P_i                 (eq: K_i equation)
* H_i = Pi_i - K_i                          (eq: H_i equation)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .graph import containment_weights
from .riccati import care_solution
from .scenario import Scenario, regulator_residual


@dataclass(frozen=True)
class Design:
    Pi: np.ndarray  # [N, m, n]
    P: np.ndarray  # [N, n, n]
    K: np.ndarray  # [N, m, n]
    H: np.ndarray  # [N, m, n]
    BtP: np.ndarray  # [N, m, n]  B_i^T P_i, used by the compensator
    W: np.ndarray  # [N, M] containment weights (convex combinations of the leaders)
    care_residual: np.ndarray  # [N] Frobenius norm of the CARE residual
    regulator_residual: np.ndarray  # [N] ||A_i + B_i Pi_i - S||


def care_residual(A, B, Q, U, P) -> float:
    R = A.T @ P + P @ A + Q - P @ B @ np.linalg.solve(U, B.T @ P)
    return float(np.linalg.norm(R))


def design(sc: Scenario) -> Design:
    Pi, P, K, H, care, reg = [], [], [], [], [], []
    for A, B, Q, U in zip(sc.A, sc.B, sc.Q, sc.U):
        Pi_i, r = regulator_residual(A, B, sc.S)
        P_i = care_solution(A, B, Q, U)
        P_i = 0.5 * (P_i + P_i.T)
        K_i = -np.linalg.solve(U, B.T @ P_i)
        Pi.append(Pi_i)
        P.append(P_i)
        K.append(K_i)
        H.append(Pi_i - K_i)
        care.append(care_residual(A, B, Q, U, P_i))
        reg.append(r)
    P = np.array(P)
    return Design(
        Pi=np.array(Pi), P=P, K=np.array(K), H=np.array(H),
        BtP=np.einsum("nji,njk->nik", sc.B, P),
        W=containment_weights(sc.adjacency, sc.pinning),
        care_residual=np.array(care), regulator_residual=np.array(reg),
    )
