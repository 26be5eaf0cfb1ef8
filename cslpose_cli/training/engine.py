"""The training loop every network runs through: a :class:`Task` says what to learn, the
:class:`Engine` does the rest.

A task gives its model, optimizer, data (a deterministic loader per step range), forward and
losses, and optionally a validation, its checkpoint keys and its curves (:class:`Task`'s hooks).
The engine owns everything around them, identically for every task:

- the update: batch to the device, the forward under bf16 autocast when the precision says so,
  the learning rate of the step (:func:`lr_at`), backward, optimizer step; forward and losses
  compiled with ``torch.compile`` where ``train.compile`` says so (:func:`~.dist.resolve_compile`),
  falling back to eager with a warning where compiling fails;
- DistributedDataParallel under torchrun (``find_unused`` where a phase leaves parameters out);
- logging: a metrics.jsonl line every ``train.log_every`` steps (mean losses over the ranks, lr,
  images per second, the loader's share of the time);
- validation at step 0, every ``val.every`` steps and at the end (rank 0, eval mode, no_grad);
- atomic checkpoints every ``train.checkpoint_every`` steps and at the end, with the curves
  picture redrawn at most once a minute;
- exact resume (model, optimizer, step, RNG states, metrics cut back to the checkpoint), and
  extending a finished run by steps whose schedule grew;
- training by minutes (``train.minutes``): a thrown-away copy of the network and optimizer trains
  a few steps on the run's first batches; the step count that fills the budget (with the
  validations it implies) follows from their speed, split into the phases by
  ``Task.phase1_fraction``, and is kept in run.json (:class:`~.run_folder.RunFolder`), so a
  resumed run keeps it. The budget is shared equally by the ``count`` networks of a run (or each
  network gets ``minutes_share`` of it: networks trained side by side each get a larger share).
  The first steps' speed can be far from the run's (a neighbour starts or ends, a cache is cut
  beside it), so the count is planned again every ``replan_every`` steps (about a minute, at most
  a twentieth of the budget) from the speed since the last plan (:func:`steps_filling`); where
  the learning rate has begun to decay, the decay's start moves so that the rate goes on from
  where it is (:func:`decay_keeping_lr`). run.json keeps the new count (and ``decay_from``), and a
  checkpoint is written on it.

Frames of reference do not apply here; times are seconds, the budget's minutes are minutes.
"""

from __future__ import annotations

import abc
import copy
import itertools
import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from torch.profiler import record_function

from ..config import to_dict
from ..errors import ConfigError
from ..fileio import append_record
from .checkpoint import read_checkpoint, rng_state, save_checkpoint, set_rng_state
from .dist import Dist, resolve_compile
from .metrics import read_metrics, truncate_metrics

Progress = Callable[[dict], None]
#: NAME/curves.png is redrawn at a checkpoint when it is older than this (and always at the end).
CURVES_EVERY_S = 60.0
#: Steps of the thrown-away copy that measures the speed for ``train.minutes`` (the first are not timed).
SPEED_STEPS, SPEED_WARMUP = 25, 5
#: A run by minutes plans its step count again after about this many seconds of training (at most a
#: twentieth of its budget apart).
REPLAN_S = 60.0


def lr_at(cfg, step: int, total: int, decay_from: float | None = None) -> float:
    """The learning rate of the update that follows ``step`` updates (0-based) of ``total``, from the
    config's ``train`` section: a linear warm-up over ``warmup_steps``, then ``lr``; with the cosine
    schedule it decays from ``lr`` to ``lr_final`` between ``decay_from`` (by default
    :func:`decay_begins`: ``decay_start x total`` or the end of the warm-up) and the last step. A
    pure function of the step: a resumed run needs no scheduler state."""
    t = cfg.train
    if step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    start = decay_begins(cfg, total) if decay_from is None else decay_from
    if t.lr_schedule == "constant" or total - 1 <= start:
        return t.lr
    frac = min(1.0, max(0.0, (step - start) / (total - 1 - start)))
    return t.lr_final + 0.5 * (t.lr - t.lr_final) * (1.0 + math.cos(math.pi * frac))


def decay_begins(cfg, total: int) -> int:
    """The step after which the cosine schedule of a run of ``total`` steps decays (see :func:`lr_at`)."""
    t = cfg.train
    return max(t.warmup_steps, int(t.decay_start * total))


