"""Detections -> 6-DoF poses: crop, network, destar, RANSAC + uncertainty-weighted PnP (+ depth).

Pipeline per detection (frames and units as in ``geometry``; pixels of the ORIGINAL image):

1. a square crop of side max(w, h) of the detection box, centred on it, resampled to the network
   input (``nn.data`` crop convention: the outputs lie on the same square at half resolution);
2. the network, batched over the detections of an image; segmentation > ``seg_threshold``;
3. csl: destar (star + dash -> object points consistent up to one symmetry); baselines: the
   predicted object coordinates as they are;
4. OpenCV RANSAC PnP for the initial pose and the outliers (with ``hypotheses`` > 1 the best
   distinct poses, and with depth 3D-3D poses too), then Levenberg-Marquardt on SE(3) minimising
   sum d^T Omega d (Omega from the network's pixel-uncertainty head), plus depth residuals weighted
   by the depth-uncertainty head when a depth image is given (the paper's depth fusion); the 6 x 6
   covariance is the inverse of the final Hessian;
5. with depth, the pose is first placed along its ray by the depth, and refined by ICP after the
   LM (``geometry.refine``); several hypotheses are rendered and verified against the
   segmentation (and the depth), the best kept (docs/infer.md).

Too few points or a failed solve skips the detection with a recorded reason; one bad detection
never stops a split. ``decode_instance`` (steps 3-4) is shared with ``--from-maps``, which decodes
given star/dash maps (e.g. those ``encode`` wrote from ground truth) without a network.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from . import bop, maps
from .errors import ConfigError, CslposeError, FormatError, GeometryError
from .fileio import file_mode, write_error
from .geometry import destar, refine_pose
from .geometry.camera import backproject, check_K, pixel_grid
from .geometry.pnp import PnPResult, pnp_hypotheses
from .geometry.refine import SurfaceCloud, agreement, icp, place_by_depth, render_points, rigid_hypotheses
from .geometry.symmetry import SymmetrySpec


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
    tolerance of the verification, times the diameter. The defaults (refine "none", one hypothesis)
    are the decoding before refinement existed; ``cslpose infer`` picks its own (``refinement_plan``).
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


@dataclass
class Estimate:
    """One pose: R (3, 3), t (3,) mm, cov (6, 6) of (omega rad, v mm) in the camera frame."""

    scene_id: int
    im_id: int
    obj_id: int
    det_index: int
    score: float
    R: np.ndarray
    t: np.ndarray
    cov: np.ndarray
    n_points: int
    n_inliers: int
    time: float = -1.0
    timings: dict = field(default_factory=dict)
    refine: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"scene_id": self.scene_id, "im_id": self.im_id, "obj_id": self.obj_id, "det_index": self.det_index,
                "score": float(self.score), "R": [float(x) for x in self.R.ravel()],
                "t": [float(x) for x in self.t], "cov": [[float(x) for x in row] for row in self.cov],
                "n_points": self.n_points, "n_inliers": self.n_inliers, "time": float(self.time),
                "timings_ms": {k: round(1e3 * v, 3) for k, v in self.timings.items()},
                **({"refine": self.refine} if self.refine else {})}


@dataclass
class Skip:
    """A detection without a pose, and why."""

    scene_id: int
    im_id: int
    obj_id: int
    det_index: int
    reason: str
    image: bool = False  # the whole image was skipped (unreadable image or depth, wrong size)

    def as_dict(self) -> dict:
        d = {"scene_id": self.scene_id, "im_id": self.im_id, "obj_id": self.obj_id, "det_index": self.det_index,
             "reason": self.reason}
        return {**d, "image_skipped": True} if self.image else d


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
    rec.update(ok=bool(better), iterations=res.iterations,
               inlier_fraction=round(res.fit.inlier_fraction, 4), rms_mm=round(res.fit.rms_mm, 3),
               inlier_fraction_before=round(res.fit_before.inlier_fraction, 4),
               rms_mm_before=round(res.fit_before.rms_mm, 3))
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


def _estimate(scene_id: int, im_id: int, obj_id: int, det_index: int, det_score: float, dec: Decoded,
              cfg: InferConfig, timings: dict) -> Estimate:
    """An :class:`Estimate` from a decoded instance; its score by ``cfg.score_mode`` (docs/formats.md)."""
    score = det_score
    if cfg.score_mode == "det*conf":
        score *= dec.n_inliers / max(dec.n_points, 1)
    elif cfg.score_mode == "auto" and dec.agreement is not None:
        score *= dec.agreement
    return Estimate(scene_id, im_id, obj_id, det_index, score, dec.R, dec.t, dec.cov, dec.n_points, dec.n_inliers,
                    timings=timings, refine=dec.refine)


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
    from .geometry.refine import surface_cloud
    from .render.jobs import load_models

    return {o: surface_cloud(m.mesh, m.info.diameter) for o, m in load_models(models_dir, obj_ids).items()}


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth image (H, W) mm at pixel positions uv (..., 2) by nearest neighbour (0 outside)."""
    H, W = depth.shape
    j = np.rint(uv[..., 0]).astype(np.int64)
    i = np.rint(uv[..., 1]).astype(np.int64)
    inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    return np.where(inside, depth[np.clip(i, 0, H - 1), np.clip(j, 0, W - 1)], 0.0)


