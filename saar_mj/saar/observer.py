"""Observer layer: each follower's estimate zeta_i of a convex combination of the leaders.

* containment information xi_i = sum_j a_ij (zeta_j - zeta_i) + sum_r g_ir (x_r - zeta_i)
  (eq: containment information)
* resilient:  dzeta_i = S zeta_i + exp(theta_i) xi_i + gamma^ol_i
  (eq: single agent observer dynamics), dtheta_i = q_i xi_i^T xi_i (eq: adaptive gain theta_i dynamics)
* fixed (the standard controller): dzeta_i = S zeta_i + c0 xi_i + gamma^ol_i, theta_i frozen.
"""

from __future__ import annotations

import numpy as np

from .attacks import safe_exp


def containment_information(zeta: np.ndarray, leaders: np.ndarray, adjacency: np.ndarray,
                            pinning: np.ndarray) -> np.ndarray:
    """xi [N, n] from zeta [N, n] and leader states [M, n]."""
    return (adjacency @ zeta - adjacency.sum(axis=1)[:, None] * zeta
            + pinning @ leaders - pinning.sum(axis=1)[:, None] * zeta)


def observer_rates(zeta: np.ndarray, theta: np.ndarray, xi: np.ndarray, S: np.ndarray, q: np.ndarray,
                   gamma_ol: np.ndarray, resilient: bool, c0: float) -> tuple[np.ndarray, np.ndarray]:
    """(dzeta [N, n], dtheta [N])."""
    if resilient:
        gain = safe_exp(theta)[:, None]
        dtheta = q * np.einsum("ni,ni->n", xi, xi)
    else:
        gain = c0
        dtheta = np.zeros_like(theta)
    return zeta @ S.T + gain * xi + gamma_ol, dtheta
