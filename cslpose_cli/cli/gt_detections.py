"""``cslpose gt-detections DATASET --split SPLIT``: detections made from ground truth."""

from __future__ import annotations

from pathlib import Path

import typer

from .. import bop
from . import app
from ._common import console, handle_errors


@app.command("gt-detections")
@handle_errors
def gt_detections_cmd(
    dataset: Path = typer.Argument(..., help="A BOP dataset folder with scene_gt.json and scene_gt_info.json."),
    split: str = typer.Option("test", "--split", help="Split of the dataset."),
    out: Path = typer.Option(..., "--out", help="Detections JSON to write (BOP default-detection form)."),
    jitter: float = typer.Option(0.0, "--jitter", min=0.0, help="Box noise: centre N(0, jitter * size), "
                                 "size x exp(N(0, jitter))."),
    min_visib: float = typer.Option(0.1, "--min-visib", min=0.0, max=1.0, help="Skip instances less visible."),
    seed: int = typer.Option(0, "--seed", help="Random seed of the jitter."),
) -> None:
    """Write a detector stand-in of known quality: GT visible boxes, optionally jittered.

    The score of a detection is the instance's visible fraction. Use it to test pose estimation
    apart from detection (as the demo and the benchmark do).
    """
    from ..detections import gt_detections

    dets = gt_detections(dataset, split, jitter=jitter, min_visib_fract=min_visib, seed=seed)
    bop.write_detections(out, dets)
    console.print(f"{len(dets)} detections -> {out}")
