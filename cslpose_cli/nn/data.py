"""Training data: instances of a BOP split, crops around the amodal box, resampled maps, augmentation.

Crop convention (shared with inference): a crop is a square of ``side`` image pixels centred at
``center`` = (u, v) (pixel-centre coordinates of the ORIGINAL image). Its pixel (i, j) of an
``n x n`` grid has its centre at image point (u0 + a j, v0 + a i) with a = side / n and
(u0, v0) = center - side / 2 + a / 2 (:func:`crop_grid`). The network input is this crop at
``input_size``; its outputs lie on the same square at ``input_size / 2``.

Maps are resampled to the output grid by nearest neighbour, so no value is blended across the mask
boundary (or across anything): every target is the exact value of one image pixel, and the targets
at an output pixel belong to the image pixel nearest to its centre.

Sampling is a deterministic stream: the sample at global position ``pos`` belongs to epoch
``pos // L`` (L = instances x crops_per_instance), its instance is the epoch's seeded permutation at
``pos % L``, and its crop and augmentation are drawn from ``default_rng([seed, pos])``. So the data
do not depend on the number of workers or processes, augmentation is fresh every epoch, and a
resumed run sees exactly the batches it would have seen.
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

#: Image normalisation: gray in 0..255 -> (gray - 127.5) / 64 (about zero mean, unit spread).
NORM_MEAN, NORM_STD = 127.5, 64.0


@dataclass(frozen=True)
class Instance:
    """One GT instance usable for training (visib_fract above the threshold, maps present)."""

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    bbox_obj: tuple[int, int, int, int]
    K: np.ndarray
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    image_path: str
    map_path: str


# ------------------------------------------------------------------------------------------------
# Crops (pure functions, shared with inference)


def box_center_side(bbox: tuple[int, int, int, int]) -> tuple[np.ndarray, float]:
    """A BOP box [x, y, w, h] (pixels x..x+w-1) -> centre (2,) in pixel-centre coords, side max(w, h)."""
    x, y, w, h = (float(v) for v in bbox)
    return np.array([x + (w - 1) / 2.0, y + (h - 1) / 2.0]), max(w, h, 1.0)


def crop_grid(center: np.ndarray, side: float, n: int) -> tuple[float, float, float]:
    """Affine map of an n x n crop grid: returns (a, u0, v0) with pixel (i, j) at (u0 + a j, v0 + a i)."""
    a = float(side) / n
    return a, float(center[0]) - side / 2.0 + a / 2.0, float(center[1]) - side / 2.0 + a / 2.0


def crop_uv(center: np.ndarray, side: float, n: int) -> np.ndarray:
    """Image coordinates of the crop grid's pixel centres: (n, n, 2) float64 (u, v)."""
    a, u0, v0 = crop_grid(center, side, n)
    j = np.arange(n, dtype=np.float64)
    uu, vv = np.meshgrid(u0 + a * j, v0 + a * j)
    return np.stack([uu, vv], axis=-1)


