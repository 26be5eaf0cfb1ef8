"""Training the detector on a BOP split (the loop is the training engine's: :mod:`cslpose_cli.training`).

Run folder (``cfg.out``), laid out as a pose run::

    OUT/config.yaml              the resolved config (task: detect)
    OUT/run.json                 {"schema": "cslpose.detector-run/1", "categories", "image_size",
                                  "input_size", "precision", "networks": [{"name": "detector", "budget"?}],
                                  "init": {"init": "scratch" or the checkpoint, "fingerprint"?}}
    OUT/detector/checkpoint.pt   the latest checkpoint (schema cslpose.detector-checkpoint/1)
    OUT/detector/metrics.jsonl   losses every log_every steps; {"step", "val": {AP, AP50, AP75, ...}} lines
    OUT/detector/curves.png      losses, held-out AP, learning rate
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from .. import bop
from ..config import load_yaml
from ..errors import ConfigError, FormatError
from ..training.checkpoint import read_checkpoint
from ..training.dist import Dist, distributed, fused_optimizer, resolve_precision
from ..training.engine import Engine, Outcome, Progress, Task
from ..training.loader import make_loader
from ..training.metrics import Panel, plot_curves
from ..training.run_folder import RESUMABLE_CHANGES, RunFolder, read_run_info
from .config import DetectRunConfig, detect_config_from_dict
from .data import STRIDE, DetectDataset, index_images, split_categories
from .model import DenseDetector, decode, trunk_encoder

RUN_SCHEMA = "cslpose.detector-run/1"
CHECKPOINT_SCHEMA = "cslpose.detector-checkpoint/1"
NAME = "detector"
#: The detector checkpoint's own keys (beside the training engine's).
CHECKPOINT_KEYS = ("categories", "image_size")


def detection_losses(out: dict, batch: dict, cfg: DetectRunConfig) -> dict:
    """FCOS's losses on the cells: sigmoid focal loss of the categories (alpha 0.25, gamma 2, over the
    cells of weight 1, per object cell), GIoU of the boxes and BCE of the centre-ness on object cells
    (the GIoU weighted by the centre-ness target), and (``loss.category_weight``) softmax cross-entropy
    among the categories on object cells. {"loss" (tensor), "cls", "box", "ctr", "cat"} (floats)."""
    x = out["cls"].float()
    gt = batch["cls"]
    pos = gt.amax(1)  # (B, Ho, Wo): an object cell
    n_pos = pos.sum().clamp(min=1.0)
    w = batch["weight"][:, None]
    p = torch.sigmoid(x)
    ce = F.binary_cross_entropy_with_logits(x, gt, reduction="none")
    p_t = p * gt + (1 - p) * (1 - gt)
    alpha = 0.25 * gt + 0.75 * (1 - gt)
    cls = (alpha * (1 - p_t) ** 2 * ce * w).sum() / n_pos
    d_pred = torch.exp(out["box"].float().clamp(max=10.0)) * STRIDE  # (B, 4, Ho, Wo) l, t, r, b
    d_gt = batch["ltrb"]
    m = pos > 0
    if m.any():
        dp, dg = d_pred.permute(0, 2, 3, 1)[m], d_gt.permute(0, 2, 3, 1)[m]  # (N, 4)
        ctr_t = batch["ctr"][m]
        box = (giou_loss(dp, dg) * ctr_t).sum() / ctr_t.sum().clamp(min=1e-6)
        ctr = F.binary_cross_entropy_with_logits(out["ctr"].float()[:, 0][m], ctr_t)
        cat = F.cross_entropy(x.permute(0, 2, 3, 1)[m], gt.permute(0, 2, 3, 1)[m].argmax(1))
    else:
        box = ctr = cat = d_pred.sum() * 0.0
    L = cfg.loss
    total = L.cls_weight * cls + L.box_weight * box + L.ctr_weight * ctr + L.category_weight * cat
    return {"loss": total, "cls": float(cls.detach()), "box": float(box.detach()), "ctr": float(ctr.detach()),
            "cat": float(cat.detach())}


def giou_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """1 - GIoU of boxes given as (N, 4) distances l, t, r, b from the same point."""
    area_a = (a[:, 0] + a[:, 2]) * (a[:, 1] + a[:, 3])
    area_b = (b[:, 0] + b[:, 2]) * (b[:, 1] + b[:, 3])
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    inter = (lo[:, 0] + lo[:, 2]) * (lo[:, 1] + lo[:, 3])
    union = area_a + area_b - inter
    hull = (hi[:, 0] + hi[:, 2]) * (hi[:, 1] + hi[:, 3])
    return 1.0 - (inter / union - (hull - union) / hull)


def read_detector_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read and check a detector checkpoint; FormatError on a bad file."""
    return read_checkpoint(path, CHECKPOINT_SCHEMA, CHECKPOINT_KEYS, map_location)


