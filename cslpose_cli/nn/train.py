"""Training the pose networks: phases, losses, crops (the loop is :mod:`cslpose_cli.training`).

``train(cfg)`` trains one network per object (default, as the paper: each object has its own
symmetry, star targets and full capacity, and networks of different objects can train in
parallel on different machines) or one network for all objects (``train.share_objects``: shared
trunk, a per-object 1 x 1 output slice; less to train and store for many objects; the trunk's
pretraining, configs/pretrain-cpu.yaml, is such a run; ``auto``: the mode that measured better,
:mod:`.share`). On a CPU, one network per object can train several networks at once
(``train.parallel_networks``), each in a spawned process with its share of the threads
(:mod:`cslpose_cli.training.side_by_side`); they learn exactly what they learn one after another.

Under ``torchrun --nproc_per_node N`` rank r takes its own slice of every step's samples (see
``training.loader``), gradients are averaged, rank 0 writes the files.

A step is one optimizer update over ``batch_size x world_size`` samples. Phase 1 (``pretrain``)
trains segmentation and coordinates; phase 2 (``finetune``) adds the NLLs. Checkpoints, resume and
training by time (``train.minutes``, the step count split into the phases in the ratio of
``pretrain : finetune`` and shared equally by the networks of a run, starting once the crop cache
is ready) are the engine's (:mod:`cslpose_cli.training.engine`).

Validation (``validate``, see :mod:`cslpose_cli.nn.validate`) runs at step 0, every ``val.every``
steps and at the end, on rank 0, with the network in eval mode; its figures go into
metrics.jsonl as lines ``{"step", "val": {...}}`` and to the progress callback.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import torch

from ..config import DataConfig, TrainRunConfig, load_yaml, train_config_from_dict
from ..training.dist import Dist, distributed, fused_optimizer, resolve_precision
from ..training.engine import Engine, Progress, Task
from ..training.loader import make_loader
from ..training.metrics import Panel, plot_curves
from ..training.run_folder import RESUMABLE_CHANGES as ENGINE_RESUMABLE
from ..training.run_folder import RunFolder
from ..training.side_by_side import run_side_by_side
from .cache import open_or_build
from .data import CropDataset, choose_negatives, coord_scales, index_instances, object_symmetries
from .losses import SymmetryTable, compute_losses
from .model import CslNet, build_model
from .run import CHECKPOINT_KEYS, CHECKPOINT_SCHEMA, RUN_SCHEMA, network_name, read_checkpoint, spec_to_dict
from .share import resolve_share_objects
from .trunk import Trunk, read_trunk, resolve_init

#: Keys that may differ between a run's saved config and the config it is resumed with.
RESUMABLE_CHANGES = ENGINE_RESUMABLE | {"data.cache", "data.cache_dir", "train.finetune", "train.parallel_networks"}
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
    with distributed(cfg.train) as dist:
        return _train_all(cfg, dist, resume, progress, validate)


@dataclass
class _Plan:
    """What every network of a run is made from (:func:`_plan`)."""

    cfg: TrainRunConfig  # with train.share_objects resolved to a bool
    instances: list
    scales: dict
    trunk: Trunk | None
    groups: list[list[int]]
    names: list[str]
    info: dict  # run.json
    others: list
    companions: list
    crop_specs: dict


def _plan(cfg: TrainRunConfig, resume: bool, device: torch.device) -> _Plan:
    """Index the data, resolve train.share_objects and train.init, group the objects into networks."""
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
    share = _share_objects(cfg, len(obj_ids), resume)
    cfg = replace(cfg, train=replace(cfg.train, share_objects=share))  # the run saves the resolved value
    groups = [obj_ids] if share else [[o] for o in obj_ids]
    names = [network_name(g, share) for g in groups]
    info = {"schema": RUN_SCHEMA, "method": method, "share_objects": share,
            "input_size": cfg.crop.input_size, "output_size": cfg.crop.input_size // 2,
            "precision": resolve_precision(cfg.train.precision, device),
            "init": trunk.info if trunk is not None else {"init": "scratch"},
            "networks": [{"name": n, "objects": g, "symmetries": {str(o): spec_to_dict(specs[o]) for o in g},
                          "coord_scale_mm": [scales[o] for o in g]} for n, g in zip(names, groups)]}
    others, companions, crop_specs = negative_pools(cfg, instances, specs, holdout)
    return _Plan(cfg, instances, scales, trunk, groups, names, info, others, companions, crop_specs)


def _dataset(plan: _Plan, index: int) -> CropDataset:
    """The training crops of the plan's network ``index``."""
    cfg, group = plan.cfg, plan.groups[index]
    mine = set(group)
    insts = [i for i in plan.instances if i.obj_id in mine]
    negatives = choose_negatives(insts, [i for i in plan.others if i.obj_id not in mine], cfg.data.negatives,
                                 cfg.train.seed)
    return CropDataset(insts, group, plan.crop_specs, cfg.train.method, cfg.data, cfg.crop, cfg.augment,
                       cfg.train.seed, negatives=negatives, companions=[i for i in plan.companions if i.obj_id in mine])


