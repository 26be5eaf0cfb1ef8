"""``render-gt --dataset DATASET --split SPLIT``: what an existing BOP split is missing.

For a split with images, scene_camera.json and scene_gt.json (T-LESS train_pbr or test, or ours)
this computes whichever of mask/, mask_visib/, scene_gt_info.json, the object-coordinate maps
(obj_coords/) and DATASET/test_targets_bop19.json (test splits) are absent, by the BOP toolkit's
rules (:mod:`cslpose_cli.render.gtinfo`). Existing BOP files are never replaced unless
``overwrite``. The scene depth for visibility is the split's depth/ image, as in the toolkit; a
split without depth images uses the depth rendered from all its GT instances instead.

An image whose own files cannot be used (its depth or rgb/gray image unreadable, missing from a
folder that has the others, or not camera.json's size) is skipped unless ``strict``: none of its
outputs are written, a ``SCENE/.cslpose_records/{im_id:06d}.skipped.json`` says why, its
scene_gt_info entry and test targets are left out (the BOP files stay consistent), and
``SPLIT/render_skipped.json`` lists every skip of the split. A rerun retries skipped images and
completes the scene files once they succeed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .. import bop
from ..errors import FormatError
from ..fileio import write_text_atomic
from ..maps import objcoords_path, write_objcoords
from .. import batch
from . import gtinfo
from .renderer import PIXEL_CONVENTIONS, Renderer

TARGETS_NAME = "test_targets_bop19.json"
SKIPPED_NAME = "render_skipped.json"


@dataclass
class ImageJob:
    """One image to complete: which outputs to write."""

    scene_id: int
    im_id: int
    masks: bool
    masks_visib: bool
    obj_coords: bool
    info: bool  # compute the scene_gt_info entries (scene_gt_info.json missing or overwritten)


@dataclass
class DatasetPlan:
    dataset: Path
    split: str
    models_dir: Path
    width: int
    height: int
    delta: float
    pixel_convention: str
    overwrite: bool
    jobs: list[ImageJob]
    scenes_info: list[int]  # scenes whose scene_gt_info.json this run writes
    images_per_scene: dict[int, list[int]] = field(default_factory=dict)
    write_targets: bool = False
    already_complete: int = 0  # images with nothing to do
    targets_written: bool = False
    strict: bool = False
    bad_images: list[dict] = field(default_factory=list)  # skipped by this run: {scene_id, im_id, path, reason}


def _image_size(dataset: Path, split: str, camera: Path | None) -> tuple[int, int]:
    """Image size from --camera, else DATASET/camera.json, else the split's first image."""
    path = camera if camera is not None else dataset / "camera.json"
    if camera is not None or path.exists():
        cam = bop.read_camera(path)
        return cam.width, cam.height
    for scene_id in bop.scene_ids(dataset, split):
        for kind in ("rgb", "gray", "depth"):
            folder = bop.scene_dir(dataset, split, scene_id) / kind
            files = sorted(folder.glob("[0-9]*.*")) if folder.is_dir() else []
            if files:
                h, w = bop.read_image(files[0]).shape[:2] if kind != "depth" else bop.read_depth(files[0], 1.0).shape
                return w, h
    raise FormatError("no camera.json and no images to take the image size from; pass --camera "
                      "(e.g. DATASET/camera_primesense.json for T-LESS)", path=dataset / "camera.json")


