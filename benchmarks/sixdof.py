"""The 6-DoF benchmark: does csl beat the usual symmetry handling at equal training budgets?

On the built-in T-LESS-like objects 1 (continuous), 2 (2-fold) and 4 (4-fold), trains csl and the
three object-coordinate baselines (plain, pmos, imos) with the same data, network, recipe
(`configs/cpu.yaml`, with `train.method` set per method) and wall-time budget (`--minutes`,
the step count fixed from the measured speed), estimates poses for the same detections (GT visible
boxes with a 5 % jitter) from RGB and from RGB-D (depth fusion), each as first measured and with
infer's refinement (verified hypotheses; with depth also ICP), scores them with `cslpose eval`,
and writes `docs/results/sixdof.md` and `docs/results/sixdof.json`.

Runnable in parts and resumable: every step is a `cslpose` command whose output is kept; a rerun
skips finished steps (training resumes from its last checkpoint).

    .venv/bin/python benchmarks/sixdof.py                           # everything (~2.5 h on 2 cores)
    .venv/bin/python benchmarks/sixdof.py --methods csl --budgets 10
    .venv/bin/python benchmarks/sixdof.py --budgets 2 --work /tmp/six --out /tmp/six.md   # a quick look
    .venv/bin/python benchmarks/sixdof.py --report-only             # rewrite the report from what exists
    .venv/bin/python benchmarks/sixdof.py --preset configs/paper.yaml --budgets 60 --parallel 1 \\
        --train-images 20000 --work bench-sixdof-gpu --out docs/results/sixdof-gpu.md      # on a GPU

With ``--parallel 2`` (the default on a CPU) two trainings of the same budget run side by side,
each with one torch thread (and its loading thread), so every run of a budget gets the same share
of the machine.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from toolbox import (ROOT, cslpose, cslpose_parallel, machine, report_commands, save_report, table_row,
                     with_earlier_rows)

METHODS = ("csl", "plain", "pmos", "imos")
#: input -> (label, `cslpose infer` options). rgb and rgbd are the comparison as first measured (no
#: refinement, one pose hypothesis, the detection score); the refined ones are infer's defaults.
INPUTS = {"rgb": ("RGB", ["--refine", "none", "--hypotheses", "1", "--score", "det"]),
          "rgbd": ("RGB-D", ["--use-depth", "--refine", "none", "--hypotheses", "1", "--score", "det"]),
          "rgb-verified": ("RGB, verified hypotheses", []),
          "rgbd-icp": ("RGB-D, ICP + verified hypotheses", ["--use-depth"])}


def prepare_data(data: Path, log: Path, *, train_images: int = 2000, test_images: int = 60,
                 objects: str = "1,2,4", jitter: float = 0.05, random_parts: tuple[int, int] | None = None) -> None:
    """The benchmark's dataset: train_synth, val_synth (held-out validation), test (3-5 objects per
    image), the csl maps of the first two, and the test detections (GT boxes with a jitter). The
    models are the built-in objects, or ``random_parts`` = (count, seed) parts of `cslpose models random`."""
    obj = ["--objects", objects] if objects else []
    if not (data / "models" / "models_info.json").is_file():
        if random_parts:
            cslpose("models", "random", random_parts[0], "--out", data, "--seed", random_parts[1], log=log)
        else:
            cslpose("models", "builtin", data, log=log)
    for split, n, seed, extra in (("train_synth", train_images, 1, []), ("val_synth", 200, 500, []),
                                  ("test", test_images, 1000, ["--objects-per-image", "3-5"])):
        cslpose("render-gt", data / "models", "--out", data, "--split", split, "-n", n, "--size", "400x300",
                "--seed", seed, *obj, *extra, log=log)  # finished images are skipped
    for split in ("train_synth", "val_synth"):
        cslpose("encode", data, "--split", split, log=log)
    if not (data / "dets.json").is_file():
        cslpose("gt-detections", data, "--split", "test", "--jitter", jitter, "--out", data / "dets.json", log=log)


def train_command(preset: Path, method: str, minutes: float, run: Path, data: Path, args) -> list:
    """`cslpose train` of one method and budget (resumes an existing run)."""
    sets = [f"train.method={method}", "val.split=val_synth", "train.init=scratch", *args.overrides]  # all from scratch
    if args.objects:
        sets.append(f"data.objects=[{args.objects}]")
    if args.parallel > 1:
        sets.append("train.threads=1")
    cmd = ["train", preset.resolve(), "--out", run, "--dataset", data, "--minutes", minutes,
           *(x for kv in sets for x in ("--set", kv))]
    return cmd + (["--resume"] if (run / "run.json").exists() else [])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "bench-sixdof", help="working folder (data, runs, results)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--inputs", default=",".join(INPUTS))
    ap.add_argument("--budgets", default="10,20,30", help="training minutes of every method")
    ap.add_argument("--csl-budgets", default="60", help="extra budgets for csl only")
    ap.add_argument("--objects", default="1,2,4", help="comma-separated obj_ids, '' = all six built-in objects")
    ap.add_argument("--train-images", type=int, default=2000)
    ap.add_argument("--test-images", type=int, default=60)
    ap.add_argument("--jitter", type=float, default=0.05)
    ap.add_argument("--parallel", type=int, default=None, help="trainings side by side (default: 2 on a CPU, 1 on a GPU)")
    ap.add_argument("--preset", type=Path, default=ROOT / "configs" / "cpu.yaml",
                    help="training preset; each method runs it with train.method set (a GPU: configs/paper.yaml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="one more training setting for every method (repeatable), e.g. train.batch_size=32")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "sixdof.md")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if args.parallel is None:
        import torch

        args.parallel = 1 if torch.cuda.is_available() else 2
    methods = [m for m in args.methods.split(",") if m]
    inputs = [i for i in args.inputs.split(",") if i]
    if set(inputs) - set(INPUTS):
        ap.error(f"--inputs: unknown {sorted(set(inputs) - set(INPUTS))} (known: {', '.join(INPUTS)})")
    budgets = [float(b) for b in args.budgets.split(",") if b]
    extra = [float(b) for b in args.csl_budgets.split(",") if b] if "csl" in methods else []
    work, data = args.work.resolve(), args.work.resolve() / "data"
    work.mkdir(parents=True, exist_ok=True)
    log = work / "commands.jsonl"
    runs = [(m, b) for b in budgets for m in methods] + [("csl", b) for b in extra if b not in budgets]
    if not args.report_only:
        prepare_data(data, log, train_images=args.train_images, test_images=args.test_images, objects=args.objects,
                     jitter=args.jitter)
        todo = [train_command(args.preset, m, b, run_dir(work, m, b), data, args) for m, b in runs
                if not finished(run_dir(work, m, b))]
        cslpose_parallel(todo, log, args.parallel)
        for m, b in runs:
            for inp in inputs:
                infer_and_score(run_dir(work, m, b), data, work / "results" / f"{m}-{b:g}min-{inp}",
                                f"{m}{b:g}min{'' if inp == 'rgb' else '-' + inp.replace('-', '')}", inp, log)
    write_report(args, work, log, runs)


def infer_and_score(run: Path, data: Path, res: Path, name: str, inp: str, log: Path) -> None:
    """`cslpose infer` of a run on the test split (the jittered GT boxes; RGB or RGB-D) and `cslpose
    eval` of its results into ``res``; each step skipped when its output exists."""
    csv = res / f"{name}_data-test.csv"
    if not csv.exists():
        cslpose("infer", "--dataset", data, "--split", "test", "--detections", data / "dets.json", "--model", run,
                "--out", res, "--name", name, *INPUTS[inp][1], log=log)
    if not (res / f"{csv.stem}_scores_bop19.json").exists():
        cslpose("eval", csv, "--dataset", data, "--split", "test", "--out", res, log=log)


def run_dir(work: Path, method: str, minutes: float) -> Path:
    return work / "runs" / f"{method}-{minutes:g}min"


def finished(run: Path) -> bool:
    """Whether every network of a run has finished (its checkpoint says so)."""
    info = run / "run.json"
    if not info.is_file():
        return False
    import torch

    for net in json.loads(info.read_text())["networks"]:
        ckpt = run / net["name"] / "checkpoint.pt"
        if not ckpt.is_file() or not torch.load(ckpt, map_location="cpu", weights_only=True).get("finished"):
            return False
    return True


def last_validation(run: Path) -> dict | None:
    """A run's steps and training minutes (summed over its networks; ``network_minutes``: the
    least and most of one network) and its last held-out validation: every figure weighted by the
    networks' validation instances. None without any."""
    if not (run / "run.json").is_file():
        return None
    steps, seconds, last = 0, [], []
    for net in json.loads((run / "run.json").read_text())["networks"]:
        path = run / net["name"] / "metrics.jsonl"
        lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()] if path.is_file() else []
        vals = [(x["step"], x["val"]) for x in lines if "val" in x]
        if vals and vals[-1][1].get("instances"):
            steps += vals[-1][0]
            seconds.append(vals[-1][1].get("elapsed_s", 0.0))
            last.append(vals[-1][1])
    if not last:
        return None
    n = sum(v["instances"] for v in last)
    keys = set.intersection(*(set(v) for v in last)) - {"instances", "seconds", "setup_seconds", "elapsed_s"}
    return {"steps": steps, "minutes": round(sum(seconds) / 60, 1), "networks": len(last),
            "network_minutes": [round(min(seconds) / 60, 2), round(max(seconds) / 60, 2)],
            **{k: round(sum(v[k] * v["instances"] for v in last) / n, 4) for k in sorted(keys)}}