def decay_keeping_lr(cfg, step: int, total: int, decay_from: float | None, new_total: int) -> float | None:
    """The ``decay_from`` (see :func:`lr_at`) of a run of ``total`` steps whose count becomes
    ``new_total`` at ``step`` (both > ``step`` + 1), such that its learning rate at ``step`` is that
    of the old count: None where the old schedule has not begun to decay at ``step`` and the new
    one's own start is not before ``step`` (the run is then one of ``new_total`` steps from the
    start); else the start that keeps the cosine's progress at ``step`` (``step`` itself where the
    decay had not begun). ``decay_from``: the old count's, None for its default."""
    start = decay_begins(cfg, total) if decay_from is None else decay_from
    if step <= start:
        return None if decay_begins(cfg, new_total) >= step else float(step)
    frac = (step - start) / (total - 1 - start)  # the cosine's progress at step (< 1: step < total - 1), kept
    return (step - frac * (new_total - 1)) / (1.0 - frac)


def steps_filling(seconds: float, step: int, pre: int | None, f1: float, per_step: tuple[float, float]
                  ) -> tuple[int, int]:
    """(total steps, steps of phase 1) of a run at ``step`` whose further steps fill ``seconds``
    at ``per_step`` = (phase 1, phase 2) seconds a step. Where phase 1 has not ended (``pre``: None,
    not fixed yet, or above ``step``) it keeps the share ``f1`` of the total, ending at ``step`` at
    the earliest; an ended one keeps ``pre``. At least one more step."""
    a1, a2 = per_step
    if pre is None or step < pre:
        total = (seconds + step * a1) / (f1 * a1 + (1 - f1) * a2)  # time(T) = (f1 T - step) a1 + (1 - f1) T a2
        if total * f1 >= step:
            total = max(step + 1, int(total))
            return total, max(step, int(round(total * f1)))
        pre = step  # the time left is too short for phase 1's share: it ends now
    return step + max(1, int(seconds / a2)), pre


class StopTraining(Exception):
    """Raised by a progress callback to stop after the current step (tests use it to simulate a kill)."""


@dataclass
class Outcome:
    """Where a network's training got: the last step, the step count, finished, the last validation."""

    step: int
    total_steps: int
    finished: bool
    val: dict | None = None


class Task(abc.ABC):
    """What one network learns; the :class:`Engine` trains it.

    A task sets ``cfg`` (the run's config: ``out``, ``train`` a ``config.ScheduleConfig``, ``val``
    a ``config.ValSchedule``, ``data`` with ``workers`` / ``prefetch``), ``name`` (its folder in
    the run), ``model`` (on the device) and ``checkpoint_schema`` in ``__init__``.
    """

    cfg: object
    name: str
    model: torch.nn.Module
    checkpoint_schema: str
    #: The task's own keys a checkpoint must hold (beside the engine's).
    checkpoint_required: tuple[str, ...] = ()

    @abc.abstractmethod
    def new_optimizer(self, params) -> torch.optim.Optimizer:
        """The optimizer over ``params`` (also for the speed measurement's copy)."""

    @abc.abstractmethod
    def epoch_len(self) -> int:
        """Samples per epoch (for the epoch column of the metrics)."""

    @abc.abstractmethod
    def plan(self, world: int) -> tuple[int, int]:
        """(steps of phase 1, total steps) of a run by steps on ``world`` ranks (phase 2 = the rest)."""

    def phase1_fraction(self) -> float:
        """The share of phase 1 in a run by minutes."""
        return 1.0

    def prepare(self, dist: Dist, progress: Progress | None) -> None:
        """Called once before the first step (e.g. to open a crop cache); ``progress`` (None on ranks
        other than 0, or without a callback) takes the task's own events, e.g. ``{"cache": (done,
        total)}``, which reach the engine's callback with "network", "index" and "count" added."""

    @abc.abstractmethod
    def loader(self, start: int, total: int, dist: Dist):
        """The batches (dicts of tensors) of steps ``start .. total - 1`` of this rank, deterministic."""

    @abc.abstractmethod
    def forward(self, net: torch.nn.Module, batch: dict, phase: int):
        """The network's outputs for a batch on the device (``net``: the model, or DDP around it)."""

    @abc.abstractmethod
    def losses(self, outputs, batch: dict, phase: int) -> dict:
        """The losses: ``"loss"`` the total (a tensor to minimise), the others floats to log."""

    def find_unused(self, phase: int) -> bool:
        """Whether DDP must look for parameters without a gradient in this phase."""
        return False

    @property
    def has_validation(self) -> bool:
        return False

    def validate(self, step: int) -> dict:
        """The held-out figures at ``step`` (the engine puts the model in eval mode, under no_grad)."""
        raise NotImplementedError

    @abc.abstractmethod
    def checkpoint_keys(self) -> dict:
        """The task's own checkpoint keys (``schema`` and what the network serves)."""

    def plot(self, metrics: Path, out_png: Path) -> None:
        """Draw the curves of ``metrics`` (metrics.jsonl) into ``out_png``."""


