"""Training throughput of a preset (default configs/cpu.yaml): images/s, the loader's share of step
time, and peak memory of all processes together (trainer + DataLoader workers).

    .venv/bin/python benchmarks/bench_train.py [--config configs/cpu.yaml] [--steps 60] [--workers N]

The data are the built-in objects rendered by `cslpose render-gt` (720 x 540, cached under
--data) and encoded by `cslpose encode`. Figures are medians over the logged windows after a
warm-up; the result is printed and written to docs/results/bench_train.json. The numbers depend on
what else runs on the machine: say so when quoting them.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "cslpose_cli", *args], check=True, stdout=subprocess.DEVNULL)


def make_data(root: Path, images: int) -> Path:
    if (root / "train_synth" / "000000" / "csl").is_dir():
        return root
    _cli("models", "builtin", str(root))
    _cli("render-gt", str(root / "models"), "--out", str(root), "-n", str(images), "--size", "720x540")
    _cli("encode", str(root), "--split", "train_synth")
    return root


def _tree_rss(pid: int) -> int:
    """Resident memory (bytes) of a process and all its descendants (Linux /proc)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) * 1024
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


class PeakSampler(threading.Thread):
    def __init__(self, period: float = 0.1):
        super().__init__(daemon=True)
        self.period, self.peak, self.stop = period, 0, threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.peak = max(self.peak, _tree_rss(os.getpid()))
            time.sleep(self.period)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "configs" / "cpu.yaml"))
    ap.add_argument("--data", default=str(Path(tempfile.gettempdir()) / "cslpose-bench-train"))
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--steps", type=int, default=60, help="steps per phase")
    ap.add_argument("--warmup", type=int, default=10, help="first steps left out of the figures")
    ap.add_argument("--workers", type=int, default=None, help="data.workers (default: the config's)")
    ap.add_argument("--objects", default="[2]", help="data.objects (one network is enough to measure)")
    ap.add_argument("--out", default=str(REPO / "docs" / "results" / "bench_train.json"))
    args = ap.parse_args()

    import torch

    from cslpose_cli.config import load_train_config
    from cslpose_cli.nn.train import train

    root = make_data(Path(args.data), args.images)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_train_config(args.config, [
            f"data.dataset={root}", f"out={tmp}/run", "train.unit=steps", f"train.pretrain={args.steps}",
            f"train.finetune={args.steps}", "train.log_every=5", f"data.objects={args.objects}",
            "train.checkpoint_every=100000", *([f"data.workers={args.workers}"] if args.workers is not None else [])])
        sampler = PeakSampler()
        sampler.start()
        t0 = time.perf_counter()
        (net,) = train(cfg)
        wall = time.perf_counter() - t0
        sampler.stop.set()
        sampler.join()
        lines = [json.loads(s) for s in (Path(cfg.out) / net.name / "metrics.jsonl").read_text().splitlines()]
    result = {"config": str(Path(args.config).relative_to(REPO)) if Path(args.config).is_relative_to(REPO) else args.config,
              "batch_size": cfg.train.batch_size, "input_size": cfg.crop.input_size, "workers": cfg.data.workers,
              "torch_threads": torch.get_num_threads(), "parameters": sum(p.numel() for p in net.model.parameters()),
              "steps": net.step, "wall_s": round(wall, 1), "peak_rss_gb_all_processes": round(sampler.peak / 2**30, 3)}
    for phase in (1, 2):
        sel = [m for m in lines if m["phase"] == phase and m["step"] > args.warmup + (phase - 1) * args.steps]
        result[f"phase{phase}_images_per_s"] = round(statistics.median(m["images_per_s"] for m in sel), 1)
        result[f"phase{phase}_loader_frac"] = round(statistics.median(m["loader_frac"] for m in sel), 4)
    result["load_average_1min"] = os.getloadavg()[0]
    result["command"] = "python benchmarks/bench_train.py " + " ".join(sys.argv[1:])
    for k, v in result.items():
        print(f"{k:32s} {v}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
