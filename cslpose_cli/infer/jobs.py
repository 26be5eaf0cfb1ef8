"""What ``infer`` works on: the images (a split's, with their cameras, or one image), their
detections (checked, the best N kept), the depth that goes with them, shards of a split.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import bop
from ..errors import CslposeError, FormatError
from ..geometry.camera import check_K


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
    #: --categories pose: per detection index, its candidate categories (obj_id, score), best first
    candidates: dict[int, list[tuple[int, float]]] | None = None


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


def shard_keys(keys, shard: tuple[int, int] | None) -> list:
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
    for scene_id, im_id in shard_keys(by_image, shard):
        cam = cams.get(scene_id, im_id, "detections")
        img = bop.image_path(dataset, split, scene_id, im_id, "rgb")
        if not img.exists():
            gray = bop.image_path(dataset, split, scene_id, im_id, "gray")
            img = gray if gray.exists() else img
        depth = bop.image_path(dataset, split, scene_id, im_id, "depth") if use_depth else None
        jobs.append(ImageJob(scene_id, im_id, img, cam.K, depth, cam.depth_scale, by_image[(scene_id, im_id)], size))
    return jobs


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


def check_camera(K: np.ndarray, source: str) -> np.ndarray:
    try:
        return check_K(K)
    except CslposeError as err:
        raise FormatError(str(err), path=source) from None
