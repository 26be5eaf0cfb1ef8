"""How much better a run's networks do on the images they trained on than on held-out images: the
generalisation gap, which says whether more steps or more training images would raise them.

    .venv/bin/python benchmarks/gap.py RUN [--dataset DIR] [--label NAME] [--instances 300]

For every network of the run, the held-out validation of training (`cslpose_cli/nn/validate.py`:
GT visible boxes with the run's `val.jitter`, fp32, RGB poses from the crops) on two sets of the
run's training split: the held-out images (the last `val.holdout` of each scene, which training
never saw) and the training images, up to --instances (a fixed seeded subset) from each. Figures: star / dash error
as a fraction of the best constant output's (on that set), segmentation IoU, AR (mean of AR_MSSD
and AR_MSPD). --dataset: where the run's training data lies on this machine (default: the run's
`data.dataset`). Networks that have not finished training are left out. Prints the table and
writes docs/results/gap.md/json (rows of other labels are kept; a row of the same label, network
and set is replaced).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from toolbox import RESULTS, machine, save_report, table_row, with_earlier_rows

from cslpose_cli import bop
from cslpose_cli.nn.run import load_run
from cslpose_cli.nn.train import saved_config
from cslpose_cli.nn.validate import Validator

PARTS = {"held-out": "val", "training": "train"}


def measure(run_dir: Path, dataset: str | None, instances: int, label: str) -> list[dict]:
    cfg = saved_config(run_dir)
    if dataset:
        cfg.data.dataset = dataset
    cfg.val.split, cfg.val.pose, cfg.val.instances = "", True, instances
    images = sum(len(bop.read_scene_gt(bop.scene_dir(cfg.data.dataset, cfg.data.split, s) / "scene_gt.json"))
                 for s in bop.scene_ids(cfg.data.dataset, cfg.data.split))
    run = load_run(run_dir, "cpu")
    validators = {part: Validator(cfg, part=key) for part, key in PARTS.items()}  # geometry read once
    rows = []
    for net in run.networks:
        if not net.finished:
            print(f"{net.name}: still training (step {net.step} of {net.total_steps}), left out")
            continue
        for part, validate in validators.items():
            r = validate(net.name, net.model, net.obj_ids, net.step)
            rows.append({"label": label, "network": net.name, "objects": net.obj_ids, "steps": net.step,
                         "training_images": images, "set": part, "instances": r["instances"],
                         "star_over_const": r.get("star_ratio"), "dash_over_const": r.get("dash_ratio"),
                         "seg_iou": r.get("seg_iou"), "AR": r.get("ar_pose")})
            print(json.dumps(rows[-1]), flush=True)
    return rows


def report(rows: list[dict], command: str) -> list[str]:
    lines = ["# The generalisation gap of trained networks (held-out against training images)", "",
             f"Command: `{command}` ({machine()}). Per network: the held-out validation of training on the "
             "run's held-out images and on its training images (GT visible boxes, 5 % jitter, RGB poses "
             "from the crops); star / dash: error over the best constant output's on that set.", "",
             "| run | network | training images | steps | set | instances | star / const | dash / const | "
             "seg IoU | AR |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(table_row([r["label"], r["network"], f"{r['training_images']:,}", f"{r['steps']:,}", r["set"],
                                r["instances"], *(f"{r[k]:.3f}" if r[k] is not None else "-"
                                                  for k in ("star_over_const", "dash_over_const", "seg_iou", "AR"))]))
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--dataset", help="the run's training dataset on this machine (default: its data.dataset)")
    ap.add_argument("--label", help="the rows' name (default: the run folder's name)")
    ap.add_argument("--instances", type=int, default=300, help="instances per network and set")
    ap.add_argument("--no-write", action="store_true", help="print only (docs/results untouched)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = measure(args.run, args.dataset, args.instances, args.label or args.run.resolve().name)
    out = RESULTS / "gap.md"
    rows = with_earlier_rows(out.with_suffix(".json"), rows, ("label", "network", "set"))
    lines = report(rows, "python benchmarks/gap.py RUN [--dataset DIR] --label NAME")
    print("\n".join(lines))
    if not args.no_write:
        save_report(out, [*lines, ""], rows)


if __name__ == "__main__":
    main()
