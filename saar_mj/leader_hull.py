"""The leaders' convex hull for generated scenes: the unit leader configurations, the hull in the
coordinates of its affine hull (depth of a point, barycentric coordinates in a Delaunay simplex) and
the lattice points inside it."""

from __future__ import annotations

import math

import numpy as np


def unit_leaders(M: int) -> np.ndarray:
    """Leader configuration [M, 3]: centroid at the origin, farthest vertex at distance 1."""
    if M == 1:
        X = np.zeros((1, 3))
    elif M == 2:
        X = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    elif M == 3:
        ang = 2 * np.pi * np.arange(3) / 3
        X = np.stack([np.cos(ang), np.sin(ang), np.zeros(3)], axis=1)
    elif M == 4:  # the paper's regular tetrahedron
        X = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])
    else:
        X = fibonacci_sphere(M)
    X = X - X.mean(axis=0)
    scale = np.linalg.norm(X, axis=1).max()
    return X / scale if scale > 0 else X


def fibonacci_sphere(K: int) -> np.ndarray:
    """K nearly evenly spread unit vectors [K, 3]."""
    k = np.arange(K) + 0.5
    z = 1.0 - 2.0 * k / K
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - math.sqrt(5.0)) * np.arange(K)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def random_rotation(rng: np.random.Generator, k: int) -> np.ndarray:
    """A random proper rotation of R^k (QR of a Gaussian matrix with the signs fixed)."""
    if k == 0:
        return np.zeros((0, 0))
    Qm, Rm = np.linalg.qr(rng.standard_normal((k, k)))
    Qm = Qm * np.sign(np.diag(Rm))
    if np.linalg.det(Qm) < 0:
        Qm[:, 0] = -Qm[:, 0]
    return Qm


class LeaderHull:
    """The leaders' convex hull at radius R, in coordinates y = V^T x of its affine (= linear) hull."""

    def __init__(self, unit: np.ndarray):
        self.unit = unit
        _, sv, Vt = np.linalg.svd(unit, full_matrices=True)
        self.k = int(np.sum(sv > 1e-9))
        self.V = Vt[: self.k].T  # [3, k]
        self.Y = unit @ self.V  # [M, k], unit radius
        if self.k >= 2:
            from scipy.spatial import ConvexHull

            eq = ConvexHull(self.Y).equations  # n . y + b <= 0 inside, |n| = 1
            self.normals, self.offsets = eq[:, :-1], eq[:, -1]
        elif self.k == 1:
            self.lo, self.hi = float(self.Y.min()), float(self.Y.max())

    def depth(self, y: np.ndarray, R: float) -> np.ndarray:
        """Distance from points y [P, k] to the boundary of the hull of radius R (negative outside)."""
        if self.k >= 2:
            return np.min(-(y @ self.normals.T + R * self.offsets), axis=1)
        if self.k == 1:
            return np.minimum(y[:, 0] - R * self.lo, R * self.hi - y[:, 0])
        return np.zeros(len(y))

    @property
    def inradius(self) -> float:
        return float(self.depth(np.zeros((1, self.k)), 1.0)[0]) if self.k else 0.0

    def barycentric(self, q: np.ndarray, R: float) -> tuple[np.ndarray, np.ndarray]:
        """(leader indices, barycentric weights) of a simplex of the leaders that contains q [k]."""
        if self.k == 0:
            return np.array([0]), np.array([1.0])
        if self.k == 1:
            lo, hi = int(np.argmin(self.Y[:, 0])), int(np.argmax(self.Y[:, 0]))
            w = (q[0] - R * self.lo) / (R * (self.hi - self.lo))
            return np.array([lo, hi]), np.array([1.0 - w, w])
        tri = self._delaunay()
        s = int(tri.find_simplex((q / R)[None, :])[0])
        if s < 0:
            raise RuntimeError("aim point outside the leaders' hull")
        T = tri.transform[s]
        b = T[: self.k] @ (q / R - T[self.k])
        w = np.append(b, 1.0 - b.sum())
        w = np.clip(w, 0.0, None)
        return tri.simplices[s], w / w.sum()

    def _delaunay(self):
        if not hasattr(self, "_tri"):
            from scipy.spatial import Delaunay

            self._tri = Delaunay(self.Y)
        return self._tri


def lattice_candidates(hull: LeaderHull, R: float, s: float, rot: np.ndarray, offset: np.ndarray,
                        min_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Lattice points (k-space) at least min_depth inside the hull of radius R, and their depths."""
    k = hull.k
    if k == 0:
        return np.zeros((1, 0)), np.zeros(1)
    half = int(math.ceil(R / s)) + 2
    axes = [np.arange(-half, half + 1, dtype=float)] * k
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, k)
    y = ((grid + offset) * s) @ rot.T
    d = hull.depth(y, R)
    keep = d >= min_depth
    return y[keep], d[keep]


def ball_volume(k: int) -> float:
    """Volume omega_k of the unit k-ball."""
    return math.pi ** (k / 2) / math.gamma(k / 2 + 1)


def min_point_distance(P: np.ndarray) -> float:
    """Smallest distance between two of the points P [K, d] (inf for fewer than two)."""
    if len(P) < 2:
        return math.inf
    from scipy.spatial.distance import pdist

    return float(pdist(P).min())
