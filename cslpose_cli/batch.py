"""What the batch stages share: model loading with checks, shards, per-image records, a worker
pool, skipped images (``render-gt``'s two modes above all; encode, infer, training and the pictures
use its model loading, shards and skip lists).

Per-image records make both modes resumable and shardable: a worker writes every file of an image
and then, last and atomically, ``SCENE/.cslpose_records/{im_id:06d}.json`` with that image's
scene_gt / scene_camera / scene_gt_info entries. An image with a record is done; a scene's JSON
files are assembled from its records once all of its images are done. Records are keyed by
(scene, image) only, so any split of the work (workers, shards, reruns) gives identical files.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from . import bop
from .errors import ConfigError, FormatError
from .fileio import write_text_atomic
from .geometry.mesh import basic_model_info

RECORDS = ".cslpose_records"
MIN_DIAMETER_MM = 1.0  # a model smaller than this is almost surely in metres


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"K/N"`` (1 <= K <= N) -> (K, N); None -> (1, 1)."""
    if text is None:
        return 1, 1
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ConfigError(f"expected K/N such as 2/8, got {text!r}", entry="--shard") from None
    if n < 1 or not 1 <= k <= n:
        raise ConfigError(f"K/N needs 1 <= K <= N, got {text!r}", entry="--shard")
    return k, n


def in_shard(index: int, shard: tuple[int, int]) -> bool:
    """Shard K/N takes every N-th scene: those with index % N == K - 1 (index in sorted order)."""
    return index % shard[1] == shard[0] - 1


# ----------------------------------------------------------------------------------------------
# Models


@dataclass
class Model:
    """A model ready to render: mesh (trimesh, mm) and its models_info entry."""

    obj_id: int
    mesh: Any
    info: bop.ModelInfo


def load_models(models_dir: str | Path, obj_ids: Iterable[int] | None = None) -> dict[int, Model]:
    """Read ``models_info.json`` and the PLYs of ``obj_ids`` (default: all listed) with checks.

    Errors (one line, naming the file): missing models_info or PLY, unreadable PLY, an obj_id not
    in models_info, a model that looks like metres (diameter < 1 mm).
    """
    models_dir = Path(models_dir)
    info_path = models_dir / "models_info.json"
    if not models_dir.is_dir():
        raise FormatError("models folder not found", path=models_dir)
    if not info_path.is_file():
        raise FormatError("no models_info.json in the models folder (write one in BOP's format, e.g. with "
                          "`cslpose models builtin`)", path=info_path)
    infos = bop.read_models_info(info_path)
    ids = sorted(infos) if obj_ids is None else sorted(set(int(i) for i in obj_ids))
    out = {}
    for obj_id in ids:
        if obj_id not in infos:
            raise FormatError(f"object {obj_id} is not in models_info.json (it lists {sorted(infos)})", path=info_path)
        path = bop.model_path(models_dir, obj_id)
        mesh = bop.read_model(path)
        measured = basic_model_info(np.asarray(mesh.vertices))
        if measured.diameter < MIN_DIAMETER_MM:
            raise FormatError(f"model diameter is {measured.diameter:.4g}: it looks like metres; BOP models are in mm "
                              "(scale the vertices by 1000)", path=path)
        if len(mesh.faces) == 0:
            raise FormatError("model has no faces (a point cloud cannot be rendered)", path=path)
        out[obj_id] = Model(obj_id, mesh, infos[obj_id])
    return out


# ----------------------------------------------------------------------------------------------
# Per-image records


def record_path(dataset: str | Path, split: str, scene_id: int, im_id: int) -> Path:
    return bop.scene_dir(dataset, split, scene_id) / RECORDS / f"{im_id:06d}.json"


def _flat(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).ravel()]


