"""``cslpose infer``: detections -> poses, for one image or a whole BOP split."""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path
from typing import Optional

import typer

from ..errors import FormatError
from ..infer.categories import DEFAULT_CANDIDATES
from . import app
from ._common import console, handle_errors, hold_lock, progress_bars, track, warn, warn_skips


@app.command("infer")
@handle_errors
def infer_cmd(
    image: Optional[Path] = typer.Argument(None, help="One image (with --detections and --camera or --K). "
                                                      "Leave out with --dataset."),
    detections: Optional[Path] = typer.Option(None, "--detections", help="Detections JSON in the BOP default "
                                              "form [{scene_id, image_id, category_id, score, bbox, time}]."),
    detector: Optional[Path] = typer.Option(None, "--detector", help="A detector run folder: detect first, "
                                            "instead of --detections (writes OUT/NAME_...detections.json)."),
    det_threshold: float = typer.Option(0.3, "--det-threshold", min=0.0, max=1.0,
                                        help="With --detector: keep detections scoring at least this."),
    max_detections: Optional[int] = typer.Option(None, "--max-detections", min=1, help="Keep only the N "
                                                 "best-scoring detections per image and object (as BOP's top-n); "
                                                 "default all. An image with more than 1000 detections gets a "
                                                 "warning."),
    model: Optional[Path] = typer.Option(None, "--model", help="A `cslpose train` run folder."),
    onnx: Optional[Path] = typer.Option(None, "--onnx", help="An `cslpose export` ONNX model instead of --model "
                                        "(needs onnxruntime: pip install 'cslpose\\[onnx]')."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="camera.json (BOP form) of the single image."),
    K_text: Optional[str] = typer.Option(None, "--K", help="Intrinsics fx,fy,cx,cy of the single image."),
    depth: Optional[Path] = typer.Option(None, "--depth", help="Depth PNG of the single image (enables depth fusion)."),
    depth_scale: float = typer.Option(1.0, "--depth-scale", help="mm per depth PNG unit (single image)."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="A BOP dataset folder: process a whole split."),
    split: str = typer.Option("test", "--split", help="Split of --dataset."),
    targets: Optional[Path] = typer.Option(None, "--targets", help="Only detections of these targets "
                                           "(e.g. DATASET/test_targets_bop19.json)."),
    use_depth: bool = typer.Option(False, "--use-depth", help="Split mode: fuse the split's depth images (RGB-D)."),
    from_maps: Optional[Path] = typer.Option(None, "--from-maps", help="Skip the network: decode the star/dash "
                                             "NPZ maps under this folder ([SPLIT/]SCENE/csl/*.npz)."),
    out: Path = typer.Option(Path("cslpose-out"), "--out", help="Output folder."),
    name: str = typer.Option("csl", "--name", help="Method name in the results file name (no '_')."),
    shard: Optional[str] = typer.Option(None, "--shard", help="K/N: process every N-th image of the split, starting "
                                        "at the K-th (1-based), for array jobs; see docs/formats.md to merge."),
    save_maps: bool = typer.Option(False, "--save-maps", help="Also write the predicted maps (encode NPZ schema)."),
    vis: bool = typer.Option(False, "--vis",
                             help="Write overlays (one per image): model contours at the estimated poses."),
    models: Optional[Path] = typer.Option(None, "--models", help="Models folder (PLYs + models_info.json) for ICP, "
                                          "the verification and --vis (default DATASET/models)."),
    refine: Optional[str] = typer.Option(None, "--refine", help="With depth: icp (place the part along its ray by the "
                                         "depth, then point-to-plane ICP against the depth pixels), place (the "
                                         "placement alone) or none (depth only in the PnP fusion). Default: icp "
                                         "with depth, none without."),
    hypotheses: Optional[int] = typer.Option(None, "--hypotheses", help="Pose hypotheses per detection (RANSAC's "
                                             "best distinct ones), each rendered and checked against the "
                                             "segmentation (and the depth); the best is kept. 1 = no check. "
                                             "Default: 5 (1 when no models are found: see --models)."),
    seg_threshold: float = typer.Option(0.75, "--seg-threshold", min=0.0, max=1.0,
                                        help="Segmentation probability for a pixel to count."),
    score_mode: str = typer.Option("auto", "--score", help="auto: the detection score times the verified pose's "
                                   "agreement with the image (the detection score alone with --hypotheses 1; with "
                                   "--categories pose: the category's probability); det: the detection score; "
                                   "det*conf: times the RANSAC inlier fraction."),
    no_uncertainty: bool = typer.Option(False, "--no-uncertainty", help="Unweighted refinement (ignore Omega)."),
    det_masks: bool = typer.Option(False, "--det-masks/--no-det-masks", help="Keep only pixels inside a "
                                   "detection's COCO RLE segmentation, where it has one (off: the network's own "
                                   "segmentation decides; coarse masks such as `cslpose detect`'s cost AR)."),
    device: Optional[str] = typer.Option(None, "--device", help="torch device (default: cuda when present, else cpu)."),
    threads: int = typer.Option(1, "--threads", min=0, help="torch CPU threads (0 = torch's default)."),
    strict: bool = typer.Option(False, "--strict", help="Split mode: fail (exit 1, nothing written) when an image "
                                "or depth cannot be used, instead of skipping it."),
    categories: str = typer.Option("detector", "--categories", help="detector: each detection keeps its category. "
                                   "pose: the boxes are merged across categories, and each takes the category (of "
                                   "the --candidates the detector gave it) that is most probable by what its pose "
                                   "network found: the verified pose's agreement with the image, the pixels it "
                                   "segmented, the inliers of PnP (and ICP), the detection score (docs/infer.md): "
                                   "one estimate per box. pose-all: as pose, and each box's other candidates with a "
                                   "pose follow its choice at their lower scores (for BOP scoring, which takes the "
                                   "best-scored estimates of each object in an image)."),
    candidates: int = typer.Option(DEFAULT_CANDIDATES, "--candidates", min=1, help="With --categories "
                                   "pose(-all): the detector's best categories of a box that are tried."),
) -> None:
    """Estimate 6-DoF poses from detections: crop, network, destar, RANSAC + weighted PnP, verified
    hypotheses; with depth also placement along the ray and ICP (docs/infer.md).

    [bold]One image:[/] cslpose infer img.png --detections dets.json --K fx,fy,cx,cy --model RUN

    [bold]A split:[/] cslpose infer --dataset DATA --split test --detections dets.json --model RUN

    [bold]Our detector:[/] cslpose infer img.png --detector DET_RUN --K fx,fy,cx,cy --model RUN (or with --dataset)

    [bold]Given maps:[/] cslpose infer --dataset DATA --split test --from-maps DATA

    Writes OUT/NAME_DATASET-SPLIT.csv (BOP results: the detection score, the time per image),
    OUT/NAME_DATASET-SPLIT.poses.json (every pose with its 6 x 6 covariance, and every skipped
    detection with its reason), and on request predicted maps and overlay PNGs. In split mode an
    image or depth that cannot be read, or of another size than camera.json, skips that image
    (recorded in the poses.json; --strict fails instead).
    """
    from ..infer.run import InferOptions, RunHooks, run_infer

    if "_" in name:
        raise FormatError(f"--name must not contain '_' (BOP results are METHOD_DATASET-SPLIT.csv), got {name!r}")
    if score_mode not in ("auto", "det", "det*conf"):
        raise FormatError(f"--score must be auto, det or det*conf, got {score_mode!r}")
    opt = InferOptions(out=out, name=name, image=image, detections=detections, detector=detector,
                       det_threshold=det_threshold, max_detections=max_detections, model=model, onnx=onnx,
                       camera=camera, K_text=K_text, depth=depth, depth_scale=depth_scale, dataset=dataset, split=split,
                       targets=targets, use_depth=use_depth, from_maps=from_maps, shard=shard, save_maps=save_maps,
                       vis=vis, models=models, refine=refine, hypotheses=hypotheses, seg_threshold=seg_threshold,
                       score_mode=score_mode, use_uncertainty=not no_uncertainty, det_masks=det_masks, device=device,
                       threads=threads, strict=strict, categories=categories, candidates=candidates)
    say = functools.partial(console.print, highlight=False)
    res = run_infer(opt, RunHooks(warn=warn, say=say, lock=hold_lock, track=track, image_bars=_image_bars))
    warn_skips([f"skipped scene {scene_id} image {im_id}: {reason}" for (scene_id, im_id), reason in res.bad_images],
               "more skipped images")
    warn_skips([f"skipped scene {s.scene_id} image {s.im_id} detection {s.det_index} (obj {s.obj_id}): {s.reason}"
                for s in res.skips if not s.image], f"more skipped detections (see {res.outputs.poses.name})")
    if res.bad_images:
        warn(f"{len(res.bad_images)} image(s) skipped, see {res.outputs.poses}")
    console.print(f"{res.count} poses, {len(res.skips)} skipped -> {res.outputs.csv}")
    if res.mean_ms:
        console.print("mean per detection: " + ", ".join(f"{k} {v:.1f} ms" for k, v in res.mean_ms.items()))


class _Bars:
    """A split's bars: the images, and a second one following an image inferred in parts."""

    def __init__(self, bars, total: int):
        self.bars, self.images, self.parts = bars, bars.add_task("inferring", total=total), []

    def part(self, done: int, total: int) -> None:
        if not self.parts:
            self.parts.append(self.bars.add_task("  detections of this image", total=total))
        self.bars.update(self.parts[0], completed=done)

    def image_done(self) -> None:
        if self.parts:
            self.bars.remove_task(self.parts.pop())
        self.bars.advance(self.images)


@contextlib.contextmanager
def _image_bars(total: int):
    with progress_bars() as bars:
        yield _Bars(bars, total)
