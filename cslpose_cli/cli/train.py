"""``cslpose train CONFIG``: train csl (or a baseline) networks from a YAML config."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ..config import load_train_config
from . import app
from ._common import console, err_console, handle_errors


@app.command("train")
@handle_errors
def train_cmd(
    config: Path = typer.Argument(..., help="YAML config (see configs/*.yaml; every key is commented there)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Run folder (overrides the config's 'out')."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="BOP dataset root (overrides data.dataset)."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in the out folder where it stopped."),
    overrides: Optional[List[str]] = typer.Option(None, "--set", help="Override a key, e.g. --set train.batch_size=8 "
                                                  "(repeatable; the value is read as YAML)."),
) -> None:
    """Train the csl network (or the plain/pmos/imos baseline) on a BOP split with encoded maps.

    One network per object by default (train.share_objects: true for one shared network). The run
    folder gets the resolved config.yaml, run.json, and per network checkpoint.pt and metrics.jsonl
    (JSON lines). Rerun with --resume after an interruption to continue exactly where the last
    checkpoint left off. Under `torchrun --nproc_per_node N` it trains with DistributedDataParallel
    (gloo on the CPU, nccl on GPUs); CUDA is used when present (train.device).
    """
    sets = list(overrides or [])
    if out is not None:
        sets.append(f"out={out}")
    if dataset is not None:
        sets.append(f"data.dataset={dataset}")
    cfg = load_train_config(config, sets)
    from ..nn.train import train  # torch is imported only once the config is valid

    main = int(os.environ.get("RANK", "0")) == 0
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("loss {task.fields[loss]:.4f}"), TextColumn("{task.fields[ips]:.1f} img/s"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    tasks: dict[str, int] = {}
    with Progress(*columns, console=err_console, disable=not (main and sys.stderr.isatty())) as bar:

        def progress(ev: dict) -> None:
            name = ev["network"]
            if name not in tasks:
                tasks[name] = bar.add_task(f"{name} ({ev['index'] + 1}/{ev['count']})", total=ev["total"],
                                           completed=ev["step"] - 1, loss=0.0, ips=0.0)
            bar.update(tasks[name], completed=ev["step"], loss=ev["loss"], ips=ev["images_per_s"],
                       description=f"{name} ({ev['index'] + 1}/{ev['count']}) phase {ev['phase']}")

        results = train(cfg, resume=resume, progress=progress)
    if not main:
        return
    table = Table(title=f"{cfg.train.method} training in {cfg.out}")
    for col in ("network", "objects", "steps", "status"):
        table.add_column(col)
    for r in results:
        table.add_row(r.name, ",".join(map(str, r.obj_ids)), f"{r.step}/{r.total_steps}",
                      "done" if r.finished else "stopped")
    console.print(table)
