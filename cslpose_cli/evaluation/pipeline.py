"""Score one BOP results file: read, select, compute errors, match, summarise.

:func:`evaluate` is the whole of ``cslpose eval`` for one file except printing and writing
(see :mod:`cslpose_cli.evaluation.report`). Progress is reported through a callback
``progress(stage, done, total)``; nothing is printed here.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import bop
from ..errors import FormatError
from .dataset import EvalDataset, SceneData
from .matching import Case, build_cases, greedy_match
from .score import (ERROR_TYPES, MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_DELTA, VSD_TAUS, VSD_THRESHOLDS, Counts,
                    average_time_per_image, summarise, thresholds)
from .workers import ErrorPool, ImageTask, default_workers

Progress = Callable[[str, int, int], None]


@dataclass
class EvalConfig:
    """Scoring settings. vsd_delta: VSD visibility tolerance (mm); workers: processes computing the
    errors, one image per task (<= 1: in this process)."""

    vsd_delta: float = VSD_DELTA
    workers: int = field(default_factory=default_workers)


@dataclass
class CaseErrors:
    """Errors of one target's (estimate, valid GT) pairs: mssd (E, G) mm (inf: centres a diameter
    or more apart), mspd (E, G) px, vsd (E, G, T) in [0, 1]; width: image width px (MSPD scale)."""

    mssd: np.ndarray
    mspd: np.ndarray
    vsd: np.ndarray
    width: int


@dataclass
class SceneResult:
    """One scene's scored targets: ``cases`` (indices into ``estimates``, the scene's estimates in
    file order) and their ``errors``; ``scene`` its annotations. Handed to ``on_scene`` and dropped."""

    scene_id: int
    scene: SceneData
    estimates: list[bop.PoseEstimate]
    cases: list[Case]
    errors: list[CaseErrors]


@dataclass
class EvalResult:
    """Scores of one results file (``scores``: the JSON content)."""

    results_path: Path
    scores: dict


def check_estimates(path: Path, estimates: list[bop.PoseEstimate], dataset: EvalDataset) -> None:
    """Every estimate must name an object of models_info (FormatError with the CSV line)."""
    for est in estimates:
        if est.obj_id not in dataset.infos:
            known = ", ".join(str(o) for o in sorted(dataset.infos))
            raise FormatError(f"obj_id {est.obj_id} is not an object of {dataset.models_dir / 'models_info.json'} "
                              f"(known: {known})", path=path, entry=f"line {est.line}")


def compute_errors(dataset: EvalDataset, scene_id: int, scene: SceneData, estimates: list[bop.PoseEstimate],
                   cases: list[Case], pool: ErrorPool, tick: Callable[[int], None] | None = None,
                   vsd_delta: float = VSD_DELTA) -> list[CaseErrors]:
    """MSSD, MSPD and VSD of every (estimate, valid GT) pair of one scene's ``cases``, one task per image."""
    errors = [CaseErrors(np.empty((len(c.est_idx), len(c.gt_ids))), np.empty((len(c.est_idx), len(c.gt_ids))),
                         np.ones((len(c.est_idx), len(c.gt_ids), len(VSD_TAUS))),
                         dataset.image_width_height(scene_id, c.target.im_id)[0]) for c in cases]
    tasks: dict[int, dict] = {}
    for ci, case in enumerate(cases):
        t = case.target
        gts = scene.gt[t.im_id]
        for i, ei in enumerate(case.est_idx):
            est = estimates[ei]
            for j, gi in enumerate(case.gt_ids):
                task = tasks.setdefault(t.im_id, {"poses": [], "index": {}, "pairs": [], "slots": []})
                a = _pose_slot(task, ("est", int(ei)), (est.obj_id, est.R, est.t))
                b = _pose_slot(task, ("gt", int(gi)), (t.obj_id, gts[gi].R_m2c, gts[gi].t_m2c))
                task["pairs"].append((a, b))
                task["slots"].append((ci, i, j))
    image_tasks = []
    for im_id, task in tasks.items():
        cam = scene.camera[im_id]
        depth_path = dataset.depth_path(scene_id, im_id)
        if not depth_path.is_file():
            raise FormatError("depth image not found (VSD needs the test depth)", path=depth_path)
        image_tasks.append(ImageTask((scene_id, im_id), str(depth_path), cam.depth_scale, cam.K,
                                     dataset.image_width_height(scene_id, im_id), task["poses"],
                                     np.array(task["pairs"], dtype=np.int64).reshape(-1, 2),
                                     float(vsd_delta), VSD_TAUS))
    results = pool.run(image_tasks, progress=tick)
    for im_id, task in tasks.items():
        r = results[(scene_id, im_id)]
        for p, (ci, i, j) in enumerate(task["slots"]):
            errors[ci].mssd[i, j], errors[ci].mspd[i, j], errors[ci].vsd[i, j] = r.mssd[p], r.mspd[p], r.vsd[p]
    return errors


def _pose_slot(task: dict, key: tuple, pose: tuple) -> int:
    if key not in task["index"]:
        task["index"][key] = len(task["poses"])
        task["poses"].append(pose)
    return task["index"][key]


