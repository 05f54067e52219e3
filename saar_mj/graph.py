"""The communication digraph: Laplacian, Phi_r and the containment weights.

``adjacency[i, j] = a_ij`` (follower i receives from follower j) and ``pinning[i, r] = g_ir``.
"""

from __future__ import annotations

import numpy as np


def laplacian(adjacency: np.ndarray) -> np.ndarray:
    """Follower-subgraph Laplacian L = D - A_f, with in-degrees on the diagonal."""
    return np.diag(adjacency.sum(axis=1)) - adjacency


def phi(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """Phi_r = L / M + G_r for every leader r, stacked [M, N, N] (Section II)."""
    N, M = pinning.shape
    L = laplacian(adjacency)
    return np.stack([L / M + np.diag(pinning[:, r]) for r in range(M)])


def containment_weights(adjacency: np.ndarray, pinning: np.ndarray) -> np.ndarray:
    """W [N, M] with target_i = sum_r W[i, r] x_r (eq: containment error vector).

    (sum_nu Phi_nu)^{-1} sum_r Phi_r (1 x_r) reduces to (L + G)^{-1} g_r because L 1 = 0; each row
    of W is a set of convex weights (non-negative, summing to one) under Assumption 1.
    """
    Phi_sum = phi(adjacency, pinning).sum(axis=0)  # = L + G
    return np.linalg.solve(Phi_sum, pinning)
