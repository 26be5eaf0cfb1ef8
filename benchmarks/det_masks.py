"""Which pixels the pose network should use: pose AR with and without the detections' masks.

    .venv/bin/python benchmarks/det_masks.py [--detector RUN] [--pose-run RUN] [--data DIR]

On the test split of benchmarks/detect.py (made here if missing: render-gt --seed 2000, 100 images),
`cslpose infer` + `cslpose eval` (RGB and RGB-D) from: the detector's detections (`cslpose detect
--score-threshold 0.3`, infer's --det-threshold) with `--det-masks`, with the same masks dilated by
2 and 5 px (OpenCV, written here into the detections JSON), and without masks (infer's default);
the GT visible boxes (`cslpose gt-detections`) without masks and with each instance's exact
`mask_visib` as its mask. Prints the ARs and writes docs/results/det_masks.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from toolbox import ROOT, RESULTS, cslpose  # the suite's commands, run as a user would


def dilated(dets: list[dict], px: int) -> list[dict]:
    """The detections with each COCO RLE mask dilated by ``px`` pixels (elliptic kernel)."""
    import cv2

    from cslpose_cli import bop
    from cslpose_cli.bop import decode_rle

    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    out = []
    for d in dets:
        seg = d["segmentation"]
        m = decode_rle(seg, tuple(seg["size"])).astype("uint8")
        out.append({**d, "segmentation": bop.encode_rle(cv2.dilate(m, kernel) > 0)})
    return out


def with_visible_masks(dets: list[dict], data: Path) -> list[dict]:
    """GT detections with the mask_visib of their instance (same object, nearest bbox_visib)."""
    import numpy as np

    from cslpose_cli import bop

    out, cache = [], {}
    for d in dets:
        s, i = int(d["scene_id"]), int(d["image_id"])
        sd = bop.scene_dir(data, "test", s)
        if s not in cache:
            cache[s] = bop.read_scene_gt(sd / "scene_gt.json"), bop.read_scene_gt_info(sd / "scene_gt_info.json")
        gts, infos = cache[s]
        cands = [k for k, g in enumerate(gts[i]) if g.obj_id == int(d["category_id"])]
        k = min(cands, key=lambda k: float(np.abs(np.subtract(infos[i][k].bbox_visib, d["bbox"])).sum()))
        out.append({**d, "segmentation": bop.encode_rle(bop.read_mask(bop.mask_path(data, "test", s, i, k, visib=True)))})
    return out


def main() -> None:
    from cslpose_cli.demo import DISTANCE, IMAGE_SIZE, SHIPPED_DETECTOR, SHIPPED_RUN
    from cslpose_cli.fileio import write_text_atomic
    from cslpose_cli.infer.results import results_name

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--detector", type=Path, default=SHIPPED_DETECTOR)
    ap.add_argument("--pose-run", type=Path, default=SHIPPED_RUN)
    ap.add_argument("--data", type=Path, default=ROOT / "bench-detect")
    a = ap.parse_args()
    data, out = a.data, a.data / "out-masks"
    if not (data / "test" / "000000" / "scene_gt_info.json").is_file():
        cslpose("models", "builtin", data)
        cslpose("render-gt", data / "models", "--out", data, "--split", "test", "-n", 100, "--size", IMAGE_SIZE,
                "--distance", DISTANCE, "--seed", 2000)
    out.mkdir(parents=True, exist_ok=True)
    det, gt = out / "detector.json", out / "gt.json"
    cslpose("detect", "--dataset", data, "--split", "test", "--model", a.detector, "--out", det, "--score-threshold", 0.3)
    cslpose("gt-detections", data, "--split", "test", "--out", gt)
    dets, gts = json.loads(det.read_text()), json.loads(gt.read_text())
    files = {"dilated2": dilated(dets, 2), "dilated5": dilated(dets, 5), "gt_masks": with_visible_masks(gts, data)}
    for name, content in files.items():
        (out / f"{name}.json").write_text(json.dumps(content))
    variants = [("detector, its masks", det, True), ("detector, masks dilated 2 px", out / "dilated2.json", True),
                ("detector, masks dilated 5 px", out / "dilated5.json", True), ("detector, no masks", det, False),
                ("GT boxes, no masks", gt, False), ("GT boxes, exact visible masks", out / "gt_masks.json", True)]
    rows = []
    for k, (label, dets_file, masks) in enumerate(variants):
        row = {"detections": label, "det_masks": masks}
        for inp, extra in (("rgb", []), ("rgbd", ["--use-depth"])):
            tag = f"v{k}{inp}"
            cslpose("infer", "--dataset", data, "--split", "test", "--model", a.pose_run, "--detections", dets_file,
                    *extra, *(["--det-masks"] if masks else []), "--name", tag, "--out", out / tag)
            csv = out / tag / results_name(data, "test", tag)
            cslpose("eval", csv, "--dataset", data, "--split", "test", "--out", out)
            sc = json.loads((out / f"{csv.stem}_scores_bop19.json").read_text())
            row[f"AR_{inp}"] = round(sc["bop19_average_recall"], 4)
            row[f"AR_{inp}_per_object"] = {o: round(v["ar"], 3) for o, v in sc["recall_per_object"].items()}
        print(f"{label:32s} RGB {row['AR_rgb']:.3f}  RGB-D {row['AR_rgbd']:.3f}", flush=True)
        rows.append(row)
    doc = {"detector": str(a.detector), "pose_run": str(a.pose_run), "test_images": 100, "rows": rows}
    write_text_atomic(RESULTS / "det_masks.json", json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
