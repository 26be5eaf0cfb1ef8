"""``cslpose toy``: the paper's 1-DoF study (Table I and Fig. 2) on a 6-fold textured disc."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..errors import ConfigError
from . import app
from ._common import console, handle_errors, track, warn

DEFAULT_OUT = Path("docs/results/toy")


@app.command("toy")
@handle_errors
def toy_cmd(
    quick: bool = typer.Option(False, "--quick", help="Fewer runs and steps (same code path): a check in ~1-3 min."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output folder (default: docs/results/toy; with --quick: docs/results/toy/quick)."),
    runs: Optional[int] = typer.Option(None, "--runs", min=1, help="Seeds per row (default: 11; with --quick: 3)."),
    steps: Optional[int] = typer.Option(None, "--steps", min=1, help="Training steps per run for both groups (default: the study's per-group budget; see docs/toy.md)."),
    seed: int = typer.Option(0, "--seed", help="Run r of a row uses seed S + r."),
    rows: Optional[List[str]] = typer.Option(None, "--rows", help="Rows to train (repeat or comma-separate) (default: all seven)."),
    jobs: int = typer.Option(2, "--jobs", min=1, help="Training processes (one torch thread each)."),
    plots: bool = typer.Option(True, "--plots/--no-plots", help="Write the Fig. 2-like PNGs."),
) -> None:
    """Train the seven output representations / losses of Table I and write the table and plots.

    Each row is trained --runs times (seeds); the run with the median final training loss is reported. Finished runs are recorded in OUT/runs.json and skipped when the command is rerun, so an interrupted study resumes. Writes OUT/table1.md, OUT/runs.json and OUT/fig2*.png.

    Rows: norm_angle_ae, angle_mos_ae, vector_mos_ae, csl_vector_ae, po_pmos_mae, po_imos_mae, csl_image_mae.
    """
    from ..toy.study import ROW_BY_KEY, ToyStudy, study_config

    row_keys = None
    if rows:
        row_keys = tuple(k.strip() for r in rows for k in r.split(",") if k.strip())
        unknown = [k for k in row_keys if k not in ROW_BY_KEY]
        if unknown:
            raise ConfigError(f"unknown row(s) {', '.join(unknown)}; rows are: {', '.join(ROW_BY_KEY)}", entry="--rows")
    cfg = study_config(quick=quick, runs=runs, steps=steps, seed=seed, rows=row_keys)
    out_dir = out if out is not None else (DEFAULT_OUT / "quick" if quick else DEFAULT_OUT)
    study = ToyStudy(cfg, out_dir)
    if study.discarded:
        warn(f"{study.json_path}: {study.discarded} recorded runs have another configuration; starting afresh")
    done = len(study.records)
    if done:
        console.print(f"resuming: {done} runs recorded in {study.json_path}, {study.pending} to train")
    for _ in track(study.run(jobs), "training runs", total=study.pending):
        pass
    summary = study.finish(plots=plots)

    table = Table(title=f"Table I (median of {cfg.runs} runs; paper beside)")
    for col in ("output", "loss", "angle err (ours)", "pixel err (ours)", "angle err (paper)", "pixel err (paper)"):
        table.add_column(col, justify="left" if col in ("output", "loss") else "right")
    f = lambda v: "" if v is None else f"{v:.4f}"  # noqa: E731
    g = lambda v: "" if v is None else f"{v:.5f}"  # noqa: E731
    for t in summary["table"]:
        table.add_row(t["output"], t["loss"], g(t["angle_error"]), g(t["pixel_error"]),
                      f(t["paper_angle_error"]), f(t["paper_pixel_error"]))
    console.print(table)
    for name, ok in summary["checks"].items():
        console.print(f"{'[green]ok[/]' if ok else '[red]NOT[/]'}  {name}")
    console.print(f"wrote {len(summary['written'])} files to {out_dir}")
