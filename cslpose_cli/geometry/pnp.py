"""Pose from 2D-3D correspondences (OpenCV RANSAC PnP).

points_obj (N, 3) mm model frame, uv (N, 2) px, K (3, 3) -> R_m2c (3, 3), t_m2c (3,) mm.
The uncertainty-weighted refinement and depth fusion of the infer stage build on this.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError
from .camera import check_K


@dataclass
class PnPResult:
    """R_m2c (3, 3), t_m2c (3,) mm, inliers (N,) bool."""

    R_m2c: np.ndarray
    t_m2c: np.ndarray
    inliers: np.ndarray


def solve_pnp_ransac(points_obj: np.ndarray, uv: np.ndarray, K: np.ndarray, *, reproj_px: float = 3.0,
                     iterations: int = 200, confidence: float = 0.999, seed: int = 0) -> PnPResult:
    """OpenCV ``solvePnPRansac`` (EPnP hypotheses, named flags only) followed by an iterative
    refinement on the inliers. Raises :class:`GeometryError` with the reason on failure."""
    import cv2

    K = check_K(K)
    P = np.ascontiguousarray(points_obj, dtype=np.float64).reshape(-1, 3)
    q = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(P) != len(q):
        raise GeometryError(f"{len(P)} object points but {len(q)} pixels")
    finite = np.all(np.isfinite(P), 1) & np.all(np.isfinite(q), 1)
    if finite.sum() < 6:
        raise GeometryError(f"only {int(finite.sum())} finite correspondences (need >= 6)")
    idx = np.flatnonzero(finite)
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(P[idx], q[idx], K, None, iterationsCount=iterations,
                                             reprojectionError=reproj_px, confidence=confidence,
                                             flags=cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < 6:
        raise GeometryError("RANSAC PnP found no pose with >= 6 inliers")
    inl = idx[inl.ravel()]
    # Refine on the inliers, then re-select the inliers with the refined pose and refine again:
    # the minimal-sample RANSAC pose is rough, and inliers chosen against it trim the noise
    # asymmetrically (which biases the depth).
    for _ in range(3):
        rvec, tvec = cv2.solvePnPRefineLM(P[inl], q[inl], K, None, rvec, tvec)
        proj, _ = cv2.projectPoints(P[idx], rvec, tvec, K, None)
        new = idx[np.linalg.norm(proj.reshape(-1, 2) - q[idx], axis=1) < reproj_px]
        if len(new) < 6 or np.array_equal(new, inl):
            break
        inl = new
    R, _ = cv2.Rodrigues(rvec)
    inliers = np.zeros(len(P), dtype=bool)
    inliers[inl] = True
    return PnPResult(R_m2c=R, t_m2c=tvec.ravel(), inliers=inliers)
