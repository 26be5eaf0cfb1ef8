"""``cslpose eval RESULTS.csv [more.csv] --dataset DATASET --split SPLIT``: BOP19 scores."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ..errors import FormatError
from . import app
from ._common import console, err_console, handle_errors, hold_lock, warn


def _eval_detections(path: Path, dataset: Path, split: str, out: Optional[Path]) -> None:
    """COCO AP of a detections JSON on a split; a table and {stem}_coco.json."""
    from ..evaluation.detection import score_detections

    scores, target = score_detections(path, dataset, split, out)
    segm = "segm" in scores
    table = Table(title=f"{path.name}: COCO AP of {scores['bbox']['detections']} detections, "
                        f"{scores['bbox']['instances']} instances")
    cols = [("bbox", k) for k in ("AP", "AP50", "AP75")] + ([("segm", "AP"), ("segm", "AP50")] if segm else [])
    table.add_column("")
    table.add_column("instances", justify="right")
    for kind, k in cols:
        table.add_column(f"{k}" if kind == "bbox" else f"mask {k}", justify="right")
    b = scores["bbox"]
    table.add_row("[bold]all[/]", str(b["instances"]), *(f"[bold]{scores[kind][k]:.4f}[/]" for kind, k in cols),
                  end_section=True)
    for obj, g in b["per_object"].items():
        table.add_row(f"obj {obj}", str(g["instances"]), *(f"{scores[kind]['per_object'][obj][k]:.4f}"
                                                          for kind, k in cols))
    console.print(table)
    console.print(f"wrote {target}", highlight=False)


def _scores_table(title: str, scores: dict) -> Table:
    t = scores["bop19_average_time_per_image"]
    table = Table(title=title, caption="time per image: " + ("unknown" if t < 0 else f"{t:.3f} s"))
    for col in ("", "instances", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
        table.add_column(col, justify="left" if col == "" else "right")
    table.add_row("[bold]all[/]", str(scores["num_instances"]),
                  *(f"[bold]{scores[k]:.4f}[/]" for k in ("bop19_average_recall", "bop19_average_recall_vsd",
                                                           "bop19_average_recall_mssd", "bop19_average_recall_mspd")),
                  end_section=True)
    for name, g in scores["recall_per_symmetry_class"].items():
        table.add_row(f"{name} ({len(g['objects'])} obj)", str(g["instances"]),
                      *(f"{g[k]:.4f}" for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd")))
    table.rows[-1].end_section = True
    for obj_id, g in scores["recall_per_object"].items():
        table.add_row(f"obj {obj_id} ({g['symmetry_class']})", str(g["instances"]),
                      *(f"{g[k]:.4f}" for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd")))
    return table


@app.command("eval")
@handle_errors
def eval_cmd(
    results: Optional[List[Path]] = typer.Argument(None, help="BOP results CSV files (scene_id,im_id,obj_id,score,R,"
                                                   "t,time)."),
    detections: Optional[Path] = typer.Option(None, "--detections", help="Instead: score 2D detections (BOP "
                                              "default-detection JSON) with COCO AP."),
    dataset: Path = typer.Option(..., "--dataset", "-d", help="BOP dataset folder (models_eval/, "
                                 "test_targets_bop19.json, SPLIT/)."),
    split: str = typer.Option(..., "--split", "-s", help="Split folder of the dataset, e.g. test."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Folder for the outputs (default: beside each CSV)."),
    errors_csv: bool = typer.Option(False, "--errors-csv", help="Also write {stem}_errors.csv: the errors of "
                                    "every scored (estimate, GT) pair."),
    plot: bool = typer.Option(False, "--plot", help="Also write {stem}_recall.png: recall against threshold."),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", min=1, help="Worker processes computing "
                                          "the errors (default: the CPUs available, at most 8; 1 = in this process)."),
    vsd_delta: float = typer.Option(15.0, "--vsd-delta", min=0.0, help="VSD visibility tolerance in mm "
                                    "(BOP: 15; 5 for ITODD)."),
) -> None:
    """Score pose estimates with the BOP19 protocol: VSD, MSSD, MSPD and their mean, AR.

    Per results file: a table, and {stem}_scores_bop19.json with the BOP toolkit's keys (bop19_average_recall, _vsd, _mssd, _mspd, bop19_average_time_per_image) plus recall per object, per symmetry class and per threshold.

    Targets come from DATASET/test_targets_bop19.json (computed from scene_gt_info when it is absent), models from DATASET/models_eval/, test depth for VSD from SPLIT/SCENE/depth/. See docs/eval.md.

    With --detections DETS.json: COCO AP, AP50 and AP75 of the boxes (and of the masks when every detection has a segmentation), in all and per object, against the split's visible boxes (instances less than 10 % visible are ignored); written to {stem}_coco.json.
    """
    if detections is not None:
        if results:
            raise FormatError("give results CSV files or --detections, not both")
        return _eval_detections(detections, dataset, split, out)
    if not results:
        raise FormatError("give results CSV files to score (or --detections DETS.json); see cslpose eval --help")
    from ..evaluation import EvalConfig, load_dataset
    from ..evaluation.report import score_file
    from ..evaluation.workers import default_workers

    ds = load_dataset(dataset, split)
    for note in ds.notices:
        warn(note)
    config = EvalConfig(vsd_delta=vsd_delta, workers=workers or default_workers())
    summary = []
    for path in results:
        with _stage_bars(path.name) as progress:
            result, written = score_file(path, ds, config, out, with_errors=errors_csv, plot=plot, progress=progress,
                                         lock=hold_lock)
        s = result.scores
        if s["num_estimates_without_target"]:
            warn(f"{path}: {s['num_estimates_without_target']} of {s['num_estimates']} estimates name an image and "
                 "object with no target (ignored, as the BOP toolkit does)")
        console.print(_scores_table(f"{path.name}: {s['num_estimates_scored']} of {s['num_estimates']} estimates "
                                    f"scored, {s['num_targets']} targets", s))
        for p in written:
            console.print(f"wrote {p}", highlight=False)
        summary.append((path.name, s))
    if len(summary) > 1:
        console.print(_summary_table(summary))


@contextmanager
def _stage_bars(name: str):
    """A transient bar per stage of scoring one results file: yields evaluate's progress(stage, done, total)."""
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()]
    with Progress(*columns, console=err_console, transient=True, disable=not sys.stderr.isatty()) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(f"{name}: {stage}", total=total)
            bar.update(tasks[stage], completed=done)

        yield progress


def _summary_table(summary: list[tuple[str, dict]]) -> Table:
    """The AR of several results files side by side."""
    table = Table(title="BOP19 average recall")
    for col in ("results", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "time/image (s)"):
        table.add_column(col, justify="left" if col == "results" else "right")
    for name, s in summary:
        t = s["bop19_average_time_per_image"]
        table.add_row(name, *(f"{s[k]:.4f}" for k in ("bop19_average_recall", "bop19_average_recall_vsd",
                                                      "bop19_average_recall_mssd", "bop19_average_recall_mspd")),
                      "unknown" if t < 0 else f"{t:.3f}")
    return table
