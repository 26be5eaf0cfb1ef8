"""BOP19 pose errors: MSSD, MSPD (vectorised over vertices and symmetries) and VSD (from depth).

Definitions (as the BOP toolkit's ``pose_error.py``), for an estimate (R_e, t_e), a ground truth
(R_g, t_g) and the object's symmetry transforms S = {(R_s, t_s)} (:func:`eval_symmetry_transforms`):

* MSSD = min_S max_v || (R_e v + t_e) - (R_g (R_s v + t_s) + t_g) ||   (mm, model_eval vertices v);
* MSPD = min_S max_v || proj(R_e v + t_e) - proj(R_g (R_s v + t_s) + t_g) ||   (px, proj with K);
* VSD: see :func:`vsd`.

Speed without approximation:

* MSSD's inner max of a convex function of v is attained at a vertex of the convex hull, so it is
  taken over the hull's vertices only (exact; :class:`ObjectGeometry` holds them).
* The outer min over symmetries is a branch and bound: the max over a small subset of the points
  is a lower bound for every symmetry; symmetries are evaluated in full in increasing order of
  that bound until the bound reaches the best value found. The result equals the brute-force
  min-max (same float operations per evaluated symmetry, up to rounding ~1e-12 mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..bop import ModelInfo
from ..geometry.symmetry import eval_symmetry_transforms

#: Points in the lower-bound subset of every object (farthest-point samples of the hull vertices).
SUBSET_SIZE = 48
#: Symmetries evaluated in full in the first round of the branch and bound (doubling after).
FIRST_CHUNK = 1


@dataclass(frozen=True)
class ObjectGeometry:
    """What the errors need of one object (model frame, mm, float64).

    pts: (N, 3) all model_eval vertices (MSPD); hull: (H, 3) the convex hull's vertices (MSSD);
    sub: (M, 3) a subset of ``hull`` for lower bounds; sym_R (S, 3, 3), sym_t (S, 3): symmetry
    transforms p -> R p + t (identity first); diameter in mm.
    """

    pts: np.ndarray
    hull: np.ndarray
    sub: np.ndarray
    sym_R: np.ndarray
    sym_t: np.ndarray
    diameter: float
    sub_sym: np.ndarray  # (S, M, 3): R_s sub + t_s

    @property
    def n_sym(self) -> int:
        return int(self.sym_R.shape[0])


def _hull_vertices(pts: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return pts[np.sort(ConvexHull(pts).vertices)]
    except (QhullError, ValueError):  # flat or degenerate point set: every point counts
        return pts


def _farthest_points(pts: np.ndarray, m: int) -> np.ndarray:
    """Greedy farthest-point subset of ``pts`` (N, 3) of size min(m, N), deterministic."""
    if len(pts) <= m:
        return pts
    centre = pts.mean(axis=0)
    idx = [int(np.argmax(((pts - centre) ** 2).sum(1)))]
    d = ((pts - pts[idx[0]]) ** 2).sum(1)
    for _ in range(m - 1):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, ((pts - pts[i]) ** 2).sum(1))
    return pts[np.array(idx)]


def object_geometry(vertices: np.ndarray, info: ModelInfo, max_sym_disc_step: float = 0.01) -> ObjectGeometry:
    """Precompute an object's points, hull and symmetry expansion.

    vertices: (N, 3) mm, the model_eval mesh's vertices in file order; info: its models_info entry.
    """
    pts = np.ascontiguousarray(vertices, dtype=np.float64)
    hull = _hull_vertices(pts)
    sub = _farthest_points(hull, SUBSET_SIZE)
    R, t = eval_symmetry_transforms(info, max_sym_disc_step)
    sub_sym = np.einsum("sij,mj->smi", R, sub) + t[:, None, :]
    return ObjectGeometry(pts, hull, sub, R, t, float(info.diameter), sub_sym)


def _branch_and_bound(lower: np.ndarray, evaluate) -> float:
    """min_s f(s) given lower bounds ``lower`` (S,) <= f and ``evaluate(idx) -> f[idx]``."""
    order = np.argsort(lower, kind="stable")
    best = np.inf
    start, chunk = 0, FIRST_CHUNK
    while start < len(order):
        idx = order[start:start + chunk]
        idx = idx[lower[idx] < best]
        if len(idx) == 0:
            break
        best = min(best, float(evaluate(idx).min()))
        start += chunk
        chunk *= 2
    return best


def _gt_sym_camera(geom: ObjectGeometry, pts: np.ndarray, idx: np.ndarray, R_g: np.ndarray, t_g: np.ndarray) -> np.ndarray:
    """Camera coordinates (k, N, 3) of ``pts`` (N, 3) under R_g (R_s p + t_s) + t_g for s in idx."""
    R = R_g @ geom.sym_R[idx]  # (k, 3, 3)
    t = geom.sym_t[idx] @ R_g.T + t_g  # (k, 3)
    return np.matmul(pts[None], R.transpose(0, 2, 1)) + t[:, None, :]


def mssd(geom: ObjectGeometry, R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray) -> float:
    """Maximum symmetry-aware surface distance in mm (inf when ||t_e - t_g|| >= diameter, as the
    toolkit). R_* (3, 3), t_* (3,) mm, model-to-camera."""
    if not np.linalg.norm(t_e - t_g) < geom.diameter:
        return float("inf")
    est_sub = geom.sub @ R_e.T + t_e  # (M, 3) camera frame
    gt_sub = geom.sub_sym @ R_g.T + t_g  # (S, M, 3)
    lower = np.sqrt(((gt_sub - est_sub) ** 2).sum(-1).max(-1))
    est_hull = geom.hull @ R_e.T + t_e

    def evaluate(idx: np.ndarray) -> np.ndarray:
        gt = _gt_sym_camera(geom, geom.hull, idx, R_g, t_g)
        return np.sqrt(((gt - est_hull) ** 2).sum(-1).max(-1))

    return _branch_and_bound(lower, evaluate)


def _project(X: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) camera points -> (..., 2) pixels, as ``K X / Z`` (the toolkit's project_pts)."""
    Z = X[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):  # points on the camera plane: inf, as the toolkit
        return (X @ K[:2].T) / Z


