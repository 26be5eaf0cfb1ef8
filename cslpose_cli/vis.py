"""Pictures (the top of the core, beside the CLI): mask overviews with object ids, star/dash map images, reusable overlays.

All functions but :func:`write_pose_overlays` are pure: numpy arrays in, (H, W, 3) uint8 RGB
arrays out (write them with ``bop.write_image``); that one renders the models at the estimated
poses and writes infer's overlay PNGs. Colours come from one palette so an object keeps its colour
across pictures.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import numpy as np

_PALETTE = np.array([  # tab10-like, RGB
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207), (255, 187, 120),
], dtype=np.uint8)


def color_of(key: int) -> tuple[int, int, int]:
    """A stable RGB colour for an integer key (e.g. an obj_id)."""
    return tuple(int(c) for c in _PALETTE[int(key) % len(_PALETTE)])


def to_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3) uint8 -> a (H, W, 3) uint8 copy."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img[..., :3]).astype(np.uint8, copy=True)


def draw_masks(image: np.ndarray, masks: Sequence[np.ndarray], labels: Sequence[str], colors: Sequence[tuple],
               *, fill: float = 0.25, thickness: int = 2) -> np.ndarray:
    """Overlay masks (each (H, W) bool) as tinted areas with contours and a text label.

    image: (H, W) or (H, W, 3) uint8 -> (H, W, 3) uint8. A label is drawn at the top-left of its
    mask's box (skipped for empty masks). Used for render-gt overviews and infer overlays.
    """
    import cv2

    out = to_rgb(image)
    tint = out.astype(np.float32)
    for m, c in zip(masks, colors):
        m = np.asarray(m, bool)
        tint[m] = (1 - fill) * tint[m] + fill * np.asarray(c, np.float32)
    out = np.clip(tint, 0, 255).astype(np.uint8)
    scale = max(0.35, min(out.shape[:2]) / 900)
    for m, label, c in zip(masks, labels, colors):
        m8 = np.asarray(m, np.uint8)
        if not m8.any():
            continue
        contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, tuple(int(v) for v in c), thickness)
        ys, xs = np.nonzero(m8)
        org = (int(xs.min()), max(int(ys.min()) - 4, 12))
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, tuple(int(v) for v in c), 1, cv2.LINE_AA)
    return out


def gt_overview(image: np.ndarray, masks_visib: Sequence[np.ndarray], obj_ids: Sequence[int],
                visib_fract: Sequence[float] | None = None) -> np.ndarray:
    """The render-gt overview: the image with each instance's visible-mask contour and its id
    (``obj {id}`` and, if given, the visible fraction)."""
    labels = [f"obj {o}" + (f" ({v:.2f})" if visib_fract is not None else "")
              for o, v in zip(obj_ids, visib_fract if visib_fract is not None else [0] * len(obj_ids))]
    return draw_masks(image, masks_visib, labels, [color_of(o) for o in obj_ids])


def vectors_to_rgb(vec: np.ndarray, mask: np.ndarray, lo: np.ndarray | None = None,
                   hi: np.ndarray | None = None) -> np.ndarray:
    """Map a (h, w, 3) vector field (mm) to colours, each channel scaled from [lo, hi] to 0..255.

    lo, hi: (3,) ranges (default: the min and max over the mask); black outside the mask.
    """
    vec = np.asarray(vec, np.float64)
    mask = np.asarray(mask, bool)
    if not mask.any():
        return np.zeros(vec.shape[:2] + (3,), np.uint8)
    lo = vec[mask].min(axis=0) if lo is None else np.asarray(lo, float)
    hi = vec[mask].max(axis=0) if hi is None else np.asarray(hi, float)
    f = (vec - lo) / np.maximum(hi - lo, 1e-9)
    out = np.clip(np.round(255 * f), 0, 255).astype(np.uint8)
    out[~mask] = 0
    return out


def csl_panel(crop: np.ndarray, mask: np.ndarray, star: np.ndarray, dash: np.ndarray, *,
              radius: float | None = None, center: np.ndarray | None = None, min_side: int = 160) -> np.ndarray:
    """Image crop | star map | dash map side by side (the paper's Fig. 4 d/e), (h, 3 w', 3) uint8.

    crop: (h, w) or (h, w, 3) uint8, the image under the maps' window; star, dash (h, w, 3) mm;
    radius / center: colour scale of star as center +- radius (the model's bounding sphere) and
    of dash as 0 +- radius, so maps of one object compare across images; default: per-map ranges.
    Small windows are enlarged (nearest neighbour) to at least ``min_side`` pixels high.
    """
    import cv2

    if radius is not None:
        c = np.zeros(3) if center is None else np.asarray(center, float)
        star_rgb = vectors_to_rgb(star, mask, c - radius, c + radius)
        dash_rgb = vectors_to_rgb(dash, mask, -np.full(3, radius), np.full(3, radius))
    else:
        star_rgb, dash_rgb = vectors_to_rgb(star, mask), vectors_to_rgb(dash, mask)
    panel = np.concatenate([to_rgb(crop), star_rgb, dash_rgb], axis=1)
    h = panel.shape[0]
    if 0 < h < min_side:
        k = int(np.ceil(min_side / h))
        panel = cv2.resize(panel, (panel.shape[1] * k, h * k), interpolation=cv2.INTER_NEAREST)
    return panel


def pose_overlay(image: np.ndarray, masks: Sequence[np.ndarray], obj_ids: Sequence[int],
                 scores: Sequence[float]) -> np.ndarray:
    """The infer overlay of one image: each estimate's rendered silhouette ((H, W) bool) tinted and
    outlined in its object's colour, labelled ``obj {id} {score:.2f}``. image (H, W) or (H, W, 3)
    uint8 -> (H, W, 3) uint8."""
    labels = [f"obj {o} {s:.2f}" for o, s in zip(obj_ids, scores)]
    return draw_masks(image, masks, labels, [color_of(o) for o in obj_ids], fill=0.15)


def write_pose_overlays(folder: Path, images: Iterable[tuple[int, int]], estimates: Iterable, models: Path,
                        image_of: Callable[[int, int], Path], camera_of: Callable[[int, int], np.ndarray], *,
                        track: Callable[..., Iterator] | None = None) -> None:
    """One PNG per image, ``folder/SCENE_IM.png`` (ids with 6 digits): the image with the model's
    silhouette contour at each estimated pose (:func:`pose_overlay`).

    images: (scene_id, im_id) pairs to draw even without an estimate (none drawn there); estimates:
    ``infer.Estimate`` objects (R (3, 3), t (3,) mm; their images are drawn too); models: a BOP
    models folder (objects without a model are left out); image_of(scene_id, im_id) -> image path;
    camera_of(scene_id, im_id) -> K (3, 3) px; track(items, description): a progress bar.
    """
    from . import bop
    from .batch import load_models
    from .render.renderer import Renderer

    loaded = load_models(models)
    by_image: dict[tuple[int, int], list] = {key: [] for key in images}
    for e in estimates:
        by_image.setdefault((e.scene_id, e.im_id), []).append(e)
    todo = sorted(by_image.items())
    renderer = None
    try:
        for (scene_id, im_id), group in (track(todo, "overlays") if track is not None else todo):
            img = bop.read_image(image_of(scene_id, im_id))
            H, W = img.shape[:2]
            if renderer is None or (renderer.width, renderer.height) != (W, H):
                if renderer is not None:
                    renderer.close()
                renderer = Renderer(W, H)
                for obj_id, m in loaded.items():
                    renderer.add_model(obj_id, m.mesh)
            K = camera_of(scene_id, im_id)
            shown = [e for e in group if e.obj_id in loaded]
            masks = [renderer.render_depth(e.obj_id, K, e.R, e.t) > 0 for e in shown]
            overlay = pose_overlay(img, masks, [e.obj_id for e in shown], [e.score for e in shown])
            bop.write_image(folder / f"{scene_id:06d}_{im_id:06d}.png", overlay)
    finally:
        if renderer is not None:
            renderer.close()


__all__ = ["color_of", "to_rgb", "draw_masks", "gt_overview", "vectors_to_rgb", "csl_panel", "pose_overlay",
           "write_pose_overlays"]
