"""``cslpose merge RUN... --out RUN``: finished per-object pose runs joined into one run folder."""

from __future__ import annotations

from pathlib import Path
from typing import List

import typer
from rich.table import Table

from . import app
from ._common import console, handle_errors


@app.command("merge")
@handle_errors
def merge_cmd(
    runs: List[Path] = typer.Argument(..., help="Finished `cslpose train` run folders of disjoint objects."),
    out: Path = typer.Option(..., "--out", "-o", help="The merged run folder (new, or empty)."),
) -> None:
    """Join finished pose runs of disjoint objects into one run folder.

    For trainings spread over machines: one `cslpose train CONFIG --objects ID --out runs/objID` per
    object (or per group of objects; examples/train-array.sh runs them as a SLURM array), then one
    merge; `infer`, `export`, `eval` and `demo --model` use the merged folder as any run. The runs
    must have the same config but for data.objects and where they ran (device, threads, loader,
    cache), train one network per object and be finished; an object in two runs, another config, a
    shared network, a detector run or an unfinished network is refused with a one-line error, and
    nothing is written. The networks' folders (checkpoint.pt with its optimizer state,
    metrics.jsonl, curves.png) are copied as they are.
    """
    from ..nn.merge import plan_merge, write_run

    plan = plan_merge(runs)
    target = write_run(plan, out)
    table = Table(title=f"merged into {target}")
    for col in ("network", "objects", "from"):
        table.add_column(col)
    for net in plan.info["networks"]:
        table.add_row(net["name"], ",".join(map(str, net["objects"])), str(plan.sources[net["name"]]))
    console.print(table)