class Engine:
    """Trains one :class:`Task` in the run folder ``cfg.out`` (its files under ``OUT/NAME/``).

    dist: the process group; precision "fp32" | "bf16"; index / count: this network's place among
    the run's networks (a budget of minutes is shared by ``count``, or this network gets
    ``minutes_share`` of it); progress: called on rank 0
    after every step with {"network", "index", "count", "step", "total", "phase", "loss",
    "images_per_s", "val"}, with {"warning": one line} (e.g. the step could not be compiled) and
    with the task's own events (:meth:`Task.prepare`).
    """

    def __init__(self, task: Task, dist: Dist, *, precision: str = "fp32", index: int = 0, count: int = 1,
                 progress: Progress | None = None, minutes_share: float | None = None):
        self.task, self.dist, self.precision = task, dist, precision
        self.index, self.count, self.progress = index, count, progress
        self.minutes_share = 1.0 / count if minutes_share is None else minutes_share
        self.cfg = task.cfg
        folder = Path(self.cfg.out) / task.name
        self.ckpt_file, self.metrics_file = folder / "checkpoint.pt", folder / "metrics.jsonl"
        self.opt = task.new_optimizer(task.model.parameters())
        self.last_val: dict | None = None
        self.elapsed_before = 0.0
        self.decay_from: float | None = None  # a run by minutes planned again in its decay: where it begins
        compiled, why_not = resolve_compile(self.cfg.train.compile, dist.device, dist.world)
        if why_not and self.cfg.train.compile is True:
            self._warn(f"train.compile: {why_not}; training eager")
        self._compiled_step = torch.compile(self._forward_losses) if compiled else None

    def _forward_losses(self, net: torch.nn.Module, batch: dict, phase: int) -> dict:
        """The task's forward (under bf16 autocast when the precision says so) and losses."""
        with torch.autocast(self.dist.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            outputs = self.task.forward(net, batch, phase)
        return self.task.losses(outputs, batch, phase)

    # -- one update ------------------------------------------------------------------------

    def update(self, net: torch.nn.Module, opt: torch.optim.Optimizer, batch: dict, step: int, pre: int,
               total: int) -> dict:
        """Forward, losses, the step's lr, backward, optimizer step; returns the losses."""
        dev = self.dist.device
        batch = {k: v.to(dev, non_blocking=True) for k, v in batch.items()}
        phase = 1 if step < pre else 2
        opt.zero_grad(set_to_none=True)
        try:  # a compiled forward compiles at its first call of a phase, its backward at the first backward
            with record_function("cslpose.forward"):
                losses = (self._compiled_step or self._forward_losses)(net, batch, phase)
            with record_function("cslpose.backward"):
                losses["loss"].backward()
        except Exception as err:
            if self._compiled_step is None:
                raise
            self._compiled_step = None  # a machine that cannot compile: say so once, go on eager
            first = (str(err).strip().splitlines() or [""])[0][:160]
            self._warn(f"train.compile: torch.compile failed ({type(err).__name__}: {first}); training eager")
            return self.update(net, opt, batch, step, pre, total)
        lr = lr_at(self.cfg, step, total, self.decay_from)
        for group in opt.param_groups:
            group["lr"] = lr
        with record_function("cslpose.optimizer"):
            opt.step()
        return losses

    # -- around the loop -------------------------------------------------------------------

    def _warn(self, message: str) -> None:
        """A one-line warning of rank 0: a progress event {"warning"} (the CLI prints it), or a
        Python warning without a callback."""
        if not self.dist.main:
            return
        if self.progress is not None:
            self._event({"warning": message})
        else:
            warnings.warn(message, stacklevel=2)

    def _event(self, ev: dict) -> None:
        """Pass ``ev`` to the progress callback with this network's name and place."""
        self.progress({"network": self.task.name, "index": self.index, "count": self.count, **ev})

    def _append_metrics(self, line: dict) -> None:
        self.metrics_file.parent.mkdir(parents=True, exist_ok=True)
        append_record(self.metrics_file, (json.dumps(line) + "\n").encode("utf-8"))

    def _run_validation(self, step: int) -> None:
        if self.task.has_validation and self.dist.main:
            elapsed = time.perf_counter() - self.t_start
            t0 = time.perf_counter()
            model = self.task.model
            model.eval()
            try:
                with torch.no_grad():
                    res = self.task.validate(step)
            finally:
                model.train()
            res["seconds"] = round(time.perf_counter() - t0, 2)
            res["elapsed_s"] = round(elapsed + self.elapsed_before, 1)  # training wall time so far (resumed: summed)
            self.last_val = res
            self._append_metrics({"step": step, "val": res})
        self.dist.barrier()

    def _extends(self, ckpt: dict) -> bool:
        """Whether resuming the finished checkpoint ``ckpt`` trains more: a run by steps whose
        schedule grew (e.g. ``--set train.finetune=15`` after 10) goes on from its last step on the
        new schedule. A changed schedule that cannot add steps is a ConfigError saying why."""
        t, saved = self.cfg.train, ckpt.get("config", {}).get("train", {})
        changed = [k for k in ("pretrain", "finetune", "minutes") if k in saved and saved[k] != getattr(t, k, None)]
        if t.minutes > 0:
            if changed:
                raise ConfigError(f"this run is by minutes (train.minutes {t.minutes:g}) and finished: its step count "
                                  f"was fixed when it started, so changing {', '.join('train.' + k for k in changed)} "
                                  "adds nothing; start a new run folder to train longer", path=self.ckpt_file)
            return False
        if self.task.plan(self.dist.world)[1] <= int(ckpt["total_steps"]):
            return False
        if not ckpt["optimizer"]:
            raise ConfigError("this checkpoint has no optimizer state (a shipped network); it cannot be extended",
                              path=self.ckpt_file)
        return True

    def _measure_speed(self) -> tuple[float, float]:
        """Seconds per step of phase 1 and of phase 2, timed on a thrown-away copy of the network
        and optimizer that trains on the run's first batches (loading included)."""
        model = copy.deepcopy(self.task.model)
        opt = self.task.new_optimizer(model.parameters())
        model.train()
        seconds = []
        phases = (SPEED_STEPS, 0) if self.task.phase1_fraction() < 1.0 else (SPEED_STEPS,)
        for pre in phases:  # phase 1 (every step before pre), then phase 2
            t0 = time.perf_counter()
            for k, batch in enumerate(self.task.loader(0, SPEED_STEPS, self.dist)):
                if k == SPEED_WARMUP:
                    t0 = time.perf_counter()
                self.update(model, opt, batch, 0, pre, SPEED_STEPS)
            seconds.append((time.perf_counter() - t0) / (SPEED_STEPS - SPEED_WARMUP))
        return seconds[0], seconds[-1]

    def _budget(self) -> dict:
        """Fix the step count of ``train.minutes`` from the measured speed (see the module docstring)."""
        t = self.cfg.train
        s1, s2 = self._measure_speed()
        f1 = self.task.phase1_fraction()
        val_s = self._validation_seconds()
        every = self.cfg.val.every if self.task.has_validation else 0
        v = val_s / every if every else 0.0  # the validations' time per step
        left = self._budget_seconds() - (time.perf_counter() - self.t_start) - val_s
        total, pre = steps_filling(left, 0, None, f1, (s1 + v, s2 + v))
        total, pre, replan_every = self._from_rank0(total, pre, self._replan_every(f1 * s1 + (1 - f1) * s2 + v))
        return {"minutes": round(t.minutes * self.minutes_share, 4), "steps": total, "pretrain_steps": pre,
                "seconds_per_step": [round(s1, 5), round(s2, 5)], "validation_seconds": val_s,
                "replan_every": replan_every}

    def _validation_seconds(self) -> float:
        """The last validation's time without its one-off setup (e.g. cutting the validation crops,
        which step 0 did); 0 without one."""
        if not self.last_val or not self.task.has_validation:
            return 0.0
        return self.last_val["seconds"] - self.last_val.get("setup_seconds", 0.0)

    def _replan_every(self, per_step: float) -> int:
        """Steps between two plans of a run by minutes at ``per_step`` seconds a step."""
        return max(1, int(min(REPLAN_S, self._budget_seconds() / 20) / per_step))

    def _budget_seconds(self) -> float:
        """This network's share of ``train.minutes``, in seconds."""
        return self.cfg.train.minutes * 60.0 * self.minutes_share

    def _from_rank0(self, *counts: int) -> tuple[int, ...]:
        """``counts`` as rank 0 has them (every rank plans alike)."""
        if self.dist.world == 1:
            return counts
        n = torch.tensor(counts, dtype=torch.long, device=self.dist.device)
        torch.distributed.broadcast(n, 0)
        return tuple(int(v) for v in n.tolist())

    def _replan(self, budget: dict, step: int, since: tuple[int, float]) -> dict | None:
        """The budget planned again at ``step`` from the speed since ``since`` (step, perf_counter
        time; validations included), or None where too few steps are left to plan. Both phases are
        taken to train at that speed: the first measurement's ratio of the two is too noisy to carry
        over (25 steps each; 0.57-1.11 over the twelve networks of one benchmarks/many.py run, where
        their logged speeds differed by about 5 %). Where the learning rate would change at or before
        ``step`` (the cosine decay of the old count has begun, or the new count's would have), the
        budget's ``decay_from`` moves the decay's start so that the rate goes on from where it is
        (:func:`decay_keeping_lr`)."""
        if step + 1 >= budget["steps"]:
            return None
        now = time.perf_counter()
        pre, f1 = budget["pretrain_steps"], self.task.phase1_fraction()
        per_step = (now - since[1]) / max(1, step - since[0])
        left = self._budget_seconds() - (now - self.t_start + self.elapsed_before) - self._validation_seconds()
        total, new_pre = steps_filling(left, step, pre, f1, (per_step, per_step))
        if total < step + 2:  # one more step: two, so that the decay can end at lr_final
            total, new_pre = step + 2, (step + 2 if new_pre >= total else new_pre)
        total, new_pre, every = self._from_rank0(total, new_pre, self._replan_every(per_step))
        new = {k: v for k, v in budget.items() if k != "decay_from"}
        if self.cfg.train.lr_schedule != "constant":
            decay_from = decay_keeping_lr(self.cfg, step, budget["steps"], budget.get("decay_from"), total)
            if decay_from is not None:
                new["decay_from"] = round(decay_from, 3)
        return {**new, "steps": total, "pretrain_steps": new_pre, "replan_every": every, "replanned_at": step}

    def _resume(self) -> tuple[int, bool]:
        """Load the checkpoint into the model and optimizer; (its step, whether training is over)."""
        ckpt = read_checkpoint(self.ckpt_file, self.task.checkpoint_schema, self.task.checkpoint_required,
                               map_location=self.dist.device)
        if not ckpt["optimizer"] and not ckpt["finished"]:
            raise ConfigError("this checkpoint has no optimizer state (a shipped network); it cannot be resumed",
                              path=self.ckpt_file)
        self.task.model.load_state_dict(ckpt["model"])
        if ckpt["optimizer"]:
            self.opt.load_state_dict(ckpt["optimizer"])
        step = int(ckpt["step"])
        set_rng_state(ckpt["rng"])
        vals = [r["val"] for r in read_metrics(self.metrics_file) if "val" in r and r["step"] <= step] \
            if self.metrics_file.is_file() else []
        self.last_val = vals[-1] if vals else None
        self.resumed_total = int(ckpt["total_steps"])
        return step, bool(ckpt.get("finished")) and not self._extends(ckpt)

    def _checkpoint(self, at: int, pre: int, total: int) -> None:
        model, dist = self.task.model, self.dist
        if dist.world > 1:  # BatchNorm statistics: every rank takes rank 0's (DDP does so before each forward)
            for buf in model.buffers():
                torch.distributed.broadcast(buf, 0)
        if dist.main:
            if at >= total or time.monotonic() - self.last_plot > CURVES_EVERY_S:
                self.task.plot(self.metrics_file, self.metrics_file.parent / "curves.png")
                self.last_plot = time.monotonic()
            save_checkpoint(self.ckpt_file, {
                **self.task.checkpoint_keys(), "name": self.task.name, "step": at, "total_steps": total,
                "pretrain_steps": pre, "finished": at >= total, "config": to_dict(self.cfg),
                "model": model.state_dict(), "optimizer": self.opt.state_dict(), "rng": rng_state(),
                "world_size": dist.world, "parameters": sum(p.numel() for p in model.parameters()),
                "torch_version": str(torch.__version__)})
        dist.barrier()

    def _wrap(self, phase: int) -> torch.nn.Module:
        """DDP around the model (``find_unused`` only where needed: the search costs a graph
        traversal per step)."""
        model, dist = self.task.model, self.dist
        if dist.world == 1:
            return model
        return torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[dist.device.index] if dist.device.type == "cuda" else None,
            find_unused_parameters=self.task.find_unused(phase))

    # -- the loop --------------------------------------------------------------------------

    def run(self, resume: bool, budget: dict | None, record_budget: Callable[[dict], None]) -> Outcome:
        """Train from step 0, or from the checkpoint with ``resume``; ``budget``: the step budget a
        previous start of a run by minutes fixed (None: measure it, then ``record_budget(budget)``)."""
        cfg, dist, task = self.cfg, self.dist, self.task
        step = 0
        if resume and self.ckpt_file.is_file():
            step, over = self._resume()
            if over:
                return Outcome(step, self.resumed_total, True, self.last_val)
        if dist.main:
            truncate_metrics(self.metrics_file, step)
        dist.barrier()
        task.prepare(dist, self._event if dist.main and self.progress is not None else None)
        self.t_start = time.perf_counter()
        self.elapsed_before = self.last_val.get("elapsed_s", 0.0) if self.last_val else 0.0
        if step == 0:
            self._run_validation(0)
        if cfg.train.minutes > 0:
            if budget is None:
                budget = self._budget()
                record_budget(budget)
            pre, total, self.decay_from = budget["pretrain_steps"], budget["steps"], budget.get("decay_from")
        else:
            pre, total = task.plan(dist.world)
        if step >= total:
            return Outcome(step, total, True, self.last_val)
        per_epoch = task.epoch_len() / (cfg.train.batch_size * dist.world)
        net_phase = 1 if step < pre else 2
        net = self._wrap(net_phase)
        self.last_plot = time.monotonic()
        task.model.train()
        acc: dict[str, float] = {}
        acc_n, wait_s, busy_s, ips = 0, 0.0, 0.0, 0.0
        t_last = time.perf_counter()
        it, stream_end = iter(task.loader(step, total, dist)), total
        # A run by minutes plans again at step next_plan (never: 0; budgets of older runs lack it).
        next_plan = step + budget["replan_every"] if cfg.train.minutes > 0 and "replan_every" in budget else 0
        since = (step, t_last)
        while step < total:
            with record_function("cslpose.step"):  # the profiler's names (benchmarks/bench_train.py)
                t0 = time.perf_counter()
                with record_function("cslpose.loader"):
                    batch = next(it)
                t1 = time.perf_counter()
                phase = 1 if step < pre else 2
                if phase != net_phase:
                    net, net_phase = self._wrap(phase), phase
                losses = self.update(net, self.opt, batch, step, pre, total)
                lr = self.opt.param_groups[0]["lr"]  # the update's, by lr_at
                step += 1
                t2 = time.perf_counter()
                wait_s += t1 - t0
                busy_s += t2 - t0
                dt, t_last = t2 - t_last, t2
                n_img = cfg.train.batch_size * dist.world
                ips = n_img / dt if ips == 0 else 0.9 * ips + 0.1 * n_img / dt
                for k, v in losses.items():
                    acc[k] = acc.get(k, 0.0) + float(v.detach() if k == "loss" else v)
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
                    t_last = time.perf_counter()
                if step % cfg.train.checkpoint_every == 0 or step == total:
                    self._checkpoint(step, pre, total)
                if step == next_plan and step < total:
                    new = self._replan(budget, step, since)
                    if new is None:
                        next_plan = 0  # the last step: nothing to plan
                    else:
                        changed = (new["steps"], new["pretrain_steps"], new.get("decay_from")) != (
                            total, pre, self.decay_from)
                        budget, pre, total, next_plan = new, new["pretrain_steps"], new["steps"], step + new["replan_every"]
                        self.decay_from = new.get("decay_from")
                        if changed:  # kept, and a checkpoint on it: a resume goes on with this schedule
                            record_budget(new)
                            self._checkpoint(step, pre, total)
                        if total > stream_end:  # the sample stream goes on where the loader stops
                            it, stream_end = itertools.chain(it, task.loader(stream_end, total, dist)), total
                    since = (step, time.perf_counter())
                if dist.main and self.progress is not None:
                    self._event({"step": step, "total": total, "phase": phase, "loss": float(losses["loss"].detach()),
                                 "images_per_s": ips, "val": self.last_val})
        return Outcome(step, total, step >= total, self.last_val)
