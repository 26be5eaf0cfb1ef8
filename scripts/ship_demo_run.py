"""Copy a `cslpose train` run into the package as the demo's shipped network: a pose run to
cslpose_cli/data/demo-run, a detector run (task: detect) to cslpose_cli/data/demo-detector.

    .venv/bin/python scripts/ship_demo_run.py RUN [RUN ...] [--fp16]

Keeps config.yaml, run.json and per network checkpoint.pt, metrics.jsonl and curves.png; the
checkpoints lose their optimizer state (three times the weights' size, needed only to resume), so
the shipped run loads for inference and export but cannot be resumed. Refuses an unfinished run.
``--fp16`` stores the floating-point weights of a pose run in half precision (half the size;
loading casts them back to fp32, see docs/results/demo.md for what that changes).

Several pose runs (one network per object, the same config but for ``data.objects``: e.g. the
objects split between two trainings side by side, one per core) are shipped as one run, joined as
`cslpose merge` joins them (cslpose_cli/nn/merge.py): their networks side by side, the config's
``data.objects`` their union.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import torch
import yaml

from cslpose_cli.detect.train import RUN_SCHEMA as DETECTOR_SCHEMA
from cslpose_cli.detect.train import read_detector_checkpoint
from cslpose_cli.nn.merge import MergePlan, plan_merge, write_run
from cslpose_cli.nn.run import read_checkpoint

DATA = Path(__file__).resolve().parents[1] / "cslpose_cli" / "data"


def ship(runs: list[Path], fp16: bool = False, target: Path | None = None) -> Path:
    """Write the runs as one run folder without optimizer state to ``target`` (default: the package's
    demo-run or demo-detector); returns it. Several pose runs are joined as `cslpose merge` joins them."""
    info = json.loads((runs[0] / "run.json").read_text())
    detector = info.get("schema") == DETECTOR_SCHEMA
    if detector:
        if len(runs) > 1:
            raise SystemExit("only pose runs can be shipped together")
        ckpt = read_detector_checkpoint(runs[0] / "detector" / "checkpoint.pt")
        if not ckpt["finished"]:
            raise SystemExit(f"{runs[0]}: training has not finished (step {ckpt['step']})")
        plan = MergePlan(yaml.safe_load((runs[0] / "config.yaml").read_text()), info, {"detector": runs[0]})
    else:
        plan = plan_merge(runs)
    read = read_detector_checkpoint if detector else read_checkpoint

    def rewrite(path: Path) -> dict:
        ckpt = read(path)
        ckpt["optimizer"] = {}
        if fp16 and not detector:
            ckpt["model"] = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
        return ckpt

    target = target or DATA / ("demo-detector" if detector else "demo-run")
    fresh = target.with_name(target.name + ".new")
    shutil.rmtree(fresh, ignore_errors=True)
    write_run(plan, fresh, rewrite)
    config = yaml.safe_load((fresh / "config.yaml").read_text())
    (fresh / "config.yaml").write_text(yaml.safe_dump(dict(config, out=plan.config.get("out")), sort_keys=False))
    shutil.rmtree(target, ignore_errors=True)
    fresh.rename(target)
    return target


def main() -> None:
    runs = [Path(a) for a in sys.argv[1:] if a != "--fp16"]
    if not runs:
        raise SystemExit(__doc__)
    target = ship(runs, "--fp16" in sys.argv[1:])
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"-> {target} ({size / 2**20:.1f} MB, torch {torch.__version__})")


if __name__ == "__main__":
    main()
