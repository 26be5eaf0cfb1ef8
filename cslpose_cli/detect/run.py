"""Running a trained detector: a run folder -> BOP default detections for images or a split.

``load_detector(RUN)`` reads ``RUN/run.json`` and ``RUN/detector/checkpoint.pt`` (see
:mod:`.train`); ``detect_image`` turns one image into detections in the BOP default-detection
form (:class:`cslpose_cli.bop.Detection`: bbox [x, y, w, h] in the image's pixels, the centre
score, the visible mask as COCO RLE, the image's detection time in
seconds); ``detect_split`` does every image of a split, skipping (and reporting) the images that
cannot be read or whose size is not the camera's. ``run_detector`` picks one of the two (for
``cslpose detect`` and ``infer --detector``); ``record_skipped`` lists the skipped images beside
the detections.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import torch

from .. import bop
from ..errors import FormatError
from ..training.run_folder import read_run_info
from .data import STRIDE, image_folder, input_height, prepare_input
from .model import DenseDetector, decode
from .train import NAME, RUN_SCHEMA, read_detector_checkpoint, saved_detect_config

#: Default score threshold and detections per image of ``cslpose detect`` (COCO scoring wants the low ones too).
THRESHOLD, TOP_K = 0.05, 100


@dataclass
class LoadedDetector:
    """A trained detector: the network (eval mode), its categories (obj_ids in channel order), the
    input width, and how far training got."""

    model: DenseDetector
    categories: list[int]
    input_width: int
    step: int
    finished: bool
    device: torch.device


def load_detector(run_dir: str | Path, device: str | None = None, threads: int = 0) -> LoadedDetector:
    """Load ``run_dir`` (a detector run folder); FormatError when it is not one or a file is damaged."""
    run_dir = Path(run_dir)
    read_run_info(run_dir, RUN_SCHEMA, "detector run")
    if threads > 0:
        torch.set_num_threads(threads)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cfg = saved_detect_config(run_dir)
    ckpt = read_detector_checkpoint(run_dir / NAME / "checkpoint.pt")
    model = DenseDetector(cfg.model, len(ckpt["categories"]), ckpt.get("encoder"))
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise FormatError(f"weights do not fit the run's config.yaml ({str(err).splitlines()[0]})",
                          path=run_dir / NAME / "checkpoint.pt") from None
    model.to(dev).eval()
    return LoadedDetector(model, [int(c) for c in ckpt["categories"]], cfg.model.input_width,
                          int(ckpt["step"]), bool(ckpt["finished"]), dev)


def detect_image(det: LoadedDetector, image: np.ndarray, *, scene_id: int = 0, im_id: int = 0,
                 threshold: float = THRESHOLD, top_k: int = TOP_K, objects: set[int] | None = None
                 ) -> list[bop.Detection]:
    """Detections of one image ((H, W, 3) RGB or (H, W) grey uint8), best first; ``objects``: keep only these."""
    t0 = time.perf_counter()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    if h < 8 or w < 8:
        raise FormatError(f"image of {w} x {h} pixels is too small to detect in")
    x = torch.from_numpy(prepare_input(gray, det.input_width))[None].to(det.device)
    with torch.no_grad():
        out = det.model(x)
    rows = int(np.ceil(h * det.input_width / w / STRIDE))
    raw = decode(out, top_k=top_k, threshold=threshold, rows=rows)[0]
    raw = [r for r in raw if objects is None or det.categories[r.category] in objects]
    scale = det.input_width / w
    masks = _masks(out["probs"][0], sorted({r.category for r in raw}), w, h, det.input_width)
    from pycocotools import mask as mask_util

    rles = {c: mask_util.encode(np.asfortranarray(m.astype(np.uint8))) for c, m in masks.items()}
    dets = []
    for r in raw:
        bx, by, bw, bh = (v / scale for v in r.box)
        x0, y0, x1, y1 = max(bx, 0.0), max(by, 0.0), min(bx + bw, w), min(by + bh, h)
        if x1 - x0 < 1 or y1 - y0 < 1:
            continue
        seg = _rle_in_box(rles[r.category], (x0, y0, x1, y1), h, w)
        dets.append(bop.Detection(scene_id, im_id, det.categories[r.category], round(r.score, 5),
                                  tuple(round(v, 2) for v in (x0, y0, x1 - x0, y1 - y0)), seg, 0.0))
    elapsed = time.perf_counter() - t0
    for d in dets:
        d.time = round(elapsed, 4)
    return dets


def _masks(probs: torch.Tensor, cats: list[int], w: int, h: int, input_width: int) -> dict[int, np.ndarray]:
    """Per category index: the (H, W) bool visible mask of the image (probability > 0.5)."""
    hi = input_height(w, h, input_width)
    scale = input_width / w
    out = {}
    for c in cats:
        m = probs[c].float().cpu().numpy() - 0.5
        m = cv2.resize(m, (input_width, hi), interpolation=cv2.INTER_LINEAR)  # cells -> input pixels
        m = m[: int(round(h * scale)), :]
        out[c] = cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) > 0.0
    return out


def _rle_in_box(category_rle: dict, box: tuple[float, float, float, float], h: int, w: int) -> dict:
    """COCO RLE {size: [h, w], counts: str} of a category's mask inside ``box`` (x0, y0, x1, y1 px;
    the whole box where that is empty), by run-length intersection (no full-size array per detection)."""
    from pycocotools import mask as mask_util

    x0, y0, x1, y1 = int(np.floor(box[0])), int(np.floor(box[1])), int(np.ceil(box[2])), int(np.ceil(box[3]))
    inside = mask_util.frPyObjects(np.array([[x0, y0, x1 - x0, y1 - y0]], np.float64), h, w)[0]
    rle = mask_util.merge([category_rle, inside], intersect=True)
    if mask_util.area(rle) == 0:
        rle = inside
    return {"size": [int(v) for v in rle["size"]], "counts": rle["counts"].decode("ascii")}



@dataclass
class Skipped:
    """An image ``detect_split`` could not use, and why."""

    scene_id: int
    im_id: int
    path: str
    reason: str

    def as_dict(self) -> dict:
        return {"scene_id": self.scene_id, "image_id": self.im_id, "path": self.path, "reason": self.reason}


def split_images(dataset: str | Path, split: str) -> list[tuple[int, int, Path]]:
    """(scene_id, im_id, image path) of every image of a split (ids from scene_camera.json, else the files)."""
    out = []
    scenes = bop.scene_ids(dataset, split)
    if not scenes:
        raise FormatError(f"split {split!r} has no scene folders", path=Path(dataset) / split)
    for scene_id in scenes:
        sd = bop.scene_dir(dataset, split, scene_id)
        folder = image_folder(dataset, split, scene_id)
        if (sd / "scene_camera.json").is_file():
            im_ids = sorted(bop.read_scene_camera(sd / "scene_camera.json"))
        else:
            im_ids = sorted(int(p.stem) for p in (sd / folder).glob("*.*") if p.stem.isdigit())
        out += [(scene_id, i, bop.image_path(dataset, split, scene_id, i, folder)) for i in im_ids]
    return out


def detect_split(det: LoadedDetector, dataset: str | Path, split: str, *, threshold: float = THRESHOLD,
                 top_k: int = TOP_K, objects: set[int] | None = None, skipped: list[Skipped] | None = None
                 ) -> Iterator[list[bop.Detection]]:
    """The detections of each image of a split, one list per image. An unreadable image, or one whose
    size is not camera.json's, is appended to ``skipped`` (with its reason) and gets an empty list;
    without ``skipped`` it is an error."""
    cam_path = Path(dataset) / "camera.json"
    size = None
    if cam_path.is_file():
        cam = bop.read_camera(cam_path)
        size = (cam.width, cam.height)
    for scene_id, im_id, path in split_images(dataset, split):
        try:
            img = bop.read_image(path)
            if size is not None and (img.shape[1], img.shape[0]) != size:
                raise FormatError(f"image is {img.shape[1]} x {img.shape[0]}, camera.json says {size[0]} x {size[1]}",
                                  path=path)
            yield detect_image(det, img, scene_id=scene_id, im_id=im_id, threshold=threshold, top_k=top_k,
                               objects=objects)
        except FormatError as err:
            if skipped is None:
                raise
            skipped.append(Skipped(scene_id, im_id, str(path), str(err)))
            yield []


def run_detector(det: LoadedDetector, *, image: Path | None, dataset: Path | None, split: str, threshold: float,
                 top_k: int, objects: set[int] | None,
                 track: Callable[..., Iterator] | None = None) -> tuple[list[bop.Detection], list[Skipped]]:
    """The detections of one image (``image``) or of every image of a split (``dataset``, which wins
    when both are given; scene_id and image_id 0 for one image), and the split's skipped images
    (``detect_split``; none for one image, whose read errors raise). ``track(items, description,
    total)``: a progress bar over the split's images. FormatError when neither is given."""
    if dataset is not None:
        skipped: list[Skipped] = []
        per_image = detect_split(det, dataset, split, threshold=threshold, top_k=top_k, objects=objects,
                                 skipped=skipped)
        if track is not None:
            per_image = track(per_image, "detecting", total=len(split_images(dataset, split)))
        return [d for ds in per_image for d in ds], skipped
    if image is None:
        raise FormatError("give an IMAGE or --dataset DATASET (see cslpose detect --help)")
    return detect_image(det, bop.read_image(image), threshold=threshold, top_k=top_k, objects=objects), []


def record_skipped(out: Path, skipped: list[Skipped], strict: bool, warn: Callable[[str], None]) -> None:
    """Warn about the skipped images (the first 10) and list them all in ``OUT.skipped.json`` beside
    the detections file ``out`` (atomic); with ``strict`` raise FormatError instead of writing."""
    if not skipped:
        return
    for s in skipped[:10]:
        warn(f"skipped scene {s.scene_id} image {s.im_id}: {s.reason}")
    if strict:
        raise FormatError(f"{len(skipped)} image(s) could not be used (--strict)", path=skipped[0].path)
    from ..fileio import write_text_atomic

    side = out.with_name(out.stem + ".skipped.json")
    write_text_atomic(side, json.dumps([s.as_dict() for s in skipped], indent=1))
    warn(f"{len(skipped)} image(s) skipped, see {side}")
