"""The training loop: phases, checkpoints, exact resume, DistributedDataParallel.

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

import copy
import json
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..config import TrainRunConfig, load_yaml, save_config, to_dict, train_config_from_dict
from ..errors import ConfigError
from ..fileio import write_text_atomic
from .cache import open_or_build
from .curves import plot_training, read_metrics
from .data import CropDataset, coord_scales, index_instances, make_loader, object_symmetries
from .losses import SymmetryTable, compute_losses
from .model import CslNet, build_model, count_parameters
from .run import (checkpoint_path, metrics_path, network_name, read_checkpoint, save_checkpoint, spec_to_dict,
                  write_run_info)

#: Keys that may differ between a run's saved config and the config it is resumed with.
RESUMABLE_CHANGES = {"out", "data.workers", "data.prefetch", "data.cache", "data.cache_dir", "train.device",
                     "train.threads", "train.log_every", "train.checkpoint_every", "train.finetune"}
#: Steps of the thrown-away copy that measures the speed for ``train.minutes`` (the first are not timed).
SPEED_STEPS, SPEED_WARMUP = 25, 5

Progress = Callable[[dict], None]
#: validate(network name, model (eval mode), obj_ids, step) -> {metric: value}
Validate = Callable[[str, torch.nn.Module, list, int], dict]
#: NAME/curves.png is redrawn at a checkpoint when it is older than this (and always at the end).
CURVES_EVERY_S = 60.0


@dataclass
class Dist:
    """The process group: rank, world size, local rank, device."""

    rank: int
    world: int
    local_rank: int
    device: torch.device
    created_group: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_cfg: str) -> Dist:
    """Read torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK) and pick the device; initialise
    the process group when WORLD_SIZE > 1 (nccl on CUDA, gloo on the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device_cfg == "auto":
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    elif device_cfg == "cuda":
        device = torch.device(f"cuda:{local}")
    else:
        device = torch.device(device_cfg)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"train.device is {device_cfg!r} but CUDA is not available")
        torch.cuda.set_device(device)
    created = False
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        created = True
    return Dist(rank, world, local, device, created)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _check_resume_config(saved: dict, cfg: TrainRunConfig, path: Path) -> None:
    a, b = _flat(saved), _flat(to_dict(cfg))
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in RESUMABLE_CHANGES)
    if diff:
        raise ConfigError(f"the config differs from the run's saved config in {', '.join(diff)}; resume with "
                          f"the saved one ({path}) or start a new run folder", path=path)


def phase_steps(cfg: TrainRunConfig, epoch_len: int, world: int) -> tuple[int, int, float]:
    """(pretrain steps, total steps, steps per epoch) for a network with ``epoch_len`` samples/epoch."""
    per_epoch = epoch_len / (cfg.train.batch_size * world)
    if cfg.train.unit == "steps":
        pre, fine = int(cfg.train.pretrain), int(cfg.train.finetune)
    else:
        pre = int(math.ceil(cfg.train.pretrain * per_epoch))
        fine = int(math.ceil(cfg.train.finetune * per_epoch))
    return pre, pre + fine, per_epoch


def lr_at(cfg: TrainRunConfig, step: int, total: int) -> float:
    """The learning rate of the update that follows ``step`` updates (0-based) of ``total``: a linear
    warm-up over ``warmup_steps``, then ``lr``; with the cosine schedule it decays from ``lr`` to
    ``lr_final`` between ``decay_start x total`` (or the end of the warm-up) and the last step. The
    schedule is a pure function of the step, so a resumed run needs no scheduler state."""
    t = cfg.train
    if step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    start = max(t.warmup_steps, int(t.decay_start * total))
    if t.lr_schedule == "constant" or total - 1 <= start:
        return t.lr
    frac = min(1.0, max(0.0, (step - start) / (total - 1 - start)))
    return t.lr_final + 0.5 * (t.lr - t.lr_final) * (1.0 + math.cos(math.pi * frac))


