"""Detections made from ground truth (for tests, the demo and the benchmark).

A stand-in for a 2D detector with known quality: every GT instance whose visible fraction is at
least ``min_visib_fract`` gets a box: its visible box (``bbox_visib``, what a detector sees) with
the centre moved by N(0, jitter * size) per axis and the size scaled by exp(N(0, jitter)), clipped
to the image. The score is the visible fraction (more visible = more confident), the time 0. When
the dataset has a models_info.json (models/ or models_eval/), an object it lacks is an error, as
in ``encode``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import bop
from .errors import FormatError


def gt_detections(dataset: str | Path, split: str, *, jitter: float = 0.0, min_visib_fract: float = 0.1,
                  seed: int = 0) -> list[bop.Detection]:
    """Detections from ``scene_gt.json`` + ``scene_gt_info.json`` of every scene of a split.

    Deterministic for a seed; boxes in pixels [x, y, w, h] of the original image.
    """
    rng = np.random.default_rng(seed)
    info_path = next((Path(dataset) / sub / "models_info.json" for sub in ("models", "models_eval")
                      if (Path(dataset) / sub / "models_info.json").is_file()), None)
    known = set(bop.read_models_info(info_path)) if info_path is not None else None
    cam_path = Path(dataset) / "camera.json"
    size = (bop.read_camera(cam_path).width, bop.read_camera(cam_path).height) if cam_path.exists() else None
    dets = []
    for scene_id in bop.scene_ids(dataset, split):
        sd = bop.scene_dir(dataset, split, scene_id)
        gts = bop.read_scene_gt(sd / "scene_gt.json")
        infos = bop.read_scene_gt_info(sd / "scene_gt_info.json")
        for im_id in sorted(gts):
            width, height = size or bop.image_size(bop.image_path(dataset, split, scene_id, im_id, "rgb"))
            for gt, info in zip(gts[im_id], infos.get(im_id, [])):
                if known is not None and gt.obj_id not in known:
                    raise FormatError(f"object {gt.obj_id} (scene {scene_id}, image {im_id}) is not in "
                                          "models_info.json", path=info_path)
                if info.visib_fract < min_visib_fract or info.bbox_visib[2] <= 0:
                    continue
                box = jitter_box(info.bbox_visib, jitter, rng, width, height)
                if box is None:
                    continue
                dets.append(bop.Detection(scene_id, im_id, gt.obj_id, round(float(info.visib_fract), 4), box,
                                          None, 0.0))
    return dets


def jitter_box(bbox, jitter: float, rng: np.random.Generator, width: int, height: int
               ) -> tuple[float, float, float, float] | None:
    """A BOP box [x, y, w, h] px with its centre moved by N(0, jitter * size) per axis and its size
    scaled by exp(N(0, jitter)), clipped to the width x height image and rounded to 0.01 px; None
    when less than a pixel is left."""
    x, y, w, h = (float(v) for v in bbox)
    cx, cy = x + w / 2 + rng.normal(0, jitter * w), y + h / 2 + rng.normal(0, jitter * h)
    w, h = w * np.exp(rng.normal(0, jitter)), h * np.exp(rng.normal(0, jitter))
    x0, y0 = max(cx - w / 2, 0.0), max(cy - h / 2, 0.0)
    x1, y1 = min(cx + w / 2, width), min(cy + h / 2, height)
    if x1 - x0 < 1 or y1 - y0 < 1:
        return None
    return tuple(float(round(v, 2)) for v in (x0, y0, x1 - x0, y1 - y0))