def decode_rle(segmentation: dict, shape: tuple[int, int]) -> np.ndarray:
    """A detection's COCO RLE segmentation ({size: [h, w], counts}) -> (H, W) bool mask."""
    from pycocotools import mask as mask_util

    rle = dict(segmentation)
    if isinstance(rle.get("counts"), str):
        rle["counts"] = rle["counts"].encode("ascii")
    try:
        m = mask_util.decode(rle).astype(bool)
    except Exception as err:  # pycocotools raises bare exceptions on malformed RLE
        raise GeometryError(f"cannot decode the detection's segmentation ({err})") from None
    if m.shape != tuple(shape):
        raise GeometryError(f"the detection's segmentation is {m.shape[1]} x {m.shape[0]}, the image "
                            f"{shape[1]} x {shape[0]}")
    return m


def sample_mask(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W) bool mask at pixel positions uv (..., 2) by nearest neighbour (False outside)."""
    return sample_depth(mask.astype(np.float32), uv) > 0.5


#: Detections of one image above which ``infer`` warns (BOP's default detections carry at most a
#: few hundred per image; far more is usually a detector without NMS, or a file joined twice).
CROWDED_IMAGE = 1000


def top_detections(detections: list[bop.Detection], n: int | None) -> list[tuple[int, bop.Detection]]:
    """(index in ``detections``, detection) of the ``n`` best-scoring detections of each (scene,
    image, object), in file order, as BOP's top-n keeps the n best estimates per image and object;
    all of them when ``n`` is None."""
    if n is None:
        return list(enumerate(detections))
    groups: dict[tuple[int, int, int], list[int]] = {}
    for i, d in enumerate(detections):
        groups.setdefault((d.scene_id, d.im_id, d.obj_id), []).append(i)
    keep = set()
    for idx in groups.values():
        keep.update(sorted(idx, key=lambda i: -detections[i].score)[:n])  # stable: ties keep file order
    return [(i, d) for i, d in enumerate(detections) if i in keep]


def check_detection(det: bop.Detection, width: int, height: int) -> str | None:
    """A reason to skip a detection whose box is unusable, else None."""
    x, y, w, h = det.bbox
    if not np.isfinite([x, y, w, h]).all():
        return f"box {list(det.bbox)} is not finite"
    if w < 0 or h < 0:
        return f"box {list(det.bbox)} has a negative {'width' if w < 0 else 'height'}"
    if w == 0 or h == 0:
        return f"box {list(det.bbox)} has zero area"
    if x >= width or y >= height or x + w <= 0 or y + h <= 0:
        return f"box {list(det.bbox)} lies outside the {width} x {height} image"
    return None


# ------------------------------------------------------------------------------------------------
# Network inference


@dataclass
class _Net:
    """One network: the objects it serves and a forward function on numpy crops."""

    name: str
    obj_ids: list[int]
    symmetries: dict[int, SymmetrySpec]
    forward: Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]


class NetworkPredictor:
    """Runs a trained run's networks on detection crops: torch from a run folder (``run_dir``), or
    ONNX Runtime from an ``export_onnx`` output (``onnx``, which needs no run folder)."""

    def __init__(self, run_dir: str | Path | None = None, *, onnx: str | Path | None = None, device: str | None = None,
                 threads: int = 1):
        """threads: torch CPU threads (1 by default: with small batches, 2 OpenMP threads on a busy
        2-core machine were measured 10x slower than one)."""
        if onnx is not None:
            from .export import load_onnx

            loaded = load_onnx(onnx)
            self.method, self.input_size, self.output_size = (loaded[0].method, loaded[0].input_size,
                                                              loaded[0].output_size)
            self.nets = [_Net(n.name, n.obj_ids, n.symmetries, n) for n in loaded]
            return
        if run_dir is None:
            raise FormatError("give a trained run (--model RUN_DIR) or an exported network (--onnx FILE)")
        import torch

        from .nn.run import load_run

        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        if threads > 0:
            torch.set_num_threads(threads)
        run = load_run(run_dir, device)
        self.method, self.input_size, self.output_size = run.method, run.input_size, run.output_size

        def torch_forward(model):
            def forward(crops: np.ndarray, obj_index: np.ndarray) -> dict[str, np.ndarray]:
                with torch.no_grad():
                    res = model(torch.from_numpy(np.ascontiguousarray(crops, dtype=np.float32)).to(device),
                                torch.from_numpy(obj_index).to(device))
                return {h: v.float().cpu().numpy() for h, v in res.items()}
            return forward

        self.nets = [_Net(n.name, n.obj_ids, n.symmetries, torch_forward(n.model)) for n in run.networks]

    @property
    def obj_ids(self) -> list[int]:
        return sorted(o for n in self.nets for o in n.obj_ids)

    def _net(self, obj_id: int) -> _Net:
        for n in self.nets:
            if obj_id in n.obj_ids:
                return n
        raise FormatError(f"object {obj_id} has no network (objects: {self.obj_ids})")

    def symmetry(self, obj_id: int) -> SymmetrySpec:
        return self._net(obj_id).symmetries[obj_id]

    def predict(self, crops: np.ndarray, obj_ids: list[int]) -> list[dict[str, np.ndarray]]:
        """crops (B, 1, S, S) float32 normalised -> per crop {head: (C, S/2, S/2) float32}; ``seg`` is
        returned as a probability (sigmoid of the logit)."""
        out: list[dict | None] = [None] * len(obj_ids)
        by_net: dict[str, list[int]] = {}
        for k, o in enumerate(obj_ids):
            by_net.setdefault(self._net(o).name, []).append(k)
        for name, idx in by_net.items():
            net = next(n for n in self.nets if n.name == name)
            obj_index = np.array([net.obj_ids.index(obj_ids[k]) for k in idx], dtype=np.int64)
            heads = net.forward(crops[idx], obj_index)
            for j, k in enumerate(idx):
                item = {h: v[j] for h, v in heads.items()}
                item["seg"] = 1.0 / (1.0 + np.exp(-item["seg"]))
                out[k] = item
        return out  # type: ignore[return-value]


def crop_detection(gray: np.ndarray, det: bop.Detection, input_size: int, output_size: int):
    """The network input of a detection and the original-image pixels of its outputs.

    gray (H, W) uint8 -> (input (1, S, S) float32, uv (S/2, S/2, 2) px, pixel size of an output pixel).
    """
    from .nn.data import box_center_side, crop_image, crop_uv, normalise

    center, side = box_center_side(tuple(det.bbox))  # type: ignore[arg-type]
    crop = normalise(crop_image(gray, center, side, input_size))
    return crop, crop_uv(center, side, output_size), side / output_size


@dataclass
class ImageJob:
    """One image to process: its detections (with their indices in the detections file)."""

    scene_id: int
    im_id: int
    image_path: Path
    K: np.ndarray
    depth_path: Path | None
    depth_scale: float
    detections: list[tuple[int, bop.Detection]]
    size: tuple[int, int] | None = None  # (W, H) the image must have (the dataset's camera.json), if known


def read_job_images(job: ImageJob) -> tuple[np.ndarray, np.ndarray | None]:
    """The grey image (H, W) uint8 and the depth (H, W) mm (or None) of a job; FormatError when one
    cannot be read or their sizes disagree (with each other or with ``job.size``)."""
    gray = bop.read_image(job.image_path, gray=True)
    H, W = gray.shape
    if job.size is not None and (W, H) != tuple(job.size):
        raise FormatError(f"image is {W} x {H}, camera.json says {job.size[0]} x {job.size[1]}", path=job.image_path)
    depth = bop.read_depth(job.depth_path, job.depth_scale) if job.depth_path is not None else None
    if depth is not None and depth.shape != (H, W):
        raise FormatError(f"depth is {depth.shape[1]} x {depth.shape[0]} but the image is {W} x {H}",
                          path=job.depth_path)
    return gray, depth


def detector_time(detections: list[tuple[int, bop.Detection]]) -> float:
    """The detector's own time of an image (s; the detections carry it, 0 when unknown): BOP
    counts it in the image's time."""
    return max((det.time for _, det in detections if det.time >= 0), default=0.0)


