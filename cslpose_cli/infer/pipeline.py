"""One image through the pipeline (crops, network, decode: :func:`infer_image`), and
``--from-maps`` (given star/dash maps decoded without a network: :func:`infer_from_maps`).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .. import bop, maps
from ..errors import FormatError, GeometryError
from ..geometry.camera import pixel_grid
from ..geometry.refine import SurfaceCloud
from .categories import candidate_detections, category_probabilities, choose
from .decode import InferConfig, decode_instance, sample_depth, sample_mask
from .jobs import ImageJob, SplitCameras, check_detection, detector_time, find_map_files, read_job_images, shard_keys
from .predictor import NetworkPredictor, crop_detection
from .results import Estimate, Skip, make_estimate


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
    candidates = job.candidates or {}
    icp = depth is not None and cfg.refine == "icp"  # which category model (categories.CATEGORY_MODEL)
    for k, det in job.detections:
        reason = check_detection(det, W, H)
        if reason is None and det.obj_id not in predictor.obj_ids and not candidates.get(k):
            reason = f"object {det.obj_id} has no network (objects: {predictor.obj_ids})"
        if reason:
            skips.append(Skip(job.scene_id, job.im_id, det.obj_id, k, reason))
        else:
            usable.append((k, det))
    for b in range(0, len(usable), cfg.batch_size):
        batch = usable[b:b + cfg.batch_size]
        t0 = time.perf_counter()
        crops = [crop_detection(gray, det, predictor.input_size, predictor.output_size) for _, det in batch]
        # Every candidate category of a box (one without candidates: its own) on the box's crop.
        pairs = [(j, cand) for j, (k, det) in enumerate(batch) for cand in candidate_detections(det, candidates.get(k))]
        t1 = time.perf_counter()
        outs = predictor.predict(np.stack([crops[j][0] for j, _ in pairs]), [cand.obj_id for _, cand in pairs])
        t2 = time.perf_counter()
        decoded: dict[int, list] = {}
        for (j, cand), out in zip(pairs, outs):
            k, det = batch[j]
            _, uv, a = crops[j]
            try:
                dec = _decode(out, det, uv, a, job, predictor.symmetry(cand.obj_id), cfg, depth, H, W,
                              (clouds or {}).get(cand.obj_id))
            except GeometryError as err:
                dec = str(err)
            decoded.setdefault(j, []).append((cand, dec, out))
        for j, options in decoded.items():
            k, det = batch[j]
            tm = {"crop": (t1 - t0) / len(batch), "network": len(options) * (t2 - t1) / len(pairs)}
            for _, dec, _ in options:
                if not isinstance(dec, str):
                    for stage, v in dec.timings.items():
                        tm[stage] = tm.get(stage, 0.0) + v
            found = [(c, None if isinstance(dec, str) else dec) for c, dec, _ in options]
            probs = category_probabilities(found, icp) if k in candidates else [
                None if dec is None else 1.0 for _, dec in found]
            best = choose(probs)
            cand, dec, out = options[max(best, 0)]
            if save_maps is not None:  # the chosen candidate's maps (the first's when none has a pose)
                save_maps(k, replace(det, obj_id=cand.obj_id), out, crops[j][1])
            if best < 0:
                skips.append(Skip(job.scene_id, job.im_id, det.obj_id, k, options[0][1]))
                continue
            if k not in candidates:
                estimates.append(make_estimate(job.scene_id, job.im_id, cand.obj_id, k, cand.score, dec, cfg, tm))
                continue
            category = {"detector": det.obj_id, "candidates": [
                [c.obj_id, round(c.score, 4), None if d is None or d.agreement is None else round(d.agreement, 4)]
                for c, d in found], "probabilities": [None if p is None else round(p, 4) for p in probs]}
            estimates.append(make_estimate(job.scene_id, job.im_id, cand.obj_id, k, cand.score, dec, cfg, tm,
                                           category=category, probability=probs[best]))
            if cfg.all_candidates:  # the others behind the choice (their probability is lower)
                estimates += [make_estimate(job.scene_id, job.im_id, c.obj_id, k, c.score, d, cfg, {},
                                            category=category, probability=p)
                              for (c, d), p in zip(found, probs) if c is not cand and d is not None]
    elapsed = time.perf_counter() - t_start
    total = elapsed + detector_time(job.detections)
    for e in estimates:
        e.time = total
    return estimates, skips


def _decode(out: dict, det: bop.Detection, uv: np.ndarray, a: float, job: ImageJob, spec, cfg: InferConfig,
            depth: np.ndarray | None, H: int, W: int, cloud: SurfaceCloud | None):
    """One network output on a detection's crop -> :class:`Decoded` (GeometryError when no pose)."""
    mask = out["seg"][0] > cfg.seg_threshold
    coords = np.moveaxis(out["star" if "star" in out else "xyz"], 0, -1)
    dash = np.moveaxis(out["dash"], 0, -1) if "dash" in out else None
    Wm = np.moveaxis(out["w"], 0, -1).reshape(*mask.shape, 2, 2)
    info = np.einsum("...ki,...kj->...ij", Wm, Wm) + 1e-6 * np.eye(2)
    d = sample_depth(depth, uv) if depth is not None else None
    dinfo = out["depth_w"][0] ** 2 + 1e-6 if "depth_w" in out else None
    if det.segmentation is not None and cfg.use_det_masks:
        mask &= sample_mask(bop.decode_rle(det.segmentation, (H, W)), uv)
    return decode_instance(coords, dash, mask, uv, job.K, spec, cfg, info=info, depth=d, depth_info=dinfo,
                           pixel_size=a, cloud=cloud)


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
    for scene_id, im_id in shard_keys(by_image, shard):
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
            ests.append(make_estimate(scene_id, im_id, m.obj_id, k, 1.0, dec, cfg, dec.timings))
        elapsed = time.perf_counter() - t0
        for e in ests:
            e.time = elapsed
        yield ests, skips
