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
"""

from __future__ import annotations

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
from .curves import plot_training
from .data import CropDataset, coord_scales, index_instances, make_loader, object_symmetries
from .losses import SymmetryTable, compute_losses
from .model import CslNet, build_model, count_parameters
from .run import (checkpoint_path, metrics_path, network_name, read_checkpoint, save_checkpoint, spec_to_dict,
                  write_run_info)

#: Keys that may differ between a run's saved config and the config it is resumed with.
RESUMABLE_CHANGES = {"data.workers", "data.prefetch", "train.device", "train.threads", "train.log_every",
                     "train.checkpoint_every", "train.finetune"}

Progress = Callable[[dict], None]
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
    """The learning rate of the update that follows ``step`` updates (0-based) of ``total``. The
    schedule is a pure function of the step, so a resumed run needs no scheduler state."""
    t = cfg.train
    if t.lr_schedule == "constant" or total <= 1:
        return t.lr
    return t.lr_final + 0.5 * (t.lr - t.lr_final) * (1.0 + math.cos(math.pi * step / (total - 1)))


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
    """Keep the metrics lines up to ``step`` (a resumed run rewrites what came after its checkpoint)."""
    if not path.is_file():
        return
    keep = []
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


class StopTraining(Exception):
    """Raised by a progress callback to stop after the current step (tests use it to simulate a kill)."""


def train(cfg: TrainRunConfig, *, resume: bool = False, progress: Progress | None = None) -> list[TrainedNetwork]:
    """Train every network of the config; returns them. Writes the run folder ``cfg.out`` (rank 0).

    resume: continue the checkpoints in ``cfg.out`` (the config must match the saved one except
    for RESUMABLE_CHANGES); without it, an existing run there is an error.
    progress: called on rank 0 after every step with {"network", "index", "count", "step", "total",
    "phase", "loss", "images_per_s"}.
    """
    dist = setup_distributed(cfg.train.device)
    try:
        return _train_all(cfg, dist, resume, progress)
    finally:
        if dist.created_group:
            torch.distributed.destroy_process_group()


def _train_all(cfg: TrainRunConfig, dist: Dist, resume: bool, progress: Progress | None) -> list[TrainedNetwork]:
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    elif dist.world > 1 and dist.device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // dist.world))
    if cfg.train.deterministic:
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False

    out = Path(cfg.out)
    method = cfg.train.method
    instances = index_instances(cfg.data, method)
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
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        if not saved_cfg.is_file():
            save_config(cfg, saved_cfg)
        write_run_info(out, {
            "method": method, "share_objects": cfg.train.share_objects, "input_size": cfg.crop.input_size,
            "output_size": cfg.crop.input_size // 2,
            "networks": [{"name": n, "objects": g, "symmetries": {str(o): spec_to_dict(specs[o]) for o in g},
                          "coord_scale_mm": [scales[o] for o in g]} for n, g in zip(names, groups)]})
    if dist.world > 1:
        torch.distributed.barrier()

    results = []
    for index, (name, group) in enumerate(zip(names, groups)):
        insts = [i for i in instances if i.obj_id in set(group)]
        results.append(_train_network(cfg, dist, name, index, len(groups), group, insts, specs, scales, resume,
                                      progress))
    return results


def _train_network(cfg: TrainRunConfig, dist: Dist, name: str, index: int, count: int, obj_ids: list[int], instances,
                   specs, scales, resume: bool, progress: Progress | None) -> TrainedNetwork:
    out = Path(cfg.out)
    method = cfg.train.method
    ckpt_file, metrics_file = checkpoint_path(out, name), metrics_path(out, name)
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg.model, method, len(obj_ids), [scales[o] for o in obj_ids]).to(dist.device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, amsgrad=cfg.train.amsgrad)
    ds = CropDataset(instances, obj_ids, specs, method, cfg.data, cfg.crop, cfg.augment, cfg.train.seed)
    pre, total, per_epoch = phase_steps(cfg, len(ds), dist.world)

    step = 0
    if resume and ckpt_file.is_file():
        ckpt = read_checkpoint(ckpt_file, map_location=dist.device)
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        _set_rng_state(ckpt["rng"])
        if step >= total:
            return TrainedNetwork(name, obj_ids, model, step, total, True)
    if dist.main:
        _truncate_metrics(metrics_file, step)
    if dist.world > 1:
        torch.distributed.barrier()

    table = SymmetryTable.build([specs[o] for o in obj_ids], cfg.train.continuous_samples).to(dist.device)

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
    coord_heads = ["seg", "star", "dash"] if method == "csl" else ["seg", "xyz"]
    n_params = count_parameters(model)

    last_plot = [time.monotonic()]

    def checkpoint(at: int) -> None:
        if dist.main:
            if at >= total or time.monotonic() - last_plot[0] > CURVES_EVERY_S:
                plot_training(metrics_file, metrics_file.parent / "curves.png", f"{name} ({method})")
                last_plot[0] = time.monotonic()
            save_checkpoint(ckpt_file, {
                "schema": "cslpose.checkpoint/1", "name": name, "step": at, "total_steps": total,
                "pretrain_steps": pre, "finished": at >= total, "method": method, "obj_ids": obj_ids,
                "symmetries": {str(o): spec_to_dict(specs[o]) for o in obj_ids},
                "coord_scale_mm": [float(scales[o]) for o in obj_ids], "config": to_dict(cfg),
                "model": model.state_dict(), "optimizer": opt.state_dict(), "rng": _rng_state(),
                "world_size": dist.world, "parameters": n_params, "torch_version": str(torch.__version__)})
        if dist.world > 1:
            torch.distributed.barrier()

    loader = make_loader(ds, cfg.data, cfg.train.batch_size, step, total, dist.rank, dist.world)
    model.train()
    acc: dict[str, float] = {}
    acc_n, wait_s, busy_s, ips = 0, 0.0, 0.0, 0.0
    t_last = time.perf_counter()
    it = iter(loader)
    while step < total:
        t0 = time.perf_counter()
        batch = next(it)
        t1 = time.perf_counter()
        batch = {k: v.to(dist.device, non_blocking=True) for k, v in batch.items()}
        phase = 1 if step < pre else 2
        if phase != net_phase:
            net, net_phase = wrap(phase), phase
        outputs = net(batch["image"], batch["obj_index"], None if phase >= 2 else coord_heads)
        scale = model.coord_scale_mm[batch["obj_index"]]
        losses = compute_losses(outputs, batch, method, phase, table, cfg.loss, scale)
        lr = lr_at(cfg, step, total)
        for group in opt.param_groups:
            group["lr"] = lr
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        step += 1
        t2 = time.perf_counter()
        wait_s += t1 - t0
        busy_s += t2 - t0
        dt = t2 - t_last
        t_last = t2
        n_img = cfg.train.batch_size * dist.world
        ips = n_img / dt if ips == 0 else 0.9 * ips + 0.1 * n_img / dt
        for k, v in losses.items():
            acc[k] = acc.get(k, 0.0) + float(v.detach())
        acc_n += 1
        if step % cfg.train.log_every == 0 or step == total:
            means = {k: v / acc_n for k, v in acc.items()}
            if dist.world > 1:
                keys = sorted(means)
                vec = torch.tensor([means[k] for k in keys], dtype=torch.float64, device=dist.device)
                torch.distributed.all_reduce(vec)
                means = dict(zip(keys, (vec / dist.world).tolist()))
            if dist.main:
                line = {"step": step, "epoch": round(step / per_epoch, 4), "phase": phase,
                        **{k: round(v, 6) for k, v in sorted(means.items())}, "lr": lr,
                        "images_per_s": round(ips, 2), "loader_frac": round(wait_s / max(busy_s, 1e-9), 4),
                        "world_size": dist.world}
                metrics_file.parent.mkdir(parents=True, exist_ok=True)
                with open(metrics_file, "a", encoding="utf-8") as f:
                    f.write(json.dumps(line) + "\n")
            acc, acc_n, wait_s, busy_s = {}, 0, 0.0, 0.0
        if step % cfg.train.checkpoint_every == 0 or step == total:
            checkpoint(step)
        if dist.main and progress is not None:
            progress({"network": name, "index": index, "count": count, "step": step, "total": total,
                      "phase": phase, "loss": float(losses["loss"].detach()), "images_per_s": ips})
    return TrainedNetwork(name, obj_ids, model, step, total, step >= total)


def saved_config(run_dir: str | Path) -> TrainRunConfig:
    """The resolved config a run saved (``RUN/config.yaml``)."""
    p = Path(run_dir) / "config.yaml"
    return train_config_from_dict(load_yaml(p), path=str(p))
