"""Training throughput of the presets: images/s, the loader's share of step time, peak memory of
all processes together (trainer + DataLoader workers; resident memory and its anonymous part, i.e.
without the file pages of the memory-mapped crop cache), and the accounting: FLOPs per image of the
training step (counted by torch.utils.flop_counter.FlopCounterMode), the GFLOP/s achieved, the
machine's peak measured in the same run (a large matmul and a conv of the network's shapes, all
threads; in fp32, or in bf16 on a CPU where `train.precision: auto` trains in bf16), their ratio
(MFU) and where the step's time goes (torch.profiler: loader, forward, backward, optimizer, the
rest = Python and logging).

    .venv/bin/python benchmarks/bench_train.py [--config configs/cpu.yaml] [--steps 60] [--set KEY=VALUE ...]
    .venv/bin/python benchmarks/bench_train.py --compare      # the committed preset against the earlier one
    .venv/bin/python benchmarks/bench_train.py --side-by-side [--repeats 3] [--steps 300] [--baseline REV]
        # two per-object networks (configs/cpu.yaml) one after another with all threads, against
        # side by side (train.parallel_networks: auto, one process per thread), eager and compiled
        # (the compile time is in the wall time: give --steps enough to see it paid): crops per second;
        # --baseline: also the preset at git revision REV training the same two networks as it did
    .venv/bin/python benchmarks/bench_train.py --accounting [--baseline REV] [--repeats 3]
        # pose (configs/cpu.yaml), detector (configs/detect-cpu.yaml) and pretraining
        # (configs/pretrain-cpu.yaml, one network for the six built-in parts) with the step compiled
        # and eager; --baseline: the same presets at git revision REV (a temporary worktree), in the
        # same run, alternating, so that both see the same machine

The data are the built-in objects rendered by `cslpose render-gt` (720 x 540, cached under
--data) and encoded by `cslpose encode`. Figures are medians over the logged windows after a
warm-up (and over --repeats); the result is printed and written to docs/results/bench_train.json
(--compare: its "results"; --accounting: its "accounting", or "accounting_bf16" on a CPU with
native bf16; --side-by-side: its "side_by_side").
The numbers depend on what else runs on the machine: say so when quoting them.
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
from contextlib import contextmanager
from pathlib import Path

from cslpose_cli.fileio import write_text_atomic
from toolbox import RESULTS, ROOT, cslpose, machine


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


#: --accounting: preset -> (config, overrides). The pretraining preset's network is shared by the
#: six built-in parts here (a slice each; the real pretraining has a thousand random parts).
PRESETS = {"pose": ("configs/cpu.yaml", ["data.objects=[2]"]),
           "detector": ("configs/detect-cpu.yaml", []),
           "pretrain": ("configs/pretrain-cpu.yaml", ["data.objects=null"])}


def run_sets(cfg_data: dict, root: Path, out: Path, steps: int) -> list[str]:
    """The overrides of a short benchmark run of a preset (its raw YAML ``cfg_data``): ``steps``
    steps per phase (the detector has one phase), no validation, no checkpoint but the last."""
    if cfg_data.get("task") == "detect":
        return [f"data.dataset={root}", f"out={out}", f"train.steps={steps}", "train.log_every=5",
                "train.checkpoint_every=100000", "val.every=0", "train.minutes=0"]
    return [f"data.dataset={root}", f"out={out}", "train.unit=steps", f"train.pretrain={steps}",
            f"train.finetune={steps}", "train.log_every=5", "train.checkpoint_every=100000", "val.every=0",
            "train.minutes=0", "train.init=scratch"]


def train_preset(config: str, sets: list[str]):
    """Train a preset with ``sets`` in this process; returns (config, the network's folder name, its
    parameter count)."""
    from cslpose_cli.config import load_yaml

    if load_yaml(config).get("task") == "detect":
        from cslpose_cli.detect.config import load_detect_config
        from cslpose_cli.detect.train import train_detector

        cfg = load_detect_config(config, sets)
        train_detector(cfg)
        return cfg, "detector", None
    from cslpose_cli.config import load_train_config
    from cslpose_cli.nn.train import train

    cfg = load_train_config(config, sets)
    (net,) = train(cfg)
    return cfg, net.name, sum(p.numel() for p in net.model.parameters())


def measure(config: str, overrides: list[str], args, ddp: int = 0) -> dict:
    """Train ``args.steps`` steps per phase of the preset with ``overrides`` (in this process, or
    under torchrun with ``ddp`` ranks of one thread each) and return its speed and peak memory."""
    import torch

    from cslpose_cli.config import load_yaml

    root = make_data(Path(args.data), args.images)
    with tempfile.TemporaryDirectory() as tmp:
        sets = [*run_sets(load_yaml(config), root, Path(tmp) / "run", args.steps), *overrides]
        sampler = PeakSampler()
        sampler.start()
        t0 = time.perf_counter()
        if ddp:
            from cslpose_cli.config import load_train_config

            cfg = load_train_config(config, sets)
            subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ddp}", "-m", "cslpose_cli", "train", config,
                            *(x for kv in [*sets, "train.threads=1"] for x in ("--set", kv))], check=True,
                           stdout=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
            name = json.loads((Path(cfg.out) / "run.json").read_text())["networks"][0]["name"]
            params = None
        else:
            cfg, name, params = train_preset(config, sets)
        wall = time.perf_counter() - t0
        sampler.stop.set()
        sampler.join()
        lines = [json.loads(s) for s in (Path(cfg.out) / name / "metrics.jsonl").read_text().splitlines()]
        lines = [m for m in lines if "loss" in m]
    result = {"overrides": overrides, "ddp_ranks": ddp, "batch_size": cfg.train.batch_size,
              "input_size": getattr(cfg, "crop", None) and cfg.crop.input_size, "workers": cfg.data.workers,
              "torch_threads": 1 if ddp else torch.get_num_threads(), "parameters": params,
              "wall_s": round(wall, 1), "peak_rss_gb": round(sampler.peak / 2**30, 3),
              "peak_rss_anon_gb": round(sampler.peak_anon / 2**30, 3)}
    for phase in (1, 2):
        sel = [m for m in lines if m["phase"] == phase and m["step"] > args.warmup + (phase - 1) * args.steps]
        if sel:
            result[f"phase{phase}_images_per_s"] = round(statistics.median(m["images_per_s"] for m in sel), 1)
            result[f"phase{phase}_loader_frac"] = round(statistics.median(m["loader_frac"] for m in sel), 4)
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    return result


# -- side by side ---------------------------------------------------------------------------------

#: --side-by-side: label -> overrides of a per-object run of two objects with the machine's threads.
SIDE_BY_SIDE = {"one after another, all threads each": ["train.parallel_networks=1"],
                "side by side, one process per thread": ["train.parallel_networks=auto"],
                "side by side, compiled": ["train.parallel_networks=auto", "train.compile=true"]}


def measure_pair(config: str, overrides: list[str], args) -> dict:
    """Train two per-object networks (objects 1 and 2, ``args.steps`` steps per phase each) with
    ``overrides`` in this process; crops per second of the whole run (both networks' crops over
    the wall time of ``train``, start-up included) and the networks' logged speed (median after
    the warm-up; summed over the networks when they ran at once)."""
    import torch

    from cslpose_cli.config import load_train_config, load_yaml
    from cslpose_cli.nn.train import train
    from cslpose_cli.training.dist import Dist

    root = make_data(Path(args.data), args.images)
    with tempfile.TemporaryDirectory() as tmp:
        sets = [*run_sets(load_yaml(config), root, Path(tmp) / "run", args.steps), "data.objects=[1,2]",
                "train.share_objects=false", *overrides]
        cfg = load_train_config(config, sets)
        try:
            from cslpose_cli.nn.train import side_by_side_count
        except ImportError:  # a --baseline revision from before side by side
            at_once = 1
        else:
            at_once = side_by_side_count(cfg, Dist(0, 1, 0, torch.device("cpu")), 2)
        t0 = time.perf_counter()
        nets = train(cfg)
        wall = time.perf_counter() - t0
        speeds = []
        for net in nets:
            lines = [json.loads(s) for s in (Path(cfg.out) / net.name / "metrics.jsonl").read_text().splitlines()]
            speeds.append(statistics.median(m["images_per_s"] for m in lines
                                            if "loss" in m and m["step"] > args.warmup))
    crops = sum(n.step for n in nets) * cfg.train.batch_size
    logged = sum(speeds) if at_once > 1 else statistics.mean(speeds)
    return {"overrides": overrides, "networks_at_once": at_once, "threads": torch.get_num_threads(),
            "steps_per_network": nets[0].step, "wall_s": round(wall, 1), "crops_per_s": round(crops / wall, 1),
            "logged_images_per_s": round(logged, 1), "load_average_1min": round(os.getloadavg()[0], 2)}


def side_by_side(args) -> None:
    """--side-by-side: the rows of SIDE_BY_SIDE (and the preset at --baseline REV), each in a fresh
    process, --repeats times alternating."""
    make_data(Path(args.data), args.images)
    config = Path(args.config).resolve()
    rel = config.relative_to(ROOT) if config.is_relative_to(ROOT) else None
    with baseline_tree(args.baseline) as tree:
        # label -> (config, overrides, the worktree whose package trains it)
        variants = {label: (str(config), [*sets, *args.overrides], None) for label, sets in SIDE_BY_SIDE.items()}
        if tree:
            if rel is None:
                raise SystemExit("--baseline needs a --config inside the repository")
            variants = {f"{args.baseline}: its preset, one after another, all threads each":
                        (str(tree / rel), list(args.overrides), tree), **variants}
        for conf, sets, pkg in {(c, p): (c, s, p) for c, s, p in variants.values()}.values():
            child(conf, sets, args, baseline=pkg, extra=["--pair", "--steps", "5", "--warmup", "0"])
        runs: dict[str, list[dict]] = {}  # (those runs cut both networks' crop caches: no row pays for it)
        for _ in range(args.repeats):
            for label, (conf, sets, pkg) in variants.items():
                runs.setdefault(label, []).append(child(conf, sets, args, baseline=pkg, extra=["--pair"]))
                print(label, json.dumps(runs[label][-1]), flush=True)
    rows = [{"label": label, **{k: round(statistics.median(r[k] for r in rs), 1)
                                for k in ("wall_s", "crops_per_s", "logged_images_per_s")},
             "networks_at_once": rs[0]["networks_at_once"], "steps_per_network": rs[0]["steps_per_network"],
             "runs": rs} for label, rs in runs.items()]
    if args.baseline:
        for row in rows:
            for k in ("crops_per_s", "logged_images_per_s"):
                row[f"{k}_vs_baseline"] = round(row[k] / rows[0][k], 2)
    update_report(args.out, side_by_side={"config": str(rel or config), "machine": machine(),
                                          "command": "python benchmarks/bench_train.py " + " ".join(sys.argv[1:]),
                                          "baseline": args.baseline, "rows": rows})


@contextmanager
def baseline_tree(rev: str | None):
    """A temporary git worktree of the repository at ``rev`` (None: yields None), removed after."""
    if not rev:
        yield None
        return
    tree = Path(tempfile.mkdtemp(prefix="cslpose-baseline-")) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), rev], check=True,
                   capture_output=True)
    try:
        yield tree
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)


# -- accounting -----------------------------------------------------------------------------------

def step_flops(config: str, overrides: list[str], args) -> dict:
    """FLOPs per image of the training step (forward + backward; the optimizer and elementwise
    losses are not counted), per phase: a short eager run of the preset under FlopCounterMode."""
    from torch.utils.flop_counter import FlopCounterMode

    from cslpose_cli.config import load_yaml

    root = make_data(Path(args.data), args.images)
    raw = load_yaml(config)
    out = {}
    phases = (1,) if raw.get("task") == "detect" else (1, 2)
    for phase in phases:
        with tempfile.TemporaryDirectory() as tmp:
            sets = run_sets(raw, root, Path(tmp) / "run", 2)
            if phase == 2:
                sets += ["train.pretrain=0"]
            elif raw.get("task") != "detect":
                sets += ["train.finetune=0"]
            with FlopCounterMode(display=False) as counter:
                cfg, _, _ = train_preset(config, [*sets, *overrides, "train.compile=false"])
            out[f"phase{phase}_gflop_per_image"] = round(counter.get_total_flops() / (2 * cfg.train.batch_size) / 1e9, 4)
    return out


def step_breakdown(config: str, overrides: list[str], args) -> dict:
    """Milliseconds per step in the engine's profiler regions (cslpose.loader, .forward,
    .backward, .optimizer; "other" = the rest of cslpose.step: Python, logging), from a profiled
    eager run, the first ``args.warmup`` steps left out."""
    from torch.profiler import ProfilerActivity, profile

    from cslpose_cli.config import load_yaml

    root = make_data(Path(args.data), args.images)
    with tempfile.TemporaryDirectory() as tmp:
        sets = [*run_sets(load_yaml(config), root, Path(tmp) / "run", args.steps), *overrides, "train.compile=false"]
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            train_preset(config, sets)
    events = [e for e in prof.events() if e.name.startswith("cslpose.")]
    steps = sorted((e for e in events if e.name == "cslpose.step"), key=lambda e: e.time_range.start)[args.warmup:]
    if not steps:
        return {}
    lo = steps[0].time_range.start
    parts = {"loader": 0.0, "forward": 0.0, "backward": 0.0, "optimizer": 0.0}
    for e in events:
        key = e.name.split(".", 1)[1]
        if key in parts and e.time_range.start >= lo:
            parts[key] += e.time_range.elapsed_us() / 1e3
    step_ms = sum(e.time_range.elapsed_us() for e in steps) / 1e3
    res = {k: round(v / len(steps), 2) for k, v in parts.items()}
    res["other"] = round(step_ms / len(steps) - sum(res.values()), 2)
    res["step"] = round(step_ms / len(steps), 2)
    return res


def peak_gflops(repeats: int = 20, precision: str = "fp32") -> dict:
    """The machine's GFLOP/s with all threads: a 2048 x 2048 matmul, and the 3 x 3 convolution of
    64 -> 64 channels on 16 x 32 x 32 (channels_last: the pose network's half-resolution level); in
    fp32, or under bf16 autocast (``precision="bf16"``, as the presets train where the CPU has it)."""
    import contextlib

    import torch

    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False).to(memory_format=torch.channels_last)
    x = torch.randn(16, 64, 32, 32).contiguous(memory_format=torch.channels_last)
    cast = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bf16" else contextlib.nullcontext()

    def rate(fn, flops: float) -> float:
        with torch.no_grad(), cast:
            for _ in range(3):
                fn()
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn()
                best = min(best, time.perf_counter() - t0)
        return round(flops / best / 1e9, 1)

    mm = rate(lambda: a @ b, 2 * 2048**3)
    cv = rate(lambda: conv(x), 2 * 16 * 64 * 64 * 9 * 32 * 32)
    return {"matmul_gflops": mm, "conv_gflops": cv, "peak_gflops": max(mm, cv), "threads": torch.get_num_threads(),
            "precision": precision}


def child(config: str, sets: list[str], args, *, baseline: Path | None = None, extra: list[str] = ()) -> dict:
    """One measurement in a fresh process (``baseline``: with the package of that worktree)."""
    cmd = [sys.executable, __file__, "--json", "--config", config, "--data", args.data, "--images", str(args.images),
           "--steps", str(args.steps), "--warmup", str(args.warmup), *extra,
           *(x for kv in sets for x in ("--set", kv))]
    env = {**os.environ, "PYTHONPATH": str(baseline)} if baseline else None
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout.strip().splitlines()[-1]
    return json.loads(out)


def machine_precision() -> str:
    """What ``train.precision: auto`` trains in on this machine's CPU: fp32 or bf16."""
    import torch

    from cslpose_cli.training.dist import resolve_precision

    return resolve_precision("auto", torch.device("cpu"))


def accounting(args) -> None:
    """--accounting: every preset, eager and compiled (and at --baseline REV), --repeats times
    alternating; FLOPs, peak, MFU and the step breakdown."""
    make_data(Path(args.data), args.images)
    variants = {"eager": ["train.compile=false"], "compiled": ["train.compile=true"]}
    precision = machine_precision()
    with baseline_tree(args.baseline) as worktree:
        peak_before = peak_gflops(precision=precision)
        rows = []
        for name, (rel, sets) in PRESETS.items():
            config = str(ROOT / rel)
            runs: dict[str, list[dict]] = {}
            for _ in range(args.repeats):
                if worktree:  # the revision's package and its preset
                    runs.setdefault("baseline", []).append(child(str(worktree / rel), sets, args, baseline=worktree))
                for v, vsets in variants.items():
                    runs.setdefault(v, []).append(child(config, [*sets, *vsets], args))
            acc = child(config, sets, args, extra=["--account"])
            row = {"preset": name, "config": rel, "overrides": sets, **acc}
            for v, results in runs.items():
                row[v] = {k: round(statistics.median(r[k] for r in results), 1)
                          for k in ("phase1_images_per_s", "phase2_images_per_s", "wall_s") if k in results[0]}
                row[v]["runs"] = [{k: r.get(k) for k in ("phase1_images_per_s", "phase2_images_per_s", "wall_s")}
                                  for r in results]
            rows.append(row)
            print(json.dumps(row), flush=True)
        peak_after = peak_gflops(precision=precision)
        peak = max(peak_before["peak_gflops"], peak_after["peak_gflops"])
        for row in rows:
            for v in (*variants, "baseline"):
                if v not in row:
                    continue
                for ph in (1, 2):
                    ips, fl = row[v].get(f"phase{ph}_images_per_s"), row.get(f"phase{ph}_gflop_per_image")
                    if ips and fl:
                        row[v][f"phase{ph}_gflops"] = round(ips * fl, 1)
                        row[v][f"phase{ph}_mfu"] = round(ips * fl / peak, 3)
        # fp32 machines write "accounting", others "accounting_bf16": each keeps its own table.
        update_report(args.out, **{"accounting" if precision == "fp32" else f"accounting_{precision}": {
            "command": "python benchmarks/bench_train.py " + " ".join(sys.argv[1:]), "machine": machine(),
            "precision": precision, "baseline": args.baseline,
            "peak": {"before": peak_before, "after": peak_after, "peak_gflops": peak},
            "load_average_1min": round(os.getloadavg()[0], 2), "presets": rows}})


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
    ap.add_argument("--accounting", action="store_true", help="FLOPs, peak, MFU and step breakdown of every preset, "
                    "eager and compiled")
    ap.add_argument("--baseline", metavar="REV", help="with --accounting or --side-by-side: also measure the "
                    "preset(s) at this git revision")
    ap.add_argument("--repeats", type=int, default=2, help="with --accounting: measurements per variant")
    ap.add_argument("--side-by-side", action="store_true", help="two per-object networks one after another with "
                    "all threads against side by side (train.parallel_networks), --repeats times")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one measurement as JSON on stdout
    ap.add_argument("--pair", action="store_true", help=argparse.SUPPRESS)  # with --json: measure_pair
    ap.add_argument("--account", action="store_true", help=argparse.SUPPRESS)  # with --json: FLOPs and breakdown
    ap.add_argument("--out", default=str(RESULTS / "bench_train.json"))
    args = ap.parse_args()
    if args.json:
        if args.pair:
            print(json.dumps(measure_pair(args.config, args.overrides, args)))
        elif args.account:
            print(json.dumps({**step_flops(args.config, args.overrides, args),
                              "breakdown_ms": step_breakdown(args.config, args.overrides, args)}))
        else:
            print(json.dumps(measure(args.config, args.overrides, args, args.ddp)))
        return
    if args.accounting:
        accounting(args)
        return
    if args.side_by_side:
        side_by_side(args)
        return
    rows = [(label, sets, 0) for label, sets in COMPARE.items()] if args.compare else [("run", args.overrides, args.ddp)]
    if args.compare:
        rows.append(("preset under torchrun, 2 ranks x 1 thread", [], 2))
    results = []
    for label, sets, ddp in rows:
        results.append({"label": label, **child(args.config, [f"data.objects={args.objects}", *sets], args,
                                                 extra=["--ddp", str(ddp)])})
        r = results[-1]
        print(f"{label}: {r['phase1_images_per_s']} / {r['phase2_images_per_s']} img/s, loader "
              f"{r['phase1_loader_frac']:.1%} / {r['phase2_loader_frac']:.1%}, peak RSS {r['peak_rss_gb']} GB "
              f"(anonymous {r['peak_rss_anon_gb']} GB)", flush=True)
    config = str(Path(args.config).relative_to(ROOT)) if Path(args.config).is_relative_to(ROOT) else args.config
    update_report(args.out, config=config, command="python benchmarks/bench_train.py " + " ".join(sys.argv[1:]),
                  machine=machine(), results=results)


def update_report(path: str, **keys) -> None:
    """Set ``keys`` of the JSON report at ``path``, atomically, keeping its other keys (--compare
    writes config, command, machine and results; --accounting writes accounting)."""
    doc = json.loads(Path(path).read_text()) if Path(path).is_file() else {}
    doc.update(keys)
    write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
    print(f"-> {path} ({', '.join(keys)})")


if __name__ == "__main__":
    main()
