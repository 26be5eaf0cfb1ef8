"""Which detector architecture learns most per minute on this CPU: torchvision's detection models
(from scratch: nothing can be downloaded) against our dense one-level detector (``ours``), at equal wall time,
on the same images, augmentation and held-out test split, scored with the same COCO AP.

    PY benchmarks/detector_arch.py --arch ours|fasterrcnn_mnv3|fcos_r18|retinanet_r18 \\
        --dataset TRAIN_DATA --test TEST_DATA --minutes 10 --threads 1 --out RESULT.json

torchvision's compiled ops need the torch build they were made for: torchvision 0.28.0 from PyPI
(a CUDA build) does not load beside the CPU torch 2.13.0 that scripts/install.sh installs, so the
torchvision rows ran in a separate environment (torch 2.14.1 + torchvision 0.29.1, see
docs/results/detect.md); the ours row runs in either. In an environment without the suite
installed, run it with ``PYTHONPATH=.`` (from the repository root) so it finds the suite's data path.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch

from cslpose_cli import bop
from cslpose_cli.detect.config import DetectRunConfig
from cslpose_cli.detect.data import STRIDE, DetectDataset, index_images, split_categories
from cslpose_cli.detect.model import DenseDetector, decode
from cslpose_cli.detect.train import detection_losses
from cslpose_cli.evaluation.detection import coco_ap, gt_coco
from cslpose_cli.fileio import write_text_atomic


def boxes_of(batch: dict, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Input-pixel boxes (x0, y0, x1, y1) and category indices of sample k, from its dense targets
    (every cell of an object holds the distances to the same box)."""
    cls = batch["cls"][k]
    cat, iy, ix = torch.nonzero(cls, as_tuple=True)
    d = batch["ltrb"][k][:, iy, ix]
    cx, cy = (ix.float() + 0.5) * STRIDE, (iy.float() + 0.5) * STRIDE
    boxes = torch.stack([cx - d[0], cy - d[1], cx + d[2], cy + d[3]], 1)
    rows = torch.cat([boxes.round(decimals=1), cat[:, None].float()], 1).unique(dim=0)
    return rows[:, :4], rows[:, 4].long()


def build(arch: str, n_cats: int, size: tuple[int, int]):
    if arch == "ours":
        return DenseDetector(DetectRunConfig().model, n_cats)
    import torchvision
    from torchvision.models.detection import backbone_utils

    kw = dict(weights=None, weights_backbone=None, num_classes=n_cats + 1, min_size=size[1], max_size=size[0])
    if arch == "fasterrcnn_mnv3":
        return torchvision.models.detection.fasterrcnn_mobilenet_v3_large_fpn(**kw)
    from torchvision.ops.feature_pyramid_network import LastLevelP6P7

    kw.pop("weights"), kw.pop("weights_backbone")
    if arch == "fcos_r18":
        bb = backbone_utils.resnet_fpn_backbone(backbone_name="resnet18", weights=None, trainable_layers=5,
                                                returned_layers=[2, 3, 4], extra_blocks=LastLevelP6P7(256, 256))
        return torchvision.models.detection.FCOS(bb, **kw)
    if arch == "retinanet_r18":
        bb = backbone_utils.resnet_fpn_backbone(backbone_name="resnet18", weights=None, trainable_layers=5,
                                                returned_layers=[2, 3, 4], extra_blocks=LastLevelP6P7(256, 256))
        return torchvision.models.detection.RetinaNet(bb, **kw)
    raise SystemExit(f"unknown --arch {arch}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arch", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--test", required=True)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--lr", type=float, default=0.0)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = DetectRunConfig()
    cfg.data.dataset = a.dataset
    items = index_images(cfg.data)
    cats = split_categories(items, cfg.data.min_visib_fract)
    ds = DetectDataset(items, cats, cfg.data, cfg.model.input_width, cfg.augment, 0)
    model = build(a.arch, len(cats), ds.input_size)
    lr = a.lr or (cfg.train.lr if a.arch == "ours" else 1e-3)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    B = cfg.train.batch_size
    model.train()
    t0, step, budget = time.perf_counter(), 0, a.minutes * 60
    while time.perf_counter() - t0 < budget:
        frac = (time.perf_counter() - t0) / budget
        for g in opt.param_groups:  # warm-up, then cosine by elapsed time
            g["lr"] = lr * min(1.0, (step + 1) / 200) * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * frac)))
        batch = ds.batch(list(range(step * B, (step + 1) * B)))
        if a.arch == "ours":
            loss = detection_losses(model(batch["image"]), batch, cfg)["loss"]
        else:
            imgs = [batch["image"][k].expand(3, -1, -1) for k in range(B)]
            targets = []
            for k in range(B):
                boxes, c = boxes_of(batch, k)
                targets.append({"boxes": boxes, "labels": c + 1})
            loss = sum(model(imgs, targets).values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % 50 == 0:
            print(f"{a.arch} step {step} {time.perf_counter() - t0:.0f}s loss {float(loss):.3f}", flush=True)
    train_s = time.perf_counter() - t0
    # held-out test split: every image, un-augmented
    model.eval()
    titems = index_images(type(cfg.data)(dataset=a.test, split="test"))
    tds = DetectDataset(titems, cats, cfg.data, cfg.model.input_width, cfg.augment, 0, train=False)
    scale = tds.input_size[0] / tds.size[0]
    dets, t_inf = [], []
    with torch.no_grad():
        for it in titems:
            x = torch.from_numpy(tds.input_image(it))[None]
            t = time.perf_counter()
            if a.arch == "ours":
                out = model(x)
                raw = [(cats[r.category], r.score, r.box) for r in decode(out, threshold=0.01)[0]]
            else:
                o = model([x[0].expand(3, -1, -1)])[0]
                raw = [(cats[int(lab) - 1], float(s), (float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])))
                       for b, s, lab in zip(o["boxes"], o["scores"], o["labels"])]
            t_inf.append(time.perf_counter() - t)
            dets += [bop.Detection(it.scene_id, it.im_id, c, s, tuple(v / scale for v in b), None, 0.0)
                     for c, s, b in raw]
    res = coco_ap(gt_coco(a.test, "test"), dets)
    row = {"arch": a.arch, "minutes": a.minutes, "threads": a.threads, "steps": step, "images": step * B,
           "train_s": round(train_s, 1), "AP": round(res["AP"], 4), "AP50": round(res["AP50"], 4),
           "AP75": round(res["AP75"], 4), "ms_per_image": round(1e3 * float(np.median(t_inf)), 1),
           "parameters": sum(p.numel() for p in model.parameters()), "torch": torch.__version__}
    print(json.dumps(row))
    write_text_atomic(a.out, json.dumps(row, indent=1))


if __name__ == "__main__":
    main()
