"""Training data: instances of a BOP split, crops around their boxes, resampled maps, augmentation.

Crops follow :mod:`cslpose_cli.crops` (shared with inference). Training crops are centred on the
instance's visible box (``crop.box: visib``, what a detector sees) or its amodal box (``obj``, as
the authors), with a random scale and shift.

Maps are resampled to the output grid by nearest neighbour, so no value is blended across the mask
boundary (or across anything): every target is the exact value of one image pixel, and the targets
at an output pixel belong to the image pixel nearest to its centre.

Sampling is a deterministic stream: the sample at global position ``pos`` belongs to epoch
``pos // L`` (L = instances x crops_per_instance) and its instance is the epoch's seeded
permutation at ``pos % L``. Its photometric augmentation is drawn from ``default_rng([seed, pos])``.
Its crop geometry (scale, shift) is drawn

* with ``data.crop_variants`` V = 0 from the same generator: a fresh crop for every sample;
* with V > 0 from ``default_rng([seed, GEOMETRY, scene, image, gt, v])``: every instance has V
  fixed crops, the d-th draw of an instance (d = epoch x crops_per_instance + copy) takes variant
  d mod V. Those crops are what the crop cache (:mod:`.cache`) stores, so a cached and an uncached
  run see the same samples.

So the data do not depend on the number of workers or processes, augmentation is fresh every
epoch, and a resumed run sees exactly the batches it would have seen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .. import bop, maps
from ..config import AugmentConfig, CropConfig, DataConfig
from ..errors import FormatError
from ..geometry.csl import undash
from ..geometry.symmetry import SymmetrySpec, symmetries_from_models_info
from ..batch import skipped_images
from ..crops import GRAY_WEIGHTS, box_center_side, crop_image, crop_uv, nearest_in_window, normalise, to_gray

#: Stream key of the crop-geometry generator of fixed variants (see the module docstring).
GEOMETRY = 104729
#: Stream key of the choice of negative instances (:func:`choose_negatives`).
NEGATIVES = 130363


@dataclass(frozen=True)
class Instance:
    """One GT instance usable for training (visib_fract above the threshold, maps present)."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    bbox_obj: tuple[int, int, int, int]
    bbox_visib: tuple[int, int, int, int]
    K: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    image_path: str
    map_path: str
    split: str  # the split folder the instance comes from