def plan_dataset(dataset: str | Path, split: str, *, models_dir: str | Path | None = None,
                 delta: float = gtinfo.DEFAULT_DELTA, pixel_convention: str = "opencv", obj_coords: bool = True,
                 targets: bool | None = None, overwrite: bool = False, shard: tuple[int, int] = (1, 1),
                 camera: str | Path | None = None, strict: bool = False) -> DatasetPlan:
    """Find what is missing. ``targets``: write test_targets_bop19.json (default: when the split's
    name starts with "test" and the file is missing). ``strict``: an unusable image is an error
    instead of a skip."""
    dataset = Path(dataset)
    if pixel_convention not in PIXEL_CONVENTIONS:
        raise FormatError(f"pixel convention must be one of {PIXEL_CONVENTIONS}", entry="--pixel-convention")
    models_dir = Path(models_dir) if models_dir is not None else dataset / "models"
    width, height = _image_size(dataset, split, Path(camera) if camera is not None else None)
    all_scenes = bop.scene_ids(dataset, split)
    if not all_scenes:
        raise FormatError("no scene folders (000000, 000001, ...) in the split", path=dataset / split)
    used: set[int] = set()
    job_list: list[ImageJob] = []
    scenes_info: list[int] = []
    per_scene: dict[int, list[int]] = {}
    complete = 0
    for index, scene_id in enumerate(all_scenes):
        if not batch.in_shard(index, shard):
            continue
        sdir = bop.scene_dir(dataset, split, scene_id)
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        bop.read_scene_camera(sdir / "scene_camera.json")  # validate early (K shape, numbers)
        for poses in gts.values():
            used.update(g.obj_id for g in poses)
        # a scene_gt_info.json written with skipped images is rewritten once they are retried
        info_missing = overwrite or not (sdir / "scene_gt_info.json").exists() or bool(batch.skip_records(sdir))
        if info_missing:
            scenes_info.append(scene_id)
        have_mask, have_visib = batch.listing(sdir / "mask"), batch.listing(sdir / "mask_visib")
        have_oc = batch.listing(sdir / "obj_coords")
        records = batch.done_images(dataset, split, scene_id)
        per_scene[scene_id] = sorted(gts)
        for im_id in sorted(gts):
            names = [f"{im_id:06d}_{gt_id:06d}" for gt_id in range(len(gts[im_id]))]
            need_m = overwrite or any(n + ".png" not in have_mask for n in names)
            need_v = overwrite or any(n + ".png" not in have_visib for n in names)
            need_o = obj_coords and (overwrite or any(n + ".npz" not in have_oc for n in names))
            need_i = info_missing and im_id not in records
            if need_m or need_v or need_o or need_i:
                job_list.append(ImageJob(scene_id, im_id, need_m, need_v, need_o, info_missing))
            else:
                complete += 1
    batch.load_models(models_dir, sorted(used))  # fail early: missing PLY, id not in models_info, metres
    targets_path = dataset / TARGETS_NAME
    if targets is None:  # also rewritten when an earlier run left images out (skipped)
        had_skips = any(batch.skip_records(bop.scene_dir(dataset, split, s)) for s in all_scenes)
        targets = split.startswith("test") and (overwrite or not targets_path.exists() or had_skips)
    elif targets and targets_path.exists() and not overwrite:
        raise FormatError("exists; pass --overwrite to replace it", path=targets_path)
    return DatasetPlan(dataset, split, models_dir, width, height, float(delta), pixel_convention, overwrite, job_list,
                       scenes_info, per_scene, bool(targets), complete, strict=strict)


_STATE: dict = {}


def _init_worker(models_dir: str, width: int, height: int, pixel_convention: str, dataset: str, split: str,
                 delta: float) -> None:
    models = batch.load_models(models_dir)
    r = Renderer(width, height)
    r_bop = Renderer(width, height, pixel_convention="bop") if pixel_convention == "bop" else None
    for obj_id, m in models.items():
        r.add_model(obj_id, m.mesh)
        if r_bop is not None:
            r_bop.add_model(obj_id, m.mesh)
    _STATE.clear()
    _STATE.update(models=models, renderer=r, renderer_bop=r_bop, dataset=Path(dataset), split=split, delta=delta,
                  width=width, height=height, scenes={})


def _scene(scene_id: int):
    """A worker's cached scene_gt / scene_camera of a scene."""
    cache = _STATE["scenes"]
    if scene_id not in cache:
        cache.clear()
        sdir = bop.scene_dir(_STATE["dataset"], _STATE["split"], scene_id)
        cache[scene_id] = (bop.read_scene_gt(sdir / "scene_gt.json"), bop.read_scene_camera(sdir / "scene_camera.json"))
    return cache[scene_id]


def _scene_depth(job: ImageJob, depth_scale: float) -> np.ndarray | None:
    """The image's measured depth (H, W) mm, or None for a scene without depth/ images. FormatError
    when the image's own files cannot be used: the rgb/gray image or the depth unreadable, missing
    from a folder that has them, or not camera.json's size (masks would not line up)."""
    st = _STATE
    dataset, split, W, H = st["dataset"], st["split"], st["width"], st["height"]
    for kind in ("rgb", "gray"):
        p = bop.image_path(dataset, split, job.scene_id, job.im_id, kind)
        if p.parent.is_dir():
            if not p.exists():
                raise FormatError(f"image not found (the scene's {kind}/ folder has others)", path=p)
            img = bop.read_image(p)
            if img.shape[:2] != (H, W):
                raise FormatError(f"image is {img.shape[1]} x {img.shape[0]} but the camera says {W} x {H}", path=p)
            break
    p = bop.image_path(dataset, split, job.scene_id, job.im_id, "depth")
    if not p.parent.is_dir():
        return None
    depth = bop.read_depth(p, depth_scale)
    if depth.shape != (H, W):
        raise FormatError(f"depth image is {depth.shape[1]} x {depth.shape[0]} but the camera says {W} x {H}", path=p)
    return depth


