"""Detector training data: whole images of a BOP split with their visible boxes and masks.

Frames and units: an image is W x H pixels (BOP's, x right, y down); the network sees it resized
to ``model.input_width`` x ``input_height(W, H)`` ("input pixels", zero-padded at the bottom to a
multiple of 32), and its outputs are at 1/4 of that (``STRIDE``: "cells"). Boxes are [x, y, w, h]
in pixels; a box target is the tight box of the instance's visible mask after the resize (so a
cut-off object gets the box of what is left).

A sample (``DetectDataset.batch``) is a dict of stacked tensors, dense per cell as in FCOS
(Tian et al. 2019), with the visible mask deciding which object a cell belongs to:

* ``image`` (B, 1, Hi, Wi) float32: the normalised grey image (``crops.normalise``);
* ``cls`` (B, C, Ho, Wo): 1 where the cell centre shows an object of category c (its visible mask);
* ``ltrb`` (B, 4, Ho, Wo): input-pixel distances from the cell centre to the left, top, right and
  bottom edge of that object's visible box (0 elsewhere);
* ``ctr`` (B, Ho, Wo): FCOS centre-ness sqrt(min(l, r) / max(l, r) x min(t, b) / max(t, b)) there;
* ``weight`` (B, Ho, Wo): 0 on objects that are neither to find nor background (less visible than
  ``min_visib_fract``, or a few pixels), else 1.

Every sample is a pure function of (seed, stream position), as the pose crops, so a resumed run
sees the same images with the same augmentation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from .. import bop
from ..crops import normalise
from ..errors import FormatError
from ..nn.data import heldout_images
from ..batch import skipped_images
from .config import DetectAugmentConfig, DetectDataConfig

STRIDE = 4
#: Fewest visible pixels (input resolution) that make an object to find.
MIN_PIXELS = 16


def input_height(width: int, height: int, input_width: int) -> int:
    """Network input height for a W x H image: the aspect-kept height rounded up to a multiple of 32."""
    return int(math.ceil(height * input_width / width / 32.0)) * 32


@dataclass
class GtObject:
    """One ground-truth instance of an image: BOP obj_id, gt index, visible box (px), visible fraction."""

    obj_id: int
    gt_id: int
    bbox_visib: tuple[int, int, int, int]
    visib_fract: float


@dataclass
class ImageItem:
    """One image of a split with its ground truth (``mask_dir``: the scene's mask_visib/)."""

    scene_id: int
    im_id: int
    path: Path
    mask_dir: Path
    objects: list[GtObject] = field(default_factory=list)


def image_folder(dataset: str | Path, split: str, scene_id: int, kind: str = "auto") -> str:
    """rgb or gray: ``kind``, or with ``auto`` rgb/ when the scene has it, else gray/."""
    if kind != "auto":
        return kind
    return "rgb" if (bop.scene_dir(dataset, split, scene_id) / "rgb").is_dir() else "gray"


def index_images(cfg: DetectDataConfig, *, split: str | None = None, holdout: float = 0.0,
                 part: str = "all") -> list[ImageItem]:
    """The images of ``split`` (default ``cfg.split``) with their GT objects of ``cfg.objects``.

    holdout / part: with holdout > 0 the last ``holdout`` fraction of each scene's images is the
    validation part ("val"), the rest "train" (``part="all"``: every image). FormatError when the
    split has no scenes or lacks scene_gt_info.json (run ``cslpose render-gt --dataset``).
    """
    split = split or cfg.split
    scenes = bop.scene_ids(cfg.dataset, split)
    if not scenes:
        raise FormatError(f"split {split!r} has no scene folders", path=Path(cfg.dataset) / split)
    wanted = set(cfg.objects) if cfg.objects else None
    items = []
    for scene_id in scenes:
        sd = bop.scene_dir(cfg.dataset, split, scene_id)
        info_path = sd / "scene_gt_info.json"
        if not info_path.is_file():
            raise FormatError("no scene_gt_info.json (write it with `cslpose render-gt --dataset D --split S`)",
                              path=info_path)
        gts = bop.read_scene_gt(sd / "scene_gt.json")
        infos = bop.read_scene_gt_info(info_path)
        im_ids = sorted(gts)
        held = heldout_images(im_ids, holdout) if holdout > 0 else set()
        folder = image_folder(cfg.dataset, split, scene_id, cfg.image)
        unusable = skipped_images(sd)
        for im_id in im_ids:
            if (part == "val" and im_id not in held) or (part == "train" and im_id in held) or im_id in unusable:
                continue
            objs = [GtObject(gt.obj_id, k, tuple(int(v) for v in info.bbox_visib), float(info.visib_fract))
                    for k, (gt, info) in enumerate(zip(gts[im_id], infos.get(im_id, [])))
                    if wanted is None or gt.obj_id in wanted]
            items.append(ImageItem(scene_id, im_id, bop.image_path(cfg.dataset, split, scene_id, im_id, folder),
                                   sd / "mask_visib", objs))
    return items


def split_categories(items: list[ImageItem], min_visib_fract: float) -> list[int]:
    """The obj_ids that are objects to find in at least one image, sorted (the run's categories)."""
    return sorted({o.obj_id for it in items for o in it.objects if o.visib_fract >= min_visib_fract})


def _affine(width: int, height: int, input_width: int, zoom: float, centre: tuple[float, float]) -> np.ndarray:
    """2 x 3 map from image pixels to input pixels: scale input_width / width x zoom about ``centre``
    (image px), which lands on the middle of the input."""
    hi = input_height(width, height, input_width)
    s = input_width / width * zoom
    return np.array([[s, 0.0, input_width / 2 - s * centre[0]], [0.0, s, hi / 2 - s * centre[1]]])


def base_affine(width: int, height: int, input_width: int) -> np.ndarray:
    """The test-time map: the whole image resized to the input width, top-left aligned."""
    s = input_width / width
    return np.array([[s, 0.0, 0.0], [0.0, s, 0.0]])


def prepare_input(gray: np.ndarray, input_width: int) -> np.ndarray:
    """A W x H grey uint8 image -> the network input (1, Hi, Wi) float32 (resized, zero-padded below)."""
    h, w = gray.shape
    hi = input_height(w, h, input_width)
    img = cv2.warpAffine(gray, base_affine(w, h, input_width), (input_width, hi), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return normalise(np.asarray(img, np.float32))


def photometric(gray: np.ndarray, rng: np.random.Generator, aug: DetectAugmentConfig) -> np.ndarray:
    """Contrast about the mean, brightness, gamma, blur and noise on a float 0..255 grey image."""
    g = gray.astype(np.float32)
    if rng.random() < aug.blur_prob:
        g = cv2.GaussianBlur(g, (0, 0), float(rng.uniform(0.5, 1.5)))
    mean = float(g.mean())
    g = (g - mean) * rng.uniform(*aug.contrast) + mean + rng.uniform(-aug.brightness, aug.brightness)
    g = np.clip(g, 0.0, 255.0)
    g = 255.0 * (g / 255.0) ** rng.uniform(*aug.gamma)
    if aug.noise_std > 0:
        g = g + rng.normal(0.0, aug.noise_std, g.shape).astype(np.float32)
    return np.clip(g, 0.0, 255.0)


class DetectDataset(torch.utils.data.Dataset):
    """Training (or validation, ``train=False``: no augmentation) samples of whole images.

    categories: the obj_ids in channel order. ``len`` is the images per epoch; stream position p
    is image ``perm_e[p mod N]`` of epoch e = p // N (a seeded permutation per epoch).
    """

    def __init__(self, items: list[ImageItem], categories: list[int], data: DetectDataConfig, input_width: int,
                 aug: DetectAugmentConfig, seed: int, *, train: bool = True):
        self.items, self.categories, self.data = items, categories, data
        self.cat_index = {c: i for i, c in enumerate(categories)}
        self.input_width, self.aug, self.seed, self.train = input_width, aug, seed, train
        self._perm_epoch, self._perm = -1, None
        first = bop.read_image(items[0].path, gray=True)
        self.size = (first.shape[1], first.shape[0])  # the split's image size (W, H); others are resized to it
        self.input_size = (input_width, input_height(*self.size, input_width))

    def __len__(self) -> int:
        return len(self.items)

    def item_at(self, pos: int) -> int:
        epoch, k = divmod(int(pos), len(self.items))
        if not self.train:
            return k
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, 104729, epoch]).permutation(len(self.items))
            self._perm_epoch = epoch
        return int(self._perm[k])

    def __getitem__(self, pos: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.batch([pos]).items()}

    def __getitems__(self, positions: list[int]) -> dict[str, torch.Tensor]:
        return self.batch(positions)

    def batch(self, positions: list[int]) -> dict[str, torch.Tensor]:
        samples = [self.sample(self.items[self.item_at(p)], np.random.default_rng([self.seed, int(p)]))
                   for p in positions]
        return {k: torch.from_numpy(np.stack([s[k] for s in samples])) for k in samples[0]}

    def _gray(self, item: ImageItem) -> np.ndarray:
        gray = bop.read_image(item.path, gray=True)
        if (gray.shape[1], gray.shape[0]) != self.size:
            gray = cv2.resize(gray, self.size, interpolation=cv2.INTER_AREA)
        return gray

    def input_image(self, item: ImageItem) -> np.ndarray:
        """The un-augmented network input (1, Hi, Wi) of one image (what ``detect`` feeds the network)."""
        return prepare_input(self._gray(item), self.input_width)

    def sample(self, item: ImageItem, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """The network input and targets of one image (see the module docstring)."""
        gray = self._gray(item)
        h, w = gray.shape
        wi, hi = self.input_size
        if self.train and self.aug.enabled:
            zoom = float(rng.uniform(*self.aug.scale))
            # the centre keeps the zoomed input inside the image where it can (and centred where it cannot)
            half_w, half_h = wi / 2 / (wi / w * zoom), hi / 2 / (wi / w * zoom)
            cx = rng.uniform(half_w, w - half_w) if w > 2 * half_w else w / 2
            cy = rng.uniform(half_h, h - half_h) if h > 2 * half_h else h / 2
            A = _affine(w, h, wi, zoom, (cx, cy))
        else:
            A = base_affine(w, h, wi)
        img = cv2.warpAffine(gray, A, (wi, hi), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=int(rng.integers(0, 256)) if self.train else 0)
        if self.train and self.aug.enabled:
            img = photometric(img, rng, self.aug)
        ho, wo = hi // STRIDE, wi // STRIDE
        C = len(self.categories)
        cls = np.zeros((C, ho, wo), np.float32)
        ltrb = np.zeros((4, ho, wo), np.float32)
        ctr = np.zeros((ho, wo), np.float32)
        weight = np.ones((ho, wo), np.float32)
        A4 = A / STRIDE
        # cell centres in input pixels
        gx = (np.arange(wo, dtype=np.float32) + 0.5) * STRIDE
        gy = (np.arange(ho, dtype=np.float32) + 0.5) * STRIDE
        for o in item.objects:
            if o.obj_id not in self.cat_index or o.bbox_visib[2] <= 0:
                continue
            m = bop.read_mask(item.mask_dir / f"{item.im_id:06d}_{o.gt_id:06d}.png").astype(np.uint8) * 255
            if m.shape != (h, w):
                m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
            cell = cv2.warpAffine(m, A4, (wo, ho), flags=cv2.INTER_LINEAR) > 127  # visible at the cell centre
            if o.visib_fract < self.data.min_visib_fract:
                weight[cell] = 0.0  # neither object nor background
                continue
            mi = cv2.warpAffine(m, A, (wi, hi), flags=cv2.INTER_NEAREST)
            ys, xs = np.nonzero(mi)
            if len(xs) < MIN_PIXELS or not cell.any():
                weight[cell] = 0.0
                continue
            x0, y0, x1, y1 = float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)
            iy, ix = np.nonzero(cell)
            l, t = gx[ix] - x0, gy[iy] - y0
            r, b = x1 - gx[ix], y1 - gy[iy]
            d = np.maximum(np.stack([l, t, r, b]), 0.5)
            cls[self.cat_index[o.obj_id], iy, ix] = 1.0
            ltrb[:, iy, ix] = d
            ctr[iy, ix] = np.sqrt(np.minimum(d[0], d[2]) / np.maximum(d[0], d[2])
                                  * np.minimum(d[1], d[3]) / np.maximum(d[1], d[3]))
        return {"image": normalise(np.asarray(img, np.float32)), "cls": cls, "ltrb": ltrb, "ctr": ctr,
                "weight": weight}
