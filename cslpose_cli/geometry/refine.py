"""Pose refinement against the depth image and agreement of a pose with the observation.

Model-based steps that follow PnP in ``infer`` (numpy, scipy's KD-tree, trimesh's surface sampler;
no files, no printing):

- :func:`place_by_depth`: move a pose along its viewing ray so that the network's points meet the
  observed depth (a monocular pose is often off in depth by 5-30 %);
- :func:`icp`: robust point-to-plane ICP of the model's surface against the depth pixels of the
  instance, coarse to fine;
- :func:`render_points` / :func:`agreement`: the model's depth rendered as a z-buffer of surface
  points on the network's output grid, and how well it agrees with the segmentation and the depth.

Frames and units: model frame (``p_obj``) and OpenCV camera frame (``x_cam``), mm; pixels of the
original image; a pose maps model to camera, x = R_m2c p + t_m2c.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError
from .pnp import point_jacobian, so3_exp


@dataclass
class SurfaceCloud:
    """Points spread evenly over a model's surface: points (N, 3) mm and outward unit normals (N, 3),
    model frame; diameter mm; ``tree``: scipy cKDTree over the points."""

    points: np.ndarray
    normals: np.ndarray
    diameter: float
    tree: object


def surface_cloud(mesh, diameter: float, n: int = 12000, seed: int = 0) -> SurfaceCloud:
    """:class:`SurfaceCloud` of ``n`` points spread over a trimesh mesh (mm) by area (trimesh's
    sampler, deterministic for a seed), with the normals of their faces."""
    import trimesh
    from scipy.spatial import cKDTree

    if len(mesh.faces) == 0 or mesh.area <= 0:
        raise GeometryError("the model has no surface to sample (no faces of non-zero area)")
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    pts = np.asarray(pts, dtype=np.float64)
    return SurfaceCloud(points=pts, normals=np.asarray(mesh.face_normals[face], dtype=np.float64),
                        diameter=float(diameter), tree=cKDTree(pts))


def place_by_depth(points_obj: np.ndarray, depth: np.ndarray, R: np.ndarray, t: np.ndarray,
                   min_points: int = 6) -> tuple[np.ndarray, float]:
    """Slide a pose along the ray through its origin so that its points meet the observed depth.

    points_obj (N, 3) mm model points (e.g. the network's, at their pixels); depth (N,) mm observed
    z-depth at the same pixels (0 = none); R (3, 3), t (3,) the pose. Returns (t' (3,) = s t, moved
    mm) with s = median(depth / z) over the pixels with depth, the robust scale that makes the
    predicted z-depths meet the observed ones (the projection of the origin stays). Raises
    GeometryError when fewer than ``min_points`` pixels have depth.
    """
    z = (np.asarray(points_obj, dtype=np.float64) @ R[2] + t[2])
    d = np.asarray(depth, dtype=np.float64)
    has = (d > 0) & (z > 0)
    if has.sum() < min_points:
        raise GeometryError(f"only {int(has.sum())} pixels with depth (need >= {min_points})")
    s = float(np.median(d[has] / z[has]))
    t_new = s * np.asarray(t, dtype=np.float64)
    return t_new, float(np.linalg.norm(t_new - t))


def kabsch(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rigid (R, t) minimising sum |R p + t - x|^2: P, X (..., N, 3) -> R (..., 3, 3), t (..., 3)."""
    cp, cx = P.mean(-2), X.mean(-2)
    C = np.swapaxes(X - cx[..., None, :], -1, -2) @ (P - cp[..., None, :])
    U, _, Vt = np.linalg.svd(C)
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.sign(np.linalg.det(U @ Vt))
    R = (U * D[..., None, :]) @ Vt
    return R, cx - np.einsum("...ij,...j->...i", R, cp)


def rigid_hypotheses(points_obj: np.ndarray, x_cam: np.ndarray, k: int, thr: float, *, samples: int = 128,
                     score_points: int = 400, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Poses from 3D-3D correspondences: the network's points and the depth at the same pixels.

    points_obj (N, 3) mm model frame, x_cam (N, 3) mm camera frame (pixels with depth only);
    RANSAC over ``samples`` 3-point samples (Kabsch), inliers within ``thr`` mm (counted on up to
    ``score_points`` of the points), the ``k`` best, each refitted on all its inliers. Returns
    [(R (3, 3), t (3,), inliers (N,) bool)], best first (fewer than 6 inliers: dropped).
    """
    P = np.asarray(points_obj, dtype=np.float64)
    X = np.asarray(x_cam, dtype=np.float64)
    if len(P) < 6 or k < 1:
        return []
    rng = np.random.default_rng(seed)
    idx = np.argsort(rng.random((samples, len(P))), axis=1)[:, :3]  # 3 distinct points per sample
    R, t = kabsch(P[idx], X[idx])
    sub = rng.choice(len(P), size=min(score_points, len(P)), replace=False)
    err = np.linalg.norm(P[sub] @ R.transpose(0, 2, 1) + t[:, None] - X[sub], axis=-1)  # (H, n)
    inl = err < thr
    out = []
    for h in np.argsort(-inl.sum(1), kind="stable")[:k]:
        m = np.linalg.norm(P @ R[h].T + t[h] - X, axis=1) < thr
        if m.sum() < 6:
            break
        Rh, th = kabsch(P[m], X[m])
        m = np.linalg.norm(P @ Rh.T + th - X, axis=1) < thr
        if m.sum() >= 6:
            out.append((Rh, th, m))
    return out


@dataclass
class DepthFit:
    """How a pose explains the observed points: inlier fraction (observed points within ``tol`` mm of
    a camera-facing model point), rms_mm (RMS point-to-plane distance of the inliers; inf without
    inliers), n (observed points)."""

    inlier_fraction: float
    rms_mm: float
    n: int


@dataclass
class IcpResult:
    """R (3, 3), t (3,) mm the refined pose; fit before and after (:class:`DepthFit`); iterations."""

    R: np.ndarray
    t: np.ndarray
    fit_before: DepthFit
    fit: DepthFit
    iterations: int


def _match(cloud: SurfaceCloud, R: np.ndarray, t: np.ndarray, x_cam: np.ndarray, max_dist: float,
           neighbours: int = 4):
    """Nearest camera-facing model point of each observed point within max_dist mm (among its
    ``neighbours`` nearest model points).

    Returns (ok (M,) bool, idx (M,) int, r (M,) point-to-plane residual n . (p_m - p_o) mm, p_o (M, 3)
    the observed points in the model frame)."""
    p_o = (x_cam - t) @ R  # R^T (x - t) for each row
    dist, idx = cloud.tree.query(p_o, k=neighbours, distance_upper_bound=max_dist)
    idx = np.where(np.isfinite(dist), idx, 0)
    # The nearest of the k whose surface faces the camera (thin walls have a back face close by).
    ray_o = x_cam @ R  # the viewing ray in the model frame, R^T x
    facing = np.isfinite(dist) & (np.einsum("mkj,mj->mk", cloud.normals[idx], ray_o) < 0)
    first = np.argmax(facing, axis=1)
    rows = np.arange(len(p_o))
    ok, idx = facing[rows, first], idx[rows, first]
    r = np.einsum("ij,ij->i", cloud.normals[idx], cloud.points[idx] - p_o)
    return ok, idx, r, p_o


def depth_fit(cloud: SurfaceCloud, R: np.ndarray, t: np.ndarray, x_cam: np.ndarray, tol: float) -> DepthFit:
    """:class:`DepthFit` of a pose against observed camera-frame points x_cam (M, 3) mm."""
    ok, _, r, _ = _match(cloud, R, t, x_cam, tol)
    ok &= np.abs(r) < tol
    n = len(x_cam)
    rms = float(np.sqrt(np.mean(r[ok] ** 2))) if ok.any() else float("inf")
    return DepthFit(float(ok.sum()) / max(n, 1), rms, n)


def icp(cloud: SurfaceCloud, R0: np.ndarray, t0: np.ndarray, x_cam: np.ndarray, *,
        stages: tuple[float, ...] = (0.1, 0.05, 0.025), iterations: int = 4, tol: float | None = None,
        point_weight: float = 0.1, min_points: int = 20, max_points: int = 300) -> IcpResult:
    """Robust point-to-plane ICP of a model against observed points, coarse to fine.

    cloud: the model's :class:`SurfaceCloud`; R0 (3, 3), t0 (3,) mm the start pose; x_cam (M, 3) mm
    the observed points of the instance (depth pixels back-projected) in the camera frame.
    Each stage matches every observed point to its nearest camera-facing model point within
    ``stage x diameter`` (farther ones, e.g. occluders and background, are outliers), and takes
    Gauss-Newton steps on SE(3), about the centroid of the matched points, of the Tukey-weighted
    point-to-plane residuals (plus ``point_weight`` times the point-to-point residuals, which hold
    the tangential directions of flat and round parts). ``tol`` (mm, default 0.02 x diameter) is
    the inlier distance of the fits. At most ``max_points`` observed points are used (a fixed
    random subset). Raises GeometryError when fewer than ``min_points`` observed points match the
    start pose.
    """
    x = np.asarray(x_cam, dtype=np.float64).reshape(-1, 3)
    if len(x) > max_points:  # an even subset: the fit needs a few hundred points, not thousands
        x = x[np.random.default_rng(0).choice(len(x), max_points, replace=False)]
    R, t = np.asarray(R0, dtype=np.float64), np.asarray(t0, dtype=np.float64).reshape(3)
    tol = 0.02 * cloud.diameter if tol is None else tol
    before = depth_fit(cloud, R, t, x, tol)
    its = 0
    for stage in stages:
        thr = stage * cloud.diameter
        for _ in range(iterations):
            ok, idx, r, p_o = _match(cloud, R, t, x, thr)
            if ok.sum() < min_points:
                if its == 0 and stage == stages[0]:
                    raise GeometryError(f"only {int(ok.sum())} of {len(x)} depth points lie near the model "
                                        f"(need >= {min_points})")
                break
            xo, ro, po, pm = x[ok], r[ok], p_o[ok], cloud.points[idx[ok]]
            n_cam = cloud.normals[idx[ok]] @ R.T
            wt = np.clip(1.0 - (ro / thr) ** 2, 0.0, None) ** 2  # Tukey's biweight
            # r(xi) = r + [(x - c) x n, n] . xi for the perturbation x <- Exp(omega) (x - c) + c + v
            # about the centroid c of the observed points: rotation and translation then barely
            # couple, and the damping below does not hold the translation back.
            c = xo.mean(axis=0)
            xc = xo - c
            J = np.concatenate([np.cross(xc, n_cam), n_cam], axis=1)  # (M, 6)
            H = (J * wt[:, None]).T @ J
            g = J.T @ (wt * ro)
            if point_weight > 0:
                # e = R (p_m - p_o) in the camera frame; de/dxi = [-[x - c]x, I]
                e = (pm - po) @ R.T
                w2 = point_weight ** 2 * wt
                Jf = point_jacobian(xc).reshape(-1, 6)
                H += (Jf * np.repeat(w2, 3)[:, None]).T @ Jf
                g += Jf.T @ (np.repeat(w2, 3) * e.reshape(-1))
            H += 1e-6 * np.trace(H) / 6 * np.eye(6)
            try:
                step = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                break
            dR = so3_exp(step[:3])
            R, t = dR @ R, dR @ (t - c) + c + step[3:]
            its += 1
            if np.linalg.norm(step[:3]) < 1e-5 and np.linalg.norm(step[3:]) < 1e-3:
                break
    return IcpResult(R=R, t=t, fit_before=before, fit=depth_fit(cloud, R, t, x, tol), iterations=its)


# ------------------------------------------------------------------------------------------------
# Agreement of a pose with the observation


def render_points(cloud: SurfaceCloud, R: np.ndarray, t: np.ndarray, K: np.ndarray, grid: tuple[float, float, float],
                  shape: tuple[int, int], close: int = 1) -> np.ndarray:
    """Depth of the model at a pose on a regular grid of the original image, from its surface points.

    grid (a, u0, v0): grid pixel (i, j) lies at image pixel (u0 + a j, v0 + a i)
    (``crops.crop_grid``); shape (h, w) of the grid; returns (h, w) float64 z-depth mm (0 = no
    model). Each point lands on its nearest grid pixel, the nearest point wins; ``close`` grid
    pixels of grey closing fill the gaps between points.
    """
    import cv2

    a, u0, v0 = grid
    X = cloud.points @ R.T + t
    front = X[:, 2] > 1e-6
    X = X[front]
    u = (K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) / X[:, 2] + K[0, 2]
    v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    j = np.rint((u - u0) / a).astype(np.int64)
    i = np.rint((v - v0) / a).astype(np.int64)
    h, w = shape
    inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    cell, z = i[inside] * w + j[inside], X[inside, 2]
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, cell, z)
    depth = depth.reshape(h, w)
    if close > 0:
        # Fill holes: a grey closing on the inverse depth (nearest surface wins), then keep the
        # filled pixels only where the silhouette's closing says the model is.
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * close + 1, 2 * close + 1))
        inv = np.where(np.isfinite(depth), 1.0 / depth, 0.0).astype(np.float32)
        inv = np.where(inv > 0, inv, cv2.dilate(inv, k))
        sil = cv2.morphologyEx(np.isfinite(depth).astype(np.uint8), cv2.MORPH_CLOSE, k) > 0
        depth = np.where(sil & (inv > 0), 1.0 / np.maximum(inv, 1e-12), 0.0)
    else:
        depth = np.where(np.isfinite(depth), depth, 0.0)
    return depth


def agreement(rendered: np.ndarray, seg: np.ndarray, depth: np.ndarray | None = None, tol: float = 10.0) -> float:
    """How well a rendered pose agrees with the observation on one grid, in [0, 1].

    rendered (n, n) mm model depth (0 = none, :func:`render_points`); seg (n, n) bool the network's
    segmentation of the visible instance; depth (n, n) mm observed z-depth (0 = none) or None.
    Without depth: the IoU of the rendered silhouette with the segmentation. With depth, model
    pixels behind the observed surface by more than ``tol`` mm are occluded and leave the
    silhouette, and a pixel of the intersection counts only where the observed depth lies within
    ``tol`` mm of the model (or is missing): a depth-checked IoU of the visible silhouette.
    """
    sil = rendered > 0
    if depth is not None:
        # Pixels where the observed surface lies in front of the model are occluded: they count
        # neither for nor against the pose.
        sil &= ~((depth > 0) & (rendered - depth > tol))
    union = int((sil | seg).sum())
    if union == 0:
        return 0.0
    inter = sil & seg
    if depth is not None:
        inter &= (depth <= 0) | (np.abs(depth - rendered) < tol)
    return float(inter.sum()) / union
