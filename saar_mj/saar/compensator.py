"""Adaptive compensational signal against attacks on the control-input layer.

gammahat_i = B_i^T P_i eps_i / (||eps_i^T P_i B_i|| + exp(-c_i t^2)) * exp(rhohat_i)
(eq: compensational signal), drhohat_i = alpha_i ||eps_i^T P_i B_i||
(eq: adaptively tuned parameter), with eps_i = x_i - zeta_i (eq: follower-observer error vector).
"""

from __future__ import annotations

import numpy as np

from .attacks import safe_exp


def compensation(t: float, eps: np.ndarray, rhohat: np.ndarray, BtP: np.ndarray, c: np.ndarray,
                 alpha: np.ndarray, layer_floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(gammahat [N, m], drhohat [N]) from eps [N, n], rhohat [N] and B_i^T P_i [N, m, n].

    ``layer_floor`` > 0 is a labelled deviation from the paper for long runs: the boundary-layer
    width is max(exp(-c_i t^2), layer_floor), so the compensator's gain stops growing.
    """
    w = np.einsum("nij,nj->ni", BtP, eps)
    w_norm = np.sqrt(np.einsum("ni,ni->n", w, w))
    layer = np.maximum(np.exp(-c * t * t), layer_floor)  # boundary-layer width exp(-c_i t^2)
    gammahat = w * (safe_exp(rhohat) / (w_norm + layer))[:, None]
    return gammahat, alpha * w_norm
