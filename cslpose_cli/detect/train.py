"""Training the detector on a BOP split (the loop is the pose networks' one: :mod:`cslpose_cli.nn.loop`).

Run folder (``cfg.out``), laid out as a pose run::

    OUT/config.yaml              the resolved config (task: detect)
    OUT/run.json                 {"schema": "cslpose.detector-run/1", "categories", "image_size",
                                  "input_size", "networks": [{"name": "detector", "budget"?}]}
    OUT/detector/checkpoint.pt   the latest checkpoint (schema cslpose.detector-checkpoint/1)
    OUT/detector/metrics.jsonl   losses every log_every steps; {"step", "val": {AP, AP50, AP75, ...}} lines
    OUT/detector/curves.png      losses, held-out AP, learning rate
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from .. import bop
from ..config import load_yaml, save_config
from ..errors import FormatError
from ..fileio import atomic_path, write_text_atomic
from ..nn.curves import read_metrics
from ..nn.data import make_loader
from ..nn.run import load_torch_file
from ..nn.loop import Job, Outcome, Progress, check_run_folder, lr_at, read_budgets, resolve_precision, \
    setup_distributed
from .config import DetectRunConfig, detect_config_from_dict
from .data import STRIDE, DetectDataset, index_images, split_categories
from .model import DenseDetector, decode, trunk_encoder

RUN_SCHEMA = "cslpose.detector-run/1"
CHECKPOINT_SCHEMA = "cslpose.detector-checkpoint/1"
NAME = "detector"
RESUMABLE_CHANGES = {"out", "data.workers", "data.prefetch", "train.device", "train.threads", "train.log_every",
                     "train.checkpoint_every"}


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
    ckpt = load_torch_file(path, map_location)
    path = Path(path)
    if not isinstance(ckpt, dict) or ckpt.get("schema") != CHECKPOINT_SCHEMA:
        got = ckpt.get("schema") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise FormatError(f"schema is {got!r}, expected {CHECKPOINT_SCHEMA!r}", path=path)
    missing = [k for k in ("model", "optimizer", "step", "config", "categories", "image_size", "rng", "finished")
               if k not in ckpt]
    if missing:
        raise FormatError(f"checkpoint lacks {missing}", path=path)
    return ckpt


class DetectorJob(Job):
    """The detector's training: model, AdamW, whole-image samples, the step, held-out COCO AP."""

    def __init__(self, cfg: DetectRunConfig, dist, train_items, val_items, categories: list[int], precision: str,
                 progress: Progress | None):
        self.cfg, self.dist, self.name, self.precision, self.progress = cfg, dist, NAME, precision, progress
        out = Path(cfg.out)
        self.ckpt_file, self.metrics_file = out / NAME / "checkpoint.pt", out / NAME / "metrics.jsonl"
        self.categories = categories
        torch.manual_seed(cfg.train.seed)
        self.encoder, state = trunk_encoder(cfg.model.encoder)
        self.model = DenseDetector(cfg.model, len(categories), self.encoder)
        if state:  # a resumed run then loads its own checkpoint over it
            self.model.encoder.load_state_dict(state)
        self.model.to(dist.device).to(memory_format=torch.channels_last)  # 1.4x the steps on CPU (oneDNN)
        self.opt = self.new_optimizer(self.model.parameters())
        mk = lambda items, train: DetectDataset(items, categories, cfg.data, cfg.model.input_width,  # noqa: E731
                                                cfg.augment, cfg.train.seed, train=train)
        self.ds = mk(train_items, True)
        self.val_ds = mk(val_items, False) if val_items else None
        self.has_validation = self.val_ds is not None and cfg.val.every > 0

    def new_optimizer(self, params) -> torch.optim.Optimizer:
        return torch.optim.AdamW(params, lr=self.cfg.train.lr, weight_decay=self.cfg.train.weight_decay)

    def epoch_len(self) -> int:
        return len(self.ds)

    def plan(self) -> tuple[int, int]:
        return self.cfg.train.steps, self.cfg.train.steps

    def loader(self, start: int, total: int):
        return make_loader(self.ds, self.cfg.data, self.cfg.train.batch_size, start, total, self.dist.rank,
                           self.dist.world)

    def step(self, net, model, opt, batch, step: int, pre: int, total: int) -> dict:
        dev = self.dist.device
        batch = {k: v.to(dev, non_blocking=True) for k, v in batch.items()}
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            out = net(batch["image"].contiguous(memory_format=torch.channels_last))
        losses = detection_losses(out, batch, self.cfg)
        for group in opt.param_groups:
            group["lr"] = lr_at(self.cfg, step, total)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        return losses

    def validate(self, step: int) -> dict:
        from ..evaluation.detection import coco_ap, gt_coco

        ds = self.val_ds
        dets = detect_samples(self.model, ds, self.categories, self.dist.device)
        images = {(it.scene_id, it.im_id) for it in ds.items}
        split = self.cfg.val.split or self.cfg.data.split
        res = coco_ap(gt_coco(self.cfg.data.dataset, split, images=images), dets)
        return {"images": len(ds.items), "instances": res["instances"], "AP": round(res["AP"], 4),
                "AP50": round(res["AP50"], 4), "AP75": round(res["AP75"], 4)}

    def read_checkpoint(self, path: Path) -> dict:
        return read_detector_checkpoint(path, map_location=self.dist.device)

    def checkpoint_keys(self) -> dict:
        return {"schema": CHECKPOINT_SCHEMA, "categories": self.categories, "image_size": list(self.ds.size),
                "input_size": list(self.ds.input_size), "encoder": self.encoder}

    def plot(self) -> None:
        plot_detector(self.metrics_file, self.metrics_file.parent / "curves.png")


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


