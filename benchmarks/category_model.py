"""Fit the category model of ``infer --categories pose`` (``CATEGORY_MODEL`` in
cslpose_cli/infer/categories.py) on held-out images, and say what it changes there.

    .venv/bin/python benchmarks/category_model.py [--work DIR] [--random-data DIR] [--builtin-detector RUN]
        [--builtin-pose-run RUN] [--features MODEL=NAME,...] [--threads 1] [--out FILE]

Two part sets, each with its own detector and pose run, on a split their training never used:

- built-in: the shipped detector and pose networks on ``bench-detect`` (benchmarks/detect.py's data),
  a ``val_det`` split of 200 images (render-gt --seed 3000; its test split has seed 2000);
- random: benchmarks/detect.py ``--random-parts 6:4242``'s detector and pose run (run that first) on
  their ``val_synth`` split (200 images, seed 500: the pose runs' validation images, never trained on).

For each: ``cslpose detect`` (score threshold 0.05, as ``detect --pose-model`` uses it), then ``cslpose
infer --categories pose-all`` with and without depth, so that every candidate's estimate is written
(files under --work; a finished step is skipped). The candidates of each merged box whose box
overlaps a GT box by IoU >= 0.5 are labelled right or wrong by that GT box's category, their
features computed by the package's own ``category_features``, and a logistic regression (L2 0.01)
is fitted per model ("image", "icp") on both sets together, on the features the package's model
uses (or those ``--features`` names, among ``FEATURES``). Printed, and written to
--out (default docs/results/category_model.json): the weights, and per set and model the share of
boxes whose right category (among the candidates with a pose) is chosen, and the COCO AP50 / AP of
the boxes written as ``detect --pose-model`` writes them, by three rules: before (detection score x
agreement / the box's best agreement, the rule until 2026-12-24), with the package's weights
(package) and with the fitted ones (after). The test splits' figures come from
benchmarks/detect.py with the weights in the package.

The package's weights were fitted with the built-in detector shipped until 2026-12-24 (the
30-minute one, ``git show 46ef04c^:cslpose_cli/data/demo-detector``) and the first run of the random
parts (docs/results/category_model.json: the four features; the "icp" model's agreement ratio was
added on those same files on 2026-12-25, which are gone). A run on new files fits slightly other
weights, no better on those files than the package's: docs/results/category_model-det90.json (the
detector shipped since 2026-12-24, four features) and docs/results/category_model-relag.json (that
detector and a second run of the random parts, with the ratio; docs/results/detect.md, "The
agreement over the box's best").
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from toolbox import ROOT, RESULTS, cslpose, machine

from cslpose_cli import bop
from cslpose_cli.evaluation.detection import coco_ap, coco_image_id, gt_coco
from cslpose_cli.fileio import write_text_atomic
from cslpose_cli.infer.categories import CATEGORY_MODEL, FEATURES, box_iou, category_features, logistic
from cslpose_cli.infer.decode import Decoded

SHIPPED_DETECTOR = ROOT / "cslpose_cli" / "data" / "demo-detector"
SHIPPED_RUN = ROOT / "cslpose_cli" / "data" / "demo-run"


def part_sets(work: Path, random: Path, detector: Path, pose: Path) -> list[dict]:
    return [
        {"name": "built-in", "data": ROOT / "bench-detect", "split": "val_det", "detector": detector,
         "pose": pose, "render": ["--seed", 3000, "--distance", "450-850"], "work": work / "built-in"},
        {"name": "random 6:4242", "data": random, "split": "val_synth", "detector": random / "runs" / "detector",
         "pose": random / "runs" / "pose", "render": None, "work": work / "random6-4242"},
    ]


def run_set(s: dict, threads: int) -> dict:
    """The detections and the two pose-all runs of one set (skipped when their files exist): their
    files, the detections read and the split's ground truth (COCO dict)."""
    data, split, work = s["data"], s["split"], s["work"]
    work.mkdir(parents=True, exist_ok=True)
    if not (data / split / "000000" / "scene_gt_info.json").is_file():
        if s["render"] is None:
            raise SystemExit(f"{data}/{split} is missing: run benchmarks/detect.py --random-parts 6:4242 first")
        cslpose("render-gt", data / "models", "--out", data, "--split", split, "-n", 200, "--size", "400x300",
                *s["render"], "-j", 1)
    dets = work / "dets.json"
    if not dets.is_file():
        cslpose("detect", "--model", s["detector"], "--dataset", data, "--split", split, "--out", dets,
                "--threads", threads)
    poses = {}
    for model, depth in (("icp", ["--use-depth"]), ("image", [])):
        out = work / model
        found = sorted(out.glob("*.poses.json")) if out.is_dir() else []
        if not found:
            cslpose("infer", "--dataset", data, "--split", split, "--model", s["pose"], "--detections", dets,
                    "--categories", "pose-all", *depth, "--models", data / "models", "--threads", threads,
                    "--name", model, "--out", out)
            found = sorted(out.glob("*.poses.json"))
        poses[model] = found[0]
    return {"dets": bop.read_detections(dets), "gt": gt_coco(data, split), **poses}