def score_fields(res: Path) -> dict | None:
    """AR, its VSD / MSSD / MSPD parts and AR per symmetry class of the `cslpose eval` scores in
    the folder ``res`` (None when it holds none)."""
    files = sorted(res.glob("*_scores_bop19.json")) if res.is_dir() else []
    if not files:
        return None
    s = json.loads(files[0].read_text())
    cls = s.get("recall_per_symmetry_class", {})
    return {"AR": round(s["bop19_average_recall"], 4), "AR_VSD": round(s["bop19_average_recall_vsd"], 4),
            "AR_MSSD": round(s["bop19_average_recall_mssd"], 4), "AR_MSPD": round(s["bop19_average_recall_mspd"], 4),
            "AR_discrete": round(cls.get("discrete", {}).get("ar", float("nan")), 4),
            "AR_continuous": round(cls.get("continuous", {}).get("ar", float("nan")), 4)}


def collect(work: Path, runs) -> list[dict]:
    """One record per (method, budget, input) that has scores."""
    out = []
    for m, b in runs:
        run = run_dir(work, m, b)
        if not (run / "run.json").is_file():
            continue
        val = last_validation(run) or {}
        precision = json.loads((run / "run.json").read_text()).get("precision", "fp32")
        for inp in INPUTS:
            scores = score_fields(work / "results" / f"{m}-{b:g}min-{inp}")
            if scores is None:
                continue
            out.append({"method": m, "input": inp, "minutes": b, "precision": precision, "steps": val.get("steps"),
                        "train_minutes_measured": val.get("minutes"), **scores,
                        "val_star_or_xyz_ratio": val.get("star_ratio", val.get("xyz_ratio")),
                        "val_seg_iou": val.get("seg_iou")})
    return out


