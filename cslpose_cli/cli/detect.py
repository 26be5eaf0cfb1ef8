"""``cslpose detect``: 2D detections from a trained detector, in the BOP default-detection form."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from .. import bop
from ..errors import FormatError
from ..infer.categories import DEFAULT_CANDIDATES
from . import app
from ._common import console, handle_errors, track, warn


def parse_objects(text: Optional[str]) -> Optional[set[int]]:
    if not text:
        return None
    try:
        return {int(v) for v in text.split(",") if v.strip()}
    except ValueError:
        raise FormatError(f"--objects must be comma-separated object ids, got {text!r}") from None


def check_objects(objects: Optional[set[int]], categories: list[int], run: Path) -> None:
    unknown = sorted(objects - set(categories)) if objects else []
    if unknown:
        raise FormatError(f"object(s) {unknown} are not categories of this detector (it knows {categories})",
                          path=run)


@app.command("detect")
@handle_errors
def detect_cmd(
    image: Optional[Path] = typer.Argument(None, help="One image (PNG/JPEG). Leave out with --dataset."),
    model: Path = typer.Option(..., "--model", help="A detector run folder (`cslpose train configs/detect-cpu.yaml`)."),
    out: Path = typer.Option(Path("detections.json"), "--out", "-o", help="Detections JSON to write."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="A BOP dataset folder: detect in a whole split."),
    split: str = typer.Option("test", "--split", help="Split of --dataset."),
    threshold: float = typer.Option(0.05, "--score-threshold", min=0.0, max=1.0,
                                    help="Keep detections scoring at least this (low values suit COCO AP)."),
    top_k: int = typer.Option(100, "--top-k", min=1, help="At most this many detections per image."),
    objects: Optional[str] = typer.Option(None, "--objects", help="Only these comma-separated object ids."),
    device: Optional[str] = typer.Option(None, "--device", help="torch device (default: cuda when present, else cpu)."),
    threads: int = typer.Option(0, "--threads", min=0, help="torch CPU threads (0 = torch's default)."),
    strict: bool = typer.Option(False, "--strict", help="Split mode: fail (exit 1) if any image is skipped."),
    pose_model: Optional[Path] = typer.Option(None, "--pose-model", help="A pose run: merge the boxes across "
                                              "categories and let its networks score each box's candidate "
                                              "categories by their verified poses, the best first (infer "
                                              "--categories pose; one image needs --K or --camera, and --models)."),
    K_text: Optional[str] = typer.Option(None, "--K", help="With --pose-model: intrinsics fx,fy,cx,cy of the image."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="With --pose-model: camera.json of the image."),
    use_depth: bool = typer.Option(False, "--use-depth", help="With --pose-model and --dataset: verify with depth."),
    models: Optional[Path] = typer.Option(None, "--models", help="With --pose-model: the models folder for the "
                                          "verification (default DATASET/models; needed for one image)."),
    candidates: int = typer.Option(DEFAULT_CANDIDATES, "--candidates", min=1, help="With --pose-model: the "
                                   "detector's best categories of a box that are tried."),
) -> None:
    """Detect the trained objects: boxes, scores and visible masks, as `infer --detections` reads them.

    [bold]One image:[/] cslpose detect img.png --model DET_RUN --out dets.json

    [bold]A split:[/] cslpose detect --dataset DATA --split test --model DET_RUN --out dets.json

    Writes a JSON list of {scene_id, image_id, category_id, score, bbox \\[x, y, w, h] px,
    segmentation (COCO RLE, when the detector predicts masks), time (s per image)}: the BOP
    default-detection form (scene_id and image_id 0 for a single image). In split mode an image
    that cannot be read, or whose size is not camera.json's, is skipped and listed in
    OUT.skipped.json. Score it with `cslpose eval --detections OUT --dataset DATA --split S`.
    """
    from ..detect.run import load_detector, record_skipped, run_detector

    wanted = parse_objects(objects)
    detector = load_detector(model, device, threads)
    check_objects(wanted, detector.categories, model)
    if not detector.finished:
        warn(f"{model}: the detector's training stopped at step {detector.step} (rerun cslpose train --resume)")
    dets, skipped = run_detector(detector, image=image, dataset=dataset, split=split, threshold=threshold,
                                 top_k=top_k, objects=wanted, track=track)
    record_skipped(out, skipped, strict, warn)
    if pose_model is not None:
        from ..infer.categories import categorise_by_pose
        from ..infer.run import RunHooks

        dets = categorise_by_pose(dets, pose_model, image=image, K_text=K_text, camera=camera, dataset=dataset,
                                  split=split, use_depth=use_depth, models=models, candidates=candidates, device=device,
                                  threads=threads or 1, hooks=RunHooks(warn=warn, track=track))
    bop.write_detections(out, dets)
    images = len({(d.scene_id, d.im_id) for d in dets})
    console.print(f"{len(dets)} detections in {images} images -> {out}", highlight=False)
