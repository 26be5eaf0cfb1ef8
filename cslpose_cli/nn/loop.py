"""The training mechanism that every network of the suite shares (floor 3).

One place for what a training run does around its network, so the pose networks
(:mod:`.train`) and the detector (:mod:`cslpose_cli.detect.train`) behave alike: the process group
(torchrun / DistributedDataParallel), the learning-rate schedule, exact resume (model, optimizer,
step, RNG states, metrics cut back to the checkpoint), training by time (``train.minutes``: a
thrown-away copy measures the speed, the step count is fixed and kept on resume), validation at
step 0 / every ``val.every`` / the end, metrics.jsonl lines, atomic checkpoints and the curves
picture.

A network's training is a :class:`Job` subclass that supplies the model, optimizer, data and the
pieces that differ (the step, the checkpoint's own keys, the curves). The config it gets needs
``out``, a ``train`` section with ``batch_size, log_every, checkpoint_every, minutes, lr,
lr_final, lr_schedule, warmup_steps, decay_start`` and a ``val`` section with ``every``.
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

from ..config import to_dict
from ..errors import ConfigError
from ..fileio import append_record, write_text_atomic
from .curves import read_metrics
from .run import save_checkpoint

Progress = Callable[[dict], None]
#: NAME/curves.png is redrawn at a checkpoint when it is older than this (and always at the end).
CURVES_EVERY_S = 60.0
#: Steps of the thrown-away copy that measures the speed for ``train.minutes`` (the first are not timed).
SPEED_STEPS, SPEED_WARMUP = 25, 5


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


def check_run_folder(out: Path, cfg, resume: bool, resumable: set[str]) -> None:
    """A run folder that already holds a run (OUT/config.yaml) needs ``resume`` and a config equal to
    its saved one outside the ``resumable`` keys; ConfigError otherwise."""
    from ..config import load_yaml

    saved = Path(out) / "config.yaml"
    if not saved.is_file():
        return
    if not resume:
        raise ConfigError("this folder already holds a run; pass --resume to continue it, or choose another "
                          "out folder", path=out)
    check_resume_config(load_yaml(saved), cfg, saved, resumable)


def check_resume_config(saved: dict, cfg, path: Path, resumable: set[str]) -> None:
    """ConfigError unless the config ``cfg`` equals the run's ``saved`` one outside ``resumable`` keys.
    A key the saved config lacks (added by a later cslpose) counts with its default value, the
    behaviour the run was trained with."""
    a, b = _flat(saved), _flat(to_dict(cfg))
    a = {**{k: v for k, v in _flat(to_dict(type(cfg)())).items() if k not in a}, **a}
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in resumable)
    if diff:
        raise ConfigError(f"the config differs from the run's saved config in {', '.join(diff)}; resume with "
                          f"the saved one ({path}) or start a new run folder", path=path)


def lr_at(cfg, step: int, total: int) -> float:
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


def rng_state() -> dict:
    np_state = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": list(random.getstate()[1]),
             "python_version": random.getstate()[0], "python_gauss": random.getstate()[2],
             "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])]}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate((state["python_version"], tuple(state["python"]), state["python_gauss"]))
    n = state["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def truncate_metrics(path: Path, step: int) -> None:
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


class StopTraining(Exception):
    """Raised by a progress callback to stop after the current step (tests use it to simulate a kill)."""


def read_budgets(out: Path) -> dict:
    """The step budgets that ``train.minutes`` fixed, per network name, from an existing run.json."""
    p = out / "run.json"
    if not p.is_file():
        return {}
    try:
        info = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    return {n["name"]: n["budget"] for n in info.get("networks", []) if "budget" in n}


@dataclass
class Outcome:
    """Where a job's training got: the last step, the step count, finished, the last validation."""

    step: int
    total_steps: int
    finished: bool
    val: dict | None = None


