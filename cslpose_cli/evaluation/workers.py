"""Pose errors of many (estimate, GT) pairs, one image per task, in parallel worker processes.

A task carries one image's camera, test depth path, the poses to score (GTs and estimates) and the
(estimate, GT) pairs. A worker computes MSSD and MSPD of every pair and VSD of the pairs whose
bounding-sphere projections overlap (the others score 1, as in the toolkit): each pose is rendered
once, alone, in the window where its model can appear (:mod:`cslpose_cli.render.renderer`, one
renderer per worker process and image size), and depth is turned into distance only on the
pairs' windows. Workers load each model once (mesh, hull, symmetry expansion).
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import bop
from ..errors import FormatError
from .errors import ObjectGeometry, depth_to_distance, mspd, mssd, object_geometry, sphere_projections_overlap, vsd

#: The renderer's pixel convention used for VSD: "bop" reproduces the toolkit's renders (half a
#: pixel up and left of the exact OpenCV projection), which the agreement figures rely on.
PIXEL_CONVENTION = "bop"
#: Below this many pairs per worker, extra processes cost more to start than they save.
PAIRS_PER_WORKER = 64


@dataclass
class ImageTask:
    """The work of one image.

    key: (scene_id, im_id); depth_path, depth_scale: the test depth PNG (mm = png * depth_scale);
    K (3, 3); size (W, H) px; poses: (obj_id, R_m2c (3, 3), t_m2c (3,) mm), GTs and estimates
    alike; pairs: (P, 2) int indices into ``poses`` (estimate, GT), both of the same object;
    delta: VSD visibility tolerance (mm); taus: (T,) VSD misalignment tolerances (x diameter).
    """

    key: tuple[int, int]
    depth_path: str
    depth_scale: float
    K: np.ndarray
    size: tuple[int, int]
    poses: list[tuple[int, np.ndarray, np.ndarray]]
    pairs: np.ndarray
    delta: float
    taus: np.ndarray


@dataclass
class PairErrors:
    """Errors of a task's pairs: mssd (P,) mm (inf when the centres are a diameter or more apart),
    mspd (P,) px, vsd (P, T)."""

    mssd: np.ndarray
    mspd: np.ndarray
    vsd: np.ndarray


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest to ``R`` (3, 3) (SVD); results files may hold R orthonormal to 1e-3 only."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


class Worker:
    """Per-process state: models and their geometry loaded on first use, renderers by image size."""

    def __init__(self, models_dir: str | Path, infos: dict[int, bop.ModelInfo]):
        self.models_dir = Path(models_dir)
        self.infos = infos
        self.meshes: dict[int, object] = {}
        self.geoms: dict[int, ObjectGeometry] = {}
        self.renderers: dict[tuple[int, int], object] = {}

    def geometry(self, obj_id: int) -> ObjectGeometry:
        if obj_id not in self.geoms:
            self.meshes[obj_id] = bop.read_model(bop.model_path(self.models_dir, obj_id))
            self.geoms[obj_id] = object_geometry(np.asarray(self.meshes[obj_id].vertices), self.infos[obj_id])
        return self.geoms[obj_id]

    def renderer(self, size: tuple[int, int]):
        if size not in self.renderers:
            from ..render.renderer import Renderer

            self.renderers[size] = Renderer(size[0], size[1], pixel_convention=PIXEL_CONVENTION)
        return self.renderers[size]

    def run(self, task: ImageTask) -> tuple[tuple[int, int], PairErrors]:
        P, T = len(task.pairs), len(task.taus)
        out = PairErrors(np.empty(P), np.empty(P), np.ones((P, T)))
        render_pairs = []
        for p, (ie, ig) in enumerate(task.pairs):
            obj_id, R_e, t_e = task.poses[ie]
            _, R_g, t_g = task.poses[ig]
            geom = self.geometry(obj_id)
            out.mssd[p] = mssd(geom, R_e, t_e, R_g, t_g)
            out.mspd[p] = mspd(geom, task.K, R_e, t_e, R_g, t_g)
            if sphere_projections_overlap(0.5 * geom.diameter, t_e, t_g):
                render_pairs.append(p)
        if render_pairs:
            self._vsd(task, render_pairs, out.vsd)
        return task.key, out

    def _vsd(self, task: ImageTask, pair_ids: list[int], out: np.ndarray) -> None:
        W, H = task.size
        depth_test = bop.read_depth(task.depth_path, task.depth_scale)
        if depth_test.shape != (H, W):
            raise FormatError(f"depth image is {depth_test.shape[1]}x{depth_test.shape[0]} px, expected {W}x{H}",
                              path=task.depth_path)
        ren = self.renderer(task.size)
        renders: dict[int, tuple] = {}
        for i in np.unique(task.pairs[pair_ids]):
            obj_id, R, t = task.poses[i]
            if not ren.has_model(obj_id):
                self.geometry(obj_id)
                ren.add_model(obj_id, self.meshes[obj_id])
            r = ren.render_instance(obj_id, task.K, nearest_rotation(R), t)  # only its window
            renders[int(i)] = _clip(r.window, r.depth, W, H)
        for p in pair_ids:
            ie, ig = task.pairs[p]
            (we, de), (wg, dg) = renders[int(ie)], renders[int(ig)]
            box = _union(we, wg)
            if box is None:  # neither pose covers a pixel of the image: empty union, error 1
                continue
            x0, y0, x1, y1 = box
            diameter = self.geoms[task.poses[ie][0]].diameter
            out[p] = vsd(depth_to_distance(_paste(we, de, box), task.K, x0, y0),
                         depth_to_distance(_paste(wg, dg, box), task.K, x0, y0),
                         depth_to_distance(depth_test[y0:y1, x0:x1], task.K, x0, y0), task.delta, task.taus, diameter)

    def close(self) -> None:
        for r in self.renderers.values():
            r.close()
        self.renderers.clear()


def _clip(window, depth, W, H):
    """Crop a render to the image and to its covered pixels: ((x0, y0, x1, y1) | None, depth)."""
    x, y, w, h = window
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
    if x1 <= x0 or y1 <= y0:
        return None, None
    d = depth[y0 - y:y1 - y, x0 - x:x1 - x]
    rows, cols = np.flatnonzero(d.any(axis=1)), np.flatnonzero(d.any(axis=0))
    if len(rows) == 0:
        return None, None
    d = d[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    return (x0 + int(cols[0]), y0 + int(rows[0]), x0 + int(cols[-1]) + 1, y0 + int(rows[-1]) + 1), d


def _union(a, b):
    boxes = [w for w in (a, b) if w is not None]
    if not boxes:
        return None
    return (min(w[0] for w in boxes), min(w[1] for w in boxes), max(w[2] for w in boxes), max(w[3] for w in boxes))


def _paste(window, depth, box) -> np.ndarray:
    x0, y0, x1, y1 = box
    out = np.zeros((y1 - y0, x1 - x0), np.float32)
    if window is not None:
        wx0, wy0, wx1, wy1 = window
        out[wy0 - y0:wy1 - y0, wx0 - x0:wx1 - x0] = depth
    return out


_STATE: dict = {}


def _init_worker(models_dir: str, infos: dict) -> None:
    _STATE["worker"] = Worker(models_dir, infos)


def _run_task(task: ImageTask):
    return _STATE["worker"].run(task)


def _context():
    """fork where it is safe (Linux, no GL context in this process: workers start in ~0.1 s
    with the parent's imports), else spawn."""
    if sys.platform.startswith("linux") and "OpenGL" not in sys.modules:
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("spawn")


class ErrorPool:
    """Computes the errors of image tasks, batch after batch (one batch per scene), in this process
    or in worker processes started on first use and kept until :meth:`close` (models load once per
    process for the whole job). ``workers`` processes at most, fewer for a small job: ``pairs_hint``
    (about how many pairs the whole job has) / PAIRS_PER_WORKER; one = in this process. Use as a
    context manager."""

    def __init__(self, models_dir: str | Path, infos: dict[int, bop.ModelInfo], workers: int = 1,
                 pairs_hint: int = 0):
        self.models_dir, self.infos = str(models_dir), infos
        self.workers = max(1, min(workers, -(-pairs_hint // PAIRS_PER_WORKER)))
        self._worker: Worker | None = None
        self._pool = None

    def run(self, tasks: list[ImageTask], progress: Callable[[int], None] | None = None
            ) -> dict[tuple[int, int], PairErrors]:
        """Errors of every task: {task.key: PairErrors}; ``progress(n)`` gets the number of pairs of
        each finished task."""
        out: dict[tuple[int, int], PairErrors] = {}
        if self.workers == 1:
            if self._worker is None:
                self._worker = Worker(self.models_dir, self.infos)
            for task in tasks:
                key, out[key] = self._worker.run(task)
                if progress:
                    progress(len(task.pairs))
            return out
        if self._pool is None:
            from ..render.renderer import select_backend

            select_backend()  # probe once here; the workers inherit the choice through the environment
            self._pool = _context().Pool(self.workers, initializer=_init_worker, initargs=(self.models_dir, self.infos))
        order = sorted(tasks, key=lambda t: -len(t.pairs))  # long tasks first: no straggler at the end
        sizes = {t.key: len(t.pairs) for t in tasks}
        for key, errs in self._pool.imap_unordered(_run_task, order, chunksize=1):
            out[key] = errs
            if progress:
                progress(sizes[key])
        return out

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def __enter__(self) -> "ErrorPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def default_workers() -> int:
    """Worker processes: the CPUs this process may use, at most 8."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(8, n))