def complete_image(job: ImageJob) -> tuple[int, int, dict | None]:
    """Compute and write one image's missing outputs (in a worker). Returns (scene_id, im_id, skip):
    skip is None, or {scene_id, im_id, path, reason} when the image's files cannot be used (then
    nothing of it is written; in strict mode that is an error instead)."""
    st = _STATE
    dataset, split, W, H = st["dataset"], st["split"], st["width"], st["height"]
    gts, cams = _scene(job.scene_id)
    poses = gts[job.im_id]
    if job.im_id not in cams:
        raise FormatError(f"image {job.im_id} has GT but no camera entry",
                          path=bop.scene_dir(dataset, split, job.scene_id) / "scene_camera.json")
    cam = cams[job.im_id]
    K = cam.K
    for g in poses:
        if g.obj_id not in st["models"]:
            raise FormatError(f"image {job.im_id}: object {g.obj_id} has no model",
                              path=bop.scene_dir(dataset, split, job.scene_id) / "scene_gt.json")
    skip = batch.skip_path(dataset, split, job.scene_id, job.im_id)
    try:
        scene_depth = _scene_depth(job, cam.depth_scale)
    except FormatError as err:
        if st.get("strict"):
            raise
        rec = {"scene_id": job.scene_id, "im_id": job.im_id, "path": str(err.path), "reason": err.message}
        write_text_atomic(skip, json.dumps(rec))
        return job.scene_id, job.im_id, rec
    renders = gtinfo.render_instances(st["renderer"], K, poses)
    if scene_depth is None:
        scene_depth = gtinfo.scene_depth_from_renders(renders, W, H)
    exact = gtinfo.image_gt(renders, scene_depth, K, st["delta"])
    if st["renderer_bop"] is not None:
        gts_conv = gtinfo.image_gt(gtinfo.render_instances(st["renderer_bop"], K, poses), scene_depth, K, st["delta"])
    else:
        gts_conv = exact
    for gt_id, (g, pose) in enumerate(zip(gts_conv, poses)):
        if job.masks:
            p = bop.mask_path(dataset, split, job.scene_id, job.im_id, gt_id)
            if st_overwrite(p):
                bop.write_mask(p, g.mask)
        if job.masks_visib:
            p = bop.mask_path(dataset, split, job.scene_id, job.im_id, gt_id, visib=True)
            if st_overwrite(p):
                bop.write_mask(p, g.mask_visib)
        if job.obj_coords:
            p = objcoords_path(dataset, split, job.scene_id, job.im_id, gt_id)
            if st_overwrite(p):
                oc = gtinfo.object_coordinates(renders[gt_id], exact[gt_id].mask_visib, K, pose,
                                               st["models"][pose.obj_id].info)
                write_objcoords(p, oc)
    if job.info:
        batch.write_record(batch.record_path(dataset, split, job.scene_id, job.im_id), None, None,
                          [g.info for g in gts_conv])
    skip.unlink(missing_ok=True)
    return job.scene_id, job.im_id, None


def st_overwrite(path: Path) -> bool:
    """Write ``path``? Yes if it is missing or the run overwrites."""
    return _STATE.get("overwrite", False) or not path.exists()


def _finalize_info(plan: DatasetPlan, scene_id: int) -> None:
    """The scene's scene_gt_info.json from its records; skipped images have no entry."""
    infos = {}
    for im_id in plan.images_per_scene[scene_id]:
        if batch.skip_path(plan.dataset, plan.split, scene_id, im_id).exists():
            continue
        infos[im_id] = batch.read_record(batch.record_path(plan.dataset, plan.split, scene_id, im_id))["scene_gt_info"]
    bop.write_scene_gt_info(bop.scene_dir(plan.dataset, plan.split, scene_id) / "scene_gt_info.json", infos)


def _write_targets(plan: DatasetPlan) -> Path | None:
    """Write the split's test targets; None (nothing written) while some scene still lacks its
    scene_gt_info.json (other shards running: the last one to finish writes the file)."""
    targets = []
    scenes = bop.scene_ids(plan.dataset, plan.split)
    if not all((bop.scene_dir(plan.dataset, plan.split, s) / "scene_gt_info.json").exists() for s in scenes):
        return None
    for scene_id in scenes:
        sdir = bop.scene_dir(plan.dataset, plan.split, scene_id)
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        infos = bop.read_scene_gt_info(sdir / "scene_gt_info.json")
        for im_id in sorted(gts):
            if im_id not in infos and batch.skip_path(plan.dataset, plan.split, scene_id, im_id).exists():
                continue  # skipped: no ground truth to score it against
            if im_id not in infos or len(infos[im_id]) != len(gts[im_id]):
                raise FormatError(f"image {im_id}: scene_gt_info does not match scene_gt", path=sdir / "scene_gt_info.json")
            targets += gtinfo.image_targets(scene_id, im_id, gts[im_id], infos[im_id])
    path = plan.dataset / TARGETS_NAME
    bop.write_targets(path, targets)
    return path