def _task(plan: _Plan, index: int, device: torch.device, validate: Validate | None) -> PoseTask:
    """The task of the plan's network ``index``."""
    return PoseTask(plan.cfg, device, plan.names[index], plan.groups[index], _dataset(plan, index), plan.crop_specs,
                    plan.scales, validate, plan.trunk)


def _train_all(cfg: TrainRunConfig, dist: Dist, resume: bool, progress: Progress | None,
               validate: Validate | None) -> list[TrainedNetwork]:
    plan = _plan(cfg, resume, dist.device)
    folder = RunFolder(plan.cfg, dist, plan.info, resume=resume, resumable=RESUMABLE_CHANGES)
    at_once = side_by_side_count(plan.cfg, dist, len(plan.names), validate)
    if at_once > 1:
        return _train_side_by_side(plan, folder, at_once, resume, progress, validate)
    results = []
    for index, (name, group) in enumerate(zip(plan.names, plan.groups)):
        task = _task(plan, index, dist.device, validate)
        engine = Engine(task, dist, precision=plan.info["precision"], index=index, count=len(plan.names),
                        progress=progress)
        done = engine.run(resume, folder.budget(name), lambda b, n=name: folder.record_budget(n, b))
        results.append(TrainedNetwork(name, group, task.model, done.step, done.total_steps, done.finished, done.val))
    return results


def side_by_side_count(cfg: TrainRunConfig, dist: Dist, networks: int, validate: Validate | None = None) -> int:
    """How many of the run's ``networks`` train at once (``train.parallel_networks``): more than one
    only for one network per object on a CPU, in one process (no torchrun), with a picklable
    ``validate``; auto = one per CPU thread of the run (``train.threads``, or torch's default)."""
    value = cfg.train.parallel_networks
    if networks < 2 or value == 1 or dist.world > 1 or dist.device.type != "cpu":
        return 1
    try:
        pickle.dumps(validate)
    except Exception:
        return 1
    threads = cfg.train.threads or torch.get_num_threads()
    return max(1, min(threads if value == "auto" else value, networks))