def write_record(path: Path, cam: bop.SceneCamera | None, poses: list[bop.GtPose] | None,
                 infos: list[bop.GtInfo] | None, extra: dict | None = None) -> None:
    """One image's entries (any of them may be None = not produced here)."""
    rec: dict[str, Any] = {}
    if cam is not None:
        rec["scene_camera"] = {"cam_K": _flat(cam.K), "depth_scale": float(cam.depth_scale)}
    if poses is not None:
        rec["scene_gt"] = [{"obj_id": int(g.obj_id), "cam_R_m2c": _flat(g.R_m2c), "cam_t_m2c": _flat(g.t_m2c)}
                           for g in poses]
    if infos is not None:
        rec["scene_gt_info"] = [{"bbox_obj": [int(v) for v in i.bbox_obj], "bbox_visib": [int(v) for v in i.bbox_visib],
                                 "px_count_all": int(i.px_count_all), "px_count_valid": int(i.px_count_valid),
                                 "px_count_visib": int(i.px_count_visib), "visib_fract": float(i.visib_fract)}
                                for i in infos]
    if extra:
        rec.update(extra)
    write_text_atomic(path, json.dumps(rec))


def read_record(path: Path) -> dict:
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise FormatError(f"unreadable progress record ({err}); delete it to redo the image", path=path) from None
    out: dict[str, Any] = dict(rec)
    if "scene_camera" in rec:
        c = rec["scene_camera"]
        out["scene_camera"] = bop.SceneCamera(K=np.array(c["cam_K"]).reshape(3, 3), depth_scale=c["depth_scale"])
    if "scene_gt" in rec:
        out["scene_gt"] = [bop.GtPose(g["obj_id"], np.array(g["cam_R_m2c"]).reshape(3, 3), np.array(g["cam_t_m2c"]))
                           for g in rec["scene_gt"]]
    if "scene_gt_info" in rec:
        out["scene_gt_info"] = [bop.GtInfo(tuple(i["bbox_obj"]), tuple(i["bbox_visib"]), i["px_count_all"],
                                           i["px_count_valid"], i["px_count_visib"], i["visib_fract"])
                                for i in rec["scene_gt_info"]]
    return out


def skip_path(dataset: str | Path, split: str, scene_id: int, im_id: int) -> Path:
    """``SCENE/.cslpose_records/{im_id:06d}.skipped.json``: render-gt --dataset could not use the
    image's files ({scene_id, im_id, path, reason}); it has no scene_gt_info entry."""
    return record_path(dataset, split, scene_id, im_id).with_suffix(".skipped.json")


def skip_records(scene_dir: Path) -> list[Path]:
    """The skip records of a scene folder, sorted."""
    d = Path(scene_dir) / RECORDS
    return sorted(d.glob("*.skipped.json")) if d.is_dir() else []


def skipped_images(scene_dir: Path) -> set[int]:
    """im_ids that render-gt --dataset skipped in a scene (left out of scene_gt_info and targets;
    the training data leaves them out too)."""
    return {int(p.name.split(".")[0]) for p in skip_records(scene_dir)}


def done_images(dataset: str | Path, split: str, scene_id: int) -> set[int]:
    d = bop.scene_dir(dataset, split, scene_id) / RECORDS
    if not d.is_dir():
        return set()
    return {int(p.stem) for p in d.iterdir() if p.suffix == ".json" and p.stem.isdigit()}


def listing(folder: Path) -> set[str]:
    """File names in a folder (empty if missing): one directory read instead of many stat calls."""
    try:
        return set(os.listdir(folder))
    except FileNotFoundError:
        return set()


# ----------------------------------------------------------------------------------------------
# Worker pool


def run_jobs(jobs: list, work: Callable[[Any], Any], init: Callable[..., None], init_args: tuple,
             workers: int) -> Iterator[Any]:
    """Run ``work(job)`` for every job, yielding results as they finish (any order).

    ``init(*init_args)`` prepares each worker's state (its renderer, models). workers <= 1 runs
    in this process; more use worker processes, forked while this process has not imported
    OpenGL (fast start), else spawned (OpenGL does not survive fork()).
    """
    if not jobs:
        return
    if workers <= 1 or len(jobs) == 1:
        init(*init_args)
        for job in jobs:
            yield work(job)
        return
    from .render.renderer import select_backend

    select_backend()  # probe once here (in a subprocess); the workers inherit the environment
    import sys

    ctx = mp.get_context("fork" if sys.platform.startswith("linux") and "OpenGL" not in sys.modules else "spawn")
    pool = ctx.Pool(min(workers, len(jobs)), initializer=init, initargs=init_args)
    try:
        yield from pool.imap_unordered(work, jobs, chunksize=1)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