def run_dataset(plan: DatasetPlan, workers: int = 1) -> Iterator[tuple[int, int]]:
    """Complete the plan's images (yielding (scene_id, im_id) as each is done), then write the
    scene_gt_info.json of scenes that lacked it, SPLIT/render_skipped.json and, if planned, the
    test targets. Images skipped by this run are appended to ``plan.bad_images``."""
    remaining = {s: 0 for s in plan.scenes_info}
    for j in plan.jobs:
        if j.info:
            remaining[j.scene_id] += 1
    for s, n in remaining.items():
        if n == 0:
            _finalize_info(plan, s)
    init_args = (str(plan.models_dir), plan.width, plan.height, plan.pixel_convention, str(plan.dataset), plan.split,
                 plan.delta)
    work = _Work(plan.overwrite, plan.strict)
    for scene_id, im_id, skip in batch.run_jobs(plan.jobs, work, _init_worker, init_args, workers):
        if skip is not None:
            plan.bad_images.append(skip)
        if scene_id in remaining:
            remaining[scene_id] -= 1
            if remaining[scene_id] == 0:
                _finalize_info(plan, scene_id)
        yield scene_id, im_id
    plan.bad_images.sort(key=lambda r: (r["scene_id"], r["im_id"]))
    write_skip_list(plan.dataset, plan.split)
    if plan.write_targets:
        plan.targets_written = _write_targets(plan) is not None


def write_skip_list(dataset: Path, split: str) -> Path | None:
    """SPLIT/render_skipped.json: every skip record of the split, in (scene, image) order (all
    shards' so far); removed when there is none. Returns its path when written."""
    path = Path(dataset) / split / SKIPPED_NAME
    recs = [json.loads(p.read_text(encoding="utf-8")) for s in bop.scene_ids(dataset, split)
            for p in batch.skip_records(bop.scene_dir(dataset, split, s))]
    if not recs:
        path.unlink(missing_ok=True)
        return None
    write_text_atomic(path, json.dumps(recs, indent=1))
    return path


def write_overviews(dataset: str | Path, split: str, count: int) -> list[Path]:
    """Overview PNGs (image, visible-mask contours, obj ids, visib_fract) of ``count`` images spread
    evenly over the split, from the files on disk: ``SPLIT/overview/{scene:06d}_{im:06d}.png``."""
    from ..vis import gt_overview

    dataset = Path(dataset)
    images = []
    for scene_id in bop.scene_ids(dataset, split):
        sdir = bop.scene_dir(dataset, split, scene_id)
        images += [(scene_id, im_id) for im_id in sorted(bop.read_scene_gt(sdir / "scene_gt.json"))
                   if not batch.skip_path(dataset, split, scene_id, im_id).exists()]
    if count <= 0 or not images:
        return []
    m = min(count, len(images))
    picks = [images[int(k * len(images) / m)] for k in range(m)]
    out, infos_cache = [], {}
    for scene_id, im_id in picks:
        sdir = bop.scene_dir(dataset, split, scene_id)
        if scene_id not in infos_cache:
            gts = bop.read_scene_gt(sdir / "scene_gt.json")
            path = sdir / "scene_gt_info.json"
            infos_cache = {scene_id: (gts, bop.read_scene_gt_info(path) if path.exists() else {})}
        gts, infos = infos_cache[scene_id]
        kind = "rgb" if bop.image_path(dataset, split, scene_id, im_id, "rgb").exists() else "gray"
        img = bop.read_image(bop.image_path(dataset, split, scene_id, im_id, kind))
        masks = [bop.read_mask(bop.mask_path(dataset, split, scene_id, im_id, g, visib=True))
                 for g in range(len(gts[im_id]))]
        vf = [i.visib_fract for i in infos[im_id]] if im_id in infos else None
        dest = dataset / split / "overview" / f"{scene_id:06d}_{im_id:06d}.png"
        bop.write_image(dest, gt_overview(img, masks, [g.obj_id for g in gts[im_id]], vf))
        out.append(dest)
    return out


class _Work:
    """Picklable job function carrying the overwrite and strict flags into the workers."""

    def __init__(self, overwrite: bool, strict: bool):
        self.overwrite, self.strict = overwrite, strict

    def __call__(self, job: ImageJob) -> tuple[int, int, dict | None]:
        _STATE.update(overwrite=self.overwrite, strict=self.strict)
        return complete_image(job)


__all__ = ["plan_dataset", "run_dataset", "write_overviews", "DatasetPlan", "ImageJob", "TARGETS_NAME", "SKIPPED_NAME"]
