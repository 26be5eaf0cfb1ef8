"""A tiny BOP training split made analytically for the training tests (no renderer needed).

Objects are boxes ray-cast exactly per pixel (slab method) with a z-buffer between instances;
object points, masks, scene_gt_info and the star/dash maps follow from the geometry, and are
written with the project's own writers (bop.py, maps.py). Each object gets a different symmetry
spec so that every branch of the losses runs: 2-fold about z, continuous about z, none, and 2-fold
about an axis offset from the origin (the box is centred off the origin).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cslpose_cli import bop, maps
from cslpose_cli.geometry import csl
from cslpose_cli.geometry.camera import pixel_grid, pixel_rays
from cslpose_cli.geometry.rotations import axis_angle_to_matrix
from cslpose_cli.geometry.symmetry import SymmetrySpec

Z = np.array([0.0, 0.0, 1.0])
# obj_id -> (box half sizes mm, box centre in the model frame mm, symmetry spec)
OBJECTS = {
    1: (np.array([30.0, 20.0, 15.0]), np.zeros(3), SymmetrySpec(2, Z, np.zeros(3))),
    2: (np.array([20.0, 20.0, 25.0]), np.zeros(3), SymmetrySpec(0, Z, np.zeros(3))),
    3: (np.array([25.0, 15.0, 10.0]), np.zeros(3), SymmetrySpec(1)),
    4: (np.array([30.0, 15.0, 12.0]), np.array([10.0, 0.0, 0.0]), SymmetrySpec(2, Z, np.array([10.0, 0.0, 0.0]))),
}


def _ray_box(R: np.ndarray, t: np.ndarray, rays: np.ndarray, half: np.ndarray, centre: np.ndarray):
    """Distances along unit camera rays (H, W, 3) to a box (model frame) at pose (R, t); inf = miss.
    Returns (dist (H, W), points (H, W, 3) model frame, normals (H, W, 3) model frame)."""
    o = R.T @ (-t) - centre  # camera centre in box coordinates
    d = rays @ R  # ray directions in the model frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - o) / d
        t2 = (half - o) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmin > 0)
    dist = np.where(hit, tmin, np.inf)
    p = o + np.where(hit, tmin, 0.0)[..., None] * d
    face = np.argmax(np.abs(p) / half, axis=-1)
    normal = np.zeros_like(p)
    np.put_along_axis(normal, face[..., None], np.sign(np.take_along_axis(p, face[..., None], -1)), -1)
    return dist, p + centre, normal


def make_tiny_dataset(root: Path, *, objects=(1, 2, 3, 4), n_images: int = 8, width: int = 128, height: int = 96,
                      per_image: int = 2, seed: int = 0, split: str = "train_synth") -> Path:
    """Write ``root/split/000000`` with ``n_images`` images; returns the dataset root."""
    rng = np.random.default_rng(seed)
    K = np.array([[170.0, 0.0, width / 2 - 0.5], [0.0, 170.0, height / 2 - 0.5], [0.0, 0.0, 1.0]])
    sdir = bop.scene_dir(root, split, 0)
    uv = pixel_grid((0, 0, width, height))
    rays = pixel_rays(uv, K)
    gts, infos, cams = {}, {}, {}
    for im_id in range(n_images):
        obj_ids = [objects[(im_id * per_image + k) % len(objects)] for k in range(per_image)]
        poses, hits = [], []
        for k, obj_id in enumerate(obj_ids):
            ax = rng.normal(size=3)
            R = axis_angle_to_matrix(ax, rng.uniform(0, np.pi))
            shift = (k - (per_image - 1) / 2) * 45.0
            t = np.array([shift + rng.normal(0, 5), rng.normal(0, 5), rng.uniform(260, 320)])
            half, centre, _ = OBJECTS[obj_id]
            hits.append(_ray_box(R, t, rays, half, centre))
            poses.append(bop.GtPose(obj_id, R, t))
        dists = np.stack([h[0] for h in hits])
        nearest = np.argmin(dists, axis=0)
        img = rng.uniform(20, 60, size=(height, width)).astype(np.float32)
        gt_infos = []
        for k, (pose, (dist, p_obj, normal)) in enumerate(zip(poses, hits)):
            mask = np.isfinite(dist)
            visib = mask & (nearest == k)
            shade = 90 + 110 * np.abs(normal @ pose.R_m2c.T @ np.array([0.3, -0.4, -0.87]))
            texture = 25 * np.sin(p_obj[..., 0] / 4.0) * np.cos(p_obj[..., 1] / 5.0)
            img = np.where(visib, shade + texture, img)
            ys, xs = np.nonzero(mask)
            bbox_obj = (int(xs.min()), int(ys.min()), int(np.ptp(xs) + 1), int(np.ptp(ys) + 1)) if len(xs) else (-1,) * 4
            vy, vx = np.nonzero(visib)
            bbox_vis = (int(vx.min()), int(vy.min()), int(np.ptp(vx) + 1), int(np.ptp(vy) + 1)) if len(vx) else (-1,) * 4
            n_all, n_vis = int(mask.sum()), int(visib.sum())
            gt_infos.append(bop.GtInfo(bbox_obj, bbox_vis, n_all, n_all, n_vis, n_vis / max(n_all, 1)))
            if n_vis == 0:
                continue
            x, y, w, h = bbox_vis
            win = (slice(y, y + h), slice(x, x + w))
            m = visib[win]
            xyz = p_obj[win].astype(np.float32)
            spec = OBJECTS[pose.obj_id][2]
            maps.write_objcoords(maps.objcoords_path(root, split, 0, im_id, k),
                                 maps.ObjCoords(pose.obj_id, np.array(bbox_vis), m, xyz))
            star = csl.star(xyz, spec)
            dash = csl.dash(xyz, pose.R_m2c, uv[win], K, spec).astype(np.float32)
            maps.write_encoded(maps.encoded_path(root, split, 0, im_id, k),
                               maps.EncodedMaps(pose.obj_id, np.array(bbox_vis), m, star, dash, spec))
        rgb = np.clip(np.stack([img, img * 0.95, img * 1.05], -1), 0, 255).astype(np.uint8)
        bop.write_image(sdir / "rgb" / f"{im_id:06d}.png", rgb)
        gts[im_id], infos[im_id] = poses, gt_infos
        cams[im_id] = bop.SceneCamera(K=K)
    bop.write_scene_gt(sdir / "scene_gt.json", gts)
    bop.write_scene_gt_info(sdir / "scene_gt_info.json", infos)
    bop.write_scene_camera(sdir / "scene_camera.json", cams)
    return root