class Job:
    """One network's training. Subclasses set the attributes below in ``__init__`` and override
    the hooks; :meth:`run` is the loop.

    cfg, dist, name, index (of count networks in the run), model, opt, ckpt_file, metrics_file,
    progress (callback or None), precision ("fp32" | "bf16"), has_validation.
    """

    name: str
    index: int = 0
    count: int = 1
    progress: Progress | None = None
    precision: str = "fp32"
    has_validation: bool = False

    # -- hooks -------------------------------------------------------------------------------

    def new_optimizer(self, params) -> torch.optim.Optimizer:
        """The job's optimizer over ``params`` (also for the speed measurement's copy)."""
        raise NotImplementedError

    def epoch_len(self) -> int:
        """Samples per epoch (for the epoch column of the metrics)."""
        raise NotImplementedError

    def plan(self) -> tuple[int, int]:
        """(steps of phase 1, total steps) of a run by steps (phase 2 = the steps after phase 1)."""
        raise NotImplementedError

    def phase1_fraction(self) -> float:
        """The share of phase 1 in a run by minutes."""
        return 1.0

    def prepare(self) -> None:
        """Called once before the first step (e.g. to open a crop cache)."""

    def loader(self, start: int, total: int):
        """The batches of steps ``start .. total - 1``, in a deterministic order."""
        raise NotImplementedError

    def step(self, net: torch.nn.Module, model: torch.nn.Module, opt, batch, step: int, pre: int,
             total: int) -> dict:
        """One update (forward, losses, ``lr_at``, backward, optimizer step); returns the losses,
        ``"loss"`` being the total as a tensor."""
        raise NotImplementedError

    def find_unused(self, phase: int) -> bool:
        """Whether DDP must look for parameters without a gradient in this phase."""
        return False

    def validate(self, step: int) -> dict:
        """The held-out figures at ``step`` (model in eval mode, under no_grad); only with has_validation."""
        raise NotImplementedError

    def read_checkpoint(self, path: Path) -> dict:
        raise NotImplementedError

    def checkpoint_keys(self) -> dict:
        """The job's own checkpoint keys (schema, what the network serves); the loop adds step,
        total_steps, pretrain_steps, finished, config, model, optimizer, rng, world_size, torch_version."""
        raise NotImplementedError

    def plot(self) -> None:
        """Redraw NAME/curves.png from the metrics."""

    # -- the mechanism -----------------------------------------------------------------------

    def _append_metrics(self, line: dict) -> None:
        self.metrics_file.parent.mkdir(parents=True, exist_ok=True)
        append_record(self.metrics_file, (json.dumps(line) + "\n").encode("utf-8"))

    def _run_validation(self, step: int) -> None:
        if not self.has_validation or not self.dist.main:
            return
        elapsed = time.perf_counter() - self.t_start
        t0 = time.perf_counter()
        self.model.eval()
        try:
            with torch.no_grad():
                res = self.validate(step)
        finally:
            self.model.train()
        res["seconds"] = round(time.perf_counter() - t0, 2)
        res["elapsed_s"] = round(elapsed + self.elapsed_before, 1)  # training wall time so far (resumed runs: summed)
        self.last_val = res
        self._append_metrics({"step": step, "val": res})

    def _extends(self, ckpt: dict) -> bool:
        """Whether resuming the finished checkpoint ``ckpt`` trains more: a run by steps whose
        schedule grew (e.g. ``--set train.finetune=15`` after 10) goes on from its last step on the
        new schedule. A changed schedule that cannot add steps is a ConfigError saying why."""
        t, saved = self.cfg.train, ckpt.get("config", {}).get("train", {})
        changed = [k for k in ("pretrain", "finetune", "minutes") if k in saved and saved[k] != getattr(t, k)]
        if t.minutes > 0:
            if changed:
                raise ConfigError(f"this run is by minutes (train.minutes {t.minutes:g}) and finished: its step count "
                                  f"was fixed when it started, so changing {', '.join('train.' + k for k in changed)} "
                                  "adds nothing; start a new run folder to train longer", path=self.ckpt_file)
            return False
        total = self.plan()[1]
        if total <= int(ckpt["total_steps"]):
            return False
        if not ckpt["optimizer"]:
            raise ConfigError("this checkpoint has no optimizer state (a shipped network); it cannot be extended",
                              path=self.ckpt_file)
        return True

    def _measure_speed(self) -> tuple[float, float]:
        """Seconds per step of phase 1 and of phase 2, timed on a thrown-away copy of the network
        and optimizer that trains on the run's first batches (loading included)."""
        model = copy.deepcopy(self.model)
        opt = self.new_optimizer(model.parameters())
        model.train()
        seconds = []
        phases = (SPEED_STEPS, 0) if self.phase1_fraction() < 1.0 else (SPEED_STEPS,)
        for pre in phases:  # phase 1 (every step before pre), then phase 2
            t0 = time.perf_counter()
            for k, batch in enumerate(self.loader(0, SPEED_STEPS)):
                if k == SPEED_WARMUP:
                    t0 = time.perf_counter()
                self.step(model, model, opt, batch, 0, pre, SPEED_STEPS)
            seconds.append((time.perf_counter() - t0) / (SPEED_STEPS - SPEED_WARMUP))
        return seconds[0], seconds[-1]

    def _budget(self, t_start: float) -> dict:
        """Fix the step count of ``train.minutes`` from the measured speed (see the module docstring)."""
        t = self.cfg.train
        s1, s2 = self._measure_speed()
        f1 = self.phase1_fraction()
        # A validation's time without the one-off setup (e.g. cutting the validation crops; step 0 did that).
        val_s = self.last_val["seconds"] - self.last_val.get("setup_seconds", 0.0) if self.last_val else 0.0
        every = self.cfg.val.every if self.has_validation else 0
        per_step = f1 * s1 + (1 - f1) * s2 + (val_s / every if every else 0.0)
        left = t.minutes * 60.0 / self.count - (time.perf_counter() - t_start) - val_s
        total = max(1, int(left / per_step))
        if self.dist.world > 1:  # every rank takes rank 0's count
            n = torch.tensor([total], dtype=torch.long, device=self.dist.device)
            torch.distributed.broadcast(n, 0)
            total = int(n.item())
        return {"minutes": round(t.minutes / self.count, 4), "steps": total, "pretrain_steps": int(round(total * f1)),
                "seconds_per_step": [round(s1, 5), round(s2, 5)], "validation_seconds": val_s}

    def run(self, resume: bool, budget: dict | None, record_budget: Callable[[dict], None]) -> Outcome:
        """Train from step 0, or from the checkpoint with ``resume``; ``budget``: the step budget a
        previous start of a run by minutes fixed (None: measure it, then ``record_budget(budget)``)."""
        cfg, dist, model, opt = self.cfg, self.dist, self.model, self.opt
        self.last_val = None
        step = 0
        if resume and self.ckpt_file.is_file():
            ckpt = self.read_checkpoint(self.ckpt_file)
            if not ckpt["optimizer"] and not ckpt["finished"]:
                raise ConfigError("this checkpoint has no optimizer state (a shipped network); it cannot be resumed",
                                  path=self.ckpt_file)
            model.load_state_dict(ckpt["model"])
            if ckpt["optimizer"]:
                opt.load_state_dict(ckpt["optimizer"])
            step = int(ckpt["step"])
            set_rng_state(ckpt["rng"])
            vals = [r["val"] for r in read_metrics(self.metrics_file) if "val" in r and r["step"] <= step] \
                if self.metrics_file.is_file() else []
            self.last_val = vals[-1] if vals else None
            if ckpt.get("finished") and not self._extends(ckpt):
                return Outcome(step, int(ckpt["total_steps"]), True, self.last_val)
        if dist.main:
            truncate_metrics(self.metrics_file, step)
        if dist.world > 1:
            torch.distributed.barrier()
        self.prepare()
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
        else:
            pre, total = self.plan()
        per_epoch = self.epoch_len() / (cfg.train.batch_size * dist.world)
        if step >= total:
            return Outcome(step, total, True, self.last_val)

        def wrap(phase: int) -> torch.nn.Module:
            """DDP around the model (``find_unused`` only where needed: the search costs a graph
            traversal per step)."""
            if dist.world == 1:
                return model
            return torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
                find_unused_parameters=self.find_unused(phase))

        net_phase = 1 if step < pre else 2
        net = wrap(net_phase)
        n_params = sum(p.numel() for p in model.parameters())
        last_plot = [time.monotonic()]

        def checkpoint(at: int) -> None:
            if dist.world > 1:  # BatchNorm statistics: every rank takes rank 0's (DDP does so before each forward)
                for buf in model.buffers():
                    torch.distributed.broadcast(buf, 0)
            if dist.main:
                if at >= total or time.monotonic() - last_plot[0] > CURVES_EVERY_S:
                    self.plot()
                    last_plot[0] = time.monotonic()
                save_checkpoint(self.ckpt_file, {
                    **self.checkpoint_keys(), "name": self.name, "step": at, "total_steps": total,
                    "pretrain_steps": pre, "finished": at >= total, "config": to_dict(cfg),
                    "model": model.state_dict(), "optimizer": opt.state_dict(), "rng": rng_state(),
                    "world_size": dist.world, "parameters": n_params, "torch_version": str(torch.__version__)})
            if dist.world > 1:
                torch.distributed.barrier()

        model.train()
        acc: dict[str, float] = {}
        acc_n, wait_s, busy_s, ips = 0, 0.0, 0.0, 0.0
        t_last = time.perf_counter()
        it = iter(self.loader(step, total))
        while step < total:
            t0 = time.perf_counter()
            batch = next(it)
            t1 = time.perf_counter()
            phase = 1 if step < pre else 2
            if phase != net_phase:
                net, net_phase = wrap(phase), phase
            losses = self.step(net, model, opt, batch, step, pre, total)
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
        return Outcome(step, total, step >= total, self.last_val)