def start_from(model: DenseDetector, source: str | Path, categories: list[int]) -> dict:
    """Load every weight of a detector run folder or checkpoint.pt (``train.init``) into ``model``.
    ConfigError when its categories differ, FormatError when its network does not fit the model
    keys. Returns what run.json records: {"init": file, "fingerprint": SHA-256 of it}."""
    from ..nn.trunk import fingerprint

    path = Path(source)
    if path.is_dir():
        path = path / NAME / "checkpoint.pt"
    try:
        ckpt = read_detector_checkpoint(path)
    except FormatError as err:  # say that it is the start
        raise FormatError(err.message, path=err.path, entry="train.init") from None
    if list(ckpt["categories"]) != list(categories):
        raise ConfigError(f"the detector has categories {list(ckpt['categories'])}, this split {list(categories)}",
                          path=str(path), entry="train.init")
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as err:  # missing / unexpected keys, other shapes
        lines = str(err).strip().splitlines()  # torch's first line is a header; the second names a tensor
        detail = (lines[1] if len(lines) > 1 else lines[0]).strip()
        detail = detail if len(detail) <= 160 else detail[:157] + "..."
        raise FormatError(f"the detector does not fit this config's model keys ({detail})", path=path,
                          entry="train.init") from None
    return {"init": str(path), "fingerprint": fingerprint(path)}


class DetectorTask(Task):
    """The detector's training: model, AdamW, whole-image samples, forward and losses, held-out COCO AP."""

    name = NAME
    checkpoint_schema = CHECKPOINT_SCHEMA
    checkpoint_required = CHECKPOINT_KEYS

    def __init__(self, cfg: DetectRunConfig, device: torch.device, train_items, val_items, categories: list[int],
                 *, start: bool = True):
        self.cfg, self.device, self.categories = cfg, device, categories
        torch.manual_seed(cfg.train.seed)
        self.encoder, state = trunk_encoder(cfg.model.encoder)
        self.model = DenseDetector(cfg.model, len(categories), self.encoder)
        if state:  # a resumed run then loads its own checkpoint over it
            self.model.encoder.load_state_dict(state)
        use_init = start and cfg.train.init != "scratch"  # start=False: a checkpoint will replace the weights
        self.init = start_from(self.model, cfg.train.init, categories) if use_init else None
        self.model.to(device).to(memory_format=torch.channels_last)  # 1.4x the steps on CPU (oneDNN)
        mk = lambda items, train: DetectDataset(items, categories, cfg.data, cfg.model.input_width,  # noqa: E731
                                                cfg.augment, cfg.train.seed, train=train)
        self.ds = mk(train_items, True)
        self.val_ds = mk(val_items, False) if val_items else None

    def new_optimizer(self, params) -> torch.optim.Optimizer:
        return torch.optim.AdamW(params, lr=self.cfg.train.lr, weight_decay=self.cfg.train.weight_decay,
                                 **fused_optimizer(self.device))

    def epoch_len(self) -> int:
        return len(self.ds)

    def plan(self, world: int) -> tuple[int, int]:
        return self.cfg.train.steps, self.cfg.train.steps

    def loader(self, start: int, total: int, dist: Dist):
        return make_loader(self.ds, self.cfg.data, self.cfg.train.batch_size, start, total, dist.rank, dist.world)

    def forward(self, net: torch.nn.Module, batch: dict, phase: int):
        return net(batch["image"].contiguous(memory_format=torch.channels_last))

    def losses(self, outputs, batch: dict, phase: int) -> dict:
        return detection_losses(outputs, batch, self.cfg)

    @property
    def has_validation(self) -> bool:
        return self.val_ds is not None and self.cfg.val.every > 0

    def validate(self, step: int) -> dict:
        from ..evaluation.detection import coco_ap, gt_coco

        ds = self.val_ds
        dets = detect_samples(self.model, ds, self.categories, self.device)
        images = {(it.scene_id, it.im_id) for it in ds.items}
        split = self.cfg.val.split or self.cfg.data.split
        res = coco_ap(gt_coco(self.cfg.data.dataset, split, images=images), dets)
        return {"images": len(ds.items), "instances": res["instances"], "AP": round(res["AP"], 4),
                "AP50": round(res["AP50"], 4), "AP75": round(res["AP75"], 4)}

    def checkpoint_keys(self) -> dict:
        return {"schema": CHECKPOINT_SCHEMA, "categories": self.categories, "image_size": list(self.ds.size),
                "input_size": list(self.ds.input_size), "encoder": self.encoder}

    def plot(self, metrics: Path, out_png: Path) -> None:
        plot_curves(metrics, out_png, "detector", DETECTOR_PANELS)