def infer_image(job: ImageJob, predictor: NetworkPredictor, cfg: InferConfig, *,
                save_maps: Callable[[int, bop.Detection, dict, np.ndarray], None] | None = None,
                skip_unreadable: bool = False,
                clouds: dict[int, SurfaceCloud] | None = None) -> tuple[list[Estimate], list[Skip]]:
    """All detections of one image -> estimates and skips. The per-image time (written into every
    estimate) is the wall time of this call plus the detector's own time when the detections
    carry one. With ``skip_unreadable`` an image (or depth) that cannot be used skips all its
    detections (``Skip.image``) instead of raising. ``clouds``: the objects' surface clouds
    (:func:`load_clouds`) for ICP and the verification; an object without one gets neither."""
    t_start = time.perf_counter()
    try:
        gray, depth = read_job_images(job)
    except FormatError as err:
        if not skip_unreadable:
            raise
        return [], [Skip(job.scene_id, job.im_id, det.obj_id, k, str(err), image=True) for k, det in job.detections]
    H, W = gray.shape
    estimates, skips = [], []
    usable = []
    for k, det in job.detections:
        reason = check_detection(det, W, H)
        if reason is None and det.obj_id not in predictor.obj_ids:
            reason = f"object {det.obj_id} has no network (objects: {predictor.obj_ids})"
        if reason:
            skips.append(Skip(job.scene_id, job.im_id, det.obj_id, k, reason))
        else:
            usable.append((k, det))
    for b in range(0, len(usable), cfg.batch_size):
        batch = usable[b:b + cfg.batch_size]
        t0 = time.perf_counter()
        crops = [crop_detection(gray, det, predictor.input_size, predictor.output_size) for _, det in batch]
        t1 = time.perf_counter()
        outs = predictor.predict(np.stack([c[0] for c in crops]), [det.obj_id for _, det in batch])
        t2 = time.perf_counter()
        for (k, det), (_, uv, a), out in zip(batch, crops, outs):
            spec = predictor.symmetry(det.obj_id)
            mask = out["seg"][0] > cfg.seg_threshold
            coords = np.moveaxis(out["star" if "star" in out else "xyz"], 0, -1)
            dash = np.moveaxis(out["dash"], 0, -1) if "dash" in out else None
            Wm = np.moveaxis(out["w"], 0, -1).reshape(*mask.shape, 2, 2)
            info = np.einsum("...ki,...kj->...ij", Wm, Wm) + 1e-6 * np.eye(2)
            d = sample_depth(depth, uv) if depth is not None else None
            dinfo = out["depth_w"][0] ** 2 + 1e-6 if "depth_w" in out else None
            if save_maps is not None:
                save_maps(k, det, out, uv)
            try:
                if det.segmentation is not None and cfg.use_det_masks:
                    mask &= sample_mask(decode_rle(det.segmentation, (H, W)), uv)
                dec = decode_instance(coords, dash, mask, uv, job.K, spec, cfg, info=info, depth=d,
                                      depth_info=dinfo, pixel_size=a, cloud=(clouds or {}).get(det.obj_id))
            except GeometryError as err:
                skips.append(Skip(job.scene_id, job.im_id, det.obj_id, k, str(err)))
                continue
            tm = {"crop": (t1 - t0) / len(batch), "network": (t2 - t1) / len(batch), **dec.timings}
            estimates.append(_estimate(job.scene_id, job.im_id, det.obj_id, k, det.score, dec, cfg, tm))
    elapsed = time.perf_counter() - t_start
    total = elapsed + detector_time(job.detections)
    for e in estimates:
        e.time = total
    return estimates, skips


