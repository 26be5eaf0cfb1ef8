"""One ``cslpose infer`` run: its parsed flags in, the results files out (docs/infer.md).

:func:`run_infer` does all the command does between parsing its flags and printing its summary:
the refinement plan, the detections (read from a file, or found by the detector first), the jobs
of a split or of one image, the output lock, the network, a split's progress file (a rerun
continues where a killed one stopped), the BOP results CSV and poses.json (both written to
temporary files and renamed at the end), and on request the predicted maps and the overlays.
``--from-maps`` decodes given maps instead of running a network. Every output is named by
:class:`~.results.InferOutputs`.

The run talks to its caller through :class:`RunHooks` (the CLI gives rich's console, bars and its
output locks; the defaults are silent).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ContextManager, Iterable, Iterator, Optional, Protocol

import numpy as np

from .. import bop
from ..errors import ConfigError, FormatError
from .categories import CATEGORY_MODES, DEFAULT_CANDIDATES, merge_categories
from .decode import InferConfig, refinement_plan
from .jobs import CROWDED_IMAGE, ImageJob, SplitCameras, check_camera, split_jobs, top_detections
from .pipeline import infer_from_maps, infer_image
from .predictor import NetworkPredictor
from .results import Estimate, InferOutputs, ResultsWriter, Skip


@dataclass
class InferOptions:
    """The flags of ``cslpose infer`` (its --help tells each one), as given: None where not given.

    image, detections, detector, model, onnx, camera, depth, dataset, targets, from_maps, models:
    paths; K_text: "fx,fy,cx,cy"; shard: "K/N"; det_threshold, seg_threshold in [0, 1];
    depth_scale: mm per depth PNG unit; refine, hypotheses: see ``decode.refinement_plan``;
    categories: one of ``categories.CATEGORY_MODES`` ("pose": each box's category is chosen by the
    pose networks among its ``candidates`` best, :mod:`.categories`; "pose-all": the other
    candidates' estimates follow).
    """

    out: Path = Path("cslpose-out")
    name: str = "csl"
    image: Optional[Path] = None
    detections: Optional[Path] = None
    detector: Optional[Path] = None
    det_threshold: float = 0.3
    max_detections: Optional[int] = None
    model: Optional[Path] = None
    onnx: Optional[Path] = None
    camera: Optional[Path] = None
    K_text: Optional[str] = None
    depth: Optional[Path] = None
    depth_scale: float = 1.0
    dataset: Optional[Path] = None
    split: str = "test"
    targets: Optional[Path] = None
    use_depth: bool = False
    from_maps: Optional[Path] = None
    shard: Optional[str] = None
    save_maps: bool = False
    vis: bool = False
    models: Optional[Path] = None
    refine: Optional[str] = None
    hypotheses: Optional[int] = None
    seg_threshold: float = 0.75
    score_mode: str = "auto"
    use_uncertainty: bool = True
    det_masks: bool = False
    device: Optional[str] = None
    threads: int = 1
    strict: bool = False
    categories: str = "detector"
    candidates: int = DEFAULT_CANDIDATES


class ImageBars(Protocol):
    """The progress of a split's images: one finished, and the detections done of an image inferred
    in parts (``resume.PART_SIZE``)."""

    def image_done(self) -> None: ...

    def part(self, done: int, total: int) -> None: ...


class _NoBars:
    def image_done(self) -> None:
        pass

    def part(self, done: int, total: int) -> None:
        pass


def _quiet(message: str) -> None:
    pass


def _no_lock(path: Path, what: str) -> None:
    pass


def _plain(items: Iterable, description: str, total: int | None = None) -> Iterator:
    return iter(items)


@dataclass
class RunHooks:
    """How a run reports: warn / say a line (stderr / stdout), lock(path, what) an output until the
    caller ends (``fileio.output_lock``), track(items, description, total) an iteration with a
    bar, image_bars(total) a context holding :class:`ImageBars` for a split's images."""

    warn: Callable[[str], None] = _quiet
    say: Callable[[str], None] = _quiet
    lock: Callable[[Path, str], None] = _no_lock
    track: Callable[..., Iterator] = _plain
    image_bars: Callable[[int], ContextManager[ImageBars]] = field(
        default=lambda total: contextlib.nullcontext(_NoBars()))


@dataclass
class InferResult:
    """What a run wrote: its outputs, the number of poses, every skipped detection (``Skip``;
    ``image`` set for a skipped image), the skipped images ((scene_id, im_id), reason) sorted, and
    the mean time per detection of each stage (ms, ``ResultsWriter.mean_ms``)."""

    outputs: InferOutputs
    count: int
    skips: list[Skip]
    bad_images: list[tuple[tuple[int, int], str]]
    mean_ms: dict[str, float]


def run_infer(opt: InferOptions, hooks: RunHooks | None = None) -> InferResult:
    """Run ``cslpose infer`` with ``opt`` (``--name`` and ``--score`` already checked): write the
    results CSV and poses.json (and the maps, overlays, the detector's detections on request).

    The output lock is taken before the network loads, so a second process on the same outputs
    stops at once. With ``opt.strict`` a skipped image is a FormatError and nothing is written.
    Raises the project's errors (FormatError, ConfigError, WriteError) with their one-line messages.
    """
    from ..batch import parse_shard

    hooks = hooks or RunHooks()
    models_dir = opt.models if opt.models is not None else opt.dataset / "models" if opt.dataset is not None else None
    mode, k, clouds, why = refinement_plan(opt.refine, opt.hypotheses, opt.use_depth or opt.depth is not None,
                                                models_dir)
    if why:
        hooks.warn(why)
    if opt.categories not in CATEGORY_MODES:
        raise ConfigError(f"--categories must be one of {', '.join(CATEGORY_MODES)}, got {opt.categories!r}")
    if opt.categories != "detector" and (k == 1 or clouds is None or opt.from_maps is not None):
        raise ConfigError(f"--categories {opt.categories} verifies each candidate's pose against the image: it "
                          "needs the network (not --from-maps), the objects' models (--models DIR) and "
                          "--hypotheses > 1")
    cfg = InferConfig(seg_threshold=opt.seg_threshold, score_mode=opt.score_mode,
                           use_uncertainty=opt.use_uncertainty, use_det_masks=opt.det_masks, refine=mode, hypotheses=k,
                           all_candidates=opt.categories == "pose-all")
    shard = parse_shard(opt.shard) if opt.shard else None
    outputs = InferOutputs.of(opt.out, opt.name, dataset=opt.dataset, split=opt.split, image=opt.image,
                                   shard=shard)
    jobs: list[ImageJob] | None = None
    progress = predictor = None
    if opt.from_maps is not None:
        if opt.dataset is None:
            raise FormatError("--from-maps needs --dataset (for the cameras)")
        results = hooks.track(infer_from_maps(opt.from_maps, opt.dataset, opt.split, cfg, use_depth=opt.use_depth,
                                                   shard=shard, clouds=clouds), "decoding maps")
        hooks.lock(outputs.lock, "these results")
    else:
        if (opt.detections is None) == (opt.detector is None):
            raise FormatError("give --detections DETS.json (BOP default-detection JSON) or --detector DET_RUN")
        if opt.detector is not None:
            predictor = _predictor(opt)
        jobs = plan_jobs(opt, shard, _detections(opt, predictor, outputs, hooks), hooks)
        hooks.lock(outputs.lock, "these results")  # before the network loads: a second process stops at once
        if predictor is None:  # after the cheap checks
            predictor = _predictor(opt)
        if opt.categories != "detector":
            for job in jobs:
                job.detections, job.candidates = merge_categories(job.detections, set(predictor.obj_ids),
                                                                  top=opt.candidates)
        maps = maps_writer(outputs.maps, predictor) if opt.save_maps else None
        if opt.dataset is not None:  # a split: finished images go to a progress file, a rerun continues
            progress, results = _split_results(opt, cfg, shard, outputs, jobs, predictor, maps, clouds, hooks)
        else:
            results = (infer_image(job, predictor, cfg, save_maps=maps(job) if maps else None, clouds=clouds)
                       for job in jobs)
    writer = write_results(outputs, results, keep=opt.vis)
    bad_images = sorted({(s.scene_id, s.im_id): s.reason for s in writer.skips if s.image}.items())
    if bad_images and opt.strict:
        writer.abort()
        if progress is not None:
            progress.remove()
        (scene_id, im_id), reason = bad_images[0]
        raise FormatError(f"{len(bad_images)} image(s) could not be used (--strict); first: scene {scene_id} "
                          f"image {im_id}: {reason}")
    writer.commit()
    if progress is not None:
        progress.remove()  # the outputs are complete
    if opt.vis:
        _overlays(opt, outputs, jobs, writer.kept, dict(bad_images), hooks)
    return InferResult(outputs, writer.count, writer.skips, bad_images, writer.mean_ms())


def _predictor(opt: InferOptions) -> NetworkPredictor:
    return NetworkPredictor(opt.model, onnx=opt.onnx, device=opt.device, threads=opt.threads)


def _detections(opt: InferOptions, predictor: NetworkPredictor | None, outputs: InferOutputs,
                hooks: RunHooks) -> list[bop.Detection]:
    """``--detections``' file, or what the detector finds (for the objects ``predictor`` serves)."""
    if opt.detections is not None:
        return bop.read_detections(opt.detections)
    return detect_first(opt.detector, set(predictor.obj_ids), image=opt.image, dataset=opt.dataset, split=opt.split,
                        threshold=opt.det_threshold, device=opt.device, path=outputs.detections, hooks=hooks)


def plan_jobs(opt: InferOptions, shard: tuple[int, int] | None, dets: list[bop.Detection],
              hooks: RunHooks) -> list[ImageJob]:
    """The images to infer: the split's that have detections (``jobs.split_jobs``: ``--targets``,
    ``--shard``, ``--max-detections``), else the one image with its camera (``--camera`` or ``--K``)
    and depth. Warns about images with more than ``jobs.CROWDED_IMAGE`` detections."""
    if opt.dataset is not None:
        tg = bop.read_targets(opt.targets) if opt.targets is not None else None
        jobs = split_jobs(opt.dataset, opt.split, dets, use_depth=opt.use_depth, targets=tg, shard=shard,
                               max_per_object=opt.max_detections)
    elif opt.image is not None:
        if (opt.camera is None) == (opt.K_text is None):
            raise FormatError("give exactly one of --camera K.json or --K fx,fy,cx,cy for a single image")
        K = bop.read_camera(opt.camera).K if opt.camera is not None else bop.parse_intrinsics(opt.K_text)
        jobs = [ImageJob(0, 0, opt.image, check_camera(K, str(opt.camera or "--K")), opt.depth,
                              opt.depth_scale, top_detections(dets, opt.max_detections))]
    else:
        raise FormatError("give an IMAGE or --dataset DATASET (see cslpose infer --help)")
    crowded = [j for j in jobs if len(j.detections) > CROWDED_IMAGE]
    if crowded:
        top = max(crowded, key=lambda j: len(j.detections))
        hooks.warn(f"{len(crowded)} image(s) with more than {CROWDED_IMAGE} detections (scene {top.scene_id} "
                   f"image {top.im_id}: {len(top.detections)}); BOP's default detections carry at most a few hundred "
                   "per image: --max-detections N keeps the N best per image and object")
    return jobs


def detect_first(detector: Path, served: set[int], *, image: Path | None, dataset: Path | None, split: str,
                 threshold: float, device: str | None, path: Path, hooks: RunHooks) -> list[bop.Detection]:
    """Run the detector on the image or split (only the pose run's objects ``served``; at most 100
    per image) and keep its detections in ``path`` (``InferOutputs.detections``), the skipped
    images beside them. FormatError when the detector and the pose run share no object."""
    from ..detect.run import load_detector, record_skipped, run_detector

    det = load_detector(detector, device)
    objects = served & set(det.categories)
    if not objects:
        raise FormatError(f"the detector knows objects {det.categories}, the pose run {sorted(served)}: none in common",
                          path=detector)
    dets, skipped = run_detector(det, image=image, dataset=dataset, split=split, threshold=threshold, top_k=100,
                                 objects=objects, track=hooks.track)
    path.parent.mkdir(parents=True, exist_ok=True)
    record_skipped(path, skipped, False, hooks.warn)
    bop.write_detections(path, dets)
    hooks.say(f"{len(dets)} detections -> {path}")
    return dets


def _split_results(opt: InferOptions, cfg: InferConfig, shard, outputs: InferOutputs,
                   jobs: list[ImageJob], predictor, maps, clouds, hooks: RunHooks):
    """Infer a split's images not in its progress file, recording each; returns (the progress file,
    every image's results read back from it one at a time, in the order of ``jobs``)."""
    from .progress import ProgressLog, fingerprint

    key = fingerprint(opt.detections, opt.detector, opt.det_threshold, opt.model, opt.onnx,
                      str(opt.dataset.resolve()), opt.split, opt.targets, opt.use_depth, shard, cfg, opt.save_maps,
                      opt.max_detections, *((opt.categories, opt.candidates) if opt.categories != "detector" else ()))
    progress = ProgressLog(outputs.progress, key)
    if progress.restarted:
        hooks.warn(f"{progress.path}: from a run with other inputs; starting afresh")
    elif progress.done or progress.unfinished:
        hooks.say(f"resuming: {len(progress.done)} of {len(jobs)} images done before" +
                  (f", {progress.unfinished} in part" if progress.unfinished else ""))
    todo = [j for j in jobs if (j.scene_id, j.im_id) not in progress.done]

    def infer_one(job):
        return infer_image(job, predictor, cfg, save_maps=maps(job) if maps else None, skip_unreadable=True,
                                clouds=clouds)

    with hooks.image_bars(len(todo)) as bars:
        for job in todo:
            progress.run_image(job, infer_one, on_part=bars.part)
            bars.image_done()
    return progress, (progress.get(j.scene_id, j.im_id) for j in jobs)


def write_results(outputs: InferOutputs, results: Iterable[tuple[list[Estimate], list[Skip]]], *,
                  keep: bool = False) -> ResultsWriter:
    """Stream ``results`` (per image: estimates, skips) into the results CSV and poses.json of
    ``outputs``, not yet renamed into place: the caller commits or aborts the returned writer (an
    error on the way aborts it here). ``keep``: keep the estimates in memory (for overlays)."""
    outputs.folder.mkdir(parents=True, exist_ok=True)
    writer = ResultsWriter(outputs.csv, outputs.poses, keep=keep)
    try:
        for ests, skips in results:
            writer.add(ests, skips)
    except BaseException:
        writer.abort()
        raise
    return writer


def maps_writer(root: Path, predictor: NetworkPredictor):
    """A per-image callback writing each detection's predicted maps in the encode NPZ schema to
    ``root/SCENE/csl/IM_K.npz`` (bbox = the output grid's box in image pixels, rounded; maps at the
    output resolution): ``maps_writer(root, p)(job)`` is ``infer_image``'s ``save_maps``."""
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


def _overlays(opt: InferOptions, outputs: InferOutputs, jobs: list[ImageJob] | None, ests: list,
              bad: dict, hooks: RunHooks) -> None:
    """``--vis``: an overlay per image of the jobs that was not skipped (with ``--from-maps``: per
    image with an estimate), from the split's images and cameras or the one image's."""
    from ..vis import write_pose_overlays

    shown = [(j.scene_id, j.im_id) for j in jobs or [] if (j.scene_id, j.im_id) not in bad]
    if opt.dataset is not None:
        dataset, split = opt.dataset, opt.split
        cams = SplitCameras(dataset, split)

        def camera_of(scene_id: int, im_id: int) -> np.ndarray:
            return cams.get(scene_id, im_id, "the estimates").K

        def image_of(scene_id: int, im_id: int) -> Path:
            p = bop.image_path(dataset, split, scene_id, im_id, "rgb")
            return p if p.exists() else bop.image_path(dataset, split, scene_id, im_id, "gray")

        write_pose_overlays(outputs.vis, shown, ests, opt.models or dataset / "models", image_of, camera_of,
                            track=hooks.track)
    elif opt.models is None:
        hooks.warn("--vis needs --models DIR for a single image; no overlays written")
    else:
        write_pose_overlays(outputs.vis, shown, ests, opt.models, lambda s, i: opt.image, lambda s, i: jobs[0].K,
                            track=hooks.track)