#: The detector's curves (beside the learning rate): the losses and the held-out bbox AP.
DETECTOR_PANELS = (
    Panel("losses", (("loss", "loss"), ("cls", "cls"), ("box", "box"), ("ctr", "ctr"), ("cat", "cat")), log=True),
    Panel("held-out bbox AP", (("AP", "AP"), ("AP50", "AP50"), ("AP75", "AP75")), val=True, ylim=(0.0, 1.0)),
)


def detect_samples(model: DenseDetector, ds: DetectDataset, categories: list[int], device, batch: int = 8,
                   threshold: float = 0.01, top_k: int = 100):
    """Detections (bop.Detection, original pixels, no masks) of every image of an un-augmented dataset."""
    scale = ds.input_size[0] / ds.size[0]
    dets = []
    for i in range(0, len(ds.items), batch):
        idx = list(range(i, min(i + batch, len(ds.items))))
        x = torch.from_numpy(np.stack([ds.input_image(ds.items[k]) for k in idx]))
        out = model(x.to(device))
        rows = int(np.ceil(ds.size[1] * scale / STRIDE))
        for k, raw in zip(idx, decode(out, top_k=top_k, threshold=threshold, rows=rows)):
            it = ds.items[k]
            for r in raw:
                dets.append(bop.Detection(it.scene_id, it.im_id, categories[r.category], round(r.score, 5),
                                          tuple(round(v / scale, 2) for v in r.box), None, -1.0))
    return dets


def train_detector(cfg: DetectRunConfig, *, resume: bool = False, progress: Progress | None = None) -> Outcome:
    """Train the detector of a config into ``cfg.out`` (see the module docstring); returns where it got."""
    with distributed(cfg.train) as dist:
        holdout = cfg.val.holdout if cfg.val.every > 0 and not cfg.val.split else 0.0
        train_items = index_images(cfg.data, holdout=holdout, part="train" if holdout else "all")
        if cfg.val.every > 0:
            val_items = index_images(cfg.data, split=cfg.val.split or None, holdout=holdout,
                                     part="val" if holdout else "all")
            step_ = max(1, len(val_items) // cfg.val.images)
            val_items = val_items[::step_][:cfg.val.images]
        else:
            val_items = []
        categories = split_categories(train_items, cfg.data.min_visib_fract)
        if not categories:
            raise FormatError(f"no object at least {cfg.data.min_visib_fract} visible in the split",
                              path=Path(cfg.data.dataset) / cfg.data.split)
        out = Path(cfg.out)
        resuming = resume and (out / NAME / "checkpoint.pt").is_file()  # train.init's start is not read again
        task = DetectorTask(cfg, dist.device, train_items, val_items, categories, start=not resuming)
        init = task.init or (read_run_info(out, RUN_SCHEMA, "detector run").get("init") if resuming else None)
        precision = resolve_precision(cfg.train.precision, dist.device)
        info = {"schema": RUN_SCHEMA, "categories": categories, "image_size": list(task.ds.size),
                "input_size": list(task.ds.input_size), "precision": precision, "networks": [{"name": NAME}],
                "init": init or {"init": "scratch"}}
        folder = RunFolder(cfg, dist, info, resume=resume, resumable=RESUMABLE_CHANGES)
        engine = Engine(task, dist, precision=precision, progress=progress)
        return engine.run(resume, folder.budget(NAME), lambda b: folder.record_budget(NAME, b))


def saved_detect_config(run_dir: str | Path) -> DetectRunConfig:
    p = Path(run_dir) / "config.yaml"
    return detect_config_from_dict(load_yaml(p), path=str(p))

