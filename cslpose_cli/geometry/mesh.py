"""Mesh measurements as BOP defines them (diameter, extents), in mm, model frame."""

from __future__ import annotations

import numpy as np

from ..bop import ModelInfo


def diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (N, 3) mm, exact: computed on the convex hull's vertices."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    v = np.asarray(vertices, dtype=np.float64)
    try:
        v = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or degenerate: fall back to all vertices
        pass
    if len(v) <= 2000:
        return float(pdist(v).max()) if len(v) > 1 else 0.0
    # Many hull vertices (smooth convex shapes): a lower bound from farthest-point hops, then only
    # the points that can reach beyond it (|p - m| + max|q - m| >= bound), in blocks of rows with
    # squared distances from one matrix product; the best pair of each block is measured again.
    v = v - v.mean(axis=0)
    i, best = 0, 0.0
    for _ in range(4):
        j = int(np.argmax(((v - v[i]) ** 2).sum(1)))
        best, i = max(best, float(np.linalg.norm(v[j] - v[i]))), j
    norm = np.linalg.norm(v, axis=1)
    v = v[norm + norm.max() >= best * (1 - 1e-9)]
    sq = (v ** 2).sum(1)
    for s in range(0, len(v), 2000):
        d2 = sq[s:s + 2000, None] + sq[None] - 2.0 * (v[s:s + 2000] @ v.T)
        a, b = np.unravel_index(int(np.argmax(d2)), d2.shape)
        best = max(best, float(np.linalg.norm(v[s + a] - v[b])))
    return best


def basic_model_info(vertices: np.ndarray) -> ModelInfo:
    """models_info entry without symmetries: diameter, min_x/y/z, size_x/y/z (mm)."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return ModelInfo(diameter=diameter(v), min_xyz=lo, size_xyz=hi - lo)