# ------------------------------------------------------------------------------------------------
# Jobs from a dataset split or one image


def _shard_keys(keys, shard: tuple[int, int] | None) -> list:
    """Sorted (scene, image) keys; with ``shard`` = (K, N) every N-th starting at the K-th."""
    keys = sorted(keys)
    return keys if shard is None else keys[shard[0] - 1::shard[1]]


class SplitCameras:
    """scene_camera.json of a split, read once per scene; a missing image is a clear error."""

    def __init__(self, dataset: Path, split: str):
        self.dataset, self.split, self._cache = dataset, split, {}

    def get(self, scene_id: int, im_id: int, who: str) -> bop.SceneCamera:
        path = bop.scene_dir(self.dataset, self.split, scene_id) / "scene_camera.json"
        if scene_id not in self._cache:
            if not path.parent.is_dir():
                raise FormatError(f"no scene {scene_id} in this split ({who} name it, image {im_id})",
                                  path=path.parent.parent)
            self._cache[scene_id] = bop.read_scene_camera(path)
        cam = self._cache[scene_id].get(im_id)
        if cam is None:
            raise FormatError(f"no camera for image {im_id} ({who} name it)", path=path)
        return cam


def split_jobs(dataset: Path, split: str, detections: list[bop.Detection], *, use_depth: bool,
               targets: list[bop.Target] | None = None, shard: tuple[int, int] | None = None,
               max_per_object: int | None = None) -> list[ImageJob]:
    """One job per image of the split that has detections (optionally only target objects, and
    only the ``max_per_object`` best of each object: :func:`top_detections`), sorted by (scene,
    image); with ``shard`` = (K, N) every N-th image starting at the K-th."""
    by_image: dict[tuple[int, int], list[tuple[int, bop.Detection]]] = {}
    wanted = None if targets is None else {(t.scene_id, t.im_id, t.obj_id) for t in targets}
    for k, det in top_detections(detections, max_per_object):
        if wanted is not None and (det.scene_id, det.im_id, det.obj_id) not in wanted:
            continue
        by_image.setdefault((det.scene_id, det.im_id), []).append((k, det))
    cams = SplitCameras(dataset, split)
    cam_path = Path(dataset) / "camera.json"
    size = None
    if cam_path.is_file():
        cam0 = bop.read_camera(cam_path)
        size = (cam0.width, cam0.height)
    jobs = []
    for scene_id, im_id in _shard_keys(by_image, shard):
        cam = cams.get(scene_id, im_id, "detections")
        img = bop.image_path(dataset, split, scene_id, im_id, "rgb")
        if not img.exists():
            gray = bop.image_path(dataset, split, scene_id, im_id, "gray")
            img = gray if gray.exists() else img
        depth = bop.image_path(dataset, split, scene_id, im_id, "depth") if use_depth else None
        jobs.append(ImageJob(scene_id, im_id, img, cam.K, depth, cam.depth_scale, by_image[(scene_id, im_id)], size))
    return jobs


