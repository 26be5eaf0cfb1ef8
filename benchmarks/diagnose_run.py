"""Is a trained network learning? Its outputs on its own training crops, per object.

For a ``cslpose train`` run (one network shared by its objects, or the first network of the run),
takes ``--instances`` random training instances, crops them as training does without jitter or
augmentation, and prints per object: the median over instances of the median star (csl) or
object-coordinate (baselines; pmos/imos to the nearest symmetric twin) error over the
instance's pixels (mm), the same for the best
constant output (the object's mean target: a network that learned nothing but the mean scores
this), and the median segmentation IoU at the inference threshold 0.75. ``--picture`` writes rows of crop | GT mask |
predicted segmentation | GT star | predicted star (x, y, z -> R, G, B, one mm scale per crop: the
GT's largest extent).

    .venv/bin/python benchmarks/diagnose_run.py bench-sixdof/runs/csl --picture docs/images/sixdof-csl-star.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from cslpose_cli import bop
from cslpose_cli.crops import NORM_MEAN, NORM_STD
from cslpose_cli.nn import data as D
from cslpose_cli.nn.run import load_run
from cslpose_cli.nn.train import saved_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--instances", type=int, default=120)
    ap.add_argument("--picture", type=Path)
    ap.add_argument("--rows", type=int, default=8, help="instances in the picture")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = saved_config(args.run)
    run = load_run(args.run, "cpu")
    net = run.networks[0]
    method = run.method
    key = "star" if method == "csl" else "xyz"
    insts = [i for i in D.index_instances(cfg.data, method) if i.obj_id in net.obj_ids]
    specs = D.object_symmetries(cfg.data, insts)
    ds = D.CropDataset(insts, net.obj_ids, specs, method, cfg.data, cfg.crop, cfg.augment, 0, train=False)
    picks = np.random.default_rng(0).choice(len(ds), min(args.instances, len(ds)), replace=False)
    per_obj: dict[int, list[tuple[float, float]]] = {}
    gts: dict[int, list[np.ndarray]] = {}  # per object: the GT target of each crop's pixels (P, 3) mm
    tiles = []
    for pos in picks:
        s = ds[int(pos)]
        with torch.no_grad():
            out = net.model(s["image"][None], s["obj_index"][None])
        mask = s["mask"].numpy() > 0
        if mask.sum() < 10:
            continue
        seg = torch.sigmoid(out["seg"][0, 0]).numpy()
        obj_id = net.obj_ids[int(s["obj_index"])]
        gt = s[key].numpy()[:, mask].T
        err = _error(out[key][0].numpy()[:, mask].T, gt, specs[obj_id], method)
        iou = ((seg > 0.75) & mask).sum() / max(((seg > 0.75) | mask).sum(), 1)
        per_obj.setdefault(obj_id, []).append((float(np.median(err)), float(iou)))
        gts.setdefault(obj_id, []).append(gt)
        if args.picture and len(tiles) < args.rows:
            tiles.append(_tile(s, seg, out[key][0].numpy(), key, mask))
    print(f"{args.run} ({method}, {net.name}): outputs on {sum(map(len, per_obj.values()))} training crops")
    for obj_id, rows in sorted(per_obj.items()):
        v = np.array(rows)
        mean = np.concatenate(gts[obj_id]).mean(axis=0)  # the best constant output (in the L2 sense)
        const = np.median([np.median(_error(np.broadcast_to(mean, g.shape), g, specs[obj_id], method))
                           for g in gts[obj_id]])
        print(f"  obj {obj_id}: {len(v)} crops, median {key} error {np.median(v[:, 0]):.1f} mm "
              f"(a constant output, the mean {key}: {const:.1f} mm), median segmentation IoU {np.median(v[:, 1]):.2f}")
    if args.picture:
        bop.write_image(args.picture, np.vstack(tiles))
        print(f"-> {args.picture}")


def _error(pred: np.ndarray, gt: np.ndarray, spec, method: str) -> np.ndarray:
    """Per-pixel error (P,) mm of (P, 3) outputs: plain distance for csl's star (unique by
    construction) and plain; for pmos/imos, whose outputs may be any symmetric twin of the GT
    point, the distance to the nearest twin (continuous symmetries sampled at 36 angles)."""
    if method in ("csl", "plain") or spec.order == 1:
        return np.linalg.norm(pred - gt, axis=1)
    R, t = spec.sample_continuous(36) if spec.order == 0 else spec.transforms()
    twins = np.einsum("kij,pj->kpi", R, gt) + t[:, None, :]
    return np.linalg.norm(twins - pred[None], axis=2).min(axis=0)


def _tile(sample: dict, seg: np.ndarray, pred: np.ndarray, key: str, mask: np.ndarray) -> np.ndarray:
    """One row of the picture, each panel 4x the output size: (4n, 20n, 3) uint8 RGB."""
    import cv2

    n = mask.shape[0]
    img = cv2.resize((sample["image"][0].numpy() * NORM_STD + NORM_MEAN).clip(0, 255).astype(np.uint8),
                     (n, n), interpolation=cv2.INTER_AREA)
    gt = sample[key].numpy()
    lo, hi = gt[:, mask].min(axis=1), gt[:, mask].max(axis=1)
    mid, span = ((lo + hi) / 2)[:, None, None], max(float((hi - lo).max()), 1.0)  # one mm scale for x, y, z

    def colour(x: np.ndarray, where: np.ndarray) -> np.ndarray:
        c = (128 + (x - mid) / span * 255).clip(0, 255).astype(np.uint8).transpose(1, 2, 0)
        return c * where[..., None]

    gray = lambda a: np.repeat((a * 255).clip(0, 255).astype(np.uint8)[..., None], 3, axis=2)  # noqa: E731
    row = np.hstack([np.repeat(img[..., None], 3, axis=2), gray(mask.astype(float)), gray(seg),
                     colour(gt, mask), colour(pred, seg > 0.5)])
    return cv2.resize(row, None, fx=4, fy=4, interpolation=cv2.INTER_NEAREST)


if __name__ == "__main__":
    main()
