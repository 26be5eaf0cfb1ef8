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
    if len(v) > 8000:  # bound the memory of the pairwise distances: blocks of rows
        return float(max(np.sqrt(((v[i:i + 2000, None] - v[None]) ** 2).sum(-1)).max()
                         for i in range(0, len(v), 2000)))
    return float(pdist(v).max()) if len(v) > 1 else 0.0


def basic_model_info(vertices: np.ndarray) -> ModelInfo:
    """models_info entry without symmetries: diameter, min_x/y/z, size_x/y/z (mm)."""
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return ModelInfo(diameter=diameter(v), min_xyz=lo, size_xyz=hi - lo)