def candidates(dets: list[bop.Detection], gt: dict, poses_path: Path, icp: bool) -> list[dict]:
    """Per merged box with candidates: {box, rows: [(obj_id, detection score, agreement, features)],
    truth: the GT category of the box it overlaps most at IoU >= 0.5, or 0}."""
    estimates = json.loads(poses_path.read_text())["estimates"]
    by_image = defaultdict(list)
    for a in gt["annotations"]:
        if not a["iscrowd"]:
            by_image[a["image_id"]].append(a)
    boxes: dict[int, dict] = {}
    for e in estimates:
        if "category" in e:
            boxes.setdefault(e["det_index"], {"cands": e["category"]["candidates"], "found": {}})["found"][
                e["obj_id"]] = Decoded(None, None, None, e["n_points"], e["n_inliers"], None, {}, e.get("refine", {}))
    out = []
    for k, b in boxes.items():
        det = dets[k]
        options = []
        for o, score, agreement in b["cands"]:
            dec = b["found"].get(o)
            options.append((replace(det, obj_id=o, score=score),
                            None if dec is None else replace(dec, agreement=agreement)))
        feats = category_features(options, icp)
        ious = [(box_iou(a["bbox"], det.bbox), a["category_id"]) for a in
                by_image[coco_image_id(det.scene_id, det.im_id)]]
        best = max(ious, default=(0.0, 0))
        out.append({"box": k, "truth": best[1] if best[0] >= 0.5 else 0,
                    "rows": [(c.obj_id, c.score, 0.0 if d is None else d.agreement, f)
                             for (c, d), f in zip(options, feats) if f is not None]})
    return out


def fit(boxes: list[dict], names: list[str]) -> dict[str, float]:
    """Logistic regression ({"bias": b, name: weight}) of "this candidate is the box's part" on the
    features ``names`` of the boxes with a truth."""
    X = np.array([[f[k] for k in names] for b in boxes if b["truth"] for _, _, _, f in b["rows"]])
    y = np.array([o == b["truth"] for b in boxes if b["truth"] for o, _, _, _ in b["rows"]], dtype=float)

    def loss(w):
        z = X @ w[1:] + w[0]
        return np.sum(np.logaddexp(0.0, z) - y * z) + 1e-2 * np.sum(w[1:] ** 2)
    w = minimize(loss, np.zeros(X.shape[1] + 1), method="L-BFGS-B").x
    return {"bias": round(float(w[0]), 3), **{k: round(float(v), 3) for k, v in zip(names, w[1:])}}


def evaluate(dets: list[bop.Detection], gt: dict, boxes: list[dict], w: dict[str, float] | None) -> dict:
    """Choice accuracy and AP50 / AP of the boxes written with the probabilities of the logistic
    weights ``w``, or with None by the rule until 2026-12-24 (detection score x agreement / the box's
    best agreement)."""
    written, right, n = [], 0, 0
    for b in boxes:
        det = dets[b["box"]]
        if not b["rows"]:
            continue
        if w is None:
            best_a = max(a for _, _, a, _ in b["rows"]) or 1.0
            p = [score * a / best_a for _, score, a, _ in b["rows"]]
        else:
            p = [logistic(w, f) for _, _, _, f in b["rows"]]
        written += [replace(det, obj_id=o, score=pi) for (o, _, _, _), pi in zip(b["rows"], p)]
        if b["truth"] in [o for o, _, _, _ in b["rows"]]:
            n += 1
            right += b["rows"][int(np.argmax(p))][0] == b["truth"]
    ap = coco_ap(gt, written)
    return {"boxes": n, "right": round(right / n, 3), "AP50": round(ap["AP50"], 4), "AP": round(ap["AP"], 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=ROOT / "bench-category-model", help="the runs' files")
    ap.add_argument("--random-data", type=Path, default=ROOT / "bench-detect-random6-4242",
                    help="benchmarks/detect.py --random-parts 6:4242's --data")
    ap.add_argument("--builtin-detector", type=Path, default=SHIPPED_DETECTOR,
                    help="the built-in parts' detector (default: the shipped one)")
    ap.add_argument("--builtin-pose-run", type=Path, default=SHIPPED_RUN,
                    help="the built-in parts' pose run (default: the shipped networks)")
    ap.add_argument("--features", action="append", default=[], metavar="MODEL=NAME,...",
                    help="fit MODEL (image, icp) on these features (of " + ", ".join(FEATURES) + ") instead of "
                    "the package model's; repeat for both")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=RESULTS / "category_model.json", help="the report (JSON)")
    a = ap.parse_args()
    names = {model: [k for k in w if k != "bias"] for model, w in CATEGORY_MODEL.items()}
    for spec in a.features:
        model, _, listed = spec.partition("=")
        names[model] = listed.split(",")
        if model not in CATEGORY_MODEL or not set(names[model]) <= set(FEATURES):
            ap.error(f"--features {spec}: give image= or icp= and names among {', '.join(FEATURES)}")
    sets = part_sets(a.work, a.random_data, a.builtin_detector, a.builtin_pose_run)
    files = [run_set(s, a.threads) for s in sets]
    command = " ".join(["python benchmarks/category_model.py", *map(shlex.quote, sys.argv[1:])])
    report = {"machine": machine(), "command": command, "models": {}}
    for model, icp in (("image", False), ("icp", True)):
        boxes = [candidates(f["dets"], f["gt"], f[model], icp) for f in files]
        w = fit([b for bs in boxes for b in bs], names[model])
        rows = {}
        for s, bs, f in zip(sets, boxes, files):
            rules = {"before": None, "package": CATEGORY_MODEL[model], "after": w}
            scored = {rule: evaluate(f["dets"], f["gt"], bs, weights) for rule, weights in rules.items()}
            rows[s["name"]] = {"boxes": scored["after"]["boxes"],
                               **{f"{k}_{rule}": r[k] for rule, r in scored.items() for k in ("right", "AP50", "AP")}}
        report["models"][model] = {"weights": w, "sets": rows}
        print(model, "weights", report["models"][model]["weights"], "(package:", CATEGORY_MODEL[model], ")")
        for name, r in rows.items():
            print(f"  {name}, {r['boxes']} boxes: " + "; ".join(f"{k} {r[k + '_before']} -> {r[k + '_after']} "
                                                               f"(package {r[k + '_package']})"
                                                               for k in ("right", "AP50", "AP")))
    write_text_atomic(a.out, json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
