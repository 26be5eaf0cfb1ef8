"""``encode``: object-coordinate maps + camera + GT pose + symmetry -> star/dash maps.

Reads, per GT instance, ``SPLIT/SCENE/obj_coords/{im:06d}_{gt:06d}.npz`` (written by render-gt),
the image's K (scene_camera.json), the pose (scene_gt.json) and the object's symmetry (the
models_info.json of the models folder, through :func:`symmetry_from_info`); writes
``SPLIT/SCENE/csl/{im:06d}_{gt:06d}.npz`` (schema ``cslpose.encoded/1``, :mod:`cslpose_cli.maps`).

star = p* (the symmetry-invariant angle-multiplied object point), dash = R_ray(u, v)^T R_m2c (p - c)
at the maps' own pixels (original-image coordinates). Existing outputs are kept unless
``overwrite`` (so a run resumes); pictures (:func:`csl_picture`) show image | star | dash.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from . import bop
from .errors import FormatError
from .geometry.camera import pixel_grid
from .geometry.csl import dash, star
from .geometry.symmetry import SymmetrySpec, symmetries_from_models_info
from .maps import EncodedMaps, ObjCoords, encoded_path, objcoords_path, read_encoded, read_objcoords, write_encoded
from .batch import in_shard


def encode_instance(oc: ObjCoords, K: np.ndarray, R_m2c: np.ndarray, spec: SymmetrySpec) -> EncodedMaps:
    """Star and dash maps of one instance.

    oc: object coordinates (window bbox [x, y, w, h], mask (h, w), xyz (h, w, 3) mm model frame);
    K (3, 3); R_m2c (3, 3) the GT rotation. Returns float32 maps of the same window, 0 off the mask.
    """
    x, y, w, h = (int(v) for v in oc.bbox)
    star_map = np.zeros((h, w, 3), np.float32)
    dash_map = np.zeros((h, w, 3), np.float32)
    if oc.mask.any():
        p = oc.xyz[oc.mask].astype(np.float64)
        uv = pixel_grid((x, y, w, h))[oc.mask]
        star_map[oc.mask] = star(p, spec)
        dash_map[oc.mask] = dash(p, R_m2c, uv, K, spec)
    return EncodedMaps(oc.obj_id, np.asarray(oc.bbox), oc.mask, star_map, dash_map, spec)


def load_symmetries(models_dir: str | Path) -> tuple[dict[int, SymmetrySpec], dict[int, bop.ModelInfo]]:
    """Symmetry specs and models_info entries of a models folder (models_info.json)."""
    path = Path(models_dir) / "models_info.json"
    if not path.is_file():
        raise FormatError("no models_info.json (encode needs the symmetry annotations)", path=path)
    infos = bop.read_models_info(path)
    return symmetries_from_models_info(infos, path=str(path)), infos


@dataclass
class EncodePlan:
    dataset: Path
    split: str
    models_dir: Path
    jobs: list[tuple[int, int, list[int]]]  # (scene_id, im_id, gt_ids to encode)
    instances: int
    skipped: int
    missing_objcoords: int


def default_models_dir(dataset: Path) -> Path:
    """DATASET/models, or DATASET/models_eval when only that one has a models_info.json."""
    for sub in ("models", "models_eval"):
        if (dataset / sub / "models_info.json").is_file():
            return dataset / sub
    return dataset / "models"


def plan_encode(dataset: str | Path, split: str, *, models_dir: str | Path | None = None,
                overwrite: bool = False, shard: tuple[int, int] = (1, 1)) -> EncodePlan:
    """List the instances whose encoded maps are missing (all with ``overwrite``).

    shard (K, N): only every N-th scene of the split, starting with the K-th (as ``render-gt
    --shard``), so that the tasks of an array job encode disjoint scenes.

    Instances without object coordinates are counted in ``missing_objcoords`` and are an error
    (run render-gt first) when no instance of the split has any."""
    dataset = Path(dataset)
    models_dir = Path(models_dir) if models_dir is not None else default_models_dir(dataset)
    specs, _ = load_symmetries(models_dir)
    job_list, n_inst, skipped, missing = [], 0, 0, 0
    for index, scene_id in enumerate(bop.scene_ids(dataset, split)):
        if not in_shard(index, shard):
            continue
        sdir = bop.scene_dir(dataset, split, scene_id)
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        have_oc = {p.name for p in (sdir / "obj_coords").glob("*.npz")} if (sdir / "obj_coords").is_dir() else set()
        have_csl = {p.name for p in (sdir / "csl").glob("*.npz")} if (sdir / "csl").is_dir() else set()
        for im_id in sorted(gts):
            todo = []
            for gt_id, g in enumerate(gts[im_id]):
                name = f"{im_id:06d}_{gt_id:06d}.npz"
                if g.obj_id not in specs:
                    raise FormatError(f"object {g.obj_id} (scene {scene_id}, image {im_id}) is not in models_info.json",
                                      path=models_dir / "models_info.json")
                if name not in have_oc:
                    missing += 1
                elif overwrite or name not in have_csl:
                    todo.append(gt_id)
                else:
                    skipped += 1
            if todo:
                job_list.append((scene_id, im_id, todo))
                n_inst += len(todo)
    if missing and not (n_inst or skipped):
        raise FormatError("no object-coordinate maps (obj_coords/) in this split: run `cslpose render-gt` first",
                          path=dataset / split)
    return EncodePlan(dataset, split, models_dir, job_list, n_inst, skipped, missing)


_STATE: dict = {}


def _init_worker(dataset: str, split: str, models_dir: str) -> None:
    specs, _ = load_symmetries(models_dir)
    _STATE.clear()
    _STATE.update(dataset=Path(dataset), split=split, specs=specs, scenes={})


def _scene(scene_id: int):
    cache = _STATE["scenes"]
    if scene_id not in cache:
        cache.clear()
        sdir = bop.scene_dir(_STATE["dataset"], _STATE["split"], scene_id)
        cache[scene_id] = (bop.read_scene_gt(sdir / "scene_gt.json"), bop.read_scene_camera(sdir / "scene_camera.json"))
    return cache[scene_id]


def encode_image(job: tuple[int, int, list[int]]) -> tuple[int, int, int, list[dict]]:
    """Encode the listed instances of one image (in a worker); returns (scene, image, count, skipped):
    an object-coordinate file that cannot be read is skipped, {scene_id, im_id, gt_id, path, reason}."""
    scene_id, im_id, gt_ids = job
    dataset, split = _STATE["dataset"], _STATE["split"]
    gts, cams = _scene(scene_id)
    if im_id not in cams:
        raise FormatError(f"image {im_id} has no camera entry",
                          path=bop.scene_dir(dataset, split, scene_id) / "scene_camera.json")
    K = cams[im_id].K
    skipped, count = [], 0
    for gt_id in gt_ids:
        g = gts[im_id][gt_id]
        path = objcoords_path(dataset, split, scene_id, im_id, gt_id)
        try:
            oc = read_objcoords(path)
        except FormatError as err:
            skipped.append({"scene_id": scene_id, "im_id": im_id, "gt_id": gt_id, "path": str(path),
                            "reason": str(err)})
            continue
        if oc.obj_id != g.obj_id:
            raise FormatError(f"holds object {oc.obj_id} but scene_gt.json says {g.obj_id} (stale maps: rerun "
                              "render-gt with --overwrite)", path=path)
        write_encoded(encoded_path(dataset, split, scene_id, im_id, gt_id),
                      encode_instance(oc, K, g.R_m2c, _STATE["specs"][g.obj_id]))
        count += 1
    return scene_id, im_id, count, skipped


def run_encode(plan: EncodePlan, workers: int = 1) -> Iterator[tuple[int, int, int, list[dict]]]:
    """Encode the plan's images, yielding (scene_id, im_id, instances written, skipped) as each finishes."""
    from .batch import run_jobs

    yield from run_jobs(plan.jobs, encode_image, _init_worker,
                        (str(plan.dataset), plan.split, str(plan.models_dir)), workers)


