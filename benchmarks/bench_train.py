"""Training throughput of a preset (default configs/cpu.yaml): images/s, the loader's share of step
time, and peak memory of all processes together (trainer + DataLoader workers; resident memory and
its anonymous part, i.e. without the file pages of the memory-mapped crop cache).

    .venv/bin/python benchmarks/bench_train.py [--config configs/cpu.yaml] [--steps 60] [--set KEY=VALUE ...]
    .venv/bin/python benchmarks/bench_train.py --compare      # the committed preset against the earlier one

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

from cslpose_cli.fileio import write_text_atomic
from toolbox import RESULTS, ROOT, cslpose


def make_data(root: Path, images: int) -> Path:
    if (root / "train_synth" / "000000" / "csl").is_dir():
        return root
    cslpose("models", "builtin", root)
    cslpose("render-gt", root / "models", "--out", root, "-n", images, "--size", "720x540")
    cslpose("encode", root, "--split", "train_synth")
    return root


#: The network this project trained before the CPU recipe (configs/cpu.yaml of December 2026).
EARLIER_NET = ["model.widths=[16,32,48,64]", "model.growth=[8,8,16,16]", "model.decoder_widths=[48,32,16]",
               "model.decoder_growth=[16,8,8]", "model.norm=none", "model.activation=selu", "model.context=none"]
#: ... and its data path and precision.
EARLIER = [*EARLIER_NET, "model.output_init=1.0", "crop.box=obj", "data.min_visib_fract=0.1", "loss.coord=l2",
           "train.precision=fp32", "data.cache=false", "data.crop_variants=0", "data.workers=2", "train.threads=1"]


def _tree_rss(pid: int, key: str = "VmRSS:") -> int:
    """Resident memory (bytes; ``key`` RssAnon: for the anonymous part) of a process and all its
    descendants (Linux /proc)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith(key):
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
        self.period, self.peak, self.peak_anon, self.stop = period, 0, 0, threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.peak = max(self.peak, _tree_rss(os.getpid()))
            self.peak_anon = max(self.peak_anon, _tree_rss(os.getpid(), "RssAnon:"))
            time.sleep(self.period)


#: --compare: label -> overrides of the preset. Rows 1-3 are the same network (the earlier one).
COMPARE = {
    "earlier preset (SELU, fp32, 2 loader workers, 1 torch thread, crops cut from the images)": EARLIER,
    "same network, crop cache + loading thread + 2 torch threads": [*EARLIER_NET, "train.precision=fp32"],
    "same network, + bf16 autocast": [*EARLIER_NET, "train.precision=bf16"],
    "preset (2x wider, BatchNorm + ReLU, context, bf16, cache, 2 threads)": [],
    "preset, 1 torch thread": ["train.threads=1"],
}


def measure(config: str, overrides: list[str], args, ddp: int = 0) -> dict:
    """Train ``2 x args.steps`` steps of the preset with ``overrides`` (in this process, or under
    torchrun with ``ddp`` ranks of one thread each) and return its speed and peak memory."""
    import torch

    from cslpose_cli.config import load_train_config

    root = make_data(Path(args.data), args.images)
    with tempfile.TemporaryDirectory() as tmp:
        sets = [f"data.dataset={root}", f"out={tmp}/run", "train.unit=steps", f"train.pretrain={args.steps}",
                f"train.finetune={args.steps}", "train.log_every=5", f"data.objects={args.objects}",
                "train.checkpoint_every=100000", "val.every=0", "train.minutes=0", "train.init=scratch", *overrides]
        cfg = load_train_config(config, sets)
        sampler = PeakSampler()
        sampler.start()
        t0 = time.perf_counter()
        if ddp:
            subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ddp}", "-m", "cslpose_cli", "train", config,
                            *(x for kv in [*sets, "train.threads=1"] for x in ("--set", kv))], check=True,
                           stdout=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
            name = json.loads((Path(cfg.out) / "run.json").read_text())["networks"][0]["name"]
            params = None
        else:
            from cslpose_cli.nn.train import train

            (net,) = train(cfg)
            name, params = net.name, sum(p.numel() for p in net.model.parameters())
        wall = time.perf_counter() - t0
        sampler.stop.set()
        sampler.join()
        lines = [json.loads(s) for s in (Path(cfg.out) / name / "metrics.jsonl").read_text().splitlines()]
        lines = [m for m in lines if "loss" in m]
    result = {"overrides": overrides, "ddp_ranks": ddp, "batch_size": cfg.train.batch_size,
              "input_size": cfg.crop.input_size, "workers": cfg.data.workers,
              "torch_threads": 1 if ddp else torch.get_num_threads(), "parameters": params,
              "wall_s": round(wall, 1), "peak_rss_gb": round(sampler.peak / 2**30, 3),
              "peak_rss_anon_gb": round(sampler.peak_anon / 2**30, 3)}
    for phase in (1, 2):
        sel = [m for m in lines if m["phase"] == phase and m["step"] > args.warmup + (phase - 1) * args.steps]
        result[f"phase{phase}_images_per_s"] = round(statistics.median(m["images_per_s"] for m in sel), 1)
        result[f"phase{phase}_loader_frac"] = round(statistics.median(m["loader_frac"] for m in sel), 4)
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "cpu.yaml"))
    ap.add_argument("--data", default=str(Path(tempfile.gettempdir()) / "cslpose-bench-train"))
    ap.add_argument("--images", type=int, default=30)
    ap.add_argument("--steps", type=int, default=100, help="steps per phase")
    ap.add_argument("--warmup", type=int, default=10, help="first steps left out of the figures")
    ap.add_argument("--objects", default="[2]", help="data.objects (one network is enough to measure)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--ddp", type=int, default=0, help="run under torchrun with this many ranks (1 thread each)")
    ap.add_argument("--compare", action="store_true", help="the rows of COMPARE and the preset under torchrun "
                    "with 2 ranks, each in its own process")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one measurement as JSON on stdout
    ap.add_argument("--out", default=str(RESULTS / "bench_train.json"))
    args = ap.parse_args()
    if args.json:
        print(json.dumps(measure(args.config, args.overrides, args, args.ddp)))
        return
    rows = [(label, sets, 0) for label, sets in COMPARE.items()] if args.compare else [("run", args.overrides, args.ddp)]
    if args.compare:
        rows.append(("preset under torchrun, 2 ranks x 1 thread", [], 2))
    results = []
    for label, sets, ddp in rows:
        cmd = [sys.executable, __file__, "--json", "--config", args.config, "--data", args.data, "--images",
               str(args.images), "--steps", str(args.steps), "--warmup", str(args.warmup), "--objects", args.objects,
               "--ddp", str(ddp), *(x for kv in sets for x in ("--set", kv))]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
        results.append({"label": label, **json.loads(out)})
        r = results[-1]
        print(f"{label}: {r['phase1_images_per_s']} / {r['phase2_images_per_s']} img/s, loader "
              f"{r['phase1_loader_frac']:.1%} / {r['phase2_loader_frac']:.1%}, peak RSS {r['peak_rss_gb']} GB "
              f"(anonymous {r['peak_rss_anon_gb']} GB)", flush=True)
    doc = {"config": str(Path(args.config).relative_to(ROOT)) if Path(args.config).is_relative_to(ROOT) else args.config,
           "command": "python benchmarks/bench_train.py " + " ".join(sys.argv[1:]), "results": results}
    write_text_atomic(args.out, json.dumps(doc, indent=2) + "\n")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