# ------------------------------------------------------------------------------------------------
# Decoding given maps (no network)


def find_map_files(maps_dir: Path, split: str | None = None) -> list[tuple[int, Path]]:
    """Encoded NPZ maps under ``maps_dir``: ``[SPLIT/]SCENE/csl/{im}_{k}.npz`` -> [(scene_id, path)]."""
    roots = [maps_dir / split] if split and (maps_dir / split).is_dir() else [maps_dir]
    out = []
    for root in roots:
        for p in sorted(root.glob("[0-9][0-9][0-9][0-9][0-9][0-9]/csl/*.npz")):
            out.append((int(p.parent.parent.name), p))
    if not out:
        raise FormatError("no encoded maps here (expected [SPLIT/]SCENE/csl/IM_K.npz, as `cslpose encode` writes)",
                      path=maps_dir)
    return out


def infer_from_maps(maps_dir: Path, dataset: Path, split: str, cfg: InferConfig, *, use_depth: bool = False,
                    shard: tuple[int, int] | None = None,
                    clouds: dict[int, SurfaceCloud] | None = None) -> Iterator[tuple[list[Estimate], list[Skip]]]:
    """Decode every encoded NPZ under ``maps_dir`` (one estimate each, score 1), image by image.

    Cameras (and depth with ``use_depth``) come from ``dataset/split``. Yields per image
    (estimates, skips); the per-image time is the decoding time.
    """
    files = find_map_files(maps_dir, split)
    by_image: dict[tuple[int, int], list[tuple[int, Path]]] = {}
    for scene_id, p in files:
        im_str, k_str = p.stem.split("_")
        by_image.setdefault((scene_id, int(im_str)), []).append((int(k_str), p))
    cams = SplitCameras(dataset, split)
    for scene_id, im_id in _shard_keys(by_image, shard):
        cam = cams.get(scene_id, im_id, "the maps")
        t0 = time.perf_counter()
        depth = None
        if use_depth:
            depth = bop.read_depth(bop.image_path(dataset, split, scene_id, im_id, "depth"), cam.depth_scale)
        ests, skips = [], []
        for k, p in sorted(by_image[(scene_id, im_id)]):
            m = maps.read_encoded(p)
            uv = pixel_grid(tuple(int(v) for v in m.bbox))
            d = sample_depth(depth, uv) if depth is not None else None
            try:
                dec = decode_instance(m.star, m.dash, m.mask, uv, cam.K, m.sym, cfg, depth=d,
                                      cloud=(clouds or {}).get(m.obj_id))
            except GeometryError as err:
                skips.append(Skip(scene_id, im_id, m.obj_id, k, str(err)))
                continue
            ests.append(_estimate(scene_id, im_id, m.obj_id, k, 1.0, dec, cfg, dec.timings))
        elapsed = time.perf_counter() - t0
        for e in ests:
            e.time = elapsed
        yield ests, skips


