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
from .dataset import EvalDataset
from .errors import mspd, mssd, sphere_projections_overlap
from .matching import Case, build_cases, greedy_match
from .score import (ERROR_TYPES, MSPD_THRESHOLDS, MSSD_THRESHOLDS, VSD_DELTA, VSD_TAUS, VSD_THRESHOLDS, Counts,
                    average_time_per_image, summarise)
from .vsd import ImageTask, default_workers, run_vsd

Progress = Callable[[str, int, int], None]


@dataclass
class EvalConfig:
    """Scoring settings. vsd_delta: visibility tolerance (mm); workers: VSD render processes
    (<= 1: in this process)."""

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
class EvalResult:
    """Scores of one results file (``scores``: the JSON content) and the per-pair details."""

    results_path: Path
    scores: dict
    estimates: list[bop.PoseEstimate]
    cases: list[Case]
    errors: list[CaseErrors]


def check_estimates(path: Path, estimates: list[bop.PoseEstimate], dataset: EvalDataset) -> None:
    """Every estimate must name an object of models_info (FormatError with the CSV line)."""
    for est in estimates:
        if est.obj_id not in dataset.infos:
            known = ", ".join(str(o) for o in sorted(dataset.infos))
            raise FormatError(f"obj_id {est.obj_id} is not an object of {dataset.models_dir / 'models_info.json'} "
                              f"(known: {known})", path=path, entry=f"line {est.line}")


def _pose_errors(dataset: EvalDataset, estimates: list[bop.PoseEstimate], cases: list[Case],
                 progress: Progress | None) -> list[CaseErrors]:
    """MSSD and MSPD of every pair; VSD left at NaN (filled by :func:`_vsd_errors`)."""
    out = []
    total = sum(len(c.est_idx) * len(c.gt_ids) for c in cases)
    done = 0
    for case in cases:
        t = case.target
        geom = dataset.geometry(t.obj_id)
        gts = dataset.scenes[t.scene_id].gt[t.im_id]
        K = dataset.scenes[t.scene_id].camera[t.im_id].K
        E, G = len(case.est_idx), len(case.gt_ids)
        e_mssd, e_mspd = np.empty((E, G)), np.empty((E, G))
        for i, ei in enumerate(case.est_idx):
            est = estimates[ei]
            for j, gi in enumerate(case.gt_ids):
                gt = gts[gi]
                e_mssd[i, j] = mssd(geom, est.R, est.t, gt.R_m2c, gt.t_m2c)
                e_mspd[i, j] = mspd(geom, K, est.R, est.t, gt.R_m2c, gt.t_m2c)
        width = dataset.image_width_height(t.scene_id, t.im_id)[0]
        out.append(CaseErrors(e_mssd, e_mspd, np.full((E, G, len(VSD_TAUS)), np.nan), width))
        done += E * G
        if progress and E * G:
            progress("MSSD, MSPD", done, total)
    return out


