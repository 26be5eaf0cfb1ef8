"""Training the pose networks: phases, losses, crops (the loop itself is :mod:`.loop`).

``train(cfg)`` trains one network per object (default, as the paper: each object has its own
symmetry, star targets and full capacity, and networks of different objects can train in
parallel on different machines) or one network for all objects (``train.share_objects``: shared
trunk, a per-object 1 x 1 output slice; less to train and store for many objects).

Launched by ``torchrun --nproc_per_node N`` (WORLD_SIZE > 1 in the environment) it trains with
DistributedDataParallel: gloo on the CPU, nccl on CUDA; rank r takes its own slice of every step's
samples (see ``data.StepBatchSampler``), gradients are averaged, rank 0 writes the files.

A step is one optimizer update over ``batch_size x world_size`` samples. Phase 1 (``pretrain``)
trains segmentation and coordinates; phase 2 (``finetune``) adds the NLLs. Checkpoints are written
every ``checkpoint_every`` steps and at the end (with ``NAME/curves.png``, the training curves,
redrawn at most once a minute); a resumed run reloads model, optimizer, step and
RNG states and continues the deterministic sample stream, so it ends with the weights of an
uninterrupted run.

Training by time (``train.minutes``): before the first step, a copy of the network trains a few
steps on the run's first batches and is thrown away; the step count that fills the budget (with
the validations it implies) follows from their speed, is split into the phases in the ratio of
``pretrain : finetune``, and is written to run.json, so a resumed run keeps it. The budget is
shared equally by the networks of a run and starts once the crop cache is ready.

Validation (``validate``, see :mod:`cslpose_cli.validate`) runs at step 0, every ``val.every``
steps and at the end, on rank 0, with the network in eval mode; its figures go into
metrics.jsonl as lines ``{"step", "val": {...}}`` and to the progress callback.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch

from ..config import TrainRunConfig, load_yaml, save_config, train_config_from_dict
from .cache import open_or_build
from .curves import plot_training
from .data import CropDataset, coord_scales, index_instances, make_loader, object_symmetries
from .losses import SymmetryTable, compute_losses
from .loop import (Dist, Job, Progress, check_run_folder, lr_at, read_budgets, resolve_precision,
                   setup_distributed)
from .model import CslNet, build_model
from .run import checkpoint_path, metrics_path, network_name, read_checkpoint, spec_to_dict, write_run_info
from .trunk import Trunk, read_trunk, resolve_init

#: Keys that may differ between a run's saved config and the config it is resumed with.
RESUMABLE_CHANGES = {"out", "data.workers", "data.prefetch", "data.cache", "data.cache_dir", "train.device",
                     "train.threads", "train.log_every", "train.checkpoint_every", "train.finetune"}
#: validate(network name, model (eval mode), obj_ids, step) -> {metric: value}
Validate = Callable[[str, torch.nn.Module, list, int], dict]


def phase_steps(cfg: TrainRunConfig, epoch_len: int, world: int) -> tuple[int, int, float]:
    """(pretrain steps, total steps, steps per epoch) for a network with ``epoch_len`` samples/epoch."""
    per_epoch = epoch_len / (cfg.train.batch_size * world)
    if cfg.train.unit == "steps":
        pre, fine = int(cfg.train.pretrain), int(cfg.train.finetune)
    else:
        pre = int(math.ceil(cfg.train.pretrain * per_epoch))
        fine = int(math.ceil(cfg.train.finetune * per_epoch))
    return pre, pre + fine, per_epoch


@dataclass
class TrainedNetwork:
    """What :func:`train` returns per network: the (unwrapped) model and where training got."""

    name: str
    obj_ids: list[int]
    model: CslNet
    step: int
    total_steps: int
    finished: bool
    val: dict | None = None  # the last validation's figures


def train(cfg: TrainRunConfig, *, resume: bool = False, progress: Progress | None = None,
          validate: Validate | None = None) -> list[TrainedNetwork]:
    """Train every network of the config; returns them. Writes the run folder ``cfg.out`` (rank 0).

    resume: continue the checkpoints in ``cfg.out`` (the config must match the saved one except
    for RESUMABLE_CHANGES); without it, an existing run there is an error.
    progress: called on rank 0 after every step with {"network", "index", "count", "step", "total",
    "phase", "loss", "images_per_s", "val"} (val: the latest validation, or None), and while the
    crop cache is built with {"network", "cache": (done, total)}.
    validate: the held-out validation (see the module docstring); None = none.
    """
    dist = setup_distributed(cfg.train.device)
    try:
        return _train_all(cfg, dist, resume, progress, validate)
    finally:
        if dist.created_group:
            torch.distributed.destroy_process_group()


def _train_all(cfg: TrainRunConfig, dist: Dist, resume: bool, progress: Progress | None,
               validate: Validate | None) -> list[TrainedNetwork]:
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    elif dist.world > 1 and dist.device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // dist.world))
    if cfg.train.deterministic:
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False

    out = Path(cfg.out)
    method = cfg.train.method
    holdout = cfg.val.holdout if cfg.val.every > 0 and not cfg.val.split else 0.0
    instances = index_instances(cfg.data, method, holdout=holdout, part="train")
    specs = object_symmetries(cfg.data, instances)
    obj_ids = sorted(specs)
    if cfg.model.coord_scale_mm > 0:
        scales = {o: cfg.model.coord_scale_mm for o in obj_ids}
    else:
        scales = coord_scales(instances, specs, method)

    init = resolve_init(cfg.train.init)
    trunk = read_trunk(init) if init is not None else None
    if trunk is not None:
        trunk.check_fits(cfg.model)  # before anything is written
    groups = [obj_ids] if cfg.train.share_objects else [[o] for o in obj_ids]
    names = [network_name(g, cfg.train.share_objects) for g in groups]

    saved_cfg = out / "config.yaml"
    check_run_folder(out, cfg, resume, RESUMABLE_CHANGES)
    if dist.world > 1:
        torch.distributed.barrier()  # every rank has checked the folder before rank 0 writes to it
    precision = resolve_precision(cfg.train.precision, dist.device)
    budgets = read_budgets(out) if resume else {}
    info = {"method": method, "share_objects": cfg.train.share_objects, "input_size": cfg.crop.input_size,
            "output_size": cfg.crop.input_size // 2, "precision": precision,
            "init": trunk.info if trunk is not None else {"init": "scratch"},
            "networks": [{"name": n, "objects": g, "symmetries": {str(o): spec_to_dict(specs[o]) for o in g},
                          "coord_scale_mm": [scales[o] for o in g], **({"budget": budgets[n]} if n in budgets else {})}
                         for n, g in zip(names, groups)]}
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        if not saved_cfg.is_file():
            save_config(cfg, saved_cfg)
        write_run_info(out, info)
    if dist.world > 1:
        torch.distributed.barrier()

    def record_budget(entry: dict, budget: dict) -> None:
        entry["budget"] = budget
        if dist.main:
            write_run_info(out, info)

    results = []
    for index, (name, group, entry) in enumerate(zip(names, groups, info["networks"])):
        insts = [i for i in instances if i.obj_id in set(group)]
        net = _Network(cfg, dist, name, index, len(groups), group, insts, specs, scales, precision, progress, validate,
                       trunk)
        done = net.run(resume, entry.get("budget"), lambda b, e=entry: record_budget(e, b))
        results.append(TrainedNetwork(name, group, net.model, done.step, done.total_steps, done.finished, done.val))
    return results


class _Network(Job):
    """One pose network's training: model, optimizer, crops, the step with its losses, validation."""

    def __init__(self, cfg: TrainRunConfig, dist: Dist, name: str, index: int, count: int, obj_ids: list[int],
                 instances, specs, scales, precision: str, progress: Progress | None, validate: Validate | None,
                 trunk: Trunk | None = None):
        self.cfg, self.dist, self.name, self.index, self.count = cfg, dist, name, index, count
        self.obj_ids, self.specs, self.scales = obj_ids, specs, scales
        self.precision, self.progress, self.validator = precision, progress, validate
        self.has_validation = validate is not None
        self.method = cfg.train.method
        out = Path(cfg.out)
        self.ckpt_file, self.metrics_file = checkpoint_path(out, name), metrics_path(out, name)
        torch.manual_seed(cfg.train.seed)
        self.model = build_model(cfg.model, self.method, len(obj_ids), [scales[o] for o in obj_ids])
        if trunk is not None:
            trunk.apply(self.model)  # encoder, decoder(s), context; the output layers stay fresh
        self.model = self.model.to(dist.device).to(memory_format=torch.channels_last)
        self.opt = self.new_optimizer(self.model.parameters())
        self.ds = CropDataset(instances, obj_ids, specs, self.method, cfg.data, cfg.crop, cfg.augment, cfg.train.seed)
        self.table = SymmetryTable.build([specs[o] for o in obj_ids], cfg.train.continuous_samples).to(dist.device)
        self.coord_heads = ["seg", "star", "dash"] if self.method == "csl" else ["seg", "xyz"]

    def new_optimizer(self, params) -> torch.optim.Optimizer:
        return torch.optim.Adam(params, lr=self.cfg.train.lr, amsgrad=self.cfg.train.amsgrad)

    def epoch_len(self) -> int:
        return len(self.ds)

    def plan(self) -> tuple[int, int]:
        pre, total, _ = phase_steps(self.cfg, len(self.ds), self.dist.world)
        return pre, total

    def phase1_fraction(self) -> float:
        t = self.cfg.train
        return t.pretrain / (t.pretrain + t.finetune)

    def prepare(self) -> None:
        """Open (or build) the crop cache."""
        cfg, dist = self.cfg, self.dist
        if not cfg.data.cache:
            return

        def report(done: int, total: int) -> None:
            if self.progress is not None:
                self.progress({"network": self.name, "index": self.index, "count": self.count, "cache": (done, total)})

        if dist.main:
            self.ds.cache = open_or_build(self.ds, cfg.data.dataset, cfg.data.split, cfg.data.cache_dir or None, report,
                                          cfg.data.models_info)
        if dist.world > 1:
            torch.distributed.barrier()
            if not dist.main:
                self.ds.cache = open_or_build(self.ds, cfg.data.dataset, cfg.data.split, cfg.data.cache_dir or None,
                                              models_info=cfg.data.models_info)

    def loader(self, start: int, total: int):
        return make_loader(self.ds, self.cfg.data, self.cfg.train.batch_size, start, total, self.dist.rank,
                           self.dist.world)

    def step(self, net: torch.nn.Module, model: CslNet, opt, batch: dict, step: int, pre: int, total: int) -> dict:
        dev = self.dist.device
        batch = {k: v.to(dev, non_blocking=True) for k, v in batch.items()}
        image = batch["image"].contiguous(memory_format=torch.channels_last)
        phase = 1 if step < pre else 2
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            outputs = net(image, batch["obj_index"], None if phase >= 2 else self.coord_heads)
        scale = model.coord_scale_mm[batch["obj_index"]]
        losses = compute_losses(outputs, batch, self.method, phase, self.table, self.cfg.loss, scale)
        lr = lr_at(self.cfg, step, total)
        for group in opt.param_groups:
            group["lr"] = lr
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        return losses

    def find_unused(self, phase: int) -> bool:
        return phase == 1  # phase 1 skips the uncertainty heads

    def validate(self, step: int) -> dict:
        return self.validator(self.name, self.model, self.obj_ids, step)

    def read_checkpoint(self, path: Path) -> dict:
        return read_checkpoint(path, map_location=self.dist.device)

    def checkpoint_keys(self) -> dict:
        return {"schema": "cslpose.checkpoint/1", "method": self.method, "obj_ids": self.obj_ids,
                "symmetries": {str(o): spec_to_dict(self.specs[o]) for o in self.obj_ids},
                "coord_scale_mm": [float(self.scales[o]) for o in self.obj_ids]}

    def plot(self) -> None:
        plot_training(self.metrics_file, self.metrics_file.parent / "curves.png", f"{self.name} ({self.method})")


def saved_config(run_dir: str | Path) -> TrainRunConfig:
    """The resolved config a run saved (``RUN/config.yaml``)."""
    p = Path(run_dir) / "config.yaml"
    return train_config_from_dict(load_yaml(p), path=str(p))