def normalised_errors(dataset: EvalDataset, case: Case, errs: CaseErrors) -> dict[str, np.ndarray]:
    """Errors as thresholded: mssd / diameter (E, G), mspd * 640 / width (E, G), vsd (E, G, T)."""
    diameter = float(dataset.infos[case.target.obj_id].diameter)
    return {"mssd": errs.mssd / diameter, "mspd": errs.mspd * (640.0 / errs.width), "vsd": errs.vsd}


def count_matches(dataset: EvalDataset, cases: list[Case], errors: list[CaseErrors]) -> Counts:
    """Greedy matching of every target for every threshold setting -> :class:`Counts` (a row per target)."""
    K = len(VSD_THRESHOLDS)
    th = {k: thresholds(k) for k in ERROR_TYPES}
    tp = {k: np.zeros((len(cases), len(th[k])), dtype=np.int64) for k in ERROR_TYPES}
    for ci, (case, errs) in enumerate(zip(cases, errors)):
        n = normalised_errors(dataset, case, errs)
        per_setting = {"vsd": np.repeat(n["vsd"], K, axis=2),
                       "mssd": np.repeat(n["mssd"][..., None], len(MSSD_THRESHOLDS), axis=2),
                       "mspd": np.repeat(n["mspd"][..., None], len(MSPD_THRESHOLDS), axis=2)}
        for k in ERROR_TYPES:
            tp[k][ci] = (greedy_match(per_setting[k], th[k]) >= 0).sum(axis=1)
    return Counts(np.array([c.target.obj_id for c in cases], dtype=np.int64),
                  np.array([len(c.gt_ids) for c in cases], dtype=np.int64), tp, np.ones(len(cases), dtype=np.int64))


def evaluate(results_path: str | Path, dataset: EvalDataset, config: EvalConfig | None = None, *,
             progress: Progress | None = None, on_scene: Callable[[SceneResult], None] | None = None) -> EvalResult:
    """Score one BOP results CSV against ``dataset``, one scene at a time (memory holds the
    estimates and one scene's annotations and errors; per object sums are all that is kept of a
    scored scene). ``on_scene`` sees each scene's result (the errors CSV is written that way);
    ``progress("images", done, total)`` counts scored images. Raises FormatError on bad input."""
    config = config or EvalConfig()
    results_path = Path(results_path)
    start = time.perf_counter()
    estimates = bop.read_results(results_path)
    check_estimates(results_path, estimates, dataset)
    targets = dataset.targets_by_scene()
    by_scene: dict[int, list[bop.PoseEstimate]] = {}
    for est in estimates:
        by_scene.setdefault(est.scene_id, []).append(est)
    for obj_id in sorted({est.obj_id for est in estimates} & {t.obj_id for t in dataset.targets}):
        if not dataset.model_path(obj_id).is_file():
            raise FormatError("model not found", path=dataset.model_path(obj_id))
    total, done, images = len({(t.scene_id, t.im_id) for t in dataset.targets}), 0, 0

    def tick(_pairs: int) -> None:  # one image's errors computed
        nonlocal done
        done += 1
        if progress:
            progress("images", done, total)

    parts, scored = [], 0
    with ErrorPool(dataset.models_dir, dataset.infos, config.workers, pairs_hint=len(estimates)) as pool:
        for scene_id, scene_targets in targets.items():
            scene = dataset.scene(scene_id)
            ests = by_scene.get(scene_id, [])
            cases = build_cases(scene_targets, scene, ests)
            errors = compute_errors(dataset, scene_id, scene, ests, cases, pool, tick, config.vsd_delta)
            parts.append(Counts.combine([count_matches(dataset, cases, errors)]))
            scored += sum(len(c.est_idx) for c in cases)
            if on_scene:
                on_scene(SceneResult(scene_id, scene, ests, cases, errors))
            images += len({t.im_id for t in scene_targets})
            done = images  # and the images with nothing to score
            if progress:
                progress("images", done, total)
    counts = Counts.combine(parts)
    scores = summarise(counts, dataset.infos)
    scores["bop19_average_time_per_image"] = average_time_per_image(estimates)
    keys = {(t.scene_id, t.im_id, t.obj_id) for t in dataset.targets}
    untargeted = sum((e.scene_id, e.im_id, e.obj_id) not in keys for e in estimates)
    scores = {**{k: scores[k] for k in ("bop19_average_recall", "bop19_average_recall_vsd",
                                         "bop19_average_recall_mssd", "bop19_average_recall_mspd",
                                         "bop19_average_time_per_image")},
              "results_file": str(results_path), "dataset": str(dataset.root), "split": dataset.split,
              "models_dir": str(dataset.models_dir), "targets_source": dataset.targets_source,
              "num_estimates": len(estimates), "num_estimates_scored": scored,
              "num_estimates_without_target": untargeted,
              "num_targets": len(dataset.targets), "num_instances": int(counts.n_valid.sum()),
              "vsd_delta": float(config.vsd_delta), "max_sym_disc_step": 0.01,
              **{k: v for k, v in scores.items() if not k.startswith("bop19_")},
              "eval_seconds": round(time.perf_counter() - start, 3)}
    return EvalResult(results_path, scores)