# ----------------------------------------------------------------------------------------------
# Pictures


def csl_picture(dataset: str | Path, split: str, scene_id: int, im_id: int, gt_id: int,
                infos: dict[int, bop.ModelInfo]) -> np.ndarray:
    """Image crop | star | dash of one encoded instance (Fig. 4 d/e of the paper), (h, 3 w, 3) uint8.

    Colours: star as the model's bounding-box centre +- half its diagonal, dash as 0 +- the same
    radius (per channel x, y, z -> R, G, B), so pictures of one object compare across images.
    """
    from .vis import csl_panel

    enc = read_encoded(encoded_path(dataset, split, scene_id, im_id, gt_id))
    img = bop.read_image(bop.image_path(dataset, split, scene_id, im_id, "rgb"))
    x, y, w, h = (int(v) for v in enc.bbox)
    crop = img[y:y + h, x:x + w]
    info = infos[enc.obj_id]
    radius = float(np.linalg.norm(info.size_xyz) / 2)
    return csl_panel(crop, enc.mask, enc.star, enc.dash, radius=radius, center=info.min_xyz + info.size_xyz / 2)


def picture_path(dataset: str | Path, split: str, scene_id: int, im_id: int, gt_id: int) -> Path:
    """Where ``encode --show`` writes a picture: beside the NPZ, ``csl/{im:06d}_{gt:06d}.png``."""
    return encoded_path(dataset, split, scene_id, im_id, gt_id).with_suffix(".png")


def write_pictures(dataset: str | Path, split: str, count: int, models_dir: str | Path | None = None) -> list[Path]:
    """Pictures of the first ``count`` encoded instances with visible pixels (scene, image, gt order)."""
    dataset = Path(dataset)
    _, infos = load_symmetries(models_dir if models_dir is not None else default_models_dir(dataset))
    out: list[Path] = []
    for scene_id in bop.scene_ids(dataset, split):
        folder = bop.scene_dir(dataset, split, scene_id) / "csl"
        for p in sorted(folder.glob("[0-9]*_[0-9]*.npz")) if folder.is_dir() else []:  # not temporary files
            if len(out) >= count:
                return out
            im_id, gt_id = (int(v) for v in p.stem.split("_"))
            if not read_encoded(p).mask.any():
                continue
            dest = picture_path(dataset, split, scene_id, im_id, gt_id)
            bop.write_image(dest, csl_picture(dataset, split, scene_id, im_id, gt_id, infos))
            out.append(dest)
    return out


__all__ = ["encode_instance", "plan_encode", "run_encode", "EncodePlan", "csl_picture", "write_pictures",
           "load_symmetries", "picture_path"]
