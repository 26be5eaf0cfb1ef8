"""A small synthetic BOP dataset with known symmetries, for scoring tests, benchmarks and the
agreement check against the BOP toolkit.

Objects (trimesh primitives, mm): 1 a box (three 2-fold axes: not one cyclic group), 2 a cylinder
(continuous about z and 2-fold flip: 630 expansion transforms), 3 a square prism on an offset axis
(4-fold about a line through (0, 12, 0)), 4 a cylinder on an offset axis (continuous, offset
(15, 0, 0)), 5 an asymmetric L-shape (no symmetry). Scenes place several instances per image in
front of a plane-free background; the test depth is the rendered nearest surface of all instances
(:class:`cslpose_cli.render.renderer.Renderer`), scene_gt_info comes from per-instance renders.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import bop
from ..geometry.mesh import basic_model_info
from ..geometry.rotations import axis_angle_to_matrix


def _rot(axis, angle) -> np.ndarray:
    return axis_angle_to_matrix(np.asarray(axis, float), float(angle))


def _sym4(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """4x4 [R t; 0 1] of a rotation about the line through ``centre``: t = c - R c."""
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, centre - R @ centre
    return M


def _subdivide(mesh, target_vertices: int):
    while len(mesh.vertices) < target_vertices:
        mesh = mesh.subdivide()
    return mesh


def make_models(subdivide_to: int = 0, n_objects: int = 5) -> dict[int, tuple[object, bop.ModelInfo]]:
    """The objects: obj_id -> (trimesh mesh, models_info entry with symmetries).

    Ids 1-5 are the five shapes above; further ids (``n_objects`` > 5) repeat them, scaled by
    1.15, 1.3, ... ``subdivide_to``: subdivide each mesh until it has at least that many vertices.
    """
    import trimesh

    pi = np.pi
    out = {}
    box = trimesh.creation.box(extents=[40.0, 60.0, 80.0])
    out[1] = (box, [_sym4(_rot([1, 0, 0], pi), np.zeros(3)), _sym4(_rot([0, 1, 0], pi), np.zeros(3)),
                    _sym4(_rot([0, 0, 1], pi), np.zeros(3))], [])
    cyl = trimesh.creation.cylinder(radius=25.0, height=70.0, sections=64)
    out[2] = (cyl, [_sym4(_rot([1, 0, 0], pi), np.zeros(3))], [(np.array([0.0, 0, 1]), np.zeros(3))])
    c3 = np.array([0.0, 12.0, 0.0])
    prism = trimesh.creation.box(extents=[40.0, 40.0, 60.0])
    prism.apply_translation(c3)
    out[3] = (prism, [_sym4(_rot([0, 0, 1], k * pi / 2), c3) for k in (1, 2, 3)], [])
    c4 = np.array([15.0, 0.0, 0.0])
    cyl2 = trimesh.creation.cylinder(radius=20.0, height=50.0, sections=48)
    cyl2.apply_translation(c4)
    out[4] = (cyl2, [], [(np.array([0.0, 0, 1]), c4)])
    a = trimesh.creation.box(extents=[60.0, 20.0, 20.0])
    b = trimesh.creation.box(extents=[20.0, 40.0, 20.0])
    b.apply_translation([20.0, 30.0, 0.0])
    c = trimesh.creation.box(extents=[20.0, 20.0, 30.0])
    c.apply_translation([-20.0, 0.0, 25.0])
    ell = trimesh.util.concatenate([a, b, c])
    out[5] = (ell, [], [])
    models = {}
    for obj_id in range(1, n_objects + 1):
        mesh, disc, cont = out[(obj_id - 1) % 5 + 1]
        scale = 1.0 + 0.15 * ((obj_id - 1) // 5)
        if scale != 1.0:
            mesh = mesh.copy()
            mesh.apply_scale(scale)
            disc = [np.block([[M[:3, :3], scale * M[:3, 3:]], [M[3:]]]) for M in disc]
            cont = [(axis, scale * offset) for axis, offset in cont]
        if subdivide_to:
            mesh = _subdivide(mesh, subdivide_to)
        info = basic_model_info(np.asarray(mesh.vertices))
        info.symmetries_discrete, info.symmetries_continuous = disc, cont
        models[obj_id] = (mesh, info)
    return models


@dataclass
class SyntheticSpec:
    """Size of the dataset: scenes x images, instances per image, image size, camera."""

    scenes: int = 1
    images: int = 4
    instances: int = 5
    width: int = 320
    height: int = 240
    focal: float = 300.0
    subdivide_to: int = 0
    objects: int = 5
    seed: int = 0


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def random_poses(spec: SyntheticSpec, rng: np.random.Generator) -> dict[int, dict[int, list[bop.GtPose]]]:
    """Random GT poses: scene_id -> im_id -> instances (objects drawn uniformly, 450-700 mm away,
    within the central 60 % of the image)."""
    W, H, f = spec.width, spec.height, spec.focal
    out: dict[int, dict[int, list[bop.GtPose]]] = {}
    for scene_id in range(1, spec.scenes + 1):
        for im_id in range(spec.images):
            poses = []
            for _ in range(spec.instances):
                obj_id = int(rng.integers(1, spec.objects + 1))
                z = rng.uniform(450.0, 700.0)
                xy = rng.uniform(-0.3, 0.3, size=2) * np.array([W, H]) / f * z
                poses.append(bop.GtPose(obj_id, random_rotation(rng), np.array([xy[0], xy[1], z])))
            out.setdefault(scene_id, {})[im_id] = poses
    return out


def make_dataset(root: str | Path, spec: SyntheticSpec | None = None, *, split: str = "test",
                 targets_file: bool = True, poses: dict[int, dict[int, list[bop.GtPose]]] | None = None
                 ) -> dict[int, tuple[object, bop.ModelInfo]]:
    """Write a BOP dataset to ``root``: camera.json, models/ and models_eval/ (same meshes),
    SPLIT/{scene}/scene_gt.json, scene_gt_info.json, scene_camera.json, depth/*.png and (when
    ``targets_file``) test_targets_bop19.json. ``poses`` (scene_id -> im_id -> GT instances)
    replaces the random placement. Returns the models (obj_id -> (mesh, info))."""
    from ..render.renderer import Renderer

    spec = spec or SyntheticSpec()
    root = Path(root)
    rng = np.random.default_rng(spec.seed)
    models = make_models(spec.subdivide_to, spec.objects)
    for folder in ("models", "models_eval"):
        for obj_id, (mesh, _) in models.items():
            bop.write_model(bop.model_path(root / folder, obj_id), mesh)
        bop.write_models_info(root / folder / "models_info.json", {o: info for o, (_, info) in models.items()})
    W, H, f = spec.width, spec.height, spec.focal
    K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    bop.write_camera(root / "camera.json", bop.Camera(K, W, H, 1.0))
    targets = []
    ren = Renderer(W, H)
    try:
        for obj_id, (mesh, _) in models.items():
            ren.add_model(obj_id, mesh)
        for scene_id, scene_poses in (poses or random_poses(spec, rng)).items():
            sdir = bop.scene_dir(root, split, scene_id)
            gts, infos, cams = {}, {}, {}
            for im_id, im_poses in sorted(scene_poses.items()):
                depths = [ren.render_depth(g.obj_id, K, g.R_m2c, g.t_m2c) for g in im_poses]
                stack = np.stack([np.where(d > 0, d, np.inf) for d in depths])
                scene_depth = stack.min(axis=0)
                owner = np.where(np.isfinite(scene_depth), stack.argmin(axis=0), -1)
                scene_depth = np.where(np.isfinite(scene_depth), scene_depth, 0.0)
                im_infos = []
                for k, d in enumerate(depths):
                    n_all = int((d > 0).sum())
                    n_vis = int((owner == k).sum())
                    im_infos.append(bop.GtInfo(_box(d > 0), _box(owner == k), n_all, n_all, n_vis,
                                               n_vis / n_all if n_all else 0.0))
                bop.write_depth(sdir / "depth" / f"{im_id:06d}.png", scene_depth, 0.1)
                gts[im_id], infos[im_id] = im_poses, im_infos
                cams[im_id] = bop.SceneCamera(K, 0.1)
                counts: dict[int, int] = {}
                for g, inf in zip(im_poses, im_infos):
                    if inf.visib_fract >= 0.1:
                        counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
                targets += [bop.Target(scene_id, im_id, o, n) for o, n in sorted(counts.items())]
            bop.write_scene_gt(sdir / "scene_gt.json", gts)
            bop.write_scene_gt_info(sdir / "scene_gt_info.json", infos)
            bop.write_scene_camera(sdir / "scene_camera.json", cams)
    finally:
        ren.close()
    if targets_file:
        bop.write_targets(root / "test_targets_bop19.json", targets)
    return models


def _box(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return (-1, -1, -1, -1)
    return (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))


def perturb(R: np.ndarray, t: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_mm: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """A pose near (R, t): rotated by ``rot_deg`` about a random axis (model frame) and shifted by
    ``trans_mm`` in a random direction."""
    axis = rng.normal(size=3)
    d = rng.normal(size=3)
    return R @ _rot(axis, np.radians(rot_deg)), t + trans_mm * d / np.linalg.norm(d)


def make_results(dataset_root: str | Path, path: str | Path, *, split: str = "test", seed: int = 1,
                 copies: int = 1, time_per_image: float = 0.25) -> list[bop.PoseEstimate]:
    """A results CSV for a synthetic dataset: per GT instance ``copies`` estimates with errors from
    tiny to large (some exact, some composed with a symmetry), some instances missed, some false
    positives. Returns the estimates written."""
    from ..geometry.symmetry import eval_symmetry_transforms

    rng = np.random.default_rng(seed)
    root = Path(dataset_root)
    infos = bop.read_models_info(root / "models_eval" / "models_info.json")
    ests = []
    for scene_id in bop.scene_ids(root, split):
        sdir = bop.scene_dir(root, split, scene_id)
        for im_id, gts in sorted(bop.read_scene_gt(sdir / "scene_gt.json").items()):
            for g in gts:
                if rng.random() < 0.1:
                    continue  # missed
                sym_R, sym_t = eval_symmetry_transforms(infos[g.obj_id])
                for _ in range(copies):
                    s = int(rng.integers(len(sym_R)))
                    R = g.R_m2c @ sym_R[s]
                    t = g.R_m2c @ sym_t[s] + g.t_m2c
                    kind = rng.random()
                    if kind < 0.15:
                        pass  # exact up to symmetry
                    else:
                        scale = infos[g.obj_id].diameter
                        R, t = perturb(R, t, rng, rng.uniform(0, 25), rng.uniform(0, 0.3) * scale)
                    ests.append(bop.PoseEstimate(scene_id, im_id, g.obj_id, float(rng.random()), R, t, time_per_image))
            if rng.random() < 0.5:  # a false positive
                g = gts[int(rng.integers(len(gts)))]
                R, t = perturb(g.R_m2c, g.t_m2c, rng, 90.0, 80.0)
                ests.append(bop.PoseEstimate(scene_id, im_id, g.obj_id, float(rng.random()), R, t, time_per_image))
    bop.write_results(path, ests)
    return ests
