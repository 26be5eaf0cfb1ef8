"""The 6-DoF benchmark: does csl beat the usual symmetry handling?

On the built-in T-LESS-like objects, trains csl and the three object-coordinate baselines (plain,
pmos, imos) with the same network, data and step budget (`configs/cpu*.yaml`, one network shared
by all objects), estimates poses for the same detections (GT visible boxes with a 5 % jitter) from
RGB and from RGB-D (depth fusion), scores them with `cslpose eval`, and writes
`docs/results/sixdof.md`.

Runnable in parts and resumable: every step is a `cslpose` command whose output is kept; a rerun
skips finished steps (training resumes from its last checkpoint).

    .venv/bin/python benchmarks/sixdof.py                       # everything (hours on 2 CPU cores)
    .venv/bin/python benchmarks/sixdof.py --methods csl         # one method
    .venv/bin/python benchmarks/sixdof.py --objects 2,4 --steps 200 --work /tmp/six   # a quick look
    .venv/bin/python benchmarks/sixdof.py --report-only         # rewrite the report from what exists
    .venv/bin/python benchmarks/sixdof.py --preset configs/paper.yaml --steps 100000 --train-images 20000 \
        --work bench-sixdof-gpu --out docs/results/sixdof-gpu.md   # on a GPU (not run yet)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("csl", "plain", "pmos", "imos")
INPUTS = ("rgb", "rgbd")
#: Training settings every method shares (on top of the preset, which differs between the methods
#: only in train.method): one network for the objects, lr 1e-3 with a cosine decay (the presets'
#: 1e-4 barely moves in a few thousand CPU steps). On a CPU also: loading in the training process,
#: one torch thread, so that a run takes one of two cores.
SHARED_SETTINGS = ("train.share_objects=true", "train.unit=steps", "train.lr=0.001", "train.lr_schedule=cosine",
                   "train.lr_final=0.00001")
CPU_SETTINGS = ("data.workers=0", "train.threads=1")


#: Everything after this line of an existing report is kept when the report is rewritten.
ANALYSIS_MARK = "<!-- analysis: written by hand, kept when the report is rewritten -->"


def cslpose(*args, log: Path) -> None:
    """Run one cslpose command; append it with its wall time to the work folder's command log
    (commands.jsonl), which the report lists."""
    text = "cslpose " + " ".join(shlex.quote(str(a)) for a in args)
    print("$", text, flush=True)
    t0 = time.time()
    subprocess.run([sys.executable, "-m", "cslpose_cli", *map(str, args)], check=True, cwd=ROOT)
    with open(log, "a", encoding="utf-8") as f:
        f.write(json.dumps({"cmd": text, "seconds": round(time.time() - t0, 1)}) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "bench-sixdof", help="working folder (data, runs, results)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--inputs", default=",".join(INPUTS))
    ap.add_argument("--objects", default="1,2,4", help="comma-separated obj_ids, '' = all six built-in objects "
                    "(default: one of each symmetry class: continuous, 2-fold, 4-fold)")
    ap.add_argument("--train-images", type=int, default=2000)
    ap.add_argument("--test-images", type=int, default=60)
    ap.add_argument("--steps", type=int, default=6000, help="training steps of 16 crops, the same for every method")
    ap.add_argument("--jitter", type=float, default=0.05)
    ap.add_argument("--preset", type=Path, default=ROOT / "configs" / "cpu.yaml",
                    help="training preset; each method runs it with train.method set (a GPU: configs/paper.yaml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="one more training setting for every method (repeatable), e.g. train.batch_size=32")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "sixdof.md")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    inputs = [i for i in args.inputs.split(",") if i]
    work, data = args.work.resolve(), args.work.resolve() / "data"
    objects = ["--objects", args.objects] if args.objects else []
    work.mkdir(parents=True, exist_ok=True)
    log = work / "commands.jsonl"
    if not args.report_only:
        cslpose("models", "builtin", data, log=log)
        for split, n, seed in (("train_synth", args.train_images, 1), ("test", args.test_images, 1000)):
            cslpose("render-gt", data / "models", "--out", data, "--split", split, "-n", n, "--size", "400x300",
                    "--seed", seed, *objects, *(["--objects-per-image", "3-5"] if split == "test" else []), log=log)
        cslpose("encode", data, "--split", "train_synth", log=log)
        cslpose("gt-detections", data, "--split", "test", "--jitter", args.jitter, "--out", data / "dets.json", log=log)
        pre = args.steps * 2 // 5
        for m in methods:
            run = work / "runs" / m
            settings = [f"train.method={m}", *training_settings(args), f"train.pretrain={pre}",
                        f"train.finetune={args.steps - pre}"]
            common = [args.preset.resolve(), "--out", run, "--dataset", data, *(x for kv in settings for x in ("--set", kv))]
            if args.objects:
                common += ["--set", f"data.objects=[{args.objects}]"]
            cslpose("train", *common, *(["--resume"] if (run / "run.json").exists() else []), log=log)
            for inp in inputs:
                res = work / "results" / f"{m}-{inp}"
                csv = res / f"{m}{'-rgbd' if inp == 'rgbd' else ''}_data-test.csv"
                if not csv.exists():
                    cslpose("infer", "--dataset", data, "--split", "test", "--detections", data / "dets.json",
                            "--model", run, "--out", res, "--name", csv.name.split("_")[0],
                            *(["--use-depth"] if inp == "rgbd" else []), log=log)
                if not (res / f"{csv.stem}_scores_bop19.json").exists():
                    cslpose("eval", csv, "--dataset", data, "--split", "test", "--out", res, log=log)
    write_report(args, work, log)


def training_settings(args) -> list[str]:
    """The --set settings every method trains with (besides method and phase lengths)."""
    import torch

    return [*SHARED_SETTINGS, *(() if torch.cuda.is_available() else CPU_SETTINGS), *args.overrides]


def _row(cells) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def write_report(args, work: Path, log: Path) -> None:
    rows, per_obj, per_class = [], [], []
    for m in METHODS:
        for inp in INPUTS:
            res = work / "results" / f"{m}-{inp}"
            files = list(res.glob("*_scores_bop19.json")) if res.is_dir() else []
            if not files:
                continue
            s = json.loads(files[0].read_text())
            label = "RGB-D" if inp == "rgbd" else "RGB"
            rows.append(_row([m, label, *(f"{s[k]:.3f}" for k in ("bop19_average_recall", "bop19_average_recall_vsd",
                                                                  "bop19_average_recall_mssd",
                                                                  "bop19_average_recall_mspd"))]))
            for obj_id, g in s["recall_per_object"].items():
                per_obj.append(_row([m, label, obj_id, g["symmetry_class"], *(f"{g[k]:.3f}" for k in
                                                                              ("ar", "ar_vsd", "ar_mssd", "ar_mspd"))]))
            for cls, g in s["recall_per_symmetry_class"].items():
                per_class.append(_row([m, label, cls, *(f"{g[k]:.3f}" for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd"))]))
    head = ["method", "input", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"]
    lines = ["# 6-DoF benchmark: csl against the usual symmetry handling", "",
             "Built-in T-LESS-like objects (`cslpose models builtin`), synthetic images (`cslpose render-gt`), "
             f"detections = GT visible boxes with a {args.jitter:g} jitter (`cslpose gt-detections`), "
             f"objects {args.objects or 'all'}, one network shared by them per method, {args.steps} steps "
             f"(identical for every method: `{os.path.relpath(args.preset.resolve(), ROOT)}` with `train.method` set per "
             f"method and {', '.join(f'`{kv}`' for kv in training_settings(args))}), {args.train_images} training "
             f"images, {args.test_images} test images.",
             "", _row(head), _row(["---"] * len(head)), *rows, "",
             "## Per symmetry class", "", _row(["method", "input", "class", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"]),
             _row(["---"] * 7), *per_class, "",
             "## Per object", "", _row(["method", "input", "obj_id", "class", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD"]),
             _row(["---"] * 8), *per_obj, "",
             "## Machine and commands", "",
             f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}. "
             "Reproduce: `.venv/bin/python benchmarks/sixdof.py` (the defaults are the settings above; "
             "`--methods`, `--inputs` run parts), which ran these commands (wall time of each on this machine, "
             "shared with other work; a rerun skips finished steps):", "",
             "```", *_command_lines(log), "```", ""]
    old = args.out.read_text(encoding="utf-8") if args.out.is_file() else ""
    lines += [ANALYSIS_MARK, old.split(ANALYSIS_MARK, 1)[1].lstrip("\n") if ANALYSIS_MARK in old else ""]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print("\n".join(lines[:8 + len(rows)]))
    print(f"-> {args.out}")


def _command_lines(log: Path) -> list[str]:
    """Each logged command once (its latest wall time), in the order first run."""
    runs: dict[str, float] = {}
    if log.is_file():
        for line in log.read_text(encoding="utf-8").splitlines():
            entry = json.loads(line)
            runs[entry["cmd"]] = entry["seconds"]
    return [f"{cmd.replace(str(ROOT) + '/', '')}   # {sec / 60:.1f} min" for cmd, sec in runs.items()]


if __name__ == "__main__":
    main()
