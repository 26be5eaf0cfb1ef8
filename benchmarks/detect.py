"""The detector against its targets: COCO AP on a test split, time per 640 x 480 image, and pose AR
with its detections next to AR with the GT boxes (same pose network).

    .venv/bin/python benchmarks/detect.py --detector RUN [--data DIR] [--pose-run RUN] [--images 100] [--det-masks]
        [--categories detector|pose|pose-all] [--candidates 6] [--threads 2] [--label NAME]
    .venv/bin/python benchmarks/detect.py --random-parts 6:4242 [--categories pose-all] [--threads 1]

``--random-parts N:SEED`` runs docs/guide.md's workflow on ``cslpose models random N --seed SEED``
(a seed pretraining never used) in --data (default ``bench-detect-randomN-SEED``) first: the
6-DoF benchmark's data (2,000 training images, 400 x 300; test split seed 1000, 3-5 parts per
image), then `configs/cpu.yaml` for ``--pose-minutes`` (60, with ``--negatives``: data.negatives)
and `configs/detect-cpu.yaml` for ``--detector-minutes`` (30) side by side, one thread each
(resumed when interrupted, skipped when finished), and measures that detector and pose run.

--data holds (or gets) a test split of the built-in objects rendered with a seed the detector's
training never used (render-gt --seed 2000, 400 x 300 as the demo). Every figure is computed by the
suite's own commands (detect, eval --detections, gt-detections, infer, eval), run here as a user
would; the timing loop calls the detector in-process on ``--threads`` (2). Prints the figures and
writes them to docs/results/detect.json (one row per --label, default the run folder's name; a row
of the same label is replaced). The tables of docs/results/detect.md are written by hand from it.
With ``--categories pose`` the pose networks choose each box's category (``detect --pose-model`` for
the AP, verified with the image alone and, for AP*_rgbd, with depth too; ``infer --categories pose``
for the AR with our detections). ms_per_box_det_*: infer's per-detection stages summed per box that
got an estimate (a merged box with its every candidate under --categories pose, one detection
otherwise), boxes_per_image_det: those boxes per test image; s_per_image_*: BOP's time per image
(the detector's included).

Besides COCO AP it rescores the same detections to say where the AP is lost (``diagnose``): the
boxes alone (class-agnostic: every detection one category, overlaps of IoU > 0.6 across categories
suppressed), the same boxes with the category of the GT box they overlap most (oracle categories),
the share of GT boxes that some class-agnostic box hits at IoU 0.5 / 0.7, and per object how often
the best-scoring detection on its box (IoU >= 0.5) has the right category; the same per visible
fraction of the object (``right_category_by_visib``: per GT category and bin, [right, all]), and
which category it has (``confusion``: per GT category, the count of each best-scoring category, "0"
where no detection hits the box).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import statistics
import time
from pathlib import Path

from sixdof import finished, prepare_data
from toolbox import ROOT, RESULTS, cslpose, cslpose_parallel


def _ious(anns: list, dets: list):
    """(len(anns), len(dets)) IoU of the GT annotations' and the detections' [x, y, w, h] boxes (pycocotools)."""
    import numpy as np
    from pycocotools import mask as mask_util

    if not anns or not dets:
        return np.zeros((len(anns), len(dets)))
    return np.asarray(mask_util.iou([list(a["bbox"]) for a in anns], [list(d.bbox) for d in dets], [0] * len(dets)))


def diagnose(gt: dict, dets: list) -> dict:
    """Class-agnostic and oracle-category AP, class-agnostic box recall, right-category rate per object
    (see the module docstring); ``gt``: evaluation.detection.gt_coco, ``dets``: bop.Detection list."""
    from collections import defaultdict
    from dataclasses import replace

    import cv2
    import numpy as np

    from cslpose_cli.evaluation.detection import coco_ap, coco_image_id

    anns = defaultdict(list)
    for a in gt["annotations"]:
        anns[a["image_id"]].append(a)
    per_image = defaultdict(list)
    for d in dets:
        per_image[coco_image_id(d.scene_id, d.im_id)].append(d)
    agnostic = {}
    for image_id, ds in per_image.items():
        keep = cv2.dnn.NMSBoxes([list(d.bbox) for d in ds], [d.score for d in ds], 0.0, 0.6)
        agnostic[image_id] = [ds[j] for j in np.asarray(keep).reshape(-1)]
    one = {**gt, "annotations": [{**a, "category_id": 0} for a in gt["annotations"]], "categories": [{"id": 0}]}
    agn = coco_ap(one, [replace(d, obj_id=0) for ds in agnostic.values() for d in ds])
    oracle, hit_iou = [], {0.5: [], 0.7: []}
    confusion = defaultdict(lambda: defaultdict(int))  # GT category -> best-scoring category on its box -> count
    bins = {"0.1-0.3": 0.3, "0.3-0.5": 0.5, "0.5-0.8": 0.8, "0.8-1": 1.01}  # visible fraction: upper edges
    by_visib = defaultdict(lambda: {label: [0, 0] for label in bins})  # category -> bin -> [right, all]
    for image_id, lst in anns.items():
        ag, ds = agnostic.get(image_id, []), per_image.get(image_id, [])
        iou_ag, iou_all = _ious(lst, ag), _ious(lst, ds)
        oracle += [replace(d, obj_id=lst[int(iou_ag[:, j].argmax())]["category_id"]) for j, d in enumerate(ag)]
        for k, a in enumerate(lst):
            if a["iscrowd"]:
                continue
            best = float(iou_ag[k].max()) if ag else 0.0
            for t in hit_iou:
                hit_iou[t].append(best >= t)
            hits = [d for d, v in zip(ds, iou_all[k]) if v >= 0.5]
            guess = max(hits, key=lambda d: d.score).obj_id if hits else 0
            ok = guess == a["category_id"]
            confusion[a["category_id"]][guess] += 1
            label = next(label for label, hi in bins.items() if a["visib_fract"] < hi)
            by_visib[a["category_id"]][label][0] += ok
            by_visib[a["category_id"]][label][1] += 1
    orc = coco_ap(gt, oracle)
    recall = {str(t): round(sum(h) / max(len(h), 1), 4) for t, h in hit_iou.items()}
    return {"agnostic_AP": round(agn["AP"], 4), "agnostic_AP50": round(agn["AP50"], 4),
            "oracle_category_AP": round(orc["AP"], 4), "oracle_category_AP50": round(orc["AP50"], 4),
            "box_recall": recall,
            "right_category": {str(c): round(confusion[c].get(c, 0) / sum(confusion[c].values()), 3)
                               for c in sorted(confusion)},
            "right_category_by_visib": {str(c): {label: [ok, n] for label, (ok, n) in by_visib[c].items()}
                                        for c in sorted(by_visib)},
            "confusion": {str(c): {str(g): n for g, n in sorted(confusion[c].items())} for c in sorted(confusion)}}


def guide_workflow(data: Path, n: int, seed: int, a) -> tuple[Path, Path]:
    """The parts, data, pose run and detector of ``--random-parts`` (see the module docstring);
    returns (detector run, pose run)."""
    log = data / "commands.jsonl"
    data.mkdir(parents=True, exist_ok=True)
    prepare_data(data, log, train_images=a.train_images, test_images=a.images, objects="", random_parts=(n, seed))
    pose, det = data / "runs" / "pose", data / "runs" / "detector"
    todo = []
    for run, preset, minutes, sets in ((pose, "cpu.yaml", a.pose_minutes, [f"data.negatives={a.negatives}"]),
                                       (det, "detect-cpu.yaml", a.detector_minutes, [])):
        if not finished(run):
            todo.append(["train", ROOT / "configs" / preset, "--dataset", data, "--out", run, "--minutes", minutes,
                         *(x for kv in ["train.threads=1", *sets] for x in ("--set", kv)),
                         *(["--resume"] if (run / "run.json").exists() else [])])
    cslpose_parallel(todo, log, 2)
    return det, pose


def main() -> None:
    from cslpose_cli.demo import DISTANCE, IMAGE_SIZE, SHIPPED_RUN
    from cslpose_cli.fileio import write_text_atomic
    from cslpose_cli.infer.categories import DEFAULT_CANDIDATES
    from cslpose_cli.infer.results import results_name

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", type=Path, help="a detector run (made here with --random-parts)")
    ap.add_argument("--data", type=Path, default=None, help="default: bench-detect (bench-detect-randomN-SEED)")
    ap.add_argument("--out", type=Path, default=None, help="the row's files (default DATA/out; two rows on one "
                    "--data at once need two)")
    ap.add_argument("--random-parts", default="", metavar="N:SEED", help="the guide's workflow on N random parts first")
    ap.add_argument("--train-images", type=int, default=2000, help="training images (--random-parts)")
    ap.add_argument("--pose-minutes", type=float, default=60.0)
    ap.add_argument("--detector-minutes", type=float, default=30.0)
    ap.add_argument("--negatives", type=float, default=0.15, help="data.negatives of the pose run (--random-parts)")
    ap.add_argument("--pose-run", type=Path, default=SHIPPED_RUN)
    ap.add_argument("--images", type=int, default=100)
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--label", default="")
    ap.add_argument("--det-threshold", type=float, default=None, help="infer --det-threshold (default: infer's)")
    ap.add_argument("--categories", choices=("detector", "pose", "pose-all"), default="detector",
                    help="pose: the pose run's networks choose each box's category (detect --pose-model, infer "
                    "--categories pose); pose-all: infer also writes each box's other candidates")
    ap.add_argument("--candidates", type=int, default=DEFAULT_CANDIDATES,
                    help="with --categories pose(-all): categories tried per box")
    ap.add_argument("--threads", type=int, default=2, help="torch threads of detect and of the timing loop (infer "
                    "runs on its default, 1)")
    ap.add_argument("--det-masks", action="store_true", help="infer --det-masks: the poses use only the pixels "
                    "inside the detections' masks (off, infer's default since 2026-12-21)")
    a = ap.parse_args()
    if a.random_parts:
        n, seed = (int(v) for v in a.random_parts.split(":"))
        a.data = a.data or ROOT / f"bench-detect-random{n}-{seed}"
        a.detector, a.pose_run = guide_workflow(a.data, n, seed, a)
        a.label = a.label or f"random{n}-{seed}-{a.categories}"
    elif a.detector is None:
        ap.error("give --detector RUN (or --random-parts N:SEED)")
    a.data = a.data or ROOT / "bench-detect"
    data, out = a.data, a.out or a.data / "out"
    if not (data / "test" / "000000" / "scene_gt_info.json").is_file():
        cslpose("models", "builtin", data)
        cslpose("render-gt", data / "models", "--out", data, "--split", "test", "-n", a.images, "--size", IMAGE_SIZE,
                "--distance", DISTANCE, "--seed", a.seed)
    dets = out / "detector.json"
    out.mkdir(parents=True, exist_ok=True)
    tried = ["--candidates", a.candidates] if a.categories != "detector" else []
    by_pose = ["--pose-model", a.pose_run, *tried] if tried else []
    coco = {}
    for inp, extra in (("RGB", []), ("RGB-D", ["--use-depth"])) if tried else (("RGB", []),):
        path = dets if inp == "RGB" else out / "detector_rgbd.json"  # the pose networks verify with depth
        cslpose("detect", "--dataset", data, "--split", "test", "--model", a.detector, "--out", path, *by_pose,
                *extra, "--threads", a.threads)
        cslpose("eval", "--detections", path, "--dataset", data, "--split", "test", "--out", out)
        coco[inp] = json.loads((out / f"{path.stem}_coco.json").read_text())
    gt = out / "gt.json"
    cslpose("gt-detections", data, "--split", "test", "--out", gt)
    common = ["infer", "--dataset", data, "--split", "test", "--model", a.pose_run]
    ar = {}
    det_flags = [] if a.det_threshold is None else ["--det-threshold", a.det_threshold]
    det_flags += ["--det-masks"] if a.det_masks else []
    det_flags += ["--categories", a.categories, *tried]
    ms_per_detection, boxes_per_image = {}, {}
    for name, src in (("gt", ["--detections", gt]), ("det", ["--detector", a.detector, *det_flags])):
        for inp, extra in (("RGB", []), ("RGB-D", ["--use-depth"])):
            tag = f"csl-{name}-{inp.lower().replace('-', '')}"
            cslpose(*common, *src, *extra, "--name", tag, "--out", out / tag)
            csv = out / tag / results_name(data, "test", tag)
            cslpose("eval", csv, "--dataset", data, "--split", "test", "--out", out)
            sc = json.loads((out / f"{csv.stem}_scores_bop19.json").read_text())
            ar[(name, inp)] = sc["bop19_average_recall"]
            ar[(name, inp, "time")] = sc["bop19_average_time_per_image"]
            ests = json.loads((out / tag / f"{csv.stem}.poses.json").read_text())["estimates"]
            boxes = {(e["scene_id"], e["im_id"], e["det_index"]) for e in ests}  # pose-all: several per box
            ms_per_detection[(name, inp)] = sum(sum(e["timings_ms"].values()) for e in ests) / max(len(boxes), 1)
            boxes_per_image[(name, inp)] = len(boxes) / a.images
    # time per 640 x 480 image, --threads, in-process (the detector alone: resize, network, decoding, masks)
    import cv2
    import torch

    from cslpose_cli import bop
    from cslpose_cli.detect.run import detect_image, load_detector

    torch.set_num_threads(a.threads)
    det = load_detector(a.detector)
    imgs = [cv2.resize(bop.read_image(bop.image_path(data, "test", 0, i, "rgb")), (640, 480))
            for i in range(min(10, a.images))]
    for img in imgs[:3]:
        detect_image(det, img)
    times = []
    for _ in range(5):
        for img in imgs:
            t0 = time.perf_counter()
            detect_image(det, img)
            times.append(time.perf_counter() - t0)
    from cslpose_cli.evaluation.detection import gt_coco

    diag = diagnose(gt_coco(data, "test"), bop.read_detections(dets))
    b, bd = coco["RGB"]["bbox"], coco["RGB-D"]["bbox"] if "RGB-D" in coco else None
    row = {"detector": str(a.detector), "label": a.label or a.detector.name, "parts": a.random_parts or "builtin",
           "pose_run": str(a.pose_run), "test_images": a.images,
           "det_threshold": a.det_threshold, "det_masks": a.det_masks, "categories": a.categories,
           "candidates": a.candidates if tried else None, "threads": a.threads,
           "AP": round(b["AP"], 4), "AP50": round(b["AP50"], 4), "AP75": round(b["AP75"], 4),
           **{f"{k}_rgbd": round(bd[k], 4) if bd else None for k in ("AP", "AP50", "AP75")},
           "mask_AP": round(coco["RGB"]["segm"]["AP"], 4) if "segm" in coco["RGB"] else None,
           "ms_per_640x480": round(1e3 * statistics.median(times), 1),
           "AR_gt_rgb": round(ar[("gt", "RGB")], 4), "AR_gt_rgbd": round(ar[("gt", "RGB-D")], 4),
           "AR_det_rgb": round(ar[("det", "RGB")], 4), "AR_det_rgbd": round(ar[("det", "RGB-D")], 4),
           "s_per_image_gt_rgb": round(ar[("gt", "RGB", "time")], 3),
           "s_per_image_det_rgb": round(ar[("det", "RGB", "time")], 3),
           "ms_per_box_det_rgb": round(ms_per_detection[("det", "RGB")], 1),
           "ms_per_box_det_rgbd": round(ms_per_detection[("det", "RGB-D")], 1),
           "boxes_per_image_det": round(boxes_per_image[("det", "RGB")], 2),
           "per_object_AP50": {o: round(v["AP50"], 4) for o, v in b["per_object"].items()}}
    row.update(diag)
    row["AR_ratio_rgb"] = round(row["AR_det_rgb"] / row["AR_gt_rgb"], 3) if row["AR_gt_rgb"] else None
    row["AR_ratio_rgbd"] = round(row["AR_det_rgbd"] / row["AR_gt_rgbd"], 3) if row["AR_gt_rgbd"] else None
    print(json.dumps(row, indent=1))
    path = RESULTS / "detect.json"
    folder = os.open(RESULTS, os.O_RDONLY)  # locked: two rows that finish at once both land
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        rows = [r for r in (json.loads(path.read_text()) if path.is_file() else []) if r["label"] != row["label"]]
        rows.append(row)
        write_text_atomic(path, json.dumps(rows, indent=1) + "\n")
    finally:
        os.close(folder)


if __name__ == "__main__":
    main()
