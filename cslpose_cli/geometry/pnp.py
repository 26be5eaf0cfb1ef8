"""Pose from 2D-3D correspondences: OpenCV RANSAC PnP (or its best distinct hypotheses), then the
uncertainty-weighted refinement.

points_obj (N, 3) mm model frame, uv (N, 2) px, K (3, 3) -> R_m2c (3, 3), t_m2c (3,) mm.
The refinement (Levenberg-Marquardt on SE(3), d^T Omega d per pixel, optional depth residuals)
gives the 6 x 6 pose covariance as the inverse of its final Hessian.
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
    # Refine on the inliers, then re-select the inliers with the refined pose and refine again:
    # the minimal-sample RANSAC pose is rough, and inliers chosen against it trim the noise
    # asymmetrically (which biases the depth).
    rvec, tvec, inl = _refine_inliers(P[idx], q[idx], K, rvec, tvec, inl.ravel(), reproj_px)
    inl = idx[inl]
    R, _ = cv2.Rodrigues(rvec)
    inliers = np.zeros(len(P), dtype=bool)
    inliers[inl] = True
    return PnPResult(R_m2c=R, t_m2c=tvec.ravel(), inliers=inliers)


def _refine_inliers(P: np.ndarray, q: np.ndarray, K: np.ndarray, rvec, tvec, inl: np.ndarray, reproj_px: float,
                    rounds: int = 3):
    """LM on the inliers, inliers re-selected with the refined pose, up to ``rounds`` times -> (rvec, tvec, inl)."""
    import cv2

    for _ in range(rounds):
        rvec, tvec = cv2.solvePnPRefineLM(P[inl], q[inl], K, None, rvec, tvec)
        proj, _ = cv2.projectPoints(P, rvec, tvec, K, None)
        new = np.flatnonzero(np.linalg.norm(proj.reshape(-1, 2) - q, axis=1) < reproj_px)
        if len(new) < 6 or np.array_equal(new, inl):
            break
        inl = new
    return rvec, tvec, inl


def pnp_hypotheses(points_obj: np.ndarray, uv: np.ndarray, K: np.ndarray, k: int, *, reproj_px: float = 3.0,
                   samples: int = 64, score_points: int = 400, min_angle_deg: float = 10.0,
                   min_shift: float = 0.05, seed: int = 0) -> list[PnPResult]:
    """The best ``k`` distinct poses supported by the correspondences, best first.

    The first is :func:`solve_pnp_ransac`'s; the others come from ``samples`` minimal 4-point
    samples (OpenCV's AP3P), ranked by their inliers on up to ``score_points`` correspondences, kept
    when they differ from every pose kept before by at least ``min_angle_deg`` of rotation or
    ``min_shift`` x |t| of translation, and refined like the first (LM on the inliers, inliers
    re-selected once; at most 2 (k - 1) are refined). points_obj (N, 3) mm, uv (N, 2) px, K (3, 3).
    Fewer than ``k`` may come back.
    """
    import cv2

    best = solve_pnp_ransac(points_obj, uv, K, reproj_px=reproj_px, seed=seed)
    out = [best]
    if k <= 1:
        return out
    K = check_K(K)
    P = np.ascontiguousarray(points_obj, dtype=np.float64).reshape(-1, 3)
    q = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    rng = np.random.default_rng(seed)
    sub = rng.choice(len(P), size=min(score_points, len(P)), replace=False)
    Rs, ts = [], []
    for idx in np.argsort(rng.random((samples, len(P))), axis=1)[:, :4]:  # 4 distinct points per sample
        ok, rvec, tvec = cv2.solvePnP(P[idx], q[idx], K, None, flags=cv2.SOLVEPNP_AP3P)
        if ok:
            Rs.append(cv2.Rodrigues(rvec)[0])
            ts.append(tvec.ravel())
    if not Rs:
        return out
    Rs, ts = np.array(Rs), np.array(ts)
    X = P[sub] @ Rs.transpose(0, 2, 1) + ts[:, None]  # (H, n, 3)
    z = X[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = X @ K.T
        err = np.linalg.norm(proj[..., :2] / proj[..., 2:] - q[sub], axis=-1)
    support = ((z > 0) & (err < reproj_px)).sum(1)
    kept_R, kept_t = [best.R_m2c], [best.t_m2c]

    def distinct(R, t):
        for R2, t2 in zip(kept_R, kept_t):
            ang = np.degrees(np.arccos(np.clip((np.trace(R.T @ R2) - 1) / 2, -1, 1)))
            if ang < min_angle_deg and np.linalg.norm(t - t2) < min_shift * np.linalg.norm(t2):
                return False
        return True

    tried = 0
    for h in np.argsort(-support, kind="stable"):
        if len(out) >= k or support[h] < 6 or tried >= 2 * (k - 1):
            break
        if not distinct(Rs[h], ts[h]):
            continue
        tried += 1
        X = P @ Rs[h].T + ts[h]
        if np.any(X[:, 2] <= 0):
            continue
        proj = X @ K.T
        inl = np.flatnonzero(np.linalg.norm(proj[:, :2] / proj[:, 2:] - q, axis=1) < reproj_px)
        if len(inl) < 6:
            continue
        rvec, tvec, inl = _refine_inliers(P, q, K, cv2.Rodrigues(Rs[h])[0], ts[h].reshape(3, 1), inl, reproj_px,
                                          rounds=1)
        R = cv2.Rodrigues(rvec)[0]
        if not distinct(R, tvec.ravel()):
            continue
        mask = np.zeros(len(P), dtype=bool)
        mask[inl] = True
        out.append(PnPResult(R_m2c=R, t_m2c=tvec.ravel(), inliers=mask))
        kept_R.append(R)
        kept_t.append(tvec.ravel())
    return out


@dataclass
class RefinedPose:
    """Result of :func:`refine_pose`.

    R_m2c (3, 3), t_m2c (3,) mm; cov (6, 6): covariance of the left perturbation
    xi = (omega [rad], v [mm]) with T = (Exp(omega) R, Exp(omega) t + v), i.e. in the camera frame,
    the inverse of the final Gauss-Newton Hessian; cost: final sum of weighted squared residuals;
    iterations: Levenberg-Marquardt steps taken.
    """

    R_m2c: np.ndarray
    t_m2c: np.ndarray
    cov: np.ndarray
    cost: float
    iterations: int


def so3_exp(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    Wx = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + Wx
    return np.eye(3) + np.sin(theta) / theta * Wx + (1 - np.cos(theta)) / theta**2 * (Wx @ Wx)


def point_jacobian(X: np.ndarray) -> np.ndarray:
    """dX/dxi = [-[X]x, I] (N, 3, 6) of camera-frame points X (N, 3) under the left perturbation
    X <- Exp(omega) X + v, xi = (omega, v)."""
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    J = np.zeros((len(X), 3, 6))
    J[:, 0, 1], J[:, 0, 2] = z, -y
    J[:, 1, 0], J[:, 1, 2] = -z, x
    J[:, 2, 0], J[:, 2, 1] = y, -x
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    return J


def _residuals(P, uv, K, R, t, info, depth, depth_info, want_jac: bool):
    """Weighted residual blocks and their Jacobians w.r.t. xi = (omega, v).

    Reprojection: d_i = pi(R P_i + t) - uv_i (2,), weight Omega_i (2, 2).
    Depth: r_i = z_i - depth_i (1,), weight depth_info_i, only where depth_i > 0.
    Returns (cost, H (6, 6), g (6,)) where H = sum J^T W J and g = sum J^T W r.
    """
    X = P @ R.T + t
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    u = fx * x / z + s * y / z + cx
    v = fy * y / z + cy
    d = np.stack([u - uv[:, 0], v - uv[:, 1]], axis=-1)  # (N, 2)
    Od = np.matmul(info, d[:, :, None])[:, :, 0]
    cost = float(np.sum(d * Od))
    if depth is not None:
        has = depth > 0
        rz = np.where(has, z - depth, 0.0)
        wz = np.where(has, depth_info, 0.0)
        cost += float(np.sum(wz * rz * rz))
    if not want_jac:
        return cost, None, None
    J_X = point_jacobian(X)
    iz = 1.0 / z
    J_pi = np.zeros((len(P), 2, 3))
    J_pi[:, 0, 0] = fx * iz
    J_pi[:, 0, 1] = s * iz
    J_pi[:, 0, 2] = -(fx * x + s * y) * iz * iz
    J_pi[:, 1, 1] = fy * iz
    J_pi[:, 1, 2] = -fy * y * iz * iz
    J = np.matmul(J_pi, J_X)  # (N, 2, 6)
    Jf = J.reshape(-1, 6)  # plain matrix products: far faster than multi-operand einsum
    H = Jf.T @ np.matmul(info, J).reshape(-1, 6)
    g = Jf.T @ Od.reshape(-1)
    if depth is not None:
        Jz = J_X[:, 2, :]  # (N, 6)
        H += (Jz * wz[:, None]).T @ Jz
        g += Jz.T @ (wz * rz)
    return cost, H, g


def refine_pose(points_obj: np.ndarray, uv: np.ndarray, K: np.ndarray, R0: np.ndarray, t0: np.ndarray, *,
                info: np.ndarray | None = None, depth: np.ndarray | None = None,
                depth_info: np.ndarray | float | None = None, iterations: int = 20) -> RefinedPose:
    """Uncertainty-weighted Levenberg-Marquardt refinement on SE(3), with optional depth fusion.

    Minimises sum_i d_i^T Omega_i d_i (+ sum_i w_i (z_i - depth_i)^2 where depth_i > 0), with
    d_i = pi(R p_i + t) - uv_i the reprojection residual of the (destarred) object point p_i.

    points_obj (N, 3) mm model frame; uv (N, 2) px; K (3, 3); R0 (3, 3), t0 (3,) mm initial pose;
    info (N, 2, 2) 1/px^2 information matrices Omega_i (default identity: 1 px noise);
    depth (N,) mm measured z-depth at each pixel (0 = none); depth_info (N,) or scalar 1/mm^2
    (default 1 / (5 mm)^2). Returns :class:`RefinedPose`; the covariance is the inverse Hessian,
    which is the pose covariance when Omega and depth_info are the true inverse noise covariances.
    """
    K = check_K(K)
    P = np.asarray(points_obj, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    info = np.broadcast_to(np.eye(2), (len(P), 2, 2)) if info is None else np.asarray(info, dtype=np.float64)
    if depth is not None:
        depth = np.asarray(depth, dtype=np.float64).reshape(-1)
        depth_info = np.broadcast_to(np.asarray(1.0 / 25.0 if depth_info is None else depth_info, float), depth.shape)
    if len(P) < 3:
        raise GeometryError(f"only {len(P)} correspondences for the refinement (need >= 3)")
    R, t = np.asarray(R0, dtype=np.float64), np.asarray(t0, dtype=np.float64).reshape(3)
    if np.any((P @ R.T + t)[:, 2] <= 0):
        raise GeometryError("initial pose puts points behind the camera")
    cost, H, g = _residuals(P, q, K, R, t, info, depth, depth_info, True)
    lam, it = 1e-3, 0
    for it in range(1, iterations + 1):
        A = H + lam * np.diag(np.maximum(np.diag(H), 1e-9))
        try:
            step = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            raise GeometryError("the pose refinement is singular (degenerate correspondences)") from None
        dR = so3_exp(step[:3])
        R_new, t_new = dR @ R, dR @ t + step[3:]
        if np.any((P @ R_new.T + t_new)[:, 2] <= 0):
            lam *= 10
            continue
        new_cost, _, _ = _residuals(P, q, K, R_new, t_new, info, depth, depth_info, False)
        if new_cost < cost:
            R, t = R_new, t_new
            U, _, Vt = np.linalg.svd(R)  # keep R exactly orthonormal
            R = U @ Vt
            converged = cost - new_cost < 1e-10 * max(cost, 1.0) or np.abs(step).max() < 1e-10
            cost, H, g = _residuals(P, q, K, R, t, info, depth, depth_info, True)
            lam = max(lam / 10, 1e-9)
            if converged:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    try:
        cov = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        raise GeometryError("the pose covariance is singular (degenerate correspondences)") from None
    return RefinedPose(R_m2c=R, t_m2c=t, cov=cov, cost=cost, iterations=it)
