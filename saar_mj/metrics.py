"""Run metrics: containment error, pairwise distances and the tail bound.

* e_c = x - (sum_nu Phi_nu (x) I_n)^{-1} sum_r (Phi_r (x) I_n) xbar_r (eq: containment error vector),
  i.e. each follower's offset from its convex combination W_i of the leaders.
* The *tail* is the last quarter of the run; ``ec_norm_tail_max`` is the maximum over it of the
  Euclidean norm of the stacked N*n vector e_c.
"""

from __future__ import annotations

import numpy as np

from .saar.jit import AVAILABLE, njit_with

TAIL_FRACTION = 0.25


def containment_error(x: np.ndarray, leaders: np.ndarray, W: np.ndarray) -> np.ndarray:
    """e_c [T, N, n] from follower states x [T, N, n], leaders [T, M, n] and weights W [N, M]."""
    return x - np.einsum("im,tmn->tin", W, leaders)


def ec_norm(e_c: np.ndarray) -> np.ndarray:
    """Norm of the stacked N*n containment error at each sample, [T]."""
    return np.linalg.norm(e_c.reshape(e_c.shape[0], -1), axis=1)


def pair_indices(N: int) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (i, j), i < j, in the paper's order (1,2), (1,3), ..., (N-1,N)."""
    return np.triu_indices(N, 1)


def pair_distances(x: np.ndarray) -> np.ndarray:
    """||x_i - x_j|| for every pair i < j, [T, N(N-1)/2]."""
    i, j = pair_indices(x.shape[1])
    return np.linalg.norm(x[:, i] - x[:, j], axis=-1)


def min_pair_distance(x: np.ndarray) -> float | None:
    """min over samples and pairs i < j of ||x_i - x_j|| for x [T, N, n], without forming every
    pair's series (None for fewer than two followers)."""
    if x.shape[1] < 2:
        return None
    return float(np.sqrt(_min_distance2(np.ascontiguousarray(x, dtype=float))))


def _min_distance2_numpy(x: np.ndarray) -> float:
    best = np.inf
    for i in range(x.shape[1] - 1):
        d = x[:, i + 1:] - x[:, i:i + 1]
        best = min(best, float(np.einsum("tjn,tjn->tj", d, d).min()))
    return best


if AVAILABLE:  # a compiled loop: the numpy form streams [T, N - i, n] temporaries through memory

    @njit_with(cache=True)
    def _min_distance2(x):
        T, N, n = x.shape
        best = np.inf
        for t in range(T):
            for i in range(N - 1):
                for j in range(i + 1, N):
                    acc = 0.0
                    for a in range(n):
                        d = x[t, i, a] - x[t, j, a]
                        acc += d * d
                    best = min(best, acc)
        return best
else:  # pragma: no cover - numba is a dependency
    _min_distance2 = _min_distance2_numpy


def tail_mask(t: np.ndarray, t_end: float | None = None) -> np.ndarray:
    """Samples in the last quarter of [0, t_end] (t_end defaults to the last sample)."""
    t_end = float(t[-1]) if t_end is None else t_end
    return t >= (1.0 - TAIL_FRACTION) * t_end - 1e-12


def tail_max(values: np.ndarray, t: np.ndarray) -> float:
    return float(values[tail_mask(t)].max())
