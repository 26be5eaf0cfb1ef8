"""Held-out validation while training: is the network learning more than a constant?

``Validator(cfg)`` is the ``validate`` callback of :func:`cslpose_cli.nn.train.train`. For a
network it takes up to ``val.instances`` instances of its objects from the held-out images
(``val.holdout`` of each scene of ``data.split``, which training then leaves out; with
``Validator(cfg, part="train")`` from the training images instead, to measure how much better the
network does on what it trained on) or from the split ``val.split``, crops them as inference does
(the GT visible box jittered like ``gt-detections --jitter val.jitter``, scale 1), runs the network
(eval mode, fp32) and returns:

* ``seg_iou``: mean IoU of the predicted segmentation (> 0.75, the inference threshold) with the
  instance's valid visible pixels;
* csl: ``star`` and ``dash``, the mean squared error per valid pixel in units of the object's
  coordinate scale (the training loss), ``star_const`` / ``dash_const`` the same for the best
  constant output (per object, the mean target over the held-out pixels), ``star_ratio`` /
  ``dash_ratio`` their quotients (below 1: better than a constant) and ``star_mm`` (mean distance);
  baselines: ``xyz``, ``xyz_const``, ``xyz_ratio``, ``xyz_mm``, each to the nearest symmetric
  twin of the ground truth for pmos and imos;
* with ``val.pose``: ``ar_mssd``, ``ar_mspd`` (BOP19 recalls averaged over their thresholds, one
  estimate per instance from the GT box, RGB only) and ``ar_pose`` (their mean), and
  ``pose_failed`` (instances without a pose);
* ``instances``: how many were scored (0, and nothing else, when the held-out images hold no
  instance of the network's objects).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .. import bop
from ..config import TrainRunConfig
from ..detections import jitter_box
from ..crops import box_center_side, crop_uv, normalise
from ..errors import FormatError, GeometryError
from ..evaluation.errors import ObjectGeometry, mspd, mssd, object_geometry
from ..evaluation.score import MSPD_THRESHOLDS, MSSD_THRESHOLDS
from ..geometry.symmetry import SymmetrySpec
from ..infer.decode import InferConfig, decode_instance
from .data import cut_crops, index_instances, object_symmetries

#: Seed of the validation subset and of its box jitter.
VAL_SEED = 20211


@dataclass
class ValSet:
    """One network's validation crops (N instances, S input, n = S / 2 output):

    image (N, 1, S, S) float32 normalised; obj_index (N,) int64; obj_ids (N,) int; mask (N, n, n)
    bool; targets {star, dash | xyz: (N, n, n, 3) float32 mm}; xyz (N, n, n, 3) mm model frame;
    uv (N, n, n, 2) px original image; K, R (N, 3, 3); t (N, 3) mm; width (N,) px of the image;
    pixel (N,) original pixels per output pixel.
    """

    image: np.ndarray
    obj_index: np.ndarray
    obj_ids: np.ndarray
    mask: np.ndarray
    targets: dict[str, np.ndarray]
    xyz: np.ndarray
    uv: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: np.ndarray
    pixel: np.ndarray


def models_folder(dataset: str | Path) -> Path:
    """DATASET/models_eval, else DATASET/models (the folder scoring uses)."""
    root = Path(dataset)
    for name in ("models_eval", "models"):
        if (root / name / "models_info.json").is_file():
            return root / name
    raise FormatError("validation of poses needs DATASET/models_eval or DATASET/models with models_info.json "
                      "(or set val.pose: false)", path=root)


class Validator:
    """The ``validate`` callback: ``validator(name, model, obj_ids, step) -> figures`` (see the module
    docstring). Validation crops and object geometry are prepared on first use and kept."""

    def __init__(self, cfg: TrainRunConfig, part: str = "val"):
        self.cfg = cfg
        self.part = part  # with val.split "": "val" = the held-out images, "train" = the training images
        self.method = cfg.train.method
        self.split = cfg.val.split or cfg.data.split
        self.infer_cfg = InferConfig()
        self._sets: dict[str, ValSet | None] = {}
        self._specs: dict[int, SymmetrySpec] = {}
        self._geoms: dict[int, ObjectGeometry] = {}
        self._infos: dict[int, bop.ModelInfo] | None = None  # read on first use

    # -- preparation ---------------------------------------------------------------------------

    def _valset(self, name: str, obj_ids: list[int]) -> ValSet | None:
        """The network's validation crops (None: the held-out images have no instance of its objects)."""
        if name in self._sets:
            return self._sets[name]
        cfg = self.cfg
        data = cfg.data
        if cfg.val.split:
            insts = index_instances(data, self.method, split=cfg.val.split, required=False)
        else:
            insts = index_instances(data, self.method, holdout=cfg.val.holdout, part=self.part, required=False)
        insts = [i for i in insts if i.obj_id in set(obj_ids)]
        if not insts:
            self._sets[name] = None
            return None
        rng = np.random.default_rng(VAL_SEED)
        if len(insts) > cfg.val.instances:
            insts = [insts[k] for k in np.sort(rng.choice(len(insts), cfg.val.instances, replace=False))]
        self._specs.update(object_symmetries(data, insts))
        S, n = cfg.crop.input_size, cfg.crop.input_size // 2
        rows = []
        for inst in insts:
            size = bop.image_size(inst.image_path)
            box = jitter_box(inst.bbox_visib, cfg.val.jitter, rng, *size) or tuple(inst.bbox_visib)
            center, side = box_center_side(box)
            raw = cut_crops(inst, [(center, side)], self.method, self._specs[inst.obj_id], S, gray=True)[0]
            rows.append((inst, raw, size[0], side / n))
        a = lambda key: np.stack([r[1][key] for r in rows])  # noqa: E731
        heads = ("star", "dash") if self.method == "csl" else ("xyz",)
        vs = ValSet(
            image=np.stack([normalise(r[1]["image"]) for r in rows]), obj_index=np.array(
                [obj_ids.index(r[0].obj_id) for r in rows], dtype=np.int64),
            obj_ids=np.array([r[0].obj_id for r in rows]), mask=a("mask"), targets={h: a(h) for h in heads},
            xyz=a("xyz"), uv=np.stack([crop_uv(r[1]["center"], float(r[1]["side"]), n) for r in rows]),
            K=np.stack([r[0].K for r in rows]), R=np.stack([r[0].R_m2c for r in rows]),
            t=np.stack([r[0].t_m2c for r in rows]), width=np.array([r[2] for r in rows], dtype=np.float64),
            pixel=np.array([r[3] for r in rows]))
        self._sets[name] = vs
        return vs

    def _geometry(self, obj_id: int) -> ObjectGeometry:
        if obj_id not in self._geoms:
            if obj_id not in self._infos:
                raise FormatError(f"object {obj_id} is not in models_info.json", path=self._models_dir)
            mesh = bop.read_model(bop.model_path(self._models_dir, obj_id))
            self._geoms[obj_id] = object_geometry(np.asarray(mesh.vertices), self._infos[obj_id])
        return self._geoms[obj_id]

    # -- scoring -------------------------------------------------------------------------------

    def __call__(self, name: str, model: torch.nn.Module, obj_ids: list[int], step: int) -> dict:
        t0 = time.perf_counter()
        if self.cfg.val.pose and self._infos is None:
            self._models_dir = models_folder(self.cfg.data.dataset)
            self._infos = bop.read_models_info(self._models_dir / "models_info.json")
        fresh = name not in self._sets
        vs = self._valset(name, obj_ids)
        if vs is None:
            return {"instances": 0}
        setup = {"setup_seconds": round(time.perf_counter() - t0, 2)} if fresh else {}  # cutting the crops, once
        device = next(model.parameters()).device
        outs: dict[str, list[np.ndarray]] = {}
        with torch.no_grad():
            for b in range(0, len(vs.image), 64):
                res = model(torch.from_numpy(vs.image[b:b + 64]).to(device),
                            torch.from_numpy(vs.obj_index[b:b + 64]).to(device))
                for h, v in res.items():
                    outs.setdefault(h, []).append(np.moveaxis(v.float().cpu().numpy(), 1, -1))
        pred = {h: np.concatenate(v) for h, v in outs.items()}
        seg = 1.0 / (1.0 + np.exp(-pred["seg"][..., 0])) > self.infer_cfg.seg_threshold
        inter = (seg & vs.mask).sum((1, 2))
        union = (seg | vs.mask).sum((1, 2))
        res: dict = {"instances": int(len(vs.image)),
                     "seg_iou": round(float(np.mean(inter / np.maximum(union, 1))), 4)}
        scale = model.coord_scale_mm.cpu().numpy()[vs.obj_index]
        for h, target in vs.targets.items():
            res.update(self._coord_errors(h, pred[h], target, vs, scale))
        if self.cfg.val.pose:
            res.update(self._pose_recalls(pred, seg, vs))
        return {**res, **setup}

    def _coord_errors(self, head: str, pred: np.ndarray, target: np.ndarray, vs: ValSet, scale: np.ndarray) -> dict:
        """Masked mean squared error (coordinate-scale units) of ``pred`` and of the best constant."""
        const = np.zeros_like(target)
        for o in np.unique(vs.obj_ids):
            sel = vs.obj_ids == o
            const[sel] = target[sel][vs.mask[sel]].mean(axis=0)
        twins = head == "xyz" and self.method in ("pmos", "imos")
        e_pred = self._sq_error(pred, target, vs, twins)
        e_const = self._sq_error(const, target, vs, twins)
        w = vs.mask / scale[:, None, None] ** 2
        err, err_c = float((e_pred * w).sum() / vs.mask.sum()), float((e_const * w).sum() / vs.mask.sum())
        return {head: round(err, 5), f"{head}_const": round(err_c, 5), f"{head}_ratio": round(err / max(err_c, 1e-12), 4),
                f"{head}_mm": round(float(np.sqrt(e_pred[vs.mask]).mean()), 2)}

    def _sq_error(self, pred: np.ndarray, target: np.ndarray, vs: ValSet, twins: bool) -> np.ndarray:
        """Per-pixel squared distance (N, n, n) mm^2; with ``twins`` to the nearest symmetric twin."""
        if not twins:
            return ((pred - target) ** 2).sum(-1)
        out = np.empty(pred.shape[:-1])
        for o in np.unique(vs.obj_ids):
            sel = vs.obj_ids == o
            spec = self._specs[int(o)]
            R, t = spec.sample_continuous(36) if spec.order == 0 else spec.transforms()
            tw = np.einsum("kij,...j->...ki", R, target[sel]) + t  # (m, n, n, K, 3)
            out[sel] = ((tw - pred[sel][..., None, :]) ** 2).sum(-1).min(-1)
        return out

    def _pose_recalls(self, pred: dict, seg: np.ndarray, vs: ValSet) -> dict:
        coords = pred["star"] if self.method == "csl" else pred["xyz"]
        dash = pred.get("dash")
        Wm = pred["w"].reshape(*pred["w"].shape[:-1], 2, 2)
        info = np.einsum("...ki,...kj->...ij", Wm, Wm) + 1e-6 * np.eye(2)
        e_mssd, e_mspd = np.full(len(seg), np.inf), np.full(len(seg), np.inf)
        for k in range(len(seg)):
            o = int(vs.obj_ids[k])
            try:
                dec = decode_instance(coords[k], None if dash is None else dash[k], seg[k], vs.uv[k], vs.K[k],
                                      self._specs[o], self.infer_cfg, info=info[k], pixel_size=vs.pixel[k])
            except GeometryError:
                continue
            g = self._geometry(o)
            e_mssd[k] = mssd(g, dec.R, dec.t, vs.R[k], vs.t[k]) / g.diameter
            e_mspd[k] = mspd(g, vs.K[k], dec.R, dec.t, vs.R[k], vs.t[k]) / (vs.width[k] / 640.0)
        ar_mssd = float(np.mean([(e_mssd < th).mean() for th in MSSD_THRESHOLDS]))
        ar_mspd = float(np.mean([(e_mspd < th).mean() for th in MSPD_THRESHOLDS]))
        return {"ar_mssd": round(ar_mssd, 4), "ar_mspd": round(ar_mspd, 4),
                "ar_pose": round((ar_mssd + ar_mspd) / 2, 4), "pose_failed": int(np.isinf(e_mspd).sum())}


def beaten_constant(val: dict | None) -> bool | None:
    """Whether the last validation's coordinate error is below the best constant's (None: no figures)."""
    if not val or not val.get("instances"):
        return None
    key = "star_ratio" if "star_ratio" in val else "xyz_ratio"
    return val[key] < 1.0 if key in val else None