def output_stem(method: str, *, dataset: Path | None = None, split: str = "test", image: Path | None = None) -> str:
    """The name every output of one infer run starts with (before any shard): ``METHOD_DATASET-SPLIT``
    for a split (DATASET the folder's name, SPLIT the BOP split without its type, each '_' as '-'),
    else ``METHOD_IMAGE-image`` for one image (IMAGE its file name without the suffix, '_' as '-'),
    else METHOD. No '_' allowed in METHOD (BOP splits the results file name at the first '_')."""
    if dataset is not None:
        return f"{method}_{Path(dataset).resolve().name.replace('_', '-')}-{split.split('_')[0]}"
    if image is not None:
        return f"{method}_{Path(image).stem.replace('_', '-')}-image"
    return method


def results_name(dataset: Path, split: str, method: str = "csl") -> str:
    """BOP results file name ``METHOD_DATASET-SPLIT.csv`` (no '_' allowed in METHOD). SPLIT is the
    BOP split without its type, as the BOP toolkit and site expect: folder test_primesense of T-LESS
    -> ``csl_tless-test.csv``."""
    return output_stem(method, dataset=dataset, split=split) + ".csv"


@dataclass(frozen=True)
class InferOutputs:
    """The files of one ``cslpose infer`` run, named here and nowhere else (docs/formats.md).

    folder: the --out folder; base: :func:`output_stem`; split: the split (the maps' folder);
    shard: (K, N) of ``--shard K/N``, which every output but the detector's detections carries
    (``_shardKofN``: the shards of a split run side by side into one folder).
    """

    folder: Path
    base: str
    split: str = "test"
    shard: tuple[int, int] | None = None

    @classmethod
    def of(cls, folder: Path, method: str, *, dataset: Path | None = None, split: str = "test",
           image: Path | None = None, shard: tuple[int, int] | None = None) -> "InferOutputs":
        """The outputs of a run on ``dataset``'s split (when given), else on ``image``."""
        return cls(Path(folder), output_stem(method, dataset=dataset, split=split, image=image), split, shard)

    @property
    def stem(self) -> str:
        """``base`` plus the shard: ``METHOD_DATASET-SPLIT[_shardKofN]``."""
        return self.base if self.shard is None else f"{self.base}_shard{self.shard[0]}of{self.shard[1]}"

    @property
    def csv(self) -> Path:
        """The BOP results CSV."""
        return self.folder / f"{self.stem}.csv"

    @property
    def poses(self) -> Path:
        """Every pose with its covariance, and every skip (``ResultsWriter``)."""
        return self.folder / f"{self.stem}.poses.json"

    @property
    def progress(self) -> Path:
        """A split's finished images, so that a rerun continues (``resume.ProgressLog``)."""
        return self.folder / f"{self.stem}.progress.jsonl"

    @property
    def lock(self) -> Path:
        """Held while the run writes (``fileio.output_lock``), beside the progress file."""
        return self.folder / f".{self.stem}.lock"

    @property
    def detections(self) -> Path:
        """What ``--detector`` found (the whole split or image: no shard)."""
        return self.folder / f"{self.base}.detections.json"

    @property
    def maps(self) -> Path:
        """The root of ``--save-maps``'s NPZ files (``SCENE/csl/IM_K.npz`` under it)."""
        return self.folder / "maps" / self.split

    @property
    def vis(self) -> Path:
        """The folder of ``--vis``'s overlays (``SCENE_IM.png``)."""
        return self.folder / "vis"


