"""COCO average precision of 2D detections on a BOP split with ground truth (pycocotools' COCOeval).

Ground truth: every instance of scene_gt.json with its visible box ``bbox_visib`` from
scene_gt_info.json (and its mask_visib/ mask for segm). Instances less visible than
``min_visib_fract`` (BOP's rule for test targets: 0.1) are "crowd" regions: a detection on one is
neither a hit nor a false positive. AP is COCO's: mean over IoU 0.50:0.05:0.95 and 101 recall
points, maxDets 100, all areas; AP50 and AP75 at one IoU; per category the same from the
precision array. Only images that the detections or the split hold are scored: with ``images``
given, exactly those.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Iterable

import numpy as np

from .. import bop


def gt_coco(dataset: str | Path, split: str, *, images: set[tuple[int, int]] | None = None, segm: bool = False,
            min_visib_fract: float = 0.1) -> dict:
    """The split's ground truth as a COCO dataset dict (image id = scene_id * 1,000,000 + im_id); each
    annotation also carries the instance's ``visib_fract`` (pycocotools ignores it)."""
    imgs, anns, cats = [], [], set()
    cam = Path(dataset) / "camera.json"
    size = (bop.read_camera(cam).width, bop.read_camera(cam).height) if cam.is_file() else None
    for scene_id in bop.scene_ids(dataset, split):
        sd = bop.scene_dir(dataset, split, scene_id)
        gts = bop.read_scene_gt(sd / "scene_gt.json")
        infos = bop.read_scene_gt_info(sd / "scene_gt_info.json")
        for im_id in sorted(gts):
            if images is not None and (scene_id, im_id) not in images:
                continue
            image_id = coco_image_id(scene_id, im_id)
            image = {"id": image_id}
            if segm:  # RLE decoding needs the image size
                w, h = size or bop.image_size(bop.image_path(dataset, split, scene_id, im_id, "rgb"))
                image.update(width=w, height=h)
            imgs.append(image)
            for gt_id, (gt, info) in enumerate(zip(gts[im_id], infos.get(im_id, []))):
                cats.add(gt.obj_id)
                x, y, w, h = (float(v) for v in info.bbox_visib)
                if w <= 0 or h <= 0:
                    continue
                ann = {"id": len(anns) + 1, "image_id": image_id, "category_id": gt.obj_id, "bbox": [x, y, w, h],
                       "area": w * h, "iscrowd": int(info.visib_fract < min_visib_fract),
                       "visib_fract": float(info.visib_fract)}
                if segm:
                    m = bop.read_mask(bop.mask_path(dataset, split, scene_id, im_id, gt_id, visib=True))
                    ann["segmentation"], ann["area"] = bop.encode_rle(m), float(m.sum())
                anns.append(ann)
    return {"images": imgs, "annotations": anns, "categories": [{"id": c} for c in sorted(cats)]}


def coco_image_id(scene_id: int, im_id: int) -> int:
    return int(scene_id) * 1_000_000 + int(im_id)


def coco_ap(gt: dict, detections: Iterable[bop.Detection], *, segm: bool = False) -> dict:
    """{"AP", "AP50", "AP75", "per_object": {obj_id: {"AP", "AP50", "AP75", "instances"}}, "detections",
    "instances"} for ``iouType`` bbox (or segm: every detection needs a segmentation)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    known = {im["id"] for im in gt["images"]}
    dts = []
    for d in detections:
        image_id = coco_image_id(d.scene_id, d.im_id)
        if image_id not in known:
            continue
        e = {"image_id": image_id, "category_id": int(d.obj_id), "score": float(d.score), "bbox": list(d.bbox)}
        if segm:
            e["segmentation"] = d.segmentation
        dts.append(e)
    instances = sum(1 for a in gt["annotations"] if not a["iscrowd"])
    per_cat = {c["id"]: sum(1 for a in gt["annotations"] if a["category_id"] == c["id"] and not a["iscrowd"])
               for c in gt["categories"]}
    empty = {"AP": 0.0, "AP50": 0.0, "AP75": 0.0}
    if not dts or not instances:
        return {**empty, "per_object": {str(c): {**empty, "instances": n} for c, n in per_cat.items()},
                "detections": len(dts), "instances": instances}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
        coco_gt = COCO()
        coco_gt.dataset = {**gt, "annotations": [dict(a) for a in gt["annotations"]]}
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(dts)
        ev = COCOeval(coco_gt, coco_dt, "segm" if segm else "bbox")
        ev.params.imgIds = sorted(known)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    prec = ev.eval["precision"]  # (T iou, R recall, K category, A area, M maxDets)

    def ap(p: np.ndarray) -> float:
        p = p[p > -1]
        return float(p.mean()) if p.size else 0.0

    per_object = {}
    for k, cat in enumerate(ev.params.catIds):
        per_object[str(cat)] = {"AP": ap(prec[:, :, k, 0, -1]), "AP50": ap(prec[0, :, k, 0, -1]),
                                "AP75": ap(prec[5, :, k, 0, -1]), "instances": per_cat.get(cat, 0)}
    return {"AP": float(ev.stats[0]), "AP50": float(ev.stats[1]), "AP75": float(ev.stats[2]),
            "per_object": per_object, "detections": len(dts), "instances": instances}


def score_detections(path: Path, dataset: str | Path, split: str, out_dir: Path | None) -> tuple[dict, Path]:
    """COCO AP of a detections JSON (BOP default-detection form) on a split: "bbox", and "segm"
    too when every detection has a segmentation (each :func:`coco_ap`'s dict), with the inputs'
    paths. Written to ``{stem}_coco.json`` in ``out_dir`` (default: beside the detections), atomically.
    Returns (the scores, that file)."""
    import json

    from ..fileio import write_text_atomic

    dets = bop.read_detections(path)
    segm = bool(dets) and all(d.segmentation is not None for d in dets)
    scores = {"detections_file": str(path), "dataset": str(dataset), "split": split}
    for kind in ("bbox", "segm") if segm else ("bbox",):
        scores[kind] = coco_ap(gt_coco(dataset, split, segm=kind == "segm"), dets, segm=kind == "segm")
    target = (out_dir or path.parent) / f"{path.stem}_coco.json"
    target.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(target, json.dumps(scores, indent=1))
    return scores, target
