"""Write the trunk of a pretraining run (configs/pretrain-cpu.yaml) into the package as the shipped
trunk, cslpose_cli/data/trunk/ (trunk.pt, trunk.json with its fingerprint, pretrain.yaml).

    .venv/bin/python scripts/ship_trunk.py RUN [--cpu-hours H] [--partial]

Refuses an unfinished run unless --partial (a trunk from the latest checkpoint of a pretraining
that goes on in later sessions). --cpu-hours: the pretraining's total CPU time, for trunk.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cslpose_cli.nn.trunk import builtin_trunk_dir, read_trunk, trunk_from_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--cpu-hours", type=float, default=None)
    ap.add_argument("--partial", action="store_true")
    a = ap.parse_args()
    note = {"cpu_hours": a.cpu_hours} if a.cpu_hours is not None else {}
    out = trunk_from_run(a.run, builtin_trunk_dir(), note, require_finished=not a.partial)
    src = read_trunk(out)
    meta = json.loads((out / "trunk.json").read_text())
    size = (out / "trunk.pt").stat().st_size / 2**20
    print(f"{out}: {meta['parameters']} parameters, {size:.1f} MB, step {meta['source']['step']}, "
          f"fingerprint {meta['fingerprint'][:12]} ({len(src.state)} tensors)")


if __name__ == "__main__":
    main()
