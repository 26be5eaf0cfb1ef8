"""Masks, visibility, ``scene_gt_info``, test targets and object coordinates, by the BOP toolkit's rules.

The rules (those of the toolkit's ``calc_gt_info.py`` / ``calc_gt_masks.py`` / targets tools):

* distances, not depths: ``dist = depth * |((u - cx) / fx, (v - cy) / fy, 1)|`` at pixel (u, v) = (j, i);
* visible (``bop19``): ``dist_gt > 0 and (dist_gt - dist_scene <= delta or dist_scene == 0)``,
  delta = 15 mm by default;
* ``mask``: the instance's full silhouette inside the image; ``mask_visib``: its visible part;
* ``px_count_all``: the whole silhouette, also where it leaves the image (the toolkit renders a 3x
  canvas: [-W, 2W) x [-H, 2H)); ``px_count_valid``: in-image silhouette pixels with scene depth > 0;
  ``px_count_visib``: visible pixels; ``visib_fract = px_count_visib / px_count_all`` (0 if empty);
* boxes ``[x, y, w, h]`` with ``w = x_max - x_min`` and ``h = y_max - y_min`` (the toolkit's
  ``calc_2d_bbox``: one less than the pixel count); ``bbox_obj`` from the amodal silhouette
  (may have negative x, y); both boxes are ``[-1, -1, -1, -1]`` when nothing is visible;
* test targets: per image and object, ``inst_count`` = instances with ``visib_fract >= 0.1``.

Object coordinates are always exact in OpenCV's convention (from an ``opencv`` render): the
rendered depth is back-projected, ``p_obj = R^T (X_c - t)``, valid where the instance is visible
and ``p_obj`` lies inside 1.1 x the model's bounding box (about its centre).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..bop import GtInfo, GtPose, ModelInfo, Target
from ..geometry.camera import backproject, check_K, pixel_grid
from ..maps import ObjCoords
from .renderer import InstanceRender, Renderer

DEFAULT_DELTA = 15.0  # mm (BOP: 5 mm for PBR images of 2020 and for ITODD)
VISIB_GT_MIN = 0.1  # test targets count instances at least this visible
BBOX_MARGIN = 1.1  # object coordinates are valid inside this multiple of the model bbox


def amodal_region(width: int, height: int) -> tuple[int, int, int, int]:
    """The toolkit's canvas for full silhouettes: [-W, 2W) x [-H, 2H) as [x, y, w, h]."""
    return (-width, -height, 3 * width, 3 * height)


