"""The edges of the leaders' convex hull, drawn in the video, snapshots and figures."""

from __future__ import annotations

import numpy as np


def hull_edges(points: np.ndarray) -> list[tuple[int, int]]:
    """Edges (a, b), a < b, of the convex hull of points [M, 3].

    Edges between two coplanar facets (the diagonals of a triangulated face) are left out.  A
    degenerate set (M <= 3, or all leaders in a plane or on a line) gives the edges of its 2D hull
    in its principal plane, or all pairs for M <= 2.
    """
    from scipy.spatial import ConvexHull, QhullError

    P = np.asarray(points, float)
    M = len(P)
    if M < 2 or not np.all(np.isfinite(P)):
        return []
    if M == 2:
        return [(0, 1)]
    if M >= 4:
        try:
            hull = ConvexHull(P)
        except QhullError:
            hull = None
        if hull is not None:
            facets: dict[tuple[int, int], list[int]] = {}
            for f, simplex in enumerate(hull.simplices):
                for a, b in ((0, 1), (1, 2), (0, 2)):
                    e = tuple(sorted((int(simplex[a]), int(simplex[b]))))
                    facets.setdefault(e, []).append(f)
            edges = []
            for e, fs in facets.items():
                if len(fs) == 2 and np.dot(hull.equations[fs[0], :3], hull.equations[fs[1], :3]) > 1 - 1e-9:
                    continue  # interior diagonal of a flat face
                edges.append(e)
            return sorted(edges)
    # planar (or collinear) leaders: 2D hull in the principal plane
    c = P - P.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    if s[1] <= 1e-9 * max(1.0, s[0]):  # collinear: the two extreme points
        proj = c @ vt[0]
        a, b = int(np.argmin(proj)), int(np.argmax(proj))
        return [tuple(sorted((a, b)))]
    q = c @ vt[:2].T
    try:
        h2 = ConvexHull(q)
    except QhullError:
        return []
    v = list(h2.vertices)
    return sorted(tuple(sorted((int(v[k]), int(v[(k + 1) % len(v)])))) for k in range(len(v)))
