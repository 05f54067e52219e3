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


class GraphSchedule:
    """The digraph over time: the nominal (a_ij, g_ir) with the scene's lost links removed."""

    def __init__(self, adjacency: np.ndarray, pinning: np.ndarray, losses=()):
        self.adjacency, self.pinning, self.losses = adjacency, pinning, tuple(losses)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        adjacency, pinning = self.adjacency, self.pinning
        down = [loss for loss in self.losses if loss.start <= t < loss.end]
        if down:
            adjacency, pinning = adjacency.copy(), pinning.copy()
            for loss in down:
                (pinning if loss.from_leader else adjacency)[loss.receiver, loss.sender] = 0.0
        return adjacency, pinning

    def switch_times(self, t0: float, t1: float) -> list[float]:
        return sorted({float(s) for loss in self.losses for s in (loss.start, loss.end) if t0 < s < t1})
