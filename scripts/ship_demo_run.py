"""Copy a `cslpose train` run into the package as the demo's shipped network: a pose run to
cslpose_cli/data/demo-run, a detector run (task: detect) to cslpose_cli/data/demo-detector.

    .venv/bin/python scripts/ship_demo_run.py RUN [RUN ...] [--fp16]

Keeps config.yaml, run.json and per network checkpoint.pt, metrics.jsonl and curves.png; the
checkpoints lose their optimizer state (three times the weights' size, needed only to resume), so
the shipped run loads for inference and export but cannot be resumed. Refuses an unfinished run.
``--fp16`` stores the floating-point weights of a pose run in half precision (half the size;
loading casts them back to fp32, see docs/results/demo.md for what that changes).

Several pose runs (one network per object, the same config but for ``data.objects``: e.g. the
objects split between two trainings side by side, one per core) are shipped as one run: their
networks side by side, the config's ``data.objects`` their union.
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
from cslpose_cli.nn.run import read_checkpoint
from cslpose_cli.training.checkpoint import save_checkpoint

DATA = Path(__file__).resolve().parents[1] / "cslpose_cli" / "data"


def merged(runs: list[Path]) -> tuple[dict, dict, dict[str, Path]]:
    """(config, run.json, {network name: its run folder}) of the runs as one: refuses runs that differ
    in more than their objects."""
    configs = [yaml.safe_load((r / "config.yaml").read_text()) for r in runs]
    infos = [json.loads((r / "run.json").read_text()) for r in runs]
    folder = {net["name"]: run for run, info in zip(runs, infos) for net in info["networks"]}
    if len(runs) == 1:
        return configs[0], infos[0], folder

    def same(d: dict, drop: set[str]) -> dict:
        return {k: v for k, v in d.items() if k not in drop}

    if any(info.get("schema") == DETECTOR_SCHEMA for info in infos):
        raise SystemExit("only pose runs can be shipped together")
    keys = {"networks", "precision"}
    for r, cfg, info in zip(runs[1:], configs[1:], infos[1:]):
        if info.get("share_objects") or same(info, keys) != same(infos[0], keys):
            raise SystemExit(f"{r}/run.json: not the same kind of run as {runs[0]} (one network per object, same "
                             "method, input size and start weights)")
        if same(cfg, {"out", "data"}) != same(configs[0], {"out", "data"}) or \
                same(cfg["data"], {"objects"}) != same(configs[0]["data"], {"objects"}):
            raise SystemExit(f"{r}/config.yaml: differs from {runs[0]}/config.yaml in more than data.objects")
    networks = [net for info in infos for net in info["networks"]]
    names = [net["name"] for net in networks]
    if len(set(names)) != len(names):
        raise SystemExit(f"the runs {', '.join(map(str, runs))} train the same network twice")
    config = dict(configs[0], data=dict(configs[0]["data"], objects=sorted(o for n in networks for o in n["objects"])))
    return config, dict(infos[0], networks=sorted(networks, key=lambda n: n["name"])), folder


def ship(runs: list[Path], fp16: bool = False, target: Path | None = None) -> Path:
    """Write the runs as one run folder without optimizer state to ``target`` (default: the package's
    demo-run or demo-detector); returns it."""
    config, info, folder = merged(runs)
    detector = info.get("schema") == DETECTOR_SCHEMA
    target = target or DATA / ("demo-detector" if detector else "demo-run")
    read = read_detector_checkpoint if detector else read_checkpoint
    ckpts = {name: read(run / name / "checkpoint.pt") for name, run in folder.items()}
    for name, ckpt in ckpts.items():
        if not ckpt["finished"]:
            raise SystemExit(f"{folder[name] / name}: training has not finished (step {ckpt['step']})")
    tmp = target.with_name(target.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    (tmp / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    (tmp / "run.json").write_text(json.dumps(info, indent=2) + "\n")
    for net in info["networks"]:
        run, ckpt = folder[net["name"]], ckpts[net["name"]]
        ckpt["optimizer"] = {}
        if fp16 and not detector:
            ckpt["model"] = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
        (tmp / net["name"]).mkdir()
        save_checkpoint(tmp / net["name"] / "checkpoint.pt", ckpt)
        for name in ("metrics.jsonl", "curves.png"):
            if (run / net["name"] / name).is_file():
                shutil.copy2(run / net["name"] / name, tmp / net["name"] / name)
    shutil.rmtree(target, ignore_errors=True)
    tmp.rename(target)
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