def crop_image(img: np.ndarray, center: np.ndarray, side: float, n: int) -> np.ndarray:
    """Bilinear crop of an image (H, W[, C]) to (n, n[, C]) float32; outside the image = 0.
    (OpenCV interpolates at 1/32 px sub-pixel steps.)"""
    import cv2

    a, u0, v0 = crop_grid(center, side, n)
    M = np.array([[a, 0.0, u0], [0.0, a, v0]])
    img = np.asarray(img)
    if img.dtype != np.uint8:  # uint8 images are cropped as they are (no float copy of the whole image)
        img = img.astype(np.float32, copy=False)
    out = cv2.warpAffine(img, M, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(np.float32, copy=False)


def nearest_in_window(bbox: np.ndarray, mask: np.ndarray, center: np.ndarray, side: float, n: int):
    """Nearest map pixel of each crop-grid pixel.

    bbox [x, y, w, h] and mask (h, w) of a map window -> (ii, jj) (n, n) int indices into the window
    (clipped) and valid (n, n) bool (inside the window and the mask).
    """
    uv = crop_uv(center, side, n)
    jj = np.rint(uv[..., 0] - bbox[0]).astype(np.int64)
    ii = np.rint(uv[..., 1] - bbox[1]).astype(np.int64)
    h, w = mask.shape
    inside = (ii >= 0) & (ii < h) & (jj >= 0) & (jj < w)
    ii, jj = np.clip(ii, 0, max(h - 1, 0)), np.clip(jj, 0, max(w - 1, 0))
    valid = inside & (mask[ii, jj] if mask.size else False)
    return ii, jj, valid


def to_gray(img: np.ndarray) -> np.ndarray:
    """(n, n, 3) RGB or (n, n) float -> (n, n) float32 gray (ITU-R 601 weights, as OpenCV)."""
    if img.ndim == 2:
        return img.astype(np.float32)
    return (img[..., 0] * 0.299 + img[..., 1] * 0.587 + img[..., 2] * 0.114).astype(np.float32)


def normalise(gray: np.ndarray) -> np.ndarray:
    """Gray 0..255 (n, n) -> the network input (1, n, n) float32."""
    return ((np.asarray(gray, dtype=np.float32) - NORM_MEAN) / NORM_STD)[None]


def augment(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Photometric augmentation of a crop (n, n[, C]) float32 on the 0..255 scale (returns a new array):
    contrast about the crop mean, U(lo, hi), one factor per channel with probability
    ``per_channel_prob``; additive Gaussian noise N(0, noise_std); brightness U(-b, b); clip to 0..255."""
    x = np.array(img, dtype=np.float32)
    channels = 1 if x.ndim == 2 else x.shape[-1]
    lo, hi = cfg.contrast
    per_channel = channels > 1 and rng.random() < cfg.per_channel_prob
    c = rng.uniform(lo, hi, size=channels if per_channel else 1).astype(np.float32)
    mean = x.mean(axis=(0, 1), keepdims=x.ndim == 3)
    x = (x - mean) * (c if x.ndim == 3 else c[0]) + mean
    if cfg.noise_std > 0:
        x += rng.normal(0.0, cfg.noise_std, size=x.shape).astype(np.float32)
    if cfg.brightness > 0:
        x += np.float32(rng.uniform(-cfg.brightness, cfg.brightness))
    return np.clip(x, 0.0, 255.0)


# ------------------------------------------------------------------------------------------------
# The instance index


def _image_kind(dataset: Path, split: str, scene_id: int, kind: str) -> str:
    if kind != "auto":
        return kind
    return "rgb" if (bop.scene_dir(dataset, split, scene_id) / "rgb").is_dir() else "gray"


def index_instances(cfg: DataConfig, method: str) -> list[Instance]:
    """Every usable instance of the split, sorted by (scene, image, gt).

    Usable: obj_id among ``cfg.objects`` (all when None), visib_fract > ``min_visib_fract``. Its map
    file (csl: ``csl/``; baselines: ``obj_coords/``) must exist, else FormatError naming the first
    missing file and the command that writes it.
    """
    dataset = Path(cfg.dataset)
    wanted = None if cfg.objects is None else set(cfg.objects)
    out: list[Instance] = []
    missing: list[Path] = []
    for scene_id in bop.scene_ids(dataset, cfg.split):
        sdir = bop.scene_dir(dataset, cfg.split, scene_id)
        gts = bop.read_scene_gt(sdir / "scene_gt.json")
        infos_path = sdir / "scene_gt_info.json"
        if not infos_path.is_file():
            raise FormatError("scene_gt_info.json not found (run cslpose render-gt --dataset)", path=infos_path)
        infos = bop.read_scene_gt_info(infos_path)
        cams = bop.read_scene_camera(sdir / "scene_camera.json")
        kind = _image_kind(dataset, cfg.split, scene_id, cfg.image)
        for im_id in sorted(gts):
            if im_id not in infos or len(infos[im_id]) != len(gts[im_id]):
                raise FormatError("scene_gt_info does not match scene_gt", path=infos_path, entry=f"image {im_id}")
            if im_id not in cams:
                raise FormatError("image missing from scene_camera.json", path=sdir / "scene_camera.json",
                                  entry=f"image {im_id}")
            img_path = bop.image_path(dataset, cfg.split, scene_id, im_id, kind)
            for gt_id, (gt, info) in enumerate(zip(gts[im_id], infos[im_id])):
                if (wanted is not None and gt.obj_id not in wanted) or info.visib_fract <= cfg.min_visib_fract:
                    continue
                mp = (maps.encoded_path if method == "csl" else maps.objcoords_path)(dataset, cfg.split, scene_id, im_id, gt_id)
                if not mp.is_file():
                    missing.append(mp)
                    continue
                out.append(Instance(scene_id, im_id, gt_id, gt.obj_id, tuple(info.bbox_obj), cams[im_id].K,
                                    gt.R_m2c, gt.t_m2c, str(img_path), str(mp)))
    if missing:
        cmd = "cslpose encode" if method == "csl" else "cslpose render-gt"
        raise FormatError(f"{len(missing)} map files missing (write them with {cmd})", path=missing[0])
    if not out:
        what = "any object" if wanted is None else f"objects {sorted(wanted)}"
        raise FormatError(f"no instances of {what} with visib_fract > {cfg.min_visib_fract}",
                          path=dataset / cfg.split)
    return out


def object_symmetries(cfg: DataConfig, instances: list[Instance]) -> dict[int, SymmetrySpec]:
    """Each object's SymmetrySpec: from ``data.models_info`` when given, else from the header of its
    first encoded map (the symmetry that ``encode`` used)."""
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
        p = maps.encoded_path(cfg.dataset, cfg.split, first.scene_id, first.im_id, first.gt_id)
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


# ------------------------------------------------------------------------------------------------
# The dataset


class CropDataset(torch.utils.data.Dataset):
    """Samples by global stream position (see the module docstring).

    ``dataset[pos]`` -> dict of tensors (n = input_size / 2):
    image (1, S, S) float32; mask (n, n) float32 (instance's valid visible pixels);
    xyz (3, n, n) float32 mm model frame (0 outside the mask); for csl also star, dash (3, n, n) mm;
    uv (2, n, n) float32 original-image coordinates of the output pixel centres;
    K (3, 3), R_m2c (3, 3), t_m2c (3,) float32; obj_index int64 (position in ``obj_ids``).
    """

    def __init__(self, instances: list[Instance], obj_ids: list[int], specs: dict[int, SymmetrySpec], method: str,
                 data: DataConfig, crop: CropConfig, aug: AugmentConfig, seed: int, train: bool = True):
        self.instances = instances
        self.obj_index = {o: k for k, o in enumerate(obj_ids)}
        self.specs = specs
        self.method = method
        self.crop, self.aug, self.seed, self.train = crop, aug, int(seed), train
        self.gray = data.image == "gray"
        self.epoch_len = len(instances) * data.crops_per_instance
        self.crops_per_instance = data.crops_per_instance
        self._perm_epoch, self._perm = -1, None

    def __len__(self) -> int:
        return self.epoch_len

    def instance_at(self, pos: int) -> Instance:
        """The instance of stream position ``pos`` (epoch-wise seeded permutations)."""
        epoch, k = divmod(int(pos), self.epoch_len)
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, 7919, epoch]).permutation(self.epoch_len)
            self._perm_epoch = epoch
        return self.instances[int(self._perm[k]) // self.crops_per_instance]

    def __getitem__(self, pos: int) -> dict[str, torch.Tensor]:
        inst = self.instance_at(pos)
        rng = np.random.default_rng([self.seed, int(pos)])
        S = self.crop.input_size
        n = S // 2
        center, side = box_center_side(inst.bbox_obj)
        if self.train:
            s = max(rng.normal(self.crop.scale_mean, self.crop.scale_std), self.crop.scale_min)
            side = side * s
            center = center + rng.normal(0.0, self.crop.shift_std * side, size=2)
        img = bop.read_image(inst.image_path, gray=self.gray)
        x = crop_image(img, center, side, S)
        if self.train and self.aug.enabled:
            x = augment(x, rng, self.aug)
        image = normalise(to_gray(x))

        spec = self.specs[inst.obj_id]
        if self.method == "csl":
            m = maps.read_encoded(inst.map_path)
            ii, jj, valid = nearest_in_window(m.bbox, m.mask, center, side, n)
            star = np.where(valid[..., None], m.star[ii, jj], 0.0).astype(np.float32)
            dash = np.where(valid[..., None], m.dash[ii, jj], 0.0).astype(np.float32)
            # The GT object point from the GT rotation (oracle): p = c + R^T R_ray(uv_src) dash.
            uv_src = np.stack([m.bbox[0] + jj, m.bbox[1] + ii], axis=-1).astype(np.float64)
            w = undash(dash, uv_src, inst.K)
            xyz = np.where(valid[..., None], w @ inst.R_m2c + spec.center, 0.0).astype(np.float32)
        else:
            m = maps.read_objcoords(inst.map_path)
            ii, jj, valid = nearest_in_window(m.bbox, m.mask, center, side, n)
            xyz = np.where(valid[..., None], m.xyz[ii, jj], 0.0).astype(np.float32)
        uv = crop_uv(center, side, n).astype(np.float32)
        out = {
            "image": torch.from_numpy(np.ascontiguousarray(image)),
            "mask": torch.from_numpy(valid.astype(np.float32)),
            "xyz": torch.from_numpy(np.ascontiguousarray(xyz.transpose(2, 0, 1))),
            "uv": torch.from_numpy(np.ascontiguousarray(uv.transpose(2, 0, 1))),
            "K": torch.from_numpy(np.asarray(inst.K, dtype=np.float32)),
            "R_m2c": torch.from_numpy(np.asarray(inst.R_m2c, dtype=np.float32)),
            "t_m2c": torch.from_numpy(np.asarray(inst.t_m2c, dtype=np.float32)),
            "obj_index": torch.tensor(self.obj_index[inst.obj_id], dtype=torch.long),
        }
        if self.method == "csl":
            out["star"] = torch.from_numpy(np.ascontiguousarray(star.transpose(2, 0, 1)))
            out["dash"] = torch.from_numpy(np.ascontiguousarray(dash.transpose(2, 0, 1)))
        return out


class StepBatchSampler(torch.utils.data.Sampler):
    """Batches of stream positions for steps [start, stop): step s, rank r of W takes positions
    s B W + r B ... s B W + (r + 1) B - 1."""

    def __init__(self, batch_size: int, start: int, stop: int, rank: int = 0, world: int = 1):
        self.B, self.start, self.stop, self.rank, self.world = batch_size, start, stop, rank, world

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def __iter__(self):
        for s in range(self.start, self.stop):
            first = (s * self.world + self.rank) * self.B
            yield list(range(first, first + self.B))


def _worker_init(_worker_id: int) -> None:
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def make_loader(ds: CropDataset, data: DataConfig, batch_size: int, start: int, stop: int, rank: int = 0,
                world: int = 1) -> torch.utils.data.DataLoader:
    """A DataLoader yielding the batches of steps [start, stop) of this rank."""
    kw = {}
    if data.workers > 0:
        # Workers are spawned, not forked: a fork of a process whose OpenMP / OpenCV thread pools
        # have run can deadlock in the child (seen here as a hang on the second loader of a process).
        kw = {"num_workers": data.workers, "prefetch_factor": data.prefetch, "persistent_workers": False,
              "worker_init_fn": _worker_init, "multiprocessing_context": "spawn"}
    return torch.utils.data.DataLoader(ds, batch_sampler=StepBatchSampler(batch_size, start, stop, rank, world), **kw)