def plot_detector(metrics: Path, out_png: Path) -> None:
    """Losses, held-out AP / AP50 and the learning rate against the step (written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics)
    vals = [(r["step"], r["val"]) for r in rows if "val" in r]
    rows = [r for r in rows if "loss" in r]
    if not rows:
        return
    steps = [r["step"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for key in ("loss", "cls", "box", "ctr", "cat"):
        if key in rows[0]:
            axes[0].plot(steps, [r.get(key, float("nan")) for r in rows], lw=1.2 if key == "loss" else 0.9, label=key)
    axes[0].set_yscale("log")
    axes[0].set_title("losses")
    axes[0].legend(fontsize=7)
    for key in ("AP", "AP50", "AP75"):
        axes[1].plot([s for s, _ in vals], [v.get(key, float("nan")) for _, v in vals], marker=".", lw=0.9, label=key)
    axes[1].set_ylim(0.0, 1.0)
    axes[1].set_title("held-out bbox AP")
    axes[1].legend(fontsize=7)
    axes[2].plot(steps, [r["lr"] for r in rows], color="tab:gray", lw=0.9)
    axes[2].set_title("learning rate")
    for ax in axes:
        ax.set_xlabel("step")
    fig.suptitle("detector")
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def train_detector(cfg: DetectRunConfig, *, resume: bool = False, progress: Progress | None = None) -> Outcome:
    """Train the detector of a config into ``cfg.out`` (see the module docstring); returns where it got."""
    dist = setup_distributed(cfg.train.device)
    try:
        if cfg.train.threads > 0:
            torch.set_num_threads(cfg.train.threads)
        elif dist.world > 1 and dist.device.type == "cpu":  # as the pose networks: the cores shared by the ranks
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // dist.world))
        out = Path(cfg.out)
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
        saved = out / "config.yaml"
        check_run_folder(out, cfg, resume, RESUMABLE_CHANGES)
        if dist.world > 1:
            torch.distributed.barrier()  # every rank has checked the folder before rank 0 writes to it
        job = DetectorJob(cfg, dist, train_items, val_items, categories, resolve_precision(cfg.train.precision,
                                                                                            dist.device), progress)
        budgets = read_budgets(out) if resume else {}
        info = {"schema": RUN_SCHEMA, "categories": categories, "image_size": list(job.ds.size),
                "input_size": list(job.ds.input_size), "precision": job.precision,
                "networks": [{"name": NAME, **({"budget": budgets[NAME]} if NAME in budgets else {})}]}

        def write_info() -> None:
            if dist.main:
                write_text_atomic(out / "run.json", json.dumps(info, indent=2))

        if dist.main:
            out.mkdir(parents=True, exist_ok=True)
            if not saved.is_file():
                save_config(cfg, saved)
            write_info()
        if dist.world > 1:
            torch.distributed.barrier()

        def record(budget: dict) -> None:
            info["networks"][0]["budget"] = budget
            write_info()

        return job.run(resume, info["networks"][0].get("budget"), record)
    finally:
        if dist.created_group:
            torch.distributed.destroy_process_group()


def saved_detect_config(run_dir: str | Path) -> DetectRunConfig:
    p = Path(run_dir) / "config.yaml"
    return detect_config_from_dict(load_yaml(p), path=str(p))