def write_report(args, work: Path, log: Path, runs) -> None:
    json_path = args.out.with_suffix(".json")
    rows = with_earlier_rows(json_path, collect(work, runs), ("method", "input", "minutes", "precision"))
    head = ["method", "input", "minutes", "precision", "steps", "AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR discrete",
            "AR continuous", "held-out coord / const", "held-out seg IoU"]
    table = [table_row(head), table_row(["---"] * len(head))]
    for r in sorted(rows, key=lambda r: (r["minutes"], r["precision"] != "fp32", METHODS.index(r["method"]),
                                         list(INPUTS).index(r["input"]))):
        table.append(table_row([r["method"], INPUTS[r["input"]][0], f"{r['minutes']:g}", r["precision"], r["steps"],
                                *(f"{r[k]:.3f}" for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR_discrete",
                                                           "AR_continuous")),
                                r["val_star_or_xyz_ratio"], r["val_seg_iou"]]))
    preset = os.path.relpath(args.preset.resolve(), ROOT)
    from cslpose_cli.config import load_train_config

    from cslpose_cli.nn.share import resolve_share_objects

    cfg = load_train_config(args.preset, args.overrides)
    parts = len(args.objects.split(",")) if args.objects else 6
    shared = any(resolve_share_objects(cfg.train.share_objects, parts, b, cfg.data.negatives) for _, b in runs)
    lines = ["# 6-DoF benchmark: csl against the usual symmetry handling, at equal training budgets", "",
             "Built-in T-LESS-like objects (`cslpose models builtin`), objects "
             f"{args.objects or 'all'} (continuous, 2-fold, 4-fold), {args.train_images} synthetic training images "
             f"(`cslpose render-gt`), {args.test_images} test images with 3-5 objects each, detections = GT visible "
             f"boxes with a {args.jitter:g} jitter (`cslpose gt-detections`). Every method trains "
             f"{'one network shared by the objects' if shared else 'one network per object'} with `{preset}` "
             "(`train.method` set per method"
             + (", " + ", ".join(f"`{kv}`" for kv in args.overrides) if args.overrides else "")
             + f") for the budget in minutes (`cslpose train --minutes`: the step count is fixed from the measured "
             f"speed; `steps` summed over a run's networks), {args.parallel} trainings side by side"
             + (" with one torch thread each" if args.parallel > 1 else "") + ". `precision`: what the runs trained "
             "in (`train.precision: auto`: bf16 on a CPU with native bf16, which here trained 2.4x the steps in the "
             "same minutes, else fp32; compare rows of different machines by their steps). `held-out coord / const` "
             "is the last validation's coordinate error (star for csl, object points for the baselines) as a "
             "fraction of the best constant output's, on `val_synth`. Figures also in `"
             f"{os.path.relpath(json_path, ROOT)}`.", "", *table, "",
             "## Machine and commands", "",
             f"{machine()}. "
             "Reproduce: `.venv/bin/python benchmarks/sixdof.py` (the defaults are the settings above), which ran "
             "these commands (wall time of each; a rerun skips finished steps):", "",
             "```", *report_commands(args.out, log), "```", ""]
    save_report(args.out, lines, rows)
    print("\n".join(table))
    print(f"-> {args.out}, {json_path}")


if __name__ == "__main__":
    main()
