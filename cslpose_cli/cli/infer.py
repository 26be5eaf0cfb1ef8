"""``cslpose infer``: detections -> poses, for one image or a whole BOP split."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer

from .. import bop
from ..errors import FormatError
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
                                        "(needs onnxruntime: pip install 'cslpose[onnx]')."),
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
                                   "agreement with the image (the detection score alone with --hypotheses 1); "
                                   "det: the detection score; det*conf: times the RANSAC inlier fraction."),
    no_uncertainty: bool = typer.Option(False, "--no-uncertainty", help="Unweighted refinement (ignore Omega)."),
    det_masks: bool = typer.Option(False, "--det-masks/--no-det-masks", help="Keep only pixels inside a "
                                   "detection's COCO RLE segmentation, where it has one (off: the network's own "
                                   "segmentation decides; coarse masks such as `cslpose detect`'s cost AR)."),
    device: Optional[str] = typer.Option(None, "--device", help="torch device (default: cuda when present, else cpu)."),
    threads: int = typer.Option(1, "--threads", min=0, help="torch CPU threads (0 = torch's default)."),
    strict: bool = typer.Option(False, "--strict", help="Split mode: fail (exit 1, nothing written) when an image "
                                "or depth cannot be used, instead of skipping it."),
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
    from .. import infer as core
    from ..render.jobs import parse_shard

    if "_" in name:
        raise FormatError(f"--name must not contain '_' (BOP results are METHOD_DATASET-SPLIT.csv), got {name!r}")
    if score_mode not in ("auto", "det", "det*conf"):
        raise FormatError(f"--score must be auto, det or det*conf, got {score_mode!r}")
    models_dir = models if models is not None else dataset / "models" if dataset is not None else None
    mode, k, clouds, why = core.refinement_plan(refine, hypotheses, use_depth or depth is not None, models_dir)
    if why:
        warn(why)
    cfg = core.InferConfig(seg_threshold=seg_threshold, score_mode=score_mode, use_uncertainty=not no_uncertainty,
                           use_det_masks=det_masks, refine=mode, hypotheses=k)
    shard_kn = parse_shard(shard) if shard else None
    progress = None

    if from_maps is not None:
        if dataset is None:
            raise FormatError("--from-maps needs --dataset (for the cameras)")
        results = track(core.infer_from_maps(from_maps, dataset, split, cfg, use_depth=use_depth, shard=shard_kn,
                                             clouds=clouds), "decoding maps")
        stem = core.results_name(dataset, split, name)[:-4]
    else:
        if (detections is None) == (detector is None):
            raise FormatError("give --detections DETS.json (BOP default-detection JSON) or --detector DET_RUN")
        if detections is not None:
            dets = bop.read_detections(detections)
        else:
            predictor = core.NetworkPredictor(model, onnx=onnx, device=device, threads=threads)
            dets = _detect_first(detector, set(predictor.obj_ids), image, dataset, split, det_threshold, device,
                                 out, name)
        if dataset is not None:
            tg = bop.read_targets(targets) if targets is not None else None
            jobs = core.split_jobs(dataset, split, dets, use_depth=use_depth, targets=tg, shard=shard_kn,
                                   max_per_object=max_detections)
            stem = core.results_name(dataset, split, name)[:-4]
        elif image is not None:
            if (camera is None) == (K_text is None):
                raise FormatError("give exactly one of --camera K.json or --K fx,fy,cx,cy for a single image")
            K = bop.read_camera(camera).K if camera is not None else bop.parse_intrinsics(K_text)
            jobs = [core.ImageJob(0, 0, image, core.check_camera(K, str(camera or "--K")), depth, depth_scale,
                                  core.top_detections(dets, max_detections))]
            stem = f"{name}_{image.stem.replace('_', '-')}-image"
        else:
            raise FormatError("give an IMAGE or --dataset DATASET (see cslpose infer --help)")
        del dets  # the jobs hold what is needed
        crowded = [j for j in jobs if len(j.detections) > core.CROWDED_IMAGE]
        if crowded:
            top = max(crowded, key=lambda j: len(j.detections))
            warn(f"{len(crowded)} image(s) with more than {core.CROWDED_IMAGE} detections (scene {top.scene_id} image "
                 f"{top.im_id}: {len(top.detections)}); BOP's default detections carry at most a few hundred per "
                 "image: --max-detections N keeps the N best per image and object")
    if shard_kn is not None:
        stem += f"_shard{shard_kn[0]}of{shard_kn[1]}"
    hold_lock(out / f".{stem}.lock", "these results")  # before the network loads: a second process stops at once
    if from_maps is None:
        if detections is not None:  # after the cheap checks
            predictor = core.NetworkPredictor(model, onnx=onnx, device=device, threads=threads)
        maps_writer = _maps_writer(out / "maps" / split, predictor) if save_maps else None
        if dataset is not None:  # a split: finished images go to a progress file, a rerun continues
            from ..resume import ProgressLog, fingerprint

            key = fingerprint(detections, detector, det_threshold, model, onnx, str(dataset.resolve()), split, targets,
                              use_depth, shard_kn, cfg, save_maps, max_detections)
            progress = ProgressLog(out / f"{stem}.progress.jsonl", key)
            if progress.restarted:
                warn(f"{progress.path}: from a run with other inputs; starting afresh")
            elif progress.done or progress.unfinished:
                console.print(f"resuming: {len(progress.done)} of {len(jobs)} images done before" +
                              (f", {progress.unfinished} in part" if progress.unfinished else ""), highlight=False)
            todo = [j for j in jobs if (j.scene_id, j.im_id) not in progress.done]

            def infer_one(job):
                return core.infer_image(job, predictor, cfg, save_maps=maps_writer(job) if maps_writer else None,
                                        skip_unreadable=True, clouds=clouds)

            with progress_bars() as bars:  # a second bar follows an image inferred in parts
                images, parts = bars.add_task("inferring", total=len(todo)), []

                def on_part(done: int, total: int) -> None:
                    if not parts:
                        parts.append(bars.add_task("  detections of this image", total=total))
                    bars.update(parts[0], completed=done)

                for job in todo:
                    progress.run_image(job, infer_one, on_part=on_part)
                    if parts:
                        bars.remove_task(parts.pop())
                    bars.advance(images)
            results = (progress.get(j.scene_id, j.im_id) for j in jobs)  # read back one image at a time
        else:
            results = (core.infer_image(job, predictor, cfg, save_maps=maps_writer(job) if maps_writer else None,
                                        clouds=clouds) for job in jobs)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / f"{stem}.csv"
    writer = core.ResultsWriter(csv_path, out / f"{stem}.poses.json", keep=vis)
    try:
        for ests_i, skips_i in results:
            writer.add(ests_i, skips_i)
    except BaseException:
        writer.abort()
        raise
    skips = writer.skips
    bad_images = sorted({(s.scene_id, s.im_id): s.reason for s in skips if s.image}.items())
    if bad_images and strict:
        writer.abort()
        if progress is not None:
            progress.remove()
        (scene_id, im_id), reason = bad_images[0]
        raise FormatError(f"{len(bad_images)} image(s) could not be used (--strict); first: scene {scene_id} "
                          f"image {im_id}: {reason}")
    writer.commit()
    if progress is not None:
        progress.remove()  # the outputs are complete
    ests = writer.kept
    if vis:
        bad = dict(bad_images)
        shown = [(j.scene_id, j.im_id) for j in jobs if (j.scene_id, j.im_id) not in bad]
        if dataset is not None:
            cams = core.SplitCameras(dataset, split)

            def camera_of(scene_id: int, im_id: int) -> np.ndarray:
                return cams.get(scene_id, im_id, "the estimates").K

            def image_of(scene_id: int, im_id: int) -> Path:
                p = bop.image_path(dataset, split, scene_id, im_id, "rgb")
                return p if p.exists() else bop.image_path(dataset, split, scene_id, im_id, "gray")

            _write_overlays(out / "vis", shown, ests, models or dataset / "models", image_of, camera_of)
        elif models is None:
            warn("--vis needs --models DIR for a single image; no overlays written")
        else:
            _write_overlays(out / "vis", shown, ests, models, lambda s, i: image, lambda s, i: jobs[0].K)
    warn_skips([f"skipped scene {scene_id} image {im_id}: {reason}" for (scene_id, im_id), reason in bad_images],
               "more skipped images")
    warn_skips([f"skipped scene {s.scene_id} image {s.im_id} detection {s.det_index} (obj {s.obj_id}): {s.reason}"
                for s in skips if not s.image], f"more skipped detections (see {stem}.poses.json)")
    if bad_images:
        warn(f"{len(bad_images)} image(s) skipped, see {out / (stem + '.poses.json')}")
    mean_ms = writer.mean_ms()
    console.print(f"{writer.count} poses, {len(skips)} skipped -> {csv_path}")
    if mean_ms:
        console.print("mean per detection: " + ", ".join(f"{k} {v:.1f} ms" for k, v in mean_ms.items()))


def _detect_first(detector: Path, served: set[int], image: Optional[Path], dataset: Optional[Path], split: str,
                  threshold: float, device: Optional[str], out: Path, name: str) -> list[bop.Detection]:
    """Run the detector on the image or split (only the pose run's objects) and keep its detections
    in OUT beside the results (NAME_DATASET-SPLIT.detections.json, or NAME_IMAGE-image.detections.json)."""
    from ..detect.run import load_detector
    from .detect import run_detector, write_skipped

    det = load_detector(detector, device)
    objects = served & set(det.categories)
    if not objects:
        raise FormatError(f"the detector knows objects {det.categories}, the pose run {sorted(served)}: none in common",
                          path=detector)
    dets, skipped = run_detector(det, image=image, dataset=dataset, split=split, threshold=threshold, top_k=100,
                                 objects=objects)
    from .. import infer as core

    stem = core.results_name(dataset, split, name)[:-4] if dataset is not None else \
        f"{name}_{image.stem.replace('_', '-')}-image" if image is not None else name
    path = out / f"{stem}.detections.json"
    out.mkdir(parents=True, exist_ok=True)
    write_skipped(path, skipped, strict=False)
    bop.write_detections(path, dets)
    console.print(f"{len(dets)} detections -> {path}", highlight=False)
    return dets


def _maps_writer(root: Path, predictor):
    """A per-image callback writing each detection's predicted maps in the encode NPZ schema
    (bbox = the output grid's box in image pixels, rounded; maps at the output resolution)."""
    from .. import maps

    def for_job(job):
        def write(k: int, det: bop.Detection, out: dict, uv: np.ndarray) -> None:
            if "star" not in out:
                return
            x0, y0 = int(round(uv[0, 0, 0])), int(round(uv[0, 0, 1]))
            n = uv.shape[0]
            mask = out["seg"][0] > 0.5
            m = maps.EncodedMaps(det.obj_id, np.array([x0, y0, n, n]), mask, np.moveaxis(out["star"], 0, -1),
                                 np.moveaxis(out["dash"], 0, -1), predictor.symmetry(det.obj_id))
            path = root / f"{job.scene_id:06d}" / "csl" / f"{job.im_id:06d}_{k:06d}.npz"
            maps.write_encoded(path, m)
        return write
    return for_job


def _write_overlays(folder: Path, images, ests, models: Path, image_of, camera_of) -> None:
    """One PNG per image of ``images`` ((scene_id, im_id) pairs): the image with the model's silhouette
    contour at each estimated pose (none drawn where no detection gave a pose).

    image_of(scene_id, im_id) -> image path; camera_of(scene_id, im_id) -> K (3, 3).
    """
    from ..render.jobs import load_models
    from ..render.renderer import Renderer
    from ..vis import color_of, draw_masks

    loaded = load_models(models)
    by_image: dict[tuple[int, int], list] = {key: [] for key in images}
    for e in ests:
        by_image.setdefault((e.scene_id, e.im_id), []).append(e)
    renderer = None
    try:
        for (scene_id, im_id), group in track(sorted(by_image.items()), "overlays"):
            img = bop.read_image(image_of(scene_id, im_id))
            H, W = img.shape[:2]
            if renderer is None or (renderer.width, renderer.height) != (W, H):
                if renderer is not None:
                    renderer.close()
                renderer = Renderer(W, H)
                for obj_id, m in loaded.items():
                    renderer.add_model(obj_id, m.mesh)
            K = camera_of(scene_id, im_id)
            shown = [e for e in group if e.obj_id in loaded]
            masks = [renderer.render_depth(e.obj_id, K, e.R, e.t) > 0 for e in shown]
            labels = [f"obj {e.obj_id} {e.score:.2f}" for e in shown]
            overlay = draw_masks(img, masks, labels, [color_of(e.obj_id) for e in shown], fill=0.15)
            bop.write_image(folder / f"{scene_id:06d}_{im_id:06d}.png", overlay)
    finally:
        if renderer is not None:
            renderer.close()
