"""VSD over many pose pairs: each estimate and each GT rendered once, in parallel worker processes.

Work is split by image: a task carries the image's depth path, camera, the GT instances and the
estimates to render, and the (estimate, GT) pairs to score. A worker renders each pose alone in the
window where its model can appear (the renderer of :mod:`cslpose_cli.render.renderer`, one per
worker process and image size), converts depth to distance only on the pairs' windows and returns
the errors for every tau (:func:`cslpose_cli.evaluation.errors.vsd`). Pairs whose bounding-sphere
projections do not overlap score 1 without rendering, as in the toolkit.
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import bop
from .errors import depth_to_distance, vsd

#: The renderer's pixel convention used for VSD: "bop" reproduces the toolkit's renders (half a
#: pixel up and left of the exact OpenCV projection), which the agreement figures rely on.
PIXEL_CONVENTION = "bop"


@dataclass
class ImageTask:
    """VSD work of one image.

    depth_path, depth_scale: the test depth PNG (mm = png * depth_scale); K (3, 3); size (W, H);
    poses: (obj_id, R_m2c (3, 3), t_m2c (3,) mm) to render, GTs and estimates alike; pairs: (P, 2)
    int indices into ``poses`` (estimate, GT); diameters: (P,) mm; delta mm; taus (T,).
    """

    key: tuple[int, int]
    depth_path: str
    depth_scale: float
    K: np.ndarray
    size: tuple[int, int]
    poses: list[tuple[int, np.ndarray, np.ndarray]]
    pairs: np.ndarray
    diameters: np.ndarray
    delta: float
    taus: np.ndarray


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation closest to ``R`` (3, 3) (SVD); results files may hold R orthonormal to 1e-3 only."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


class _Worker:
    """Per-process state: renderers by image size, models added on first use."""

    def __init__(self, models_dir: str):
        self.models_dir = Path(models_dir)
        self.renderers: dict[tuple[int, int], object] = {}

    def renderer(self, size: tuple[int, int]):
        if size not in self.renderers:
            from ..render.renderer import Renderer

            self.renderers[size] = Renderer(size[0], size[1], pixel_convention=PIXEL_CONVENTION)
        return self.renderers[size]

    def run(self, task: ImageTask) -> tuple[tuple[int, int], np.ndarray]:
        W, H = task.size
        ren = self.renderer(task.size)
        depth_test = bop.read_depth(task.depth_path, task.depth_scale)
        if depth_test.shape != (H, W):
            from ..errors import FormatError

            raise FormatError(f"depth image is {depth_test.shape[1]}x{depth_test.shape[0]}, expected {W}x{H}",
                              path=task.depth_path)
        needed = np.unique(task.pairs)
        renders = {}
        for i in needed:
            obj_id, R, t = task.poses[i]
            if not ren.has_model(obj_id):
                ren.add_model(obj_id, bop.read_model(bop.model_path(self.models_dir, obj_id)))
            r = ren.render_instance(obj_id, task.K, nearest_rotation(R), t)  # only its window
            renders[int(i)] = _clip(r.window, r.depth, W, H)
        out = np.ones((len(task.pairs), len(task.taus)))
        for p, (ie, ig) in enumerate(task.pairs):
            (we, de), (wg, dg) = renders[int(ie)], renders[int(ig)]
            box = _union(we, wg)
            if box is None:  # neither pose covers a pixel of the image: empty union, error 1
                continue
            x0, y0, x1, y1 = box
            d_est, d_gt = _paste(we, de, box), _paste(wg, dg, box)
            d_test = depth_test[y0:y1, x0:x1]
            out[p] = vsd(depth_to_distance(d_est, task.K, x0, y0), depth_to_distance(d_gt, task.K, x0, y0),
                         depth_to_distance(d_test, task.K, x0, y0), task.delta, task.taus, float(task.diameters[p]))
        return task.key, out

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


def _init_worker(models_dir: str) -> None:
    _STATE["worker"] = _Worker(models_dir)


def _run_task(task: ImageTask):
    return _STATE["worker"].run(task)


def run_vsd(tasks: list[ImageTask], models_dir: str | Path, *, workers: int = 1,
            progress: Callable[[int], None] | None = None) -> dict[tuple[int, int], np.ndarray]:
    """Score every task; returns {task.key: (P, T) errors}. ``workers`` <= 1 renders in this
    process; more start that many processes (spawned, each with its own GL context).
    ``progress(n)`` is called with the number of pairs of each finished task."""
    out: dict[tuple[int, int], np.ndarray] = {}
    if not tasks:
        return out
    workers = max(1, min(workers, len(tasks)))
    if workers == 1:
        worker = _Worker(str(models_dir))
        try:
            for task in tasks:
                key, errs = worker.run(task)
                out[key] = errs
                if progress:
                    progress(len(task.pairs))
        finally:
            worker.close()
        return out
    from ..render.renderer import select_backend

    select_backend()  # probe once here; the workers inherit the choice through the environment
    ctx = multiprocessing.get_context("spawn")
    # Large tasks first, so that no worker is left with a long one at the end.
    order = sorted(tasks, key=lambda t: -len(t.pairs))
    with ctx.Pool(workers, initializer=_init_worker, initargs=(str(models_dir),)) as pool:
        sizes = {t.key: len(t.pairs) for t in tasks}
        for key, errs in pool.imap_unordered(_run_task, order, chunksize=1):
            out[key] = errs
            if progress:
                progress(sizes[key])
    return out


def default_workers() -> int:
    """Worker processes for VSD: the CPUs this process may use, at most 8."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(8, n))