def _vsd_errors(dataset: EvalDataset, estimates: list[bop.PoseEstimate], cases: list[Case],
                errors: list[CaseErrors], config: EvalConfig, progress: Progress | None) -> None:
    """Fill ``errors[*].vsd``: one task per image, pairs whose sphere projections overlap."""
    tasks: dict[tuple[int, int], dict] = {}
    for ci, case in enumerate(cases):
        t = case.target
        diameter = dataset.infos[t.obj_id].diameter
        gts = dataset.scenes[t.scene_id].gt[t.im_id]
        errs = errors[ci].vsd
        errs[:] = 1.0
        for i, ei in enumerate(case.est_idx):
            est = estimates[ei]
            for j, gi in enumerate(case.gt_ids):
                if not sphere_projections_overlap(0.5 * diameter, est.t, gts[gi].t_m2c):
                    continue  # the toolkit's shortcut: error 1 for every tau, without rendering
                task = tasks.setdefault((t.scene_id, t.im_id), {"poses": [], "index": {}, "pairs": [], "diam": [],
                                                                "slots": []})
                a = _pose_slot(task, ("est", int(ei)), (est.obj_id, est.R, est.t))
                b = _pose_slot(task, ("gt", int(gi)), (t.obj_id, gts[gi].R_m2c, gts[gi].t_m2c))
                task["pairs"].append((a, b))
                task["diam"].append(diameter)
                task["slots"].append((ci, i, j))
    image_tasks = []
    for (scene_id, im_id), task in tasks.items():
        cam = dataset.scenes[scene_id].camera[im_id]
        depth_path = dataset.depth_path(scene_id, im_id)
        if not depth_path.is_file():
            raise FormatError("depth image not found (VSD needs the test depth)", path=depth_path)
        image_tasks.append(ImageTask((scene_id, im_id), str(depth_path), cam.depth_scale, cam.K,
                                     dataset.image_width_height(scene_id, im_id), task["poses"],
                                     np.array(task["pairs"], dtype=np.int64).reshape(-1, 2),
                                     np.array(task["diam"]), float(config.vsd_delta), VSD_TAUS))
    total, done = sum(len(t.pairs) for t in image_tasks), 0

    def tick(n: int) -> None:
        nonlocal done
        done += n
        if progress:
            progress("VSD", done, total)

    for model_obj in {p[0] for t in image_tasks for p in t.poses}:
        if not dataset.model_path(model_obj).is_file():
            raise FormatError("model not found", path=dataset.model_path(model_obj))
    results = run_vsd(image_tasks, dataset.models_dir, workers=config.workers, progress=tick)
    for key, task in tasks.items():
        for (ci, i, j), row in zip(task["slots"], results[key]):
            errors[ci].vsd[i, j] = row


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
    """Greedy matching of every target for every threshold setting -> :class:`Counts`."""
    T, K = len(VSD_TAUS), len(VSD_THRESHOLDS)
    th = {"vsd": np.tile(VSD_THRESHOLDS, T), "mssd": MSSD_THRESHOLDS, "mspd": MSPD_THRESHOLDS}
    tp = {k: np.zeros((len(cases), len(th[k])), dtype=np.int64) for k in ERROR_TYPES}
    for ci, (case, errs) in enumerate(zip(cases, errors)):
        n = normalised_errors(dataset, case, errs)
        per_setting = {"vsd": np.repeat(n["vsd"], K, axis=2),
                       "mssd": np.repeat(n["mssd"][..., None], len(MSSD_THRESHOLDS), axis=2),
                       "mspd": np.repeat(n["mspd"][..., None], len(MSPD_THRESHOLDS), axis=2)}
        for k in ERROR_TYPES:
            tp[k][ci] = (greedy_match(per_setting[k], th[k]) >= 0).sum(axis=1)
    return Counts(np.array([c.target.obj_id for c in cases], dtype=np.int64),
                  np.array([len(c.gt_ids) for c in cases], dtype=np.int64), tp)


def evaluate(results_path: str | Path, dataset: EvalDataset, config: EvalConfig | None = None, *,
             progress: Progress | None = None) -> EvalResult:
    """Score one BOP results CSV against ``dataset``. Raises FormatError on bad input."""
    config = config or EvalConfig()
    results_path = Path(results_path)
    start = time.perf_counter()
    estimates = bop.read_results(results_path)
    check_estimates(results_path, estimates, dataset)
    cases = build_cases(dataset, estimates)
    errors = _pose_errors(dataset, estimates, cases, progress)
    _vsd_errors(dataset, estimates, cases, errors, config, progress)
    counts = count_matches(dataset, cases, errors)
    scores = summarise(counts, dataset.infos)
    scores["bop19_average_time_per_image"] = average_time_per_image(estimates)
    scored = sum(len(c.est_idx) for c in cases)
    scores = {**{k: scores[k] for k in ("bop19_average_recall", "bop19_average_recall_vsd",
                                         "bop19_average_recall_mssd", "bop19_average_recall_mspd",
                                         "bop19_average_time_per_image")},
              "results_file": str(results_path), "dataset": str(dataset.root), "split": dataset.split,
              "models_dir": str(dataset.models_dir), "targets_source": dataset.targets_source,
              "num_estimates": len(estimates), "num_estimates_scored": scored,
              "num_targets": len(cases), "num_instances": int(counts.n_valid.sum()),
              "vsd_delta": float(config.vsd_delta), "max_sym_disc_step": 0.01,
              **{k: v for k, v in scores.items() if not k.startswith("bop19_")},
              "eval_seconds": round(time.perf_counter() - start, 3)}
    return EvalResult(results_path, scores, estimates, cases, errors)