def augment(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Photometric augmentation of one crop (n, n[, 3]) float32 on the 0..255 scale -> the
    augmented gray crop (n, n) float32; see :func:`augment_batch`."""
    return augment_batch(np.asarray(img, dtype=np.float32)[None], [rng], cfg)[0]


def augment_batch(imgs: np.ndarray, rngs: list[np.random.Generator], cfg: AugmentConfig) -> np.ndarray:
    """Photometric augmentation of crops (B, n, n[, 3]) float32 (0..255), each from its own
    generator, returned as the augmented gray crops (B, n, n) float32 (a new array): contrast about
    the crop mean, U(lo, hi), one factor per channel with probability ``per_channel_prob``; gray;
    additive Gaussian noise; brightness U(-b, b); clip to 0..255. Noise of ``noise_std`` per colour
    channel is drawn as the gray noise it becomes (sigma x |GRAY_WEIGHTS|: the same distribution at a
    third of the cost). Every crop's draws come from its generator alone, in a fixed order, so a
    crop is augmented alike in any batch."""
    x = np.asarray(imgs, dtype=np.float32)
    B = x.shape[0]
    channels = 1 if x.ndim == 3 else x.shape[-1]
    lo, hi = cfg.contrast
    contrast = np.empty((B, channels), dtype=np.float32)
    noise = np.empty(x.shape[:3], dtype=np.float32)
    bright = np.zeros(B, dtype=np.float32)
    sigma = cfg.noise_std * (float(np.linalg.norm(GRAY_WEIGHTS)) if channels == 3 else 1.0)
    for b, rng in enumerate(rngs):
        per_channel = channels > 1 and rng.random() < cfg.per_channel_prob
        contrast[b] = rng.uniform(lo, hi, size=channels if per_channel else 1)
        if cfg.noise_std > 0:
            noise[b] = rng.standard_normal(size=x.shape[1:3], dtype=np.float32)
        if cfg.brightness > 0:
            bright[b] = rng.uniform(-cfg.brightness, cfg.brightness)
    # gray((x - m) c + m) = x . (w c) + m . (w (1 - c)), w the gray weights (1 for gray crops).
    w = GRAY_WEIGHTS if channels == 3 else np.ones(1, dtype=np.float32)
    flat = x.reshape(B, -1, channels)  # (B, P, C)
    mean = np.matmul(np.ones((1, flat.shape[1]), dtype=np.float32), flat)[:, 0] / flat.shape[1]  # (B, C), fast
    wc = w * contrast
    offset = (mean * (w - wc)).sum(axis=1) + bright  # (B,)
    gray = np.matmul(flat, wc[:, :, None]).reshape(x.shape[:3])
    gray += offset[:, None, None]
    if cfg.noise_std > 0:
        gray += np.float32(sigma) * noise
    return np.clip(gray, 0.0, 255.0, out=gray)


# ------------------------------------------------------------------------------------------------
# The instance index


def _image_kind(dataset: Path, split: str, scene_id: int, kind: str) -> str:
    if kind != "auto":
        return kind
    return "rgb" if (bop.scene_dir(dataset, split, scene_id) / "rgb").is_dir() else "gray"


def heldout_images(im_ids: list[int], fraction: float) -> set[int]:
    """The held-out images of a scene: the last ``round(fraction * len)`` of its sorted image ids
    (a contiguous block, so that held-out frames of a real sequence are not neighbours of training
    frames except at one boundary)."""
    ids = sorted(im_ids)
    k = int(round(fraction * len(ids)))
    return set(ids[len(ids) - k:]) if k > 0 else set()


def index_instances(cfg: DataConfig, method: str, *, split: str | None = None, holdout: float = 0.0,
                    part: str = "all", required: bool = True) -> list[Instance]:
    """Every usable instance of the split (``cfg.split`` unless given), sorted by (scene, image, gt).

    Usable: obj_id among ``cfg.objects`` (all when None), visib_fract > ``min_visib_fract``. Its map
    file (csl: ``csl/``; baselines: ``obj_coords/``) must exist, else FormatError naming the first
    missing file and the command that writes it. ``part``: "all" images, or with ``holdout`` > 0
    only the "train" images or only the held-out "val" images of each scene (:func:`heldout_images`).
    No usable instance is a FormatError when ``required``, else an empty list.
    """
    dataset = Path(cfg.dataset)
    split = split or cfg.split
    wanted = None if cfg.objects is None else set(cfg.objects)
    out: list[Instance] = []
    missing: list[Path] = []
    for scene_id in bop.scene_ids(dataset, split):
        sdir = bop.scene_dir(dataset, split, scene_id)
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        infos_path = sdir / "scene_gt_info.json"
        if not infos_path.is_file():
            raise FormatError("scene_gt_info.json not found (run cslpose render-gt --dataset)", path=infos_path)
        infos = bop.read_scene_gt_info(infos_path)
        cams = bop.read_scene_camera(sdir / "scene_camera.json")
        kind = _image_kind(dataset, split, scene_id, cfg.image)
        held = heldout_images(list(gts), holdout) if part != "all" else set()
        unusable = skipped_images(sdir)
        for im_id in sorted(gts):
            if (part == "train" and im_id in held) or (part == "val" and im_id not in held) or im_id in unusable:
                continue
            if im_id not in infos or len(infos[im_id]) != len(gts[im_id]):
                raise FormatError("scene_gt_info does not match scene_gt", path=infos_path, entry=f"image {im_id}")
            if im_id not in cams:
                raise FormatError("image missing from scene_camera.json", path=sdir / "scene_camera.json",
                                  entry=f"image {im_id}")
            img_path = bop.image_path(dataset, split, scene_id, im_id, kind)
            for gt_id, (gt, info) in enumerate(zip(gts[im_id], infos[im_id])):
                if (wanted is not None and gt.obj_id not in wanted) or info.visib_fract <= cfg.min_visib_fract:
                    continue
                mp = (maps.encoded_path if method == "csl" else maps.objcoords_path)(dataset, split, scene_id, im_id, gt_id)
                if not mp.is_file():
                    missing.append(mp)
                    continue
                out.append(Instance(scene_id, im_id, gt_id, gt.obj_id, tuple(info.bbox_obj), tuple(info.bbox_visib),
                                    cams[im_id].K, gt.R_m2c, gt.t_m2c, str(img_path), str(mp), split))
    if missing:
        cmd = "cslpose encode" if method == "csl" else "cslpose render-gt"
        raise FormatError(f"{len(missing)} map files missing (write them with {cmd})", path=missing[0])
    if not out and required:
        what = "any object" if wanted is None else f"objects {sorted(wanted)}"
        which = {"train": " (outside the held-out images)", "val": " in the held-out images"}.get(part, "")
        raise FormatError(f"no instances of {what} with visib_fract > {cfg.min_visib_fract}{which}",
                          path=dataset / split)
    return out


def object_symmetries(cfg: DataConfig, instances: list[Instance]) -> dict[int, SymmetrySpec]:
    """Each object's SymmetrySpec: from ``data.models_info`` when given, else from the header of its
    first instance's encoded map (the symmetry that ``encode`` used), in that instance's split."""
    objs = sorted({i.obj_id for i in instances})
    if cfg.models_info:
        specs = symmetries_from_models_info(bop.read_models_info(cfg.models_info), path=cfg.models_info)
        absent = [o for o in objs if o not in specs]
        if absent:
            raise FormatError(f"objects {absent} are not in models_info", path=cfg.models_info)
        return {o: specs[o] for o in objs}
    out = {}
    for o in objs:
        first = next(i for i in instances if i.obj_id == o)
        p = maps.encoded_path(cfg.dataset, first.split, first.scene_id, first.im_id, first.gt_id)
        if not p.is_file():
            raise FormatError("no encoded map to read the symmetry from (run cslpose encode, or set "
                              "data.models_info)", path=p)
        out[o] = maps.read_encoded(p).sym
    return out


def coord_scales(instances: list[Instance], specs: dict[int, SymmetrySpec], method: str, per_object: int = 16) -> dict[int, float]:
    """Per object, mm per network output unit: the largest |p - c| over the first ``per_object``
    instances' maps (c the axis point), at least 1 mm. (|star - c| = |p - c|: star keeps radius and
    axial coordinate.)"""
    out: dict[int, float] = {}
    counts: dict[int, int] = {}
    for inst in instances:
        if counts.get(inst.obj_id, 0) >= per_object:
            continue
        counts[inst.obj_id] = counts.get(inst.obj_id, 0) + 1
        if method == "csl":
            m = maps.read_encoded(inst.map_path)
            pts = m.star[m.mask]
        else:
            m = maps.read_objcoords(inst.map_path)
            pts = m.xyz[m.mask]
        r = float(np.linalg.norm(pts - specs[inst.obj_id].center, axis=-1).max()) if len(pts) else 0.0
        out[inst.obj_id] = max(out.get(inst.obj_id, 1.0), r)
    return {o: float(math.ceil(v)) for o, v in out.items()}


def choose_negatives(own: list[Instance], others: list[Instance], fraction: float, seed: int) -> list[Instance]:
    """Instances of other objects for a per-object network's crops (``data.negatives``): about
    ``fraction`` of the positives + negatives, drawn without replacement (all of ``others`` when
    there are fewer), seeded by ``seed`` and the network's object so that a resumed run draws the
    same, returned in index order."""
    if fraction <= 0 or not own or not others:
        return []
    k = min(len(others), int(round(len(own) * fraction / (1.0 - fraction))))
    rng = np.random.default_rng([int(seed), NEGATIVES, own[0].obj_id])
    return [others[i] for i in sorted(rng.choice(len(others), size=k, replace=False))]


# ------------------------------------------------------------------------------------------------
# The dataset


def crop_box(inst: Instance, crop: CropConfig) -> tuple[np.ndarray, float]:
    """Centre (2,) and side of the unjittered training crop: the visible or the amodal box."""
    return box_center_side(inst.bbox_visib if crop.box == "visib" else inst.bbox_obj)


def jitter_crop(center: np.ndarray, side: float, crop: CropConfig, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """A random training crop around a box: side x s, s ~ max(N(mean, std), min); centre + N(0, shift_std x side)."""
    s = max(rng.normal(crop.scale_mean, crop.scale_std), crop.scale_min)
    side = side * s
    return center + rng.normal(0.0, crop.shift_std * side, size=2), side


def cut_crops(inst: Instance, geometry: list[tuple[np.ndarray, float]], method: str, spec: SymmetrySpec,
              input_size: int, gray: bool) -> list[dict[str, np.ndarray]]:
    """The raw (unaugmented) crops of one instance, one per (center, side); the image and the map
    are read once. Each is a dict (S = input_size, n = S / 2):

    image (S, S, 3) or (S, S) uint8; mask (n, n) bool (valid visible pixels); xyz (n, n, 3) float32
    mm model frame, for csl also star and dash (n, n, 3) float32 mm (0 outside the mask);
    center (2,) float64 px and side () float64 px (the crop square, original image).
    """
    n = input_size // 2
    img = bop.read_image(inst.image_path, gray=gray)
    if method == "csl":
        m = maps.read_encoded(inst.map_path)
    else:
        m = maps.read_objcoords(inst.map_path)
    out = []
    for center, side in geometry:
        x = crop_image(img, center, side, input_size)  # uint8 values (OpenCV keeps the source type)
        ii, jj, valid = nearest_in_window(m.bbox, m.mask, center, side, n)
        raw = {"image": x.astype(np.uint8), "mask": valid, "center": np.asarray(center, dtype=np.float64),
               "side": np.float64(side)}
        if method == "csl":
            raw["star"] = np.where(valid[..., None], m.star[ii, jj], 0.0).astype(np.float32)
            raw["dash"] = np.where(valid[..., None], m.dash[ii, jj], 0.0).astype(np.float32)
            # The GT object point from the GT rotation (oracle): p = c + R^T R_ray(uv_src) dash.
            uv_src = np.stack([m.bbox[0] + jj, m.bbox[1] + ii], axis=-1).astype(np.float64)
            w = undash(raw["dash"], uv_src, inst.K)
            raw["xyz"] = np.where(valid[..., None], w @ inst.R_m2c + spec.center, 0.0).astype(np.float32)
        else:
            raw["xyz"] = np.where(valid[..., None], m.xyz[ii, jj], 0.0).astype(np.float32)
        out.append(raw)
    return out


def _chw(a: np.ndarray) -> torch.Tensor:
    """(B, n, n, C) -> a contiguous (B, C, n, n) tensor."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(a, -1, 1)))