def _train_side_by_side(plan: _Plan, folder: RunFolder, at_once: int, resume: bool, progress: Progress | None,
                        validate: Validate | None) -> list[TrainedNetwork]:
    """The networks of ``plan`` trained ``at_once`` at a time (:mod:`..training.side_by_side`), each
    process with its share of the threads; with ``--minutes`` every network gets the time of one
    round of them (a round: ``at_once`` networks side by side)."""
    cfg = plan.cfg
    threads = max(1, (cfg.train.threads or torch.get_num_threads()) // at_once)
    share = 1.0 / math.ceil(len(plan.names) / at_once)
    budgets = {n: folder.budget(n) for n in plan.names}

    def on_event(kind: str, payload) -> None:
        if kind == "budget":
            folder.record_budget(*payload)
        elif progress is not None:
            progress(payload)

    if cfg.data.cache:  # every cache first: no network measures its speed beside one cutting crops
        run_side_by_side(len(plan.names), at_once, _cache_worker, (plan, threads), on_event)
    done = run_side_by_side(len(plan.names), at_once, _side_by_side_worker,
                            (plan, resume, validate, threads, share, budgets), on_event)
    results = []
    for index, (name, group) in enumerate(zip(plan.names, plan.groups)):
        out = done[index]
        model = build_model(cfg.model, cfg.train.method, len(group), [plan.scales[o] for o in group])
        model.load_state_dict(read_checkpoint(Path(cfg.out) / name / "checkpoint.pt")["model"])
        results.append(TrainedNetwork(name, group, model, out.step, out.total_steps, out.finished, out.val))
    return results


def _cache_worker(plan: _Plan, threads: int, take, emit) -> None:
    """The first pass of :func:`_train_side_by_side`: opens (or builds) the crop cache of each
    network it takes. Each network's step budget (``--minutes``) comes from the speed of its first
    steps, so a sibling cutting its cache then would have made it plan too few."""
    with distributed(replace(plan.cfg.train, threads=threads)) as dist:
        while (index := take()) is not None:
            base = {"network": plan.names[index], "index": index, "count": len(plan.names)}
            open_crop_cache(_dataset(plan, index), plan.cfg.data, dist, lambda ev: emit("progress", {**base, **ev}))


def open_crop_cache(ds: CropDataset, data: DataConfig, dist: Dist, progress: Progress | None) -> None:
    """Open (or build) the crop cache of ``ds`` (``data.cache``; ``data``: the run's data config):
    rank 0 builds it, the others open it once it is there; ``progress`` gets {"cache": (done, total)}."""
    if not data.cache:
        return

    def report(done: int, total: int) -> None:
        if progress is not None:
            progress({"cache": (done, total)})

    if dist.main:
        ds.cache = open_or_build(ds, data.dataset, data.split, data.cache_dir or None, report, data.models_info)
    dist.barrier()
    if not dist.main:
        ds.cache = open_or_build(ds, data.dataset, data.split, data.cache_dir or None, models_info=data.models_info)


def _side_by_side_worker(plan: _Plan, resume: bool, validate: Validate | None, threads: int, share: float,
                         budgets: dict, take, emit) -> None:
    """One process of :func:`_train_side_by_side`: trains the networks of the parent's ``plan`` that
    it takes, one at a time, with ``threads`` torch threads."""
    with distributed(replace(plan.cfg.train, threads=threads)) as dist:
        while (index := take()) is not None:
            name = plan.names[index]
            engine = Engine(_task(plan, index, dist.device, validate), dist, precision=plan.info["precision"],
                            index=index, count=len(plan.names), progress=lambda ev: emit("progress", ev),
                            minutes_share=share)
            done = engine.run(resume, budgets[name], lambda b, n=name: emit("budget", (n, b)))
            emit("done", (index, done))


def _share_objects(cfg: TrainRunConfig, parts: int, resume: bool) -> bool:
    """``train.share_objects`` as a bool: "auto" resolved by :func:`.share.resolve_share_objects`,
    or, resuming a run, as that run resolved it when it started (its config.yaml)."""
    value = cfg.train.share_objects
    saved = Path(cfg.out) / "config.yaml"
    if value == "auto" and resume and saved.is_file():
        value = load_yaml(saved).get("train", {}).get("share_objects", value)
    return resolve_share_objects(value, parts, cfg.train.minutes, cfg.data.negatives)


def negative_pools(cfg: TrainRunConfig, instances, specs, holdout: float):
    """For ``data.negatives``: (the instances negatives are drawn from: every object of the split,
    whatever ``data.objects`` trains; the instances of the trained objects however little visible,
    whose pixels the negatives' crops show; the symmetries of every object in either). Without
    negatives: (``instances``, ``instances``, ``specs``)."""
    if cfg.data.negatives <= 0:
        return instances, instances, specs
    method = cfg.train.method
    others = index_instances(replace(cfg.data, objects=None), method, holdout=holdout, part="train")
    companions = index_instances(replace(cfg.data, min_visib_fract=0.0), method, holdout=holdout, part="train")
    return others, companions, {**object_symmetries(replace(cfg.data, objects=None), others), **specs}


class PoseTask(Task):
    """One pose network's training: model, optimizer, crops, forward and losses, validation."""

    checkpoint_schema = CHECKPOINT_SCHEMA
    checkpoint_required = CHECKPOINT_KEYS

    def __init__(self, cfg: TrainRunConfig, device: torch.device, name: str, obj_ids: list[int], ds: CropDataset,
                 specs, scales, validate: Validate | None, trunk: Trunk | None = None):
        self.cfg, self.device, self.name, self.obj_ids = cfg, device, name, obj_ids
        self.specs, self.scales = specs, scales
        self.validator = validate
        self.method = cfg.train.method
        torch.manual_seed(cfg.train.seed)
        model = build_model(cfg.model, self.method, len(obj_ids), [scales[o] for o in obj_ids])
        if trunk is not None:
            trunk.apply(model)  # encoder, decoder(s), context; the output layers stay fresh
        self.model = model.to(device).to(memory_format=torch.channels_last)
        self.ds = ds
        self.table = SymmetryTable.build([specs[o] for o in obj_ids], cfg.train.continuous_samples).to(device)
        self.coord_heads = ["seg", "star", "dash"] if self.method == "csl" else ["seg", "xyz"]

    def new_optimizer(self, params) -> torch.optim.Optimizer:
        return torch.optim.Adam(params, lr=self.cfg.train.lr, amsgrad=self.cfg.train.amsgrad,
                                **fused_optimizer(self.device))

    def epoch_len(self) -> int:
        return len(self.ds)

    def plan(self, world: int) -> tuple[int, int]:
        pre, total, _ = phase_steps(self.cfg, len(self.ds), world)
        return pre, total

    def phase1_fraction(self) -> float:
        t = self.cfg.train
        return t.pretrain / (t.pretrain + t.finetune)

    def prepare(self, dist: Dist, progress: Progress | None) -> None:
        open_crop_cache(self.ds, self.cfg.data, dist, progress)

    def loader(self, start: int, total: int, dist: Dist):
        return make_loader(self.ds, self.cfg.data, self.cfg.train.batch_size, start, total, dist.rank, dist.world)

    def forward(self, net: torch.nn.Module, batch: dict, phase: int):
        image = batch["image"].contiguous(memory_format=torch.channels_last)
        return net(image, batch["obj_index"], None if phase >= 2 else self.coord_heads)

    def losses(self, outputs, batch: dict, phase: int) -> dict:
        scale = self.model.coord_scale_mm[batch["obj_index"]]
        return compute_losses(outputs, batch, self.method, phase, self.table, self.cfg.loss, scale)

    def find_unused(self, phase: int) -> bool:
        return phase == 1  # phase 1 skips the uncertainty heads

    @property
    def has_validation(self) -> bool:
        return self.validator is not None

    def validate(self, step: int) -> dict:
        return self.validator(self.name, self.model, self.obj_ids, step)

    def checkpoint_keys(self) -> dict:
        return {"schema": CHECKPOINT_SCHEMA, "method": self.method, "obj_ids": self.obj_ids,
                "symmetries": {str(o): spec_to_dict(self.specs[o]) for o in self.obj_ids},
                "coord_scale_mm": [float(self.scales[o]) for o in self.obj_ids]}

    def plot(self, metrics: Path, out_png: Path) -> None:
        plot_curves(metrics, out_png, f"{self.name} ({self.method})", POSE_PANELS)


#: The pose networks' curves (beside the learning rate): the losses (total, segmentation,
#: coordinates: star + dash for csl, xyz for the baselines), the mean distance of the recovered
#: object point to the ground truth (mm) and the held-out validation (coordinate error as a
#: fraction of the best constant output's, below 1 = better than a constant; segmentation IoU;
#: AR_MSSD, AR_MSPD).
POSE_PANELS = (
    Panel("losses", (("loss", "loss"), ("seg", "seg"), ("star", "star"), ("dash", "dash"), ("xyz", "xyz")), log=True),
    Panel("object point error (mm)", (("point_err_mm", "point error"),)),
    Panel("held-out validation", (("star_ratio", "star / constant"), ("dash_ratio", "dash / constant"),
                                  ("xyz_ratio", "xyz / constant"), ("seg_iou", "seg IoU"), ("ar_mssd", "AR_MSSD"),
                                  ("ar_mspd", "AR_MSPD")), val=True, ylim=(0.0, 1.5), hline=1.0),
)


def saved_config(run_dir: str | Path) -> TrainRunConfig:
    """The resolved config a run saved (``RUN/config.yaml``)."""
    p = Path(run_dir) / "config.yaml"
    return train_config_from_dict(load_yaml(p), path=str(p))
