"""``cslpose train CONFIG``: train csl (or a baseline) networks from a YAML config."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator, List, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ..config import load_train_config
from . import app
from ._common import console, err_console, handle_errors, hold_lock, main_process, warn


@app.command("train")
@handle_errors
def train_cmd(
    config: Path = typer.Argument(..., help="YAML config (see configs/*.yaml; every key is commented there)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run folder (overrides the config's 'out')."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="BOP dataset root (overrides data.dataset)."),
    minutes: Optional[float] = typer.Option(None, "--minutes", help="Train for about this many minutes in all "
                                            "(train.minutes): the step count is fixed from the speed of the first "
                                            "steps, planned again about once a minute, and kept on --resume."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in the out folder where it stopped."),
    objects: Optional[str] = typer.Option(None, "--objects", help="Train only these object ids, e.g. 3,7 "
                                          "(data.objects): a slice of the objects, for trainings spread over "
                                          "machines and joined by `cslpose merge`."),
    init: Optional[str] = typer.Option(None, "--init", help="Start weights (train.init): scratch; trunk (the "
                                       "pretrained trunk shipped with cslpose, for configs/cpu.yaml's widths: best "
                                       "for short CPU budgets); or a trunk folder, run folder or checkpoint.pt. "
                                       "For a detector config: scratch, or a detector run folder or checkpoint.pt "
                                       "to go on training from."),
    overrides: Optional[List[str]] = typer.Option(None, "--set", help="Override a key, e.g. --set train.batch_size=8 "
                                                  "(repeatable; the value is read as YAML)."),
) -> None:
    """Train a pose network (csl or a baseline) or the detector from a YAML config.

    A pose config trains on a BOP split with encoded maps; a detector config (task: detect, e.g.
    configs/detect-cpu.yaml) on any BOP split with scene_gt_info and mask_visib.

    Start weights (--init, train.init): scratch, or a pretrained trunk (encoder and decoder learnt on
    random parts; only the per-object output layers start fresh) that reaches a given accuracy in
    fewer minutes; see docs/train.md.

    One network per object, or one shared by all (train.share_objects: false, true, or auto: the
    mode that measured better for the number of objects and --minutes, the CPU presets' default;
    docs/train.md); --objects trains a slice of them, and `cslpose merge` joins the slices' run
    folders (per-object networks) into one. The run
    folder gets the resolved config.yaml, run.json, and per network checkpoint.pt, metrics.jsonl
    (JSON lines) and curves.png. With val.every > 0 a held-out validation (segmentation IoU,
    coordinate error against the best constant output, AR_MSSD/AR_MSPD from GT boxes) is scored
    at step 0, every val.every steps and at the end; the summary says whether the network beat
    the constant. data.cache: true cuts the training crops once into a memory-mapped cache
    (DATASET/cslpose-cache) that later runs reuse. Rerun with --resume after an interruption to
    continue exactly where the last checkpoint left off. Under `torchrun --nproc_per_node N` it
    trains with DistributedDataParallel (gloo on the CPU, nccl on GPUs); CUDA is used when
    present (train.device).

    A detector run (task: detect) gets the same folder layout (OUT/detector/checkpoint.pt,
    metrics.jsonl, curves.png), --minutes, --resume and a held-out COCO AP validation; run it
    with `cslpose detect` or `cslpose infer --detector`.
    """
    sets = list(overrides or [])
    if out is not None:
        sets.append(f"out={out}")
    if dataset is not None:
        sets.append(f"data.dataset={dataset}")
    if minutes is not None:
        sets.append(f"train.minutes={minutes}")
    if init is not None:
        sets.append(f"train.init={init}")
    if objects is not None:
        sets.append(f"data.objects=[{_object_ids(objects)}]")
    from ..config import load_yaml
    from ..detect.config import is_detect_config

    if is_detect_config(load_yaml(config)):
        return _train_detector(config, sets, resume)
    cfg = load_train_config(config, sets)
    hold_lock(Path(cfg.out) / ".train.lock", "this run")
    from ..nn.train import train  # torch is imported only once the config is valid
    from ..nn.validate import Validator, beaten_constant

    validator = Validator(cfg) if cfg.val.every > 0 else None
    main = main_process()
    with _training_bar(main, _val_text) as progress:
        results = train(cfg, resume=resume, progress=progress, validate=validator)
    if not main:
        return
    table = Table(title=f"{cfg.train.method} training in {cfg.out}")
    for col in ("network", "objects", "steps", "status", *(["held-out validation"] if validator else [])):
        table.add_column(col)
    for r in results:
        table.add_row(r.name, ",".join(map(str, r.obj_ids)), f"{r.step}/{r.total_steps}",
                      "done" if r.finished else "stopped", *([_val_text(r.val) if r.val else "-"] if validator else []))
    console.print(table)
    for r in results:
        if r.finished and beaten_constant(r.val) is False:
            warn(f"{r.name}: the held-out coordinate error is not below the best constant output's "
                 f"({_val_text(r.val)}): the network has not learned yet; train longer (a run by steps: --resume "
                 "--set train.finetune=MORE; a run by minutes: a new run folder with more minutes)")


def _train_detector(config: Path, sets: list[str], resume: bool) -> None:
    """`cslpose train` of a detector config: one network, a progress bar, a summary line."""
    from ..detect.config import load_detect_config

    cfg = load_detect_config(config, sets)
    hold_lock(Path(cfg.out) / ".train.lock", "this run")
    from ..detect.train import train_detector

    main = main_process()
    with _training_bar(main, lambda val: f"AP {val['AP']:.3f} AP50 {val['AP50']:.3f}" if "AP" in val else "") as progress:
        res = train_detector(cfg, resume=resume, progress=progress)
    if not main:
        return  # under torchrun the main process reports
    val = f", held-out AP {res.val['AP']:.3f}, AP50 {res.val['AP50']:.3f}" if res.val and "AP" in res.val else ""
    console.print(f"detector: step {res.step}/{res.total_steps} ({'done' if res.finished else 'stopped'}){val} "
                  f"-> {cfg.out}", highlight=False)


def _object_ids(text: str) -> str:
    """``--objects 3,7`` as "3, 7"; ConfigError for anything but positive integers."""
    from ..errors import ConfigError

    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise ConfigError(f"--objects takes object ids separated by commas, e.g. 3,7; got {text!r}")
    return ", ".join(str(int(p)) for p in parts)


@contextmanager
def _training_bar(main: bool, val_text: Callable[[dict], str]) -> Iterator[Callable[[dict], None]]:
    """A progress bar per network of a training (and one while a crop cache is cut), shown by the
    main process on a terminal; yields the engine's progress callback. ``val_text``: the last
    validation's figures in a few words."""
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    tasks: dict[str, int] = {}
    with Progress(*columns, console=err_console, disable=not (main and sys.stderr.isatty())) as bar:

        def progress(ev: dict) -> None:
            name = ev["network"]
            label = name if ev["count"] == 1 else f"{name} ({ev['index'] + 1}/{ev['count']})"
            if "warning" in ev:
                warn(f"{label}: {ev['warning']}")
                return
            if "cache" in ev:
                done, total = ev["cache"]
                key = f"{name}/cache"
                if key not in tasks:
                    tasks[key] = bar.add_task(f"{label} caching crops", total=total, info="")
                bar.update(tasks[key], completed=done)
                return
            if name not in tasks:
                tasks[name] = bar.add_task(label, total=ev["total"], completed=ev["step"] - 1, info="")
            val = val_text(ev["val"]) if ev.get("val") else ""
            info = f"loss {ev['loss']:.4f}  {ev['images_per_s']:.0f} img/s" + (f"  val {val}" if val else "")
            bar.update(tasks[name], completed=ev["step"], total=ev["total"], info=info,
                       description=f"{label} phase {ev['phase']}")

        yield progress


def _val_text(val: dict) -> str:
    """One line of validation figures: coordinate error / constant, seg IoU, AR."""
    if not val.get("instances"):
        return "no held-out instances of these objects"
    parts = []
    for key in ("star_ratio", "xyz_ratio"):
        if key in val:
            parts.append(f"{key.split('_')[0]} {val[key]:.2f}x const")
    parts.append(f"IoU {val['seg_iou']:.2f}")
    if "ar_pose" in val:
        parts.append(f"AR(mssd,mspd) {val['ar_pose']:.3f}")
    return ", ".join(parts)
