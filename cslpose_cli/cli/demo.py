"""``cslpose demo``: the main job on the built-in default (what ``make demo`` runs)."""

from __future__ import annotations

import shlex
import time
from pathlib import Path

import typer
from rich.table import Table

from ..errors import CslposeError
from . import app
from ._common import console, handle_errors


@app.command("demo")
@handle_errors
def demo_cmd(
    out: Path = typer.Option(Path("demo-out"), "--out", help="Output folder (data, poses, overlays, scores)."),
    train: bool = typer.Option(False, "--train", help="Train the networks first (pose networks from the shipped "
                               "pretrained trunk, the detector's encoder too) instead of using the shipped ones (see "
                               "README for the time it takes)."),
    test_images: int = typer.Option(10, "--test-images", min=1, help="Images in the test split."),
    train_images: int = typer.Option(6000, "--train-images", min=10, help="With --train: training images "
                                     "(the shipped networks saw 6000; with 1500 they learnt them by heart, "
                                     "docs/results/gap.md)."),
    train_minutes: float = typer.Option(60.0, "--train-minutes", min=0.1, help="With --train: training time "
                                        "in one training (the shipped networks: 80 minutes, two networks side by "
                                        "side, on a 2-core CPU with native bf16, docs/results/demo.md)."),
    detector_minutes: float = typer.Option(30.0, "--detector-minutes", min=0.1, help="With --train: the "
                                           "detector's training time (the shipped one: 30 minutes)."),
    train_steps: int = typer.Option(0, "--train-steps", min=0, help="With --train: train this many steps of 16 "
                                    "crops (and detector steps of 8 images) instead of the minutes."),
    workers: int = typer.Option(0, "--workers", "-j", help="Worker processes for rendering (0 = one per core)."),
) -> None:
    """Run the whole pipeline on the built-in objects and print the BOP scores.

    Built-in objects -> a rendered test split -> detections from the GT boxes (5 % jitter) and from
    the shipped detector -> poses from RGB and from RGB-D with the shipped network -> `cslpose eval`
    (BOP AR for both kinds of detections, COCO AP for the detector). Every step is one of
    the suite's own commands, printed before it runs, so you can rerun any of them by hand.
    Overlays: OUT/rgb/vis/*.png; recall curves: OUT/*_recall.png.
    """
    from typer.main import get_command

    from ..demo import DemoOptions, demo_commands, read_scores

    opt = DemoOptions(out=out, train=train, test_images=test_images, train_images=train_images,
                      train_minutes=train_minutes, detector_minutes=detector_minutes, train_steps=train_steps,
                      workers=workers)
    cli = get_command(app)
    t_start = time.perf_counter()
    steps = demo_commands(opt)
    for i, (what, args) in enumerate(steps, start=1):
        if what:
            console.rule(f"[bold]{i}/{len(steps)}[/] {what}")
        console.print("$ cslpose " + " ".join(shlex.quote(a) for a in args), style="dim", highlight=False)
        code = cli.main(args=args, prog_name="cslpose", standalone_mode=False)
        if code:
            raise CslposeError(f"demo step {i} ({what}) failed; rerun it by hand to see why", path=out)
    scores, coco = read_scores(opt)
    table, detector_line = _scores_table(scores, coco, test_images)
    console.rule()
    console.print(table)
    console.print(detector_line, highlight=False)
    console.print(f"overlays: {out / 'rgb' / 'vis'}   recall plots: {out}/*_recall.png   "
                  f"({time.perf_counter() - t_start:.0f} s)")


def _scores_table(scores: list[dict], coco: dict, test_images: int) -> tuple[Table, str]:
    """The demo's BOP scores (one row per results file of ``demo.result_files``), and the line
    after them: the detector's COCO AP and the AR with its detections over the AR with GT boxes."""
    table = Table(title=f"cslpose demo: built-in objects, {test_images} test images")
    for col in ("detections", "input", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "time / image"):
        table.add_column(col, justify="left" if col in ("detections", "input") else "right")
    ar = {}
    # (detections, input, the key of the AR ratio below or None), in the order of result_files
    labels = [("GT boxes, 5 % jitter", "RGB", (False, "RGB")), ("", "RGB-D", (False, "RGB-D")),
              ("", "RGB-D, no refinement", None), ("our detector", "RGB", (True, "RGB")),
              ("", "RGB-D", (True, "RGB-D"))]
    for k, ((dets, inp, key), s) in enumerate(zip(labels, scores)):
        t = s["bop19_average_time_per_image"]
        if key is not None:
            ar[key] = s["bop19_average_recall"]
        table.add_row(dets, inp, *(f"{s[k]:.3f}" for k in ("bop19_average_recall", "bop19_average_recall_vsd",
                                                            "bop19_average_recall_mssd", "bop19_average_recall_mspd")),
                      "unknown" if t < 0 else f"{t:.2f} s", end_section=k == 2)
    ratios = ", ".join(f"{inp} {ar[(True, inp)] / ar[(False, inp)]:.2f}" if ar[(False, inp)] > 0 else f"{inp} -"
                       for inp in ("RGB", "RGB-D"))
    return table, (f"detector: bbox AP {coco['AP']:.3f}, AP50 {coco['AP50']:.3f}, AP75 {coco['AP75']:.3f}; "
                   f"AR with our detections / AR with GT boxes: {ratios}")
