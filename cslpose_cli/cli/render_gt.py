"""``cslpose render-gt``: BOP ground truth from CAD models (synthesis) or for an existing dataset."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from ..errors import ConfigError, FormatError
from . import app
from ._common import console, handle_errors, hold_lock, shard_tag, track, warn, warn_skips
from .models import parse_id_list


def _range(text: str, option: str, cast=float) -> tuple:
    """``"3-6"`` or ``"5"`` -> (lo, hi)."""
    try:
        parts = [cast(v) for v in text.split("-")] if "-" in text.strip("-") else [cast(text)] * 2
    except ValueError:
        raise ConfigError(f"expected a number or a range LO-HI, got {text!r}", entry=option) from None
    if len(parts) != 2 or parts[0] > parts[1]:
        raise ConfigError(f"expected LO-HI with LO <= HI, got {text!r}", entry=option)
    return tuple(parts)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"expected WIDTHxHEIGHT such as 720x540, got {text!r}", entry="--size") from None
    return w, h


@app.command("render-gt")
@handle_errors
def render_gt_cmd(
    models_dir: Optional[Path] = typer.Argument(None, help="Models folder (PLYs in mm + models_info.json) to "
                                                "synthesise training images from."),
    out: Optional[Path] = typer.Option(None, "--out", help="Dataset folder to write the synthetic split into."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="Instead: complete this existing BOP dataset."),
    split: Optional[str] = typer.Option(None, "--split", help="Split name (synthesis default: train_synth; "
                                        "required with --dataset)."),
    images: int = typer.Option(1000, "--images", "-n", help="Synthesis: number of images."),
    size: str = typer.Option("720x540", "--size", help="Synthesis: image size WIDTHxHEIGHT."),
    K: Optional[str] = typer.Option(None, "--K", help="Synthesis: intrinsics fx,fy,cx,cy (default: a T-LESS-like "
                                    "focal length, centred)."),
    objects: Optional[str] = typer.Option(None, "--objects", help="Synthesis: comma-separated obj_ids (default all)."),
    per_image: str = typer.Option("3-6", "--objects-per-image", help="Synthesis: objects per image, LO-HI."),
    clutter: str = typer.Option("1-4", "--clutter", help="Synthesis: distractor shapes per image, LO-HI."),
    distance: str = typer.Option("450-850", "--distance", help="Synthesis: camera-object distance range, mm."),
    per_scene: int = typer.Option(200, "--images-per-scene", help="Synthesis: images per scene folder."),
    seed: int = typer.Option(0, "--seed", help="Synthesis: random seed (the output is a function of it)."),
    models: Optional[Path] = typer.Option(None, "--models", help="--dataset mode: models folder (default "
                                          "DATASET/models; for T-LESS's toolkit figures use models_cad)."),
    camera: Optional[Path] = typer.Option(None, "--camera", help="--dataset mode: camera file with the image size "
                                          "(default DATASET/camera.json, else the first image's size)."),
    obj_coords: bool = typer.Option(True, "--obj-coords/--no-obj-coords", help="Write object-coordinate maps."),
    targets: Optional[bool] = typer.Option(None, "--targets/--no-targets", help="--dataset mode: write "
                                           "test_targets_bop19.json (default: for test* splits, when missing)."),
    pixel_convention: str = typer.Option("opencv", "--pixel-convention", help="Masks and scene_gt_info: 'opencv' "
                                         "(exact) or 'bop' (the BOP toolkit's renderer, half a pixel up-left)."),
    depth_noise: str = typer.Option("none", "--depth-noise", help="Synthesis: sensor noise of the written depth: "
                                    "none (exact) or primesense (a structured-light sensor like T-LESS's: noise "
                                    "growing with distance, quantised, holes at edges and grazing surfaces; "
                                    "masks and GT stay exact)."),
    delta: float = typer.Option(15.0, "--delta", help="Visibility tolerance, mm (BOP: 15; 5 for PBR 2020, ITODD)."),
    workers: int = typer.Option(0, "--workers", "-j", help="Worker processes (0 = one per core)."),
    shard: Optional[str] = typer.Option(None, "--shard", help="K/N: only every N-th scene, starting with the K-th "
                                        "(1-based), for cluster array jobs; together identical to one run."),
    overview: int = typer.Option(0, "--overview", help="Write N overview PNGs (image, mask contours, object ids) "
                                 "to SPLIT/overview/."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs (default: keep them and "
                                   "resume)."),
    strict: bool = typer.Option(False, "--strict", help="--dataset mode: stop at an image whose files cannot be used "
                                "(default: skip it and record it in SPLIT/render_skipped.json)."),
) -> None:
    """Render BOP ground truth: synthesise a training split, or complete an existing dataset.

    Synthesis, MODELS_DIR --out DATASET: random objects and poses, occlusion, clutter, backgrounds, light, grey shading.

    It writes rgb/, depth/, mask/, mask_visib/, obj_coords/ and the scene JSON files; same --seed, same files; rerun to resume.

    Dataset, --dataset DATASET --split SPLIT: writes the missing masks, scene_gt_info, obj_coords, test targets (BOP rules).
    An image whose depth or rgb file is unreadable, missing or of another size than the camera is skipped (no outputs,
    no scene_gt_info entry or targets) and listed in SPLIT/render_skipped.json; rerun after fixing it.

    Object coordinates are exact in OpenCV's convention; --pixel-convention (opencv or bop) applies to the BOP files.
    """
    from .. import batch

    n_workers = workers if workers > 0 else batch.default_workers()
    shard_kn = batch.parse_shard(shard)
    if dataset is not None:
        if models_dir is not None or out is not None:
            raise ConfigError("use either MODELS_DIR --out DATASET (synthesis) or --dataset DATASET --split SPLIT")
        if split is None:
            raise ConfigError("--dataset needs --split (e.g. test, train_pbr)", entry="--split")
        from ..render.dataset_gt import plan_dataset

        t0 = time.perf_counter()
        plan = plan_dataset(dataset, split, models_dir=models, delta=delta, pixel_convention=pixel_convention,
                            obj_coords=obj_coords, targets=targets, overwrite=overwrite, shard=shard_kn,
                            camera=camera, strict=strict)
        return _complete_dataset(plan, shard_kn, n_workers, overview, t0)
    if models_dir is None or out is None:
        raise ConfigError("give MODELS_DIR and --out DATASET (synthesis) or --dataset DATASET --split SPLIT")
    from ..render.synth import DEFAULT_SPLIT, SynthConfig

    t0 = time.perf_counter()
    width, height = _size(size)
    cfg = SynthConfig(n_images=images, width=width, height=height, K=_K_list(K),
                      obj_ids=parse_id_list(objects, "--objects") if objects else None, seed=seed,
                      images_per_scene=per_scene, objects_per_image=_range(per_image, "--objects-per-image", int),
                      clutter_per_image=_range(clutter, "--clutter", int), distance=_range(distance, "--distance"),
                      delta=delta, pixel_convention=pixel_convention, depth_noise=depth_noise)
    _synthesise(models_dir, out, split or DEFAULT_SPLIT, cfg, shard_kn, n_workers, overview, overwrite, t0)


def _K_list(text: Optional[str]) -> Optional[list[float]]:
    """``--K fx,fy,cx,cy`` -> [fx, fy, cx, cy] (None when not given)."""
    if text is None:
        return None
    from ..bop import parse_intrinsics

    Km = parse_intrinsics(text)
    return [Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]]


def _lock(dataset: Path, split: str, shard_kn: tuple[int, int]) -> None:
    hold_lock(dataset / f".{split}.render-gt{shard_tag(shard_kn)}.lock", f"split {split}")


def _complete_dataset(plan, shard_kn: tuple[int, int], n_workers: int, overview: int, t0: float) -> None:
    """--dataset mode: run ``render.dataset_gt``'s plan, report the skipped images and what was written."""
    from ..render.dataset_gt import SKIPPED_NAME, TARGETS_NAME, run_dataset, write_overviews

    dataset, split = plan.dataset, plan.split
    _lock(dataset, split, shard_kn)
    n = len(plan.jobs)
    for _ in track(run_dataset(plan, n_workers), f"completing {dataset / split}", total=n):
        pass
    dt = time.perf_counter() - t0
    bad = plan.bad_images
    warn_skips([f"skipped scene {r['scene_id']} image {r['im_id']}: {r['path']}: {r['reason']}" for r in bad])
    if bad:
        warn(f"{len(bad)} image(s) skipped, see {dataset / split / SKIPPED_NAME}")
        if len(bad) == n:
            raise FormatError(f"none of the {n} image(s) could be used (first: {bad[0]['reason']})",
                              path=bad[0]["path"])
    console.print(f"{n - len(bad)} images completed, {plan.already_complete} already complete; scene_gt_info.json written for "
                  f"{len(plan.scenes_info)} scenes" + (f"; {dataset / TARGETS_NAME} written" if plan.targets_written
                                                       else "; test targets wait for the other shards"
                                                       if plan.write_targets else "") + f" ({dt:.1f} s, {n / max(dt, 1e-9):.1f} images/s)")
    if overview > 0:
        pics = write_overviews(dataset, split, overview)
        console.print(f"{len(pics)} overviews in {dataset / split / 'overview'}")


def _synthesise(models_dir: Path, out: Path, name: str, cfg, shard_kn: tuple[int, int], n_workers: int,
                overview: int, overwrite: bool, t0: float) -> None:
    """Synthesis mode: plan and render split ``name`` of ``out`` (``render.synth``), report what was done."""
    from ..render.synth import plan_synthesis, run_synthesis

    _lock(out, name, shard_kn)
    plan = plan_synthesis(models_dir, out, cfg, split=name, shard=shard_kn, overview=overview, overwrite=overwrite)
    n = len(plan.jobs)
    for _ in track(run_synthesis(plan, n_workers), f"rendering {out / name}", total=n):
        pass
    dt = time.perf_counter() - t0
    console.print(f"{n} images rendered, {plan.done} already done, {len(plan.scenes)} scenes in {out / name} "
                  f"({dt:.1f} s, {n / max(dt, 1e-9):.1f} images/s)" +
                  (f"; overviews in {out / name / 'overview'}" if overview else ""))
