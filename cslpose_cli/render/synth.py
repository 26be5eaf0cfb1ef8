"""Synthetic training scenes in BOP format (``render-gt MODELS_DIR --out DATASET``).

Each image: a random subset of the objects at random poses (rotations uniform on the sphere,
distances in a range, positions over the whole image so some are cut by its border), mutual
occlusion, distractor clutter, a procedural grey background, random lighting and grey colourless
shading like T-LESS. Written per image: rgb/ (grey in 3 channels), depth/, mask/, mask_visib/,
obj_coords/ (NPZ, :mod:`cslpose_cli.maps`); per scene: scene_camera.json, scene_gt.json,
scene_gt_info.json; per split: ``render_config.json`` (the resolved configuration).

Determinism: image (scene s, image i) draws from ``np.random.default_rng([seed, s, i])`` only, so
any order, number of workers or ``--shard`` gives identical files; the sensor noise of
``depth_noise`` (:mod:`.depth_noise`) draws from its own ``[seed, s, i, 7]``, so a split with noise
shows the same scenes as one without. Resumable through per-image
records (:mod:`cslpose_cli.batch`).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .. import bop
from ..errors import ConfigError
from ..fileio import write_text_atomic
from ..geometry.camera import check_K
from ..maps import objcoords_path, write_objcoords
from .. import batch
from . import gtinfo
from .depth_noise import DEPTH_NOISE_MODELS, add_depth_noise
from .renderer import PIXEL_CONVENTIONS, Instance, Light, Renderer

DEFAULT_SPLIT = "train_synth"
CONFIG_NAME = "render_config.json"
#: Settings added after splits were rendered without them, with the value those splits had.
ADDED_KEYS = {"depth_noise": "none"}


@dataclass
class SynthConfig:
    """Everything that determines a synthetic split (saved as SPLIT/render_config.json).

    K: [fx, fy, cx, cy] px (default: T-LESS Primesense-like focal length, centred);
    objects_per_image / clutter_per_image: inclusive ranges; distance: camera-object centre
    distance range, mm; delta: visibility tolerance, mm; pixel_convention of the BOP masks and
    scene_gt_info ("opencv" exact, "bop" as the toolkit); depth_scale: mm per depth PNG unit;
    depth_noise: the sensor noise of the written depth ("none" or "primesense", :mod:`.depth_noise`;
    masks, scene_gt_info and object coordinates always come from the exact depth).
    """

    n_images: int = 1000
    width: int = 720
    height: int = 540
    K: list[float] | None = None
    obj_ids: list[int] | None = None
    seed: int = 0
    images_per_scene: int = 200
    objects_per_image: tuple[int, int] = (3, 6)
    clutter_per_image: tuple[int, int] = (1, 4)
    distance: tuple[float, float] = (450.0, 850.0)
    delta: float = gtinfo.DEFAULT_DELTA
    pixel_convention: str = "opencv"
    depth_scale: float = 0.1
    image_ext: str = "jpg"
    noise_sigma: tuple[float, float] = (0.0, 3.0)
    depth_noise: str = "none"

    def resolved(self, models: dict[int, batch.Model]) -> "SynthConfig":
        """Check values and fill defaults (K from the size, obj_ids from the models)."""
        c = SynthConfig(**asdict(self))
        if c.n_images < 1 or c.width < 8 or c.height < 8 or c.images_per_scene < 1:
            raise ConfigError("need n_images >= 1, width and height >= 8, images_per_scene >= 1")
        if c.K is None:
            f = 1075.0 * c.width / 720.0
            c.K = [f, f, (c.width - 1) / 2.0, (c.height - 1) / 2.0]
        if len(c.K) != 4 or min(c.K[0], c.K[1]) <= 0:
            raise ConfigError(f"K must be [fx, fy, cx, cy] with positive focal lengths, got {c.K}", entry="--K")
        c.obj_ids = sorted(models) if c.obj_ids is None else sorted(set(int(i) for i in c.obj_ids))
        missing = [i for i in c.obj_ids if i not in models]
        if missing:
            raise ConfigError(f"objects {missing} are not in the models folder (it has {sorted(models)})",
                              entry="--objects")
        for name in ("objects_per_image", "clutter_per_image", "distance", "noise_sigma"):
            lo, hi = getattr(c, name)
            if lo > hi or lo < 0:
                raise ConfigError(f"{name} must be a range lo <= hi with lo >= 0, got {(lo, hi)}")
            setattr(c, name, (type(lo)(lo), type(hi)(hi)))
        if c.objects_per_image[0] < 1:
            raise ConfigError("at least one object per image", entry="objects_per_image")
        if c.distance[0] < 50:
            raise ConfigError("distance must be >= 50 mm", entry="distance")
        if c.pixel_convention not in PIXEL_CONVENTIONS:
            raise ConfigError(f"pixel_convention must be one of {PIXEL_CONVENTIONS}", entry="--pixel-convention")
        if 1.25 * c.distance[1] + 200 > 65535 * c.depth_scale:  # keep far clutter inside the uint16 depth range
            c.depth_scale = float(np.ceil((1.25 * c.distance[1] + 200) / 65535 * 10) / 10)
        if c.depth_noise not in DEPTH_NOISE_MODELS:
            raise ConfigError(f"depth_noise must be one of {', '.join(DEPTH_NOISE_MODELS)}, got {c.depth_noise!r}",
                              entry="--depth-noise")
        if c.image_ext not in ("jpg", "png"):
            raise ConfigError("image_ext must be jpg or png")
        return c

    @property
    def K_matrix(self) -> np.ndarray:
        fx, fy, cx, cy = self.K
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def scene_of(self, index: int) -> tuple[int, int]:
        """Global image index -> (scene_id, im_id)."""
        return index // self.images_per_scene, index % self.images_per_scene

    def n_scenes(self) -> int:
        return -(-self.n_images // self.images_per_scene)

    def images_in_scene(self, scene_id: int) -> int:
        return min(self.images_per_scene, self.n_images - scene_id * self.images_per_scene)

    def to_json(self) -> dict:
        d = asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


# ----------------------------------------------------------------------------------------------
# Random scene content (pure functions of an rng)


def distractor_meshes() -> list:
    """A fixed library of clutter shapes (mm): boxes, cylinders, spheres, capsules, a torus."""
    import trimesh

    c = trimesh.creation
    return [c.box(extents=(60, 25, 15)), c.box(extents=(30, 30, 30)), c.box(extents=(90, 12, 12)),
            c.cylinder(radius=10, height=70, sections=24), c.cylinder(radius=28, height=18, sections=32),
            c.icosphere(subdivisions=2, radius=18), c.capsule(height=50, radius=9, count=[16, 8]),
            c.torus(major_radius=25, minor_radius=6, major_sections=32, minor_sections=12),
            c.cone(radius=20, height=45, sections=24), c.box(extents=(45, 45, 6))]


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3) (normalised Gaussian quaternion)."""
    from scipy.spatial.transform import Rotation

    q = rng.normal(size=4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def _position(rng, K, width, height, z, margin=0.08) -> np.ndarray:
    u = rng.uniform(-margin * width, (1 + margin) * width)
    v = rng.uniform(-margin * height, (1 + margin) * height)
    return z * np.linalg.solve(K, np.array([u, v, 1.0]))


def sample_scene(rng: np.random.Generator, cfg: SynthConfig, radii: dict[int, float], n_clutter_shapes: int):
    """Poses of objects and clutter for one image.

    radii: bounding-sphere radius per obj_id (mm). Returns (objects [(obj_id, R, t)], clutter
    [(shape index, R, t)]). Objects avoid interpenetration of their bounding spheres beyond 20 %.
    """
    K = cfg.K_matrix
    ids = np.asarray(cfg.obj_ids)
    k = int(rng.integers(cfg.objects_per_image[0], cfg.objects_per_image[1] + 1))
    chosen = rng.choice(ids, size=k, replace=k > len(ids))
    objects: list[tuple[int, np.ndarray, np.ndarray]] = []
    for obj_id in chosen:
        r = radii[int(obj_id)]
        for _ in range(50):
            t = _position(rng, K, cfg.width, cfg.height, rng.uniform(*cfg.distance))
            if all(np.linalg.norm(t - t2) >= 0.8 * (r + radii[o2]) for o2, _, t2 in objects):
                break
        objects.append((int(obj_id), random_rotation(rng), t))
    clutter = []
    for _ in range(int(rng.integers(cfg.clutter_per_image[0], cfg.clutter_per_image[1] + 1))):
        z = rng.uniform(0.7 * cfg.distance[0], 1.2 * cfg.distance[1])
        clutter.append((int(rng.integers(n_clutter_shapes)), random_rotation(rng), _position(rng, K, cfg.width,
                                                                                              cfg.height, z, 0.0)))
    return objects, clutter


def random_light(rng: np.random.Generator) -> Light:
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.4  # from the camera's side towards the scene
    return Light(direction=d / np.linalg.norm(d), intensity=float(rng.uniform(0.75, 1.15)),
                 ambient=float(rng.uniform(0.15, 0.45)), specular=float(rng.uniform(0.0, 0.35)),
                 shininess=float(rng.uniform(5.0, 40.0)))


def procedural_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A grey background (H, W) uint8: smooth noise at a random scale, a gradient, random shapes."""
    import cv2

    cell = int(rng.integers(8, 64))
    low = rng.uniform(0, 1, size=(height // cell + 2, width // cell + 2)).astype(np.float32)
    img = cv2.resize(low, (width, height), interpolation=cv2.INTER_LINEAR)
    a = rng.uniform(0, 2 * np.pi)
    gx = (np.cos(a) / width * np.arange(width, dtype=np.float32))[None, :]
    gy = (np.sin(a) / height * np.arange(height, dtype=np.float32))[:, None]
    base, contrast, slope = rng.uniform(40, 200), rng.uniform(10, 60), rng.uniform(-40, 40)
    img = (contrast * img + (base - 0.5 * contrast)) + slope * (gx + gy)
    for _ in range(int(rng.integers(3, 12))):
        col = float(rng.uniform(0, 255))
        kind = int(rng.integers(3))
        p1 = (int(rng.integers(width)), int(rng.integers(height)))
        if kind == 0:
            p2 = (int(rng.integers(width)), int(rng.integers(height)))
            cv2.line(img, p1, p2, col, int(rng.integers(1, 8)), cv2.LINE_AA)
        elif kind == 1:
            p2 = (p1[0] + int(rng.integers(10, width // 3)), p1[1] + int(rng.integers(10, height // 3)))
            cv2.rectangle(img, p1, p2, col, -1 if rng.uniform() < 0.5 else int(rng.integers(1, 5)))
        else:
            axes = (int(rng.integers(5, width // 6)), int(rng.integers(5, height // 6)))
            cv2.ellipse(img, p1, axes, float(rng.uniform(0, 180)), 0, 360, col, -1, cv2.LINE_AA)
    return np.clip(img, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# Worker


_STATE: dict = {}


def _init_worker(models_dir: str, cfg_json: dict, out: str, split: str) -> None:
    cfg = SynthConfig(**{k: (tuple(v) if k in ("objects_per_image", "clutter_per_image", "distance", "noise_sigma")
                             else v) for k, v in cfg_json.items()})
    models = batch.load_models(models_dir, cfg.obj_ids)
    r = Renderer(cfg.width, cfg.height)
    for obj_id, m in models.items():
        r.add_model(obj_id, m.mesh)
    shapes = distractor_meshes()
    for i, mesh in enumerate(shapes):
        r.add_model(("clutter", i), mesh)
    r_bop = None
    if cfg.pixel_convention == "bop":
        r_bop = Renderer(cfg.width, cfg.height, pixel_convention="bop")
        for obj_id, m in models.items():
            r_bop.add_model(obj_id, m.mesh)
    radii = {obj_id: float(np.linalg.norm(m.mesh.vertices - m.mesh.bounds.mean(axis=0), axis=1).max())
             for obj_id, m in models.items()}
    _STATE.clear()
    _STATE.update(cfg=cfg, models=models, renderer=r, renderer_bop=r_bop, radii=radii, n_shapes=len(shapes),
                  out=Path(out), split=split)


def render_image(job: tuple[int, int, bool]) -> tuple[int, int]:
    """Render and write one image (in a worker). job = (scene_id, im_id, write an overview)."""
    scene_id, im_id, overview = job
    st = _STATE
    cfg: SynthConfig = st["cfg"]
    r: Renderer = st["renderer"]
    out, split = st["out"], st["split"]
    K = cfg.K_matrix
    W, H = cfg.width, cfg.height
    rng = np.random.default_rng([cfg.seed, scene_id, im_id])
    objects, clutter = sample_scene(rng, cfg, st["radii"], st["n_shapes"])
    light = random_light(rng)
    for obj_id in cfg.obj_ids:
        r.set_albedo(obj_id, float(rng.uniform(0.45, 0.85)))
    for i in range(st["n_shapes"]):
        r.set_albedo(("clutter", i), float(rng.uniform(0.15, 0.95)))
    background = procedural_background(rng, W, H)
    sigma = float(rng.uniform(*cfg.noise_sigma))
    noise = sigma * rng.standard_normal((H, W), dtype=np.float32) if sigma > 0 else 0.0

    insts = [Instance(o, R, t) for o, R, t in objects]
    scene = r.render_scene(K, insts, clutter=[Instance(("clutter", s), R, t) for s, R, t in clutter], shade=True,
                           light=light, region=gtinfo.amodal_region(W, H))
    depth = scene.depth
    gray = np.where(depth > 0, scene.gray, background)
    if sigma > 0:
        g = gray.astype(np.float32)
        g += noise
        np.clip(g, 0.0, 255.0, out=g)
        gray = np.rint(g, out=g).astype(np.uint8)
    poses = [bop.GtPose(o, R, t) for o, R, t in objects]

    # BOP ground truth (the chosen convention) and exact object coordinates (always OpenCV's).
    exact = gtinfo.image_gt(scene.instances, depth, K, cfg.delta)
    if st["renderer_bop"] is not None:
        bop_renders = gtinfo.render_instances(st["renderer_bop"], K, poses)
        gts = gtinfo.image_gt(bop_renders, depth, K, cfg.delta)
    else:
        gts = exact

    sdir = bop.scene_dir(out, split, scene_id)
    bop.write_image(sdir / "rgb" / f"{im_id:06d}.{cfg.image_ext}", np.repeat(gray[..., None], 3, axis=2))
    if cfg.depth_noise != "none":  # the sensor's view of the scene; masks and GT stay exact
        depth = add_depth_noise(depth, K, cfg.depth_noise, np.random.default_rng([cfg.seed, scene_id, im_id, 7]))
    bop.write_depth(sdir / "depth" / f"{im_id:06d}.png", depth, cfg.depth_scale)
    for gt_id, (g, ex, pose) in enumerate(zip(gts, exact, poses)):
        bop.write_mask(bop.mask_path(out, split, scene_id, im_id, gt_id), g.mask)
        bop.write_mask(bop.mask_path(out, split, scene_id, im_id, gt_id, visib=True), g.mask_visib)
        oc = gtinfo.object_coordinates(scene.instances[gt_id], ex.mask_visib, K, pose, st["models"][pose.obj_id].info)
        write_objcoords(objcoords_path(out, split, scene_id, im_id, gt_id), oc)
    if overview:
        from ..vis import gt_overview

        pic = gt_overview(gray, [g.mask_visib for g in gts], [p.obj_id for p in poses],
                          [g.info.visib_fract for g in gts])
        bop.write_image(Path(out) / split / "overview" / f"{scene_id:06d}_{im_id:06d}.png", pic)
    batch.write_record(batch.record_path(out, split, scene_id, im_id), bop.SceneCamera(K, cfg.depth_scale), poses,
                      [g.info for g in gts])
    return scene_id, im_id


# ----------------------------------------------------------------------------------------------
# Planning and running


@dataclass
class SynthPlan:
    """What a run will do: pending (scene_id, im_id, overview) jobs and the scenes it covers."""

    cfg: SynthConfig
    models_dir: Path
    out: Path
    split: str
    jobs: list[tuple[int, int, bool]]
    scenes: list[int]
    done: int = 0
    remaining_per_scene: dict[int, int] = field(default_factory=dict)


def plan_synthesis(models_dir: str | Path, out: str | Path, cfg: SynthConfig, *, split: str = DEFAULT_SPLIT,
                   shard: tuple[int, int] = (1, 1), overview: int = 0, overwrite: bool = False) -> SynthPlan:
    """Check inputs, save the resolved config, and list the images still to render.

    A split rendered before with a different configuration (other than n_images) is an error
    unless ``overwrite`` (which deletes the split first). ``overview``: write N overview PNGs,
    for images spread evenly over the whole set.
    """
    models_dir, out = Path(models_dir), Path(out)
    models = batch.load_models(models_dir, cfg.obj_ids)
    cfg = cfg.resolved(models)
    check_K(cfg.K_matrix, name="--K")
    split_dir = out / split
    cfg_path = split_dir / CONFIG_NAME
    if split_dir.exists() and overwrite:
        shutil.rmtree(split_dir)
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        new = cfg.to_json()
        diff = sorted(k for k in new if k != "n_images" and old.get(k, ADDED_KEYS.get(k)) != new[k])
        if diff:
            raise ConfigError(f"this split was rendered with other settings ({', '.join(diff)} differ): rerun with the "
                              "same options to resume, use another --split, or pass --overwrite", path=cfg_path)
    elif split_dir.exists() and any(split_dir.iterdir()):
        raise ConfigError("the split folder exists and was not made by render-gt; choose another --split or pass "
                          "--overwrite", path=split_dir)
    split_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(cfg_path, json.dumps(cfg.to_json(), indent=2) + "\n")
    _copy_models(models_dir, out, models)
    cam_path = out / "camera.json"
    if not cam_path.exists():
        bop.write_camera(cam_path, bop.Camera(cfg.K_matrix, cfg.width, cfg.height, cfg.depth_scale))

    step = max(1, cfg.n_images // overview) if overview > 0 else 0
    scenes = [s for s in range(cfg.n_scenes()) if batch.in_shard(s, shard)]
    pending, remaining, done = [], {}, 0
    for s in scenes:
        have = batch.done_images(out, split, s)
        todo = [i for i in range(cfg.images_in_scene(s)) if i not in have]
        done += cfg.images_in_scene(s) - len(todo)
        remaining[s] = len(todo)
        for i in todo:
            g = s * cfg.images_per_scene + i
            pending.append((s, i, bool(step) and g % step == 0 and g // step < overview))
    return SynthPlan(cfg, models_dir, out, split, pending, scenes, done, remaining)


def _copy_models(models_dir: Path, out: Path, models: dict[int, batch.Model]) -> None:
    """Put the models beside the data (OUT/models) unless they are already there."""
    dest = out / "models"
    if dest.resolve() == models_dir.resolve() or (dest / "models_info.json").exists():
        return
    dest.mkdir(parents=True, exist_ok=True)
    for obj_id in models:
        shutil.copyfile(bop.model_path(models_dir, obj_id), bop.model_path(dest, obj_id))
    bop.write_models_info(dest / "models_info.json", {i: m.info for i, m in models.items()})


def finalize_scene(out: Path, split: str, scene_id: int, n_images: int) -> None:
    """Assemble a scene's scene_camera / scene_gt / scene_gt_info JSON from its image records."""
    cams, gts, infos = {}, {}, {}
    for im_id in range(n_images):
        rec = batch.read_record(batch.record_path(out, split, scene_id, im_id))
        cams[im_id], gts[im_id], infos[im_id] = rec["scene_camera"], rec["scene_gt"], rec["scene_gt_info"]
    sdir = bop.scene_dir(out, split, scene_id)
    bop.write_scene_camera(sdir / "scene_camera.json", cams)
    bop.write_scene_gt(sdir / "scene_gt.json", gts)
    bop.write_scene_gt_info(sdir / "scene_gt_info.json", infos)


def run_synthesis(plan: SynthPlan, workers: int = 1) -> Iterator[tuple[int, int]]:
    """Render the plan's images (yielding (scene_id, im_id) as each is written) and write each
    scene's JSON files when its last image is done (also scenes completed by an earlier run)."""
    cfg = plan.cfg
    remaining = dict(plan.remaining_per_scene)
    for s, n in remaining.items():
        if n == 0 and not (bop.scene_dir(plan.out, plan.split, s) / "scene_gt_info.json").exists():
            finalize_scene(plan.out, plan.split, s, cfg.images_in_scene(s))
    init_args = (str(plan.models_dir), cfg.to_json(), str(plan.out), plan.split)
    for scene_id, im_id in batch.run_jobs(plan.jobs, render_image, _init_worker, init_args, workers):
        remaining[scene_id] -= 1
        if remaining[scene_id] == 0:
            finalize_scene(plan.out, plan.split, scene_id, cfg.images_in_scene(scene_id))
        yield scene_id, im_id


__all__ = ["DEFAULT_SPLIT", "SynthConfig", "SynthPlan", "plan_synthesis", "run_synthesis", "finalize_scene",
           "sample_scene", "random_rotation", "procedural_background", "distractor_meshes"]