def resolve_precision(precision: str, device: torch.device) -> str:
    """fp32 or bf16: ``auto`` is bf16 on a GPU that supports it and on a CPU with native bf16
    (AVX512-BF16 or AMX), where oneDNN's bf16 convolutions are about 1.5x faster than fp32."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    native = any(getattr(torch.cpu, f, lambda: False)() for f in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"))
    return "bf16" if native else "fp32"


def _rng_state() -> dict:
    np_state = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]),
             "python_version": random.getstate()[0], "python_gauss": random.getstate()[2],
             "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])]}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate((state["python_version"], tuple(state["python"]), state["python_gauss"]))
    n = state["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _truncate_metrics(path: Path, step: int) -> None:
    """Keep the metrics lines up to ``step`` (a resumed run rewrites what came after its checkpoint;
    a run that starts at step 0 keeps nothing)."""
    if not path.is_file():
        return
    keep = []
    if step == 0:
        write_text_atomic(path, "")
        return
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            break  # a line cut by a kill: drop it and the rest
    write_text_atomic(path, "".join(f"{line}\n" for line in keep))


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


class StopTraining(Exception):
    """Raised by a progress callback to stop after the current step (tests use it to simulate a kill)."""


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

    groups = [obj_ids] if cfg.train.share_objects else [[o] for o in obj_ids]
    names = [network_name(g, cfg.train.share_objects) for g in groups]

    saved_cfg = out / "config.yaml"
    if saved_cfg.is_file():
        if not resume:
            raise ConfigError("this folder already holds a run; pass --resume to continue it, or choose another "
                              "out folder", path=out)
        _check_resume_config(load_yaml(saved_cfg), cfg, saved_cfg)
    if dist.world > 1:
        torch.distributed.barrier()  # every rank has checked the folder before rank 0 writes to it
    precision = resolve_precision(cfg.train.precision, dist.device)
    budgets = _read_budgets(out) if resume else {}
    info = {"method": method, "share_objects": cfg.train.share_objects, "input_size": cfg.crop.input_size,
            "output_size": cfg.crop.input_size // 2, "precision": precision,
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
        net = _Network(cfg, dist, name, index, len(groups), group, insts, specs, scales, precision, progress, validate)
        results.append(net.run(resume, entry.get("budget"), lambda b, e=entry: record_budget(e, b)))
    return results


def _read_budgets(out: Path) -> dict:
    """The step budgets that ``train.minutes`` fixed, per network name, from an existing run.json."""
    p = out / "run.json"
    if not p.is_file():
        return {}
    try:
        info = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    return {n["name"]: n["budget"] for n in info.get("networks", []) if "budget" in n}


class _Network:
    """One network's training: model, optimizer, data, the step function, validation, checkpoints."""

    def __init__(self, cfg: TrainRunConfig, dist: Dist, name: str, index: int, count: int, obj_ids: list[int],
                 instances, specs, scales, precision: str, progress: Progress | None, validate: Validate | None):
        self.cfg, self.dist, self.name, self.index, self.count = cfg, dist, name, index, count
        self.obj_ids, self.specs, self.scales = obj_ids, specs, scales
        self.precision, self.progress, self.validate = precision, progress, validate
        self.method = cfg.train.method
        out = Path(cfg.out)
        self.ckpt_file, self.metrics_file = checkpoint_path(out, name), metrics_path(out, name)
        torch.manual_seed(cfg.train.seed)
        self.model = build_model(cfg.model, self.method, len(obj_ids), [scales[o] for o in obj_ids])
        self.model = self.model.to(dist.device).to(memory_format=torch.channels_last)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.train.lr, amsgrad=cfg.train.amsgrad)
        self.ds = CropDataset(instances, obj_ids, specs, self.method, cfg.data, cfg.crop, cfg.augment, cfg.train.seed)
        self.table = SymmetryTable.build([specs[o] for o in obj_ids], cfg.train.continuous_samples).to(dist.device)
        self.coord_heads = ["seg", "star", "dash"] if self.method == "csl" else ["seg", "xyz"]
        self.last_val: dict | None = None
        self.t_start, self.elapsed_before = time.perf_counter(), 0.0

    # -- pieces ------------------------------------------------------------------------------

    def _open_cache(self) -> None:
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

    def _step(self, net: torch.nn.Module, model: CslNet, opt, batch: dict, step: int, pre: int, total: int) -> dict:
        """One optimizer update; returns the detached losses."""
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

    def _measure_speed(self) -> tuple[float, float]:
        """Seconds per step of phase 1 and of phase 2, timed on a thrown-away copy of the network
        that trains on the run's first batches (loading included)."""
        model = copy.deepcopy(self.model)
        opt = torch.optim.Adam(model.parameters(), lr=self.cfg.train.lr, amsgrad=self.cfg.train.amsgrad)
        model.train()
        seconds = []
        for pre in (SPEED_STEPS, 0):  # phase 1 (every step before pre), then phase 2
            loader = make_loader(self.ds, self.cfg.data, self.cfg.train.batch_size, 0, SPEED_STEPS, self.dist.rank,
                                 self.dist.world)
            t0 = time.perf_counter()
            for k, batch in enumerate(loader):
                if k == SPEED_WARMUP:
                    t0 = time.perf_counter()
                self._step(model, model, opt, batch, 0, pre, SPEED_STEPS)
            seconds.append((time.perf_counter() - t0) / (SPEED_STEPS - SPEED_WARMUP))
        return seconds[0], seconds[1]

    def _run_validation(self, step: int) -> None:
        if self.validate is None or not self.dist.main:
            return
        elapsed = time.perf_counter() - self.t_start
        t0 = time.perf_counter()
        self.model.eval()
        try:
            with torch.no_grad():
                res = self.validate(self.name, self.model, self.obj_ids, step)
        finally:
            self.model.train()
        res["seconds"] = round(time.perf_counter() - t0, 2)
        res["elapsed_s"] = round(elapsed + self.elapsed_before, 1)  # training wall time so far (resumed runs: summed)
        self.last_val = res
        self._append_metrics({"step": step, "val": res})

    def _append_metrics(self, line: dict) -> None:
        self.metrics_file.parent.mkdir(parents=True, exist_ok=True)
        with open(self.metrics_file, "a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")

    def _budget(self, t_start: float) -> dict:
        """Fix the step count of ``train.minutes`` from the measured speed (see the module docstring)."""
        t = self.cfg.train
        s1, s2 = self._measure_speed()
        f1 = t.pretrain / (t.pretrain + t.finetune)
        # A validation's time without the one-off cutting of the validation crops (step 0 did that).
        val_s = self.last_val["seconds"] - self.last_val.get("setup_seconds", 0.0) if self.last_val else 0.0
        every = self.cfg.val.every if self.validate is not None else 0
        per_step = f1 * s1 + (1 - f1) * s2 + (val_s / every if every else 0.0)
        left = t.minutes * 60.0 / self.count - (time.perf_counter() - t_start) - val_s
        total = max(1, int(left / per_step))
        if self.dist.world > 1:  # every rank takes rank 0's count
            n = torch.tensor([total], dtype=torch.long, device=self.dist.device)
            torch.distributed.broadcast(n, 0)
            total = int(n.item())
        return {"minutes": round(t.minutes / self.count, 4), "steps": total, "pretrain_steps": int(round(total * f1)),
                "seconds_per_step": [round(s1, 5), round(s2, 5)], "validation_seconds": val_s}

    # -- the loop ----------------------------------------------------------------------------

    def run(self, resume: bool, budget: dict | None, record_budget: Callable[[dict], None]) -> TrainedNetwork:
        cfg, dist, model, opt = self.cfg, self.dist, self.model, self.opt
        step = 0
        if resume and self.ckpt_file.is_file():
            ckpt = read_checkpoint(self.ckpt_file, map_location=dist.device)
            if not ckpt["optimizer"] and not ckpt["finished"]:
                raise ConfigError("this checkpoint has no optimizer state (a shipped network); it cannot be resumed",
                                  path=self.ckpt_file)
            model.load_state_dict(ckpt["model"])
            if ckpt["optimizer"]:
                opt.load_state_dict(ckpt["optimizer"])
            step = int(ckpt["step"])
            _set_rng_state(ckpt["rng"])
            vals = [r["val"] for r in read_metrics(self.metrics_file) if "val" in r and r["step"] <= step] \
                if self.metrics_file.is_file() else []
            self.last_val = vals[-1] if vals else None
            if ckpt.get("finished"):
                return TrainedNetwork(self.name, self.obj_ids, model, step, int(ckpt["total_steps"]), True,
                                      self.last_val)
        if dist.main:
            _truncate_metrics(self.metrics_file, step)
        if dist.world > 1:
            torch.distributed.barrier()
        self._open_cache()
        t_start = self.t_start = time.perf_counter()
        self.elapsed_before = self.last_val["elapsed_s"] if self.last_val and "elapsed_s" in self.last_val else 0.0
        if step == 0:
            self._run_validation(0)
            if dist.world > 1:
                torch.distributed.barrier()
        if cfg.train.minutes > 0:
            if budget is None:
                budget = self._budget(t_start)
                record_budget(budget)
            pre, total = budget["pretrain_steps"], budget["steps"]
            per_epoch = len(self.ds) / (cfg.train.batch_size * dist.world)
        else:
            pre, total, per_epoch = phase_steps(cfg, len(self.ds), dist.world)
        if step >= total:
            return TrainedNetwork(self.name, self.obj_ids, model, step, total, True, self.last_val)

        def wrap(phase: int) -> torch.nn.Module:
            """DDP around the model; phase 1 skips the uncertainty heads, so DDP must look for unused
            parameters then (and only then: the search costs a graph traversal per step)."""
            if dist.world == 1:
                return model
            return torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
                find_unused_parameters=phase == 1)

        net_phase = 1 if step < pre else 2
        net = wrap(net_phase)
        n_params = count_parameters(model)
        last_plot = [time.monotonic()]
        title = f"{self.name} ({self.method})"

        def checkpoint(at: int) -> None:
            if dist.world > 1:  # BatchNorm statistics: every rank takes rank 0's (DDP does so before each forward)
                for buf in model.buffers():
                    torch.distributed.broadcast(buf, 0)
            if dist.main:
                if at >= total or time.monotonic() - last_plot[0] > CURVES_EVERY_S:
                    plot_training(self.metrics_file, self.metrics_file.parent / "curves.png", title)
                    last_plot[0] = time.monotonic()
                save_checkpoint(self.ckpt_file, {
                    "schema": "cslpose.checkpoint/1", "name": self.name, "step": at, "total_steps": total,
                    "pretrain_steps": pre, "finished": at >= total, "method": self.method, "obj_ids": self.obj_ids,
                    "symmetries": {str(o): spec_to_dict(self.specs[o]) for o in self.obj_ids},
                    "coord_scale_mm": [float(self.scales[o]) for o in self.obj_ids], "config": to_dict(cfg),
                    "model": model.state_dict(), "optimizer": opt.state_dict(), "rng": _rng_state(),
                    "world_size": dist.world, "parameters": n_params, "torch_version": str(torch.__version__)})
            if dist.world > 1:
                torch.distributed.barrier()

        loader = make_loader(self.ds, cfg.data, cfg.train.batch_size, step, total, dist.rank, dist.world)
        model.train()
        acc: dict[str, float] = {}
        acc_n, wait_s, busy_s, ips = 0, 0.0, 0.0, 0.0
        t_last = time.perf_counter()
        it = iter(loader)
        while step < total:
            t0 = time.perf_counter()
            batch = next(it)
            t1 = time.perf_counter()
            phase = 1 if step < pre else 2
            if phase != net_phase:
                net, net_phase = wrap(phase), phase
            losses = self._step(net, model, opt, batch, step, pre, total)
            lr = lr_at(cfg, step, total)
            step += 1
            t2 = time.perf_counter()
            wait_s += t1 - t0
            busy_s += t2 - t0
            dt = t2 - t_last
            t_last = t2
            n_img = cfg.train.batch_size * dist.world
            ips = n_img / dt if ips == 0 else 0.9 * ips + 0.1 * n_img / dt
            for k, v in losses.items():
                if k != "loss":
                    acc[k] = acc.get(k, 0.0) + float(v)
            acc["loss"] = acc.get("loss", 0.0) + float(losses["loss"].detach())
            acc_n += 1
            if step % cfg.train.log_every == 0 or step == total:
                means = {k: v / acc_n for k, v in acc.items()}
                if dist.world > 1:
                    keys = sorted(means)
                    vec = torch.tensor([means[k] for k in keys], dtype=torch.float64, device=dist.device)
                    torch.distributed.all_reduce(vec)
                    means = dict(zip(keys, (vec / dist.world).tolist()))
                if dist.main:
                    self._append_metrics({
                        "step": step, "epoch": round(step / per_epoch, 4), "phase": phase,
                        **{k: round(v, 6) for k, v in sorted(means.items())}, "lr": lr, "images_per_s": round(ips, 2),
                        "loader_frac": round(wait_s / max(busy_s, 1e-9), 4), "world_size": dist.world})
                acc, acc_n, wait_s, busy_s = {}, 0, 0.0, 0.0
            if cfg.val.every > 0 and (step % cfg.val.every == 0 or step == total):
                self._run_validation(step)
                if dist.world > 1:
                    torch.distributed.barrier()
                t_last = time.perf_counter()
            if step % cfg.train.checkpoint_every == 0 or step == total:
                checkpoint(step)
            if dist.main and self.progress is not None:
                self.progress({"network": self.name, "index": self.index, "count": self.count, "step": step,
                               "total": total, "phase": phase, "loss": float(losses["loss"].detach()),
                               "images_per_s": ips, "val": self.last_val})
        return TrainedNetwork(self.name, self.obj_ids, model, step, total, step >= total, self.last_val)


def saved_config(run_dir: str | Path) -> TrainRunConfig:
    """The resolved config a run saved (``RUN/config.yaml``)."""
    p = Path(run_dir) / "config.yaml"
    return train_config_from_dict(load_yaml(p), path=str(p))