class CropDataset(torch.utils.data.Dataset):
    """Samples by global stream position (see the module docstring).

    ``dataset[pos]`` -> dict of tensors (n = input_size / 2):
    image (1, S, S) float32; mask (n, n) float32 (instance's valid visible pixels);
    xyz (3, n, n) float32 mm model frame (0 outside the mask); for csl also star, dash (3, n, n) mm;
    uv (2, n, n) float32 original-image coordinates of the output pixel centres;
    K (3, 3), R_m2c (3, 3), t_m2c (3,) float32; obj_index int64 (position in ``obj_ids``).

    cache: a :class:`.cache.CropCache` of these instances' crop variants (then no image is read).
    negatives: instances of other objects (:func:`choose_negatives`; ``obj_ids`` is then one object),
    sampled as the others: the crop is centred on the negative's box, its targets (mask, maps, pose)
    are those of the network's own object's instance in the same image where ``companions`` (default
    ``instances``; better all of the object's instances however little visible, since a negative
    often hides it) has one: its pixels in that crop, often none; else empty (mask and maps 0).
    obj_index 0.
    """

    def __init__(self, instances: list[Instance], obj_ids: list[int], specs: dict[int, SymmetrySpec], method: str,
                 data: DataConfig, crop: CropConfig, aug: AugmentConfig, seed: int, train: bool = True,
                 cache=None, negatives: list[Instance] = (), companions: list[Instance] | None = None):
        if negatives and len(obj_ids) != 1:
            raise ValueError("negatives are for a network of one object")
        self.positives = len(instances)
        own = {(i.scene_id, i.im_id): i for i in (instances if companions is None else companions)}
        #: Per instance, the one whose maps its crops show (None: an empty target).
        self.shown: list[Instance | None] = list(instances) + [own.get((n.scene_id, n.im_id)) for n in negatives]
        instances = list(instances) + list(negatives)
        self.instances = instances
        self.obj_index = {o: k for k, o in enumerate(obj_ids)}
        self.specs = specs
        self.method = method
        self.crop, self.aug, self.seed, self.train = crop, aug, int(seed), train
        self.gray = data.image == "gray"
        self.variants = data.crop_variants
        self.epoch_len = len(instances) * data.crops_per_instance
        self.crops_per_instance = data.crops_per_instance
        self.cache = cache
        self._perm_epoch, self._perm = -1, None

    def __len__(self) -> int:
        return self.epoch_len

    def draw_at(self, pos: int) -> tuple[int, int]:
        """(instance index, draw number d of that instance) of stream position ``pos``."""
        epoch, k = divmod(int(pos), self.epoch_len)
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, 7919, epoch]).permutation(self.epoch_len)
            self._perm_epoch = epoch
        idx, copy = divmod(int(self._perm[k]), self.crops_per_instance)
        return idx, epoch * self.crops_per_instance + copy

    def instance_at(self, pos: int) -> Instance:
        """The instance of stream position ``pos`` (epoch-wise seeded permutations)."""
        return self.instances[self.draw_at(pos)[0]]

    def variant_geometry(self, idx: int, variant: int) -> tuple[np.ndarray, float]:
        """Crop (center, side) of fixed variant ``variant`` of instance ``idx`` (V > 0)."""
        inst = self.instances[idx]
        center, side = crop_box(inst, self.crop)
        if not self.train:
            return center, side
        rng = np.random.default_rng([self.seed, GEOMETRY, inst.scene_id, inst.im_id, inst.gt_id, variant])
        return jitter_crop(center, side, self.crop, rng)

    def raw_variants(self, idx: int) -> list[dict[str, np.ndarray]]:
        """All V raw crops of instance ``idx`` (what the cache stores)."""
        return self._cut(idx, [self.variant_geometry(idx, v) for v in range(max(self.variants, 1))])

    def _cut(self, idx: int, geometry: list[tuple[np.ndarray, float]]) -> list[dict[str, np.ndarray]]:
        """Raw crops of instance ``idx`` at ``geometry``, with the targets of ``shown[idx]``."""
        shown = self.shown[idx] or self.instances[idx]
        raws = cut_crops(shown, geometry, self.method, self.specs[shown.obj_id], self.crop.input_size, self.gray)
        if self.shown[idx] is None:  # no pixel of the network's object in this image
            raws = [{**r, **{k: np.zeros_like(r[k]) for k in ("mask", "xyz", "star", "dash") if k in r}} for r in raws]
        return raws

    def __getitem__(self, pos: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.batch([pos]).items()}

    def __getitems__(self, positions: list[int]) -> dict[str, torch.Tensor]:
        return self.batch(positions)  # the DataLoader's batched fetch (see make_loader)

    def _raw(self, idx: int, draw: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The raw crop of draw ``draw`` of instance ``idx`` (from the cache when there is one)."""
        inst = self.instances[idx]
        if self.variants > 0:
            variant = draw % self.variants
            if self.cache is not None:
                return self.cache.get(idx, variant)
            geometry = self.variant_geometry(idx, variant)
        else:
            geometry = crop_box(inst, self.crop)
            if self.train:
                geometry = jitter_crop(*geometry, self.crop, rng)
        return self._cut(idx, [geometry])[0]

    def batch(self, positions: list[int]) -> dict[str, torch.Tensor]:
        """The samples of stream positions ``positions``, stacked: every entry of the class
        docstring with a leading batch axis (B, ...). Augmentation, gray and normalisation are
        vectorised over the batch; each sample's draws come from its own generator."""
        rngs = [np.random.default_rng([self.seed, int(p)]) for p in positions]
        draws = [self.draw_at(p) for p in positions]
        raws = [self._raw(idx, d, rng) for (idx, d), rng in zip(draws, rngs)]
        insts = [self.shown[idx] or self.instances[idx] for idx, _ in draws]  # whose pose the targets are
        stack = lambda key: np.stack([r[key] for r in raws])  # noqa: E731
        x = stack("image").astype(np.float32)
        color = x.ndim == 4
        gray = augment_batch(x, rngs, self.aug) if self.train and self.aug.enabled else to_gray(x, color)
        n = self.crop.input_size // 2
        uv = np.stack([crop_uv(r["center"], float(r["side"]), n) for r in raws]).astype(np.float32)
        f32 = lambda a: torch.from_numpy(np.asarray(a, dtype=np.float32))  # noqa: E731
        out = {
            "image": torch.from_numpy(normalise(gray)),
            "mask": f32(stack("mask")),
            "xyz": _chw(stack("xyz")),
            "uv": _chw(uv),
            "K": f32(np.stack([i.K for i in insts])),
            "R_m2c": f32(np.stack([i.R_m2c for i in insts])),
            "t_m2c": f32(np.stack([i.t_m2c for i in insts])),
            "obj_index": torch.tensor([self.obj_index.get(i.obj_id, 0) for i in insts], dtype=torch.long),
        }
        if self.method == "csl":
            out["star"] = _chw(stack("star"))
            out["dash"] = _chw(stack("dash"))
        return out
