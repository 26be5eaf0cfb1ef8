"""Copy a `cslpose train` run into the package as the demo's shipped network: a pose run to
cslpose_cli/data/demo-run, a detector run (task: detect) to cslpose_cli/data/demo-detector.

    .venv/bin/python scripts/ship_demo_run.py RUN [--fp16]

Keeps config.yaml, run.json and per network checkpoint.pt, metrics.jsonl and curves.png; the
checkpoints lose their optimizer state (three times the weights' size, needed only to resume), so
the shipped run loads for inference and export but cannot be resumed. Refuses an unfinished run.
``--fp16`` stores the floating-point weights of a pose run in half precision (half the size;
loading casts them back to fp32, see docs/results/demo.md for what that changes).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import torch

from cslpose_cli.detect.train import RUN_SCHEMA as DETECTOR_SCHEMA
from cslpose_cli.detect.train import read_detector_checkpoint
from cslpose_cli.nn.run import read_checkpoint, save_checkpoint

DATA = Path(__file__).resolve().parents[1] / "cslpose_cli" / "data"


def main() -> None:
    args = [a for a in sys.argv[1:] if a != "--fp16"]
    if len(args) != 1:
        raise SystemExit(__doc__)
    run, fp16 = Path(args[0]), "--fp16" in sys.argv[1:]
    info = json.loads((run / "run.json").read_text())
    detector = info.get("schema") == DETECTOR_SCHEMA
    TARGET = DATA / ("demo-detector" if detector else "demo-run")
    read = read_detector_checkpoint if detector else read_checkpoint
    ckpts = {net["name"]: read(run / net["name"] / "checkpoint.pt") for net in info["networks"]}
    for name, ckpt in ckpts.items():
        if not ckpt["finished"]:
            raise SystemExit(f"{run / name}: training has not finished (step {ckpt['step']})")
    tmp = TARGET.with_name(TARGET.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in ("config.yaml", "run.json"):
        shutil.copy2(run / name, tmp / name)
    for net in info["networks"]:
        ckpt = ckpts[net["name"]]
        ckpt["optimizer"] = {}
        if fp16 and not detector:
            ckpt["model"] = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
        (tmp / net["name"]).mkdir()
        save_checkpoint(tmp / net["name"] / "checkpoint.pt", ckpt)
        for name in ("metrics.jsonl", "curves.png"):
            if (run / net["name"] / name).is_file():
                shutil.copy2(run / net["name"] / name, tmp / net["name"] / name)
    shutil.rmtree(TARGET, ignore_errors=True)
    tmp.rename(TARGET)
    size = sum(p.stat().st_size for p in TARGET.rglob("*") if p.is_file())
    print(f"-> {TARGET} ({size / 2**20:.1f} MB, torch {torch.__version__})")


if __name__ == "__main__":
    main()