def check_camera(K: np.ndarray, source: str) -> np.ndarray:
    try:
        return check_K(K)
    except CslposeError as err:
        raise FormatError(str(err), path=source) from None


class ResultsWriter:
    """Streams a split's results, image by image in (scene, image) order, into the BOP results CSV
    and the poses.json beside it, so memory does not grow with the number of images.

    Both are written to temporary files and renamed by :meth:`commit` (nothing appears before, and
    :meth:`abort` leaves nothing); poses.json is ``{"schema": "cslpose.poses/1", "estimates":
    [...], "skipped": [...]}`` with one estimate per line. Kept in memory: the skips, counts and
    the per-stage timing sums. ``keep``: also keep the estimates (for overlays).
    """

    def __init__(self, csv_path: Path, poses_path: Path, keep: bool = False):
        import tempfile

        self.csv_path, self.poses_path = Path(csv_path), Path(poses_path)
        self._files = []
        with self._writing():
            self.csv_path.parent.mkdir(parents=True, exist_ok=True)
            for final in (self.csv_path, self.poses_path):
                fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=".tmp", dir=final.parent)
                self._files.append((open(fd, "w", encoding="utf-8"), Path(tmp), final))
            self._csv, self._poses = self._files[0][0], self._files[1][0]
            self._csv.write(bop.RESULTS_HEADER + "\n")
            self._poses.write('{"schema": "cslpose.poses/1", "estimates": [\n')
        self.count, self.skips, self.kept = 0, [], [] if keep else None
        self.timing_sums: dict[str, list[float]] = {}  # stage -> [sum s, count]

    def add(self, ests: list[Estimate], skips: list[Skip]) -> None:
        """One image's estimates (any order: written sorted by obj_id, then score high to low) and
        skips. A failed write (e.g. a full disk) removes the temporary files and raises WriteError."""
        with self._writing():
            ests = sorted(ests, key=lambda e: (e.scene_id, e.im_id, e.obj_id, -e.score))
            rows = [bop.PoseEstimate(e.scene_id, e.im_id, e.obj_id, e.score, e.R, e.t, e.time) for e in ests]
            self._csv.write(bop.format_results(rows, header=False))
            for e in ests:
                self._poses.write(("" if self.count == 0 else ",\n") + json.dumps(e.as_dict()))
                self.count += 1
                for k, v in e.timings.items():
                    acc = self.timing_sums.setdefault(k, [0.0, 0])
                    acc[0] += v
                    acc[1] += 1
            self.skips += skips
            if self.kept is not None:
                self.kept += ests

    @contextlib.contextmanager
    def _writing(self):
        """An OSError in the block removes the temporary files and becomes a WriteError."""
        try:
            yield
        except OSError as err:
            self.abort()
            raise write_error(self.csv_path, err) from None

    def commit(self) -> None:
        with self._writing():
            self._poses.write("\n], \"skipped\": [\n" + ",\n".join(json.dumps(s.as_dict()) for s in self.skips)
                              + "\n]}\n")
            for f, _, _ in self._files:
                f.close()
            for _, tmp, final in self._files:
                os.chmod(tmp, file_mode())
                os.replace(tmp, final)

    def abort(self) -> None:
        for f, tmp, _ in self._files:
            with contextlib.suppress(OSError):  # closing flushes, which fails again on a full disk
                f.close()
            tmp.unlink(missing_ok=True)

    def mean_ms(self) -> dict[str, float]:
        """Mean time per detection of each stage that ran (crop, network, destar, pnp, refine, verify), ms."""
        stages = ("crop", "network", "destar", "pnp", "refine", "verify")
        return {k: 1e3 * self.timing_sums[k][0] / self.timing_sums[k][1] for k in stages
                if self.timing_sums.get(k, [0, 0])[1]}