def mspd(geom: ObjectGeometry, K: np.ndarray, R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray) -> float:
    """Maximum symmetry-aware projection distance in px (not normalised), over all model_eval
    vertices. K (3, 3); R_* (3, 3), t_* (3,) mm, model-to-camera."""
    est_sub = _project(geom.sub @ R_e.T + t_e, K)  # (M, 2)
    gt_sub = _project(geom.sub_sym @ R_g.T + t_g, K)  # (S, M, 2)
    lower = np.sqrt(((gt_sub - est_sub) ** 2).sum(-1).max(-1))
    est_all = _project(geom.pts @ R_e.T + t_e, K)

    def evaluate(idx: np.ndarray) -> np.ndarray:
        gt = _project(_gt_sym_camera(geom, geom.pts, idx, R_g, t_g), K)
        return np.sqrt(((gt - est_all) ** 2).sum(-1).max(-1))

    return _branch_and_bound(lower, evaluate)


def mssd_bruteforce(pts: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray, R_e, t_e, R_g, t_g) -> float:
    """Reference MSSD over all points and all symmetries (for tests), mm."""
    est = pts @ R_e.T + t_e
    gt = np.einsum("sij,nj->sni", R_g @ sym_R, pts) + (sym_t @ R_g.T + t_g)[:, None]
    return float(np.sqrt(((gt - est) ** 2).sum(-1)).max(-1).min())


def mspd_bruteforce(pts: np.ndarray, sym_R: np.ndarray, sym_t: np.ndarray, K, R_e, t_e, R_g, t_g) -> float:
    """Reference MSPD over all points and all symmetries (for tests), px."""
    est = _project(pts @ R_e.T + t_e, K)
    gt = _project(np.einsum("sij,nj->sni", R_g @ sym_R, pts) + (sym_t @ R_g.T + t_g)[:, None], K)
    return float(np.sqrt(((gt - est) ** 2).sum(-1)).max(-1).min())


# ----------------------------------------------------------------------------------------------
# VSD


def sphere_projections_overlap(radius: float, t_e: np.ndarray, t_g: np.ndarray) -> bool:
    """The toolkit's approximate test whether the projections of two spheres of ``radius`` (mm)
    centred at t_e and t_g (camera frame) overlap; VSD is 1 for every tau when they do not."""
    if t_e[2] == 0 or t_g[2] == 0:
        return False
    dist = np.linalg.norm(t_e[:2] / t_e[2] - t_g[:2] / t_g[2])
    return bool(dist < radius * (1.0 / t_e[2] + 1.0 / t_g[2]))


def depth_to_distance(depth: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """(h, w) z-depth (mm, 0 = none) -> (h, w) float64 distance from the camera centre (mm).

    (x0, y0): pixel position of ``depth[0, 0]`` in the full image (for crops); pixel centres at
    integer coordinates (OpenCV), as the toolkit's ``depth_im_to_dist_im_fast``.
    """
    h, w = depth.shape
    xs = (np.arange(x0, x0 + w) - K[0, 2]) / np.float64(K[0, 0])
    ys = (np.arange(y0, y0 + h) - K[1, 2]) / np.float64(K[1, 1])
    d = depth.astype(np.float64)
    return np.sqrt((xs[None, :] * d) ** 2 + (ys[:, None] * d) ** 2 + d ** 2)


def vsd(dist_est: np.ndarray, dist_gt: np.ndarray, dist_test: np.ndarray, delta: float, taus: np.ndarray,
        diameter: float) -> np.ndarray:
    """Visible surface discrepancy (step cost, bop19 visibility) for every tau.

    dist_*: (h, w) distance images (mm, 0 = none) of the model at the estimated and GT pose and of
    the test depth, on the same pixels (any crop that contains every pixel where the model is
    rendered in either pose); delta: visibility tolerance (mm); taus: (T,) misalignment tolerances
    as fractions of ``diameter`` (mm). Returns (T,) float64 errors in [0, 1].

    V_gt = (d_gt > 0) & (d_gt - d_test <= delta | d_test == 0);
    V_est = [(d_est > 0) & (d_est - d_test <= delta | d_test == 0)] | (V_gt & d_est > 0);
    e = (#{V_gt & V_est : |d_gt - d_est| / diameter >= tau} + |union| - |inter|) / |union|,
    1 when the union is empty. Differences for visibility in float32, as the toolkit.
    """
    taus = np.asarray(taus, dtype=np.float64)
    test32 = dist_test.astype(np.float32)
    test_missing = dist_test == 0
    visib_gt = ((dist_gt.astype(np.float32) - test32 <= delta) | test_missing) & (dist_gt > 0)
    visib_est = ((dist_est.astype(np.float32) - test32 <= delta) | test_missing) & (dist_est > 0)
    visib_est |= visib_gt & (dist_est > 0)
    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    costs = (dists[None, :] >= taus[:, None]).sum(axis=1)
    return (costs + comp_count) / float(union_count)