def depth_to_distance(depth: np.ndarray, K: np.ndarray, offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Distance from the camera centre of each pixel's 3D point, as the toolkit computes it.

    depth: (h, w) mm (0 = none) of the window whose top-left pixel is image pixel ``offset``
    (x, y) -> (h, w) float64 mm (0 where depth is 0). Pixel (i, j) is at (u, v) = (x + j, y + i).
    """
    K = check_K(K)
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape
    u = (np.arange(w, dtype=np.float64) + offset[0] - K[0, 2]) / K[0, 0]
    v = (np.arange(h, dtype=np.float64) + offset[1] - K[1, 2]) / K[1, 1]
    return d * np.sqrt(u[None, :] ** 2 + v[:, None] ** 2 + 1.0)


def visible_mask(dist_scene: np.ndarray, dist_gt: np.ndarray, delta: float = DEFAULT_DELTA) -> np.ndarray:
    """BOP19 visibility: ``dist_gt > 0 and (dist_gt - dist_scene <= delta or dist_scene == 0)``."""
    diff = dist_gt.astype(np.float32) - dist_scene.astype(np.float32)
    return (dist_gt > 0) & ((diff <= delta) | (dist_scene == 0))


def _extent(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x_min, y_min, x_max, y_max) of a 2-D mask's set pixels, None if empty (row/column reductions,
    cheaper than nonzero on large masks)."""
    cols = np.flatnonzero(mask.any(axis=0))
    if len(cols) == 0:
        return None
    rows = np.flatnonzero(mask.any(axis=1))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def bop_bbox(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> tuple[int, int, int, int]:
    """The toolkit's box of a mask: [x_min, y_min, x_max - x_min, y_max - y_min] in image pixels
    (``offset`` = image position of the mask's pixel (0, 0)); [-1, -1, -1, -1] if empty."""
    e = _extent(mask)
    if e is None:
        return (-1, -1, -1, -1)
    x0, y0, x1, y1 = e
    return (x0 + offset[0], y0 + offset[1], x1 - x0, y1 - y0)


def pixel_window(mask: np.ndarray) -> tuple[int, int, int, int]:
    """The tight window [x, y, w, h] of a mask with w, h = pixel counts (maps' convention);
    (0, 0, 0, 0) if empty."""
    e = _extent(mask)
    if e is None:
        return (0, 0, 0, 0)
    x0, y0, x1, y1 = e
    return (x0, y0, x1 - x0 + 1, y1 - y0 + 1)


@dataclass
class InstanceGt:
    """BOP ground truth of one instance: mask, mask_visib (H, W) bool (in-image) and its GtInfo."""

    mask: np.ndarray
    mask_visib: np.ndarray
    info: GtInfo


def _clip_window(window, width: int, height: int) -> tuple[int, int, int, int]:
    """In-image part of a window as (x0, y0, x1, y1) (may be empty: x1 <= x0 or y1 <= y0)."""
    x, y, w, h = window
    return max(x, 0), max(y, 0), min(x + w, width), min(y + h, height)


def instance_gt(render: InstanceRender, scene_depth: np.ndarray, K: np.ndarray, delta: float = DEFAULT_DELTA
                ) -> InstanceGt:
    """scene_gt_info entry and masks of one instance from its amodal render.

    render: the instance alone (window within the amodal region, see :func:`amodal_region`);
    scene_depth: (H, W) depth of the scene, mm (from the dataset's depth image, or rendered).
    Distances are computed in the instance's window only.
    """
    H, W = scene_depth.shape
    mask = np.zeros((H, W), bool)
    visib = np.zeros((H, W), bool)
    x0, y0, x1, y1 = _clip_window(render.window, W, H)
    px_valid = px_visib = 0
    bbox_visib = (-1, -1, -1, -1)
    if x1 > x0 and y1 > y0:
        rx, ry = render.window[:2]
        d = render.depth[y0 - ry:y1 - ry, x0 - rx:x1 - rx]
        dist_gt = depth_to_distance(d, K, (x0, y0))
        ds = depth_to_distance(scene_depth[y0:y1, x0:x1], K, (x0, y0))
        m_w = dist_gt > 0
        v_w = visible_mask(ds, dist_gt, delta)
        mask[y0:y1, x0:x1] = m_w
        visib[y0:y1, x0:x1] = v_w
        px_valid = int(np.count_nonzero(ds[m_w] > 0))
        px_visib = int(np.count_nonzero(v_w))
        bbox_visib = bop_bbox(v_w, (x0, y0))
    px_all = int(np.count_nonzero(render.depth > 0))
    vf = px_visib / float(px_all) if px_all > 0 else 0.0
    if px_visib > 0:
        bbox_obj = bop_bbox(render.depth > 0, (render.window[0], render.window[1]))
    else:
        bbox_obj = bbox_visib = (-1, -1, -1, -1)
    return InstanceGt(mask, visib, GtInfo(bbox_obj, bbox_visib, px_all, px_valid, px_visib, vf))


def render_instances(renderer: Renderer, K: np.ndarray, poses: Sequence[GtPose]) -> list[InstanceRender]:
    """Every GT instance alone, amodally (windows within the toolkit's 3x canvas)."""
    region = amodal_region(renderer.width, renderer.height)
    return [renderer.render_instance(g.obj_id, K, g.R_m2c, g.t_m2c, region=region) for g in poses]


def scene_depth_from_renders(renders: Sequence[InstanceRender], width: int, height: int) -> np.ndarray:
    """Depth of all instances together (per-pixel nearest), (H, W) float32 mm, 0 = none."""
    nearest = np.full((height, width), np.inf, np.float32)
    for r in renders:
        d = r.in_image(width, height)
        nearest = np.where((d > 0) & (d < nearest), d, nearest)
    return np.where(np.isfinite(nearest), nearest, 0).astype(np.float32)


def image_gt(renders: Sequence[InstanceRender], scene_depth: np.ndarray, K: np.ndarray,
             delta: float = DEFAULT_DELTA) -> list[InstanceGt]:
    """Masks and scene_gt_info entries of every instance of an image (scene_depth (H, W) mm)."""
    return [instance_gt(r, scene_depth, K, delta) for r in renders]


def image_targets(scene_id: int, im_id: int, poses: Sequence[GtPose], infos: Sequence[GtInfo],
                  visib_gt_min: float = VISIB_GT_MIN) -> list[Target]:
    """Test targets of one image: per object, the number of instances with visib_fract >= min."""
    counts: dict[int, int] = {}
    for g, info in zip(poses, infos):
        if info.visib_fract >= visib_gt_min:
            counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
    return [Target(scene_id, im_id, obj_id, n) for obj_id, n in sorted(counts.items())]


def object_coordinates(render: InstanceRender, visib: np.ndarray, K: np.ndarray, pose: GtPose, info: ModelInfo
                       ) -> ObjCoords:
    """Object coordinates of one instance, exact in OpenCV's convention.

    render: the instance alone from an ``opencv`` renderer; visib: (H, W) bool visible mask (the
    window is cut to its in-image pixels); info: the model's extents for the validity box.
    Returns maps cropped to the tight window of the valid pixels (empty window if none).
    """
    H, W = visib.shape
    x0, y0, x1, y1 = _clip_window(render.window, W, H)
    if x1 > x0 and y1 > y0:
        rx, ry = render.window[:2]
        dwin = render.depth[y0 - ry:y1 - ry, x0 - rx:x1 - rx]
        x, y, w, h = pixel_window(visib[y0:y1, x0:x1] & (dwin > 0))
    else:
        w = 0
    if w == 0:
        return ObjCoords(pose.obj_id, np.array([0, 0, 0, 0]), np.zeros((0, 0), bool), np.zeros((0, 0, 3), np.float32))
    d = dwin[y:y + h, x:x + w]
    x, y = x + x0, y + y0
    X_c = backproject(d, pixel_grid((x, y, w, h)), K)
    p_obj = (X_c - pose.t_m2c) @ pose.R_m2c  # R^T (X_c - t), row-vector form
    centre = info.min_xyz + info.size_xyz / 2
    half = BBOX_MARGIN * np.maximum(info.size_xyz, 1e-6) / 2
    inside = np.all(np.abs(p_obj - centre) <= half, axis=-1)
    valid = visib[y:y + h, x:x + w] & (d > 0) & inside
    xyz = np.where(valid[..., None], p_obj, 0).astype(np.float32)
    return ObjCoords(pose.obj_id, np.array([x, y, w, h]), valid, xyz)


__all__ = ["DEFAULT_DELTA", "VISIB_GT_MIN", "InstanceGt", "amodal_region", "depth_to_distance", "visible_mask",
           "bop_bbox", "pixel_window", "instance_gt", "render_instances", "scene_depth_from_renders", "image_gt",
           "image_targets", "object_coordinates"]
