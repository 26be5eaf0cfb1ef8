"""One instance's maps -> a pose: destar, PnP hypotheses, depth placement, LM fusion, ICP and
verification (steps 3-5 of :mod:`cslpose_cli.infer`), shared by the network's outputs and by
``--from-maps`` (star/dash maps, e.g. those ``encode`` wrote from ground truth), and the
refinement plan of a run (``--refine``, ``--hypotheses``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ConfigError, FormatError, GeometryError
from ..geometry import destar, refine_pose
from ..geometry.camera import backproject
from ..geometry.pnp import PnPResult, pnp_hypotheses
from ..geometry.refine import DepthFit, SurfaceCloud, agreement, icp, place_by_depth, render_points, rigid_hypotheses
from ..geometry.symmetry import SymmetrySpec


#: Pose hypotheses verified per detection when ``--hypotheses`` is not given (docs/results/refine.md).
DEFAULT_HYPOTHESES = 5


#: ``--refine`` modes: placement + ICP, the depth placement alone, neither (docs/infer.md).
REFINE_MODES = ("icp", "place", "none")


@dataclass
class InferConfig:
    """Options of the decoding (``cslpose infer`` flags).

    seg_threshold: segmentation probability above which an output pixel is used (paper: 0.75);
    min_points: fewest valid pixels to attempt a pose; ransac_px: RANSAC reprojection threshold in
    original-image pixels (raised to 2 output pixels for large crops); use_uncertainty: weight the
    refinement with the predicted Omega (else identity); depth_sigma_mm: depth noise assumed when the
    network gives no depth uncertainty (from-maps); score_mode: "det" (the detection score) or
    "det*conf" (times the pose confidence = RANSAC inlier fraction) or "auto" (times the verified
    pose's agreement when hypotheses were verified, else "det"); batch_size: crops per forward;
    use_det_masks: where a detection carries a COCO RLE segmentation, keep only the pixels inside it
    (off by default: the demo detector's masks, coarse at 1/4 of its input, lost 0.03 AR RGB-D and
    exact visible masks gained 0.006; docs/results/detect.md).
    With depth, refine: one of REFINE_MODES (docs/infer.md; "none" is the paper's depth fusion
    alone). hypotheses: PnP poses per detection, verified against the image when > 1 (needs the
    model's cloud); rigid_hypotheses: 3D-3D poses added to them when depth is given; icp_top: how
    many of the best-verified are refined (LM, ICP) and verified again; verify_tol: the depth
    tolerance of the verification, times the diameter. all_candidates (``--categories pose-all``):
    a merged box gives an estimate for every candidate category with a pose, not only the chosen
    one. The defaults (refine "none", one hypothesis) are the decoding before refinement existed;
    ``cslpose infer`` picks its own (``refinement_plan``).
    """

    seg_threshold: float = 0.75
    min_points: int = 12
    ransac_px: float = 3.0
    use_uncertainty: bool = True
    depth_sigma_mm: float = 5.0
    score_mode: str = "auto"
    batch_size: int = 8
    use_det_masks: bool = False
    refine: str = "none"
    hypotheses: int = 1
    verify_tol: float = 0.05
    icp_top: int = 2
    rigid_hypotheses: int = 3
    all_candidates: bool = False


@dataclass
class Decoded:
    """What :func:`decode_instance` found for one instance.

    R (3, 3), t (3,) mm, cov (6, 6) as :class:`Estimate`; n_points valid pixels, n_inliers RANSAC
    inliers (of the chosen hypothesis); agreement in [0, 1] of the chosen pose with the observation
    (:func:`geometry.refine.agreement`; None when no hypothesis was verified); timings s per stage;
    refine: what the depth steps did (``Estimate.refine``, docs/formats.md).
    """

    R: np.ndarray
    t: np.ndarray
    cov: np.ndarray
    n_points: int
    n_inliers: int
    agreement: float | None
    timings: dict
    refine: dict


@dataclass
class _Hypothesis:
    """One pose hypothesis of :func:`decode_instance`: R (3, 3), t (3,) mm, its inliers among the
    valid pixels, its ``Estimate.refine`` record, and cov (6, 6) once refined."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    record: dict
    cov: np.ndarray | None = None


def _place(points, d, R, t, cfg: InferConfig) -> tuple[np.ndarray, dict]:
    """Depth placement of one hypothesis (``cfg.refine`` != "none"): points (N, 3) mm its inliers,
    d (N,) mm the observed depth at their pixels (0 = none). Returns (t, record)."""
    rec: dict = {"method": cfg.refine}
    if cfg.refine != "none":
        try:
            t, moved = place_by_depth(points, d, R, t)
            rec["placed_mm"] = round(moved, 2)
        except GeometryError as err:
            rec["placed_mm"], rec["place_skipped"] = 0.0, str(err)
    return t, rec


def _fuse(points, q, K, info, d, di, R, t, cfg: InferConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The weighted LM refinement of one hypothesis, with the depth residuals gated against it.

    points (N, 3) mm, q (N, 2) px its inliers; info (N, 2, 2) or None; d (N,) mm observed depth at
    q (0 = none) or None (RGB), di (N,) 1/mm^2. Returns (R, t, cov)."""
    if d is not None:
        # Gate depth outliers (occluders, holes) against the pose before fusing.
        z = (points @ R.T + t)[:, 2]
        d = np.where(np.abs(z - d) > max(3 * cfg.depth_sigma_mm, 0.05 * float(np.median(z))), 0.0, d)
    ref = refine_pose(points, q, K, R, t, info=info, depth=d, depth_info=di if d is not None else None)
    return ref.R_m2c, ref.t_m2c, ref.cov


def fit_record(fit: DepthFit) -> dict:
    """A depth fit as poses.json's ``refine`` records it: inlier_fraction, and rms_mm (None when no
    observed point is an inlier, so that the file stays strict JSON)."""
    return {"inlier_fraction": round(fit.inlier_fraction, 4),
            "rms_mm": round(fit.rms_mm, 3) if math.isfinite(fit.rms_mm) else None}


def _icp_step(R, t, cloud, x_obs, rec: dict) -> tuple[np.ndarray, np.ndarray, dict]:
    """ICP of one pose against the instance's depth points x_obs (M, 3) mm; the pose is kept (and
    the reason recorded) when ICP cannot run or does not improve the depth fit."""
    rec = dict(rec)
    if cloud is None:
        return R, t, {**rec, "ok": False, "reason": "no model to align"}
    if len(x_obs) < 20:
        return R, t, {**rec, "ok": False, "reason": f"only {len(x_obs)} depth pixels in the mask"}
    try:
        res = icp(cloud, R, t, x_obs)
    except GeometryError as err:
        return R, t, {**rec, "ok": False, "reason": str(err)}
    better = res.fit.inlier_fraction > res.fit_before.inlier_fraction
    rec.update(ok=bool(better), iterations=res.iterations, **fit_record(res.fit),
               **{f"{k}_before": v for k, v in fit_record(res.fit_before).items()})
    if not better:
        rec["reason"] = "the depth fit got no better"
        return R, t, rec
    return res.R, res.t, rec


def decode_instance(coords: np.ndarray, dash: np.ndarray | None, mask: np.ndarray, uv: np.ndarray, K: np.ndarray,
                    spec: SymmetrySpec, cfg: InferConfig, *, info: np.ndarray | None = None,
                    depth: np.ndarray | None = None, depth_info: np.ndarray | None = None,
                    pixel_size: float = 1.0, cloud: SurfaceCloud | None = None) -> Decoded:
    """Maps of one instance -> pose.

    coords (h, w, 3) mm: star (csl, with ``dash``) or object coordinates (baselines, ``dash=None``);
    mask (h, w) bool; uv (h, w, 2) px of the original image, a regular grid (a crop's output grid or
    a map window); K (3, 3); info (h, w, 2, 2) 1/px^2; depth (h, w) mm z-depth at each pixel
    (0 = none); depth_info (h, w) 1/mm^2; pixel_size: original pixels per map pixel (widens the
    RANSAC threshold for coarse maps); cloud: the model's surface points, needed by ICP
    (``cfg.refine == "icp"``) and by the verification of ``cfg.hypotheses`` > 1 poses.
    Returns :class:`Decoded`. Raises GeometryError.
    """
    t0 = time.perf_counter()
    mask = np.asarray(mask, dtype=bool) & np.all(np.isfinite(coords), -1)
    n_points = int(mask.sum())
    if n_points < cfg.min_points:
        raise GeometryError(f"only {n_points} valid pixels (need >= {cfg.min_points})")
    if dash is not None:
        res = destar(coords, dash, mask, uv, K, spec)
        points, valid = res.points[res.valid], res.valid
    else:
        points, valid = np.asarray(coords, dtype=np.float64)[mask], mask
    t1 = time.perf_counter()
    q = np.asarray(uv, dtype=np.float64)[valid]
    spread = np.linalg.svd(q - q.mean(0), compute_uv=False) / np.sqrt(len(q))
    if spread[-1] < 1.0:
        raise GeometryError(f"the {len(q)} valid pixels lie on a line (spread {spread[-1]:.2f} px): no pose")
    verify = cfg.hypotheses > 1 and cloud is not None  # (no model: the first hypothesis, unverified)
    hyps = pnp_hypotheses(points, q, K, cfg.hypotheses if verify else 1,
                          reproj_px=max(cfg.ransac_px, 2.0 * pixel_size))
    hyps = [h for h in hyps if h.inliers.sum() >= cfg.min_points // 2]
    if not hyps:
        raise GeometryError(f"fewer than {cfg.min_points // 2} RANSAC inliers of {n_points} points")
    t2 = time.perf_counter()
    Om = np.asarray(info, dtype=np.float64)[valid] if info is not None and cfg.use_uncertainty else None
    d = di = x_obs = d_grid = None
    if depth is not None:
        d = np.asarray(depth, dtype=np.float64)[valid]
        di = (np.full(len(d), 1.0 / cfg.depth_sigma_mm**2) if depth_info is None or not cfg.use_uncertainty
              else np.asarray(depth_info, dtype=np.float64)[valid])
        d_grid = np.asarray(depth, dtype=np.float64)
        has = mask & (d_grid > 0)
        x_obs = backproject(d_grid[has], np.rint(np.asarray(uv)[has]), K)
        if verify and cfg.rigid_hypotheses > 0:
            # 3D-3D hypotheses: the network's points against the depth at their own pixels.
            hd = d > 0
            x_pts = backproject(d[hd], np.rint(q[hd]), K)
            for R, t, m in rigid_hypotheses(points[hd], x_pts, cfg.rigid_hypotheses, 0.1 * cloud.diameter):
                full = np.zeros(len(points), dtype=bool)
                full[np.flatnonzero(hd)[m]] = True
                if full.sum() >= cfg.min_points // 2:
                    hyps.append(PnPResult(R, t, full))
    # Every hypothesis is placed and verified; the best few are refined (LM, ICP: the costly steps)
    # and verified again, and the best of those is kept.
    cands = []
    for h in hyps:
        t, rec = (h.t_m2c, {}) if d is None else _place(points[h.inliers], d[h.inliers], h.R_m2c, h.t_m2c, cfg)
        cands.append(_Hypothesis(h.R_m2c, t, h.inliers, rec))
    t3 = time.perf_counter()
    if verify:
        uv = np.asarray(uv, dtype=np.float64)
        a = float(uv[0, 1, 0] - uv[0, 0, 0]) if uv.shape[1] > 1 else 1.0
        grid = (a, float(uv[0, 0, 0]), float(uv[0, 0, 1]))
        tol = cfg.verify_tol * cloud.diameter

        def agree(R, t):
            return agreement(render_points(cloud, R, t, K, grid, mask.shape), mask, d_grid, tol)
        agreements = [agree(c.R, c.t) for c in cands]
    else:
        agreements = [0.0] * len(cands)
    t4 = time.perf_counter()
    refined = [int(i) for i in np.argsort(agreements, kind="stable")[::-1][:max(cfg.icp_top, 1)]]
    for i in refined:
        c, inl = cands[i], cands[i].inliers
        c.R, c.t, c.cov = _fuse(points[inl], q[inl], K, None if Om is None else Om[inl],
                                None if d is None else d[inl], None if di is None else di[inl], c.R, c.t, cfg)
        if d is not None and cfg.refine == "icp":
            c.R, c.t, c.record = _icp_step(c.R, c.t, cloud, x_obs, c.record)
        if verify:
            agreements[i] = agree(c.R, c.t)
    t5 = time.perf_counter()
    timings = {"destar": t1 - t0, "pnp": t2 - t1, "refine": (t3 - t2) + (t5 - t4)}
    if verify:
        timings["verify"] = t4 - t3
    best = max(refined, key=lambda i: agreements[i])
    c = cands[best]
    rec = c.record
    if verify:
        rec = {**rec, "hypotheses": len(cands), "chosen": best, "agreements": [round(v, 4) for v in agreements]}
    return Decoded(c.R, c.t, c.cov, n_points, int(c.inliers.sum()), agreements[best] if verify else None, timings,
                   rec)


def refinement_plan(refine: str | None, hypotheses: int | None, has_depth: bool,
                    models_dir: Path | None) -> tuple[str, int, dict[int, SurfaceCloud] | None, str | None]:
    """The refinement ``infer`` runs: (refine mode, hypotheses, the objects' clouds or None, a
    warning or None).

    refine None: "icp" with depth, else "none"; hypotheses None: DEFAULT_HYPOTHESES. ICP and the
    verification of several hypotheses need the objects' models (``models_dir``: models_info.json
    and the PLYs): without them, or when they cannot be read, options left at their defaults fall
    back to depth placement and one hypothesis (the warning says why), options given explicitly are
    an error. ConfigError for a mode that needs depth without it, or an unknown mode.
    """
    if refine is not None and refine not in REFINE_MODES:
        raise ConfigError(f"--refine must be one of {', '.join(REFINE_MODES)}, got {refine!r}")
    if refine in ("icp", "place") and not has_depth:
        raise ConfigError(f"--refine {refine} needs depth (--use-depth for a split, --depth for one image)")
    if hypotheses is not None and hypotheses < 1:
        raise ConfigError(f"--hypotheses must be >= 1, got {hypotheses}")
    mode = refine or ("icp" if has_depth else "none")
    k = DEFAULT_HYPOTHESES if hypotheses is None else hypotheses
    if mode != "icp" and k == 1:
        return mode, k, None, None
    try:
        if models_dir is None:
            raise FormatError("no models folder given (--models DIR)")
        return mode, k, load_clouds(models_dir), None
    except FormatError as err:
        why = str(err)
    if refine == "icp" or (hypotheses or 1) > 1:
        raise ConfigError(f"ICP and pose verification need the objects' models: {why} (or pass --refine "
                          "place/none and --hypotheses 1)")
    return ("place" if mode == "icp" else mode), 1, None, f"{why}: no ICP and no verified hypotheses"


def load_clouds(models_dir: str | Path, obj_ids=None) -> dict[int, SurfaceCloud]:
    """The surface clouds of ``obj_ids`` (default: every object models_info.json lists) from a BOP
    models folder, for ICP and the verification. FormatError names a missing or bad file."""
    from ..geometry.refine import surface_cloud
    from ..batch import load_models

    return {o: surface_cloud(m.mesh, m.info.diameter) for o, m in load_models(models_dir, obj_ids).items()}


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth image (H, W) mm at pixel positions uv (..., 2) by nearest neighbour (0 outside)."""
    H, W = depth.shape
    j = np.rint(uv[..., 0]).astype(np.int64)
    i = np.rint(uv[..., 1]).astype(np.int64)
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    return np.where(inside, depth[np.clip(i, 0, H - 1), np.clip(j, 0, W - 1)], 0.0)


def sample_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W) bool mask at pixel positions uv (..., 2) by nearest neighbour (False outside)."""
    return sample_depth(mask.astype(np.float32), uv) > 0.5
