"""Many objects at a fixed CPU budget: one network shared by all parts against one network per part.

For each part set (the six built-in parts; N random parts of `cslpose models random` with T-LESS's
mix of symmetries, from a seed the trunk's pretraining never used), renders a training split, a
held-out validation split and a fresh test split (`benchmarks/sixdof.py`'s data: 400 x 300, the
test with 3-5 parts per image, detections = GT visible boxes with a 5 % jitter), trains csl from
the shipped trunk (`configs/cpu.yaml`) in both modes at equal total budgets (`--minutes` in all:
per-object mode splits it between the networks), infers (`--inputs`: rgb and rgbd as first
measured, no refinement and one hypothesis; rgb-verified and rgbd-icp with infer's refinement) and
scores with `cslpose eval`. Writes docs/results/many.md and docs/results/many.json: a list of
{"objects", "set", "mode", "total_minutes", "train_minutes", "network_minutes" ([least, most] of one
network), "steps", "precision", "input", "AR", "AR_discrete", "AR_continuous",
"held_out_star_over_const"}.

Runnable in parts and resumable (every step is a kept `cslpose` command; training resumes):

    .venv/bin/python benchmarks/many.py                                   # 6 built-in + 12 random, 30/60/120 min
    .venv/bin/python benchmarks/many.py --sets builtin --budgets 30       # one set, one budget
    .venv/bin/python benchmarks/many.py --random 4 --budgets 2 --train-images 200 --test-images 10 \\
        --work /tmp/many --out /tmp/many.md                               # a quick look that it runs
    .venv/bin/python benchmarks/many.py --report-only

The report keeps the rows it already holds that a run does not measure again, so the grid can be
filled over several machines (each with its own work folder).

Two trainings run side by side (`--parallel 2`, one torch thread each) so that both modes of a
budget get the same share of the machine.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sixdof import INPUTS, finished, infer_and_score, last_validation, prepare_data, score_fields
from toolbox import ROOT, cslpose_parallel, machine, report_commands, save_report, table_row, with_earlier_rows

MODES = {"shared": ["train.share_objects=true"], "per-object": ["train.share_objects=false"]}
#: The seed of the random parts: the shipped trunk was pretrained on seed 100's parts.
RANDOM_SEED = 4242


def part_sets(args) -> dict[str, dict]:
    """set name -> how prepare_data makes it (built-in parts, or random ones)."""
    sets = {}
    for name in [s for s in args.sets.split(",") if s]:
        if name == "builtin":
            sets[name] = {"objects": "", "random_parts": None}
        elif name == "random":
            sets[f"random{args.random}"] = {"objects": "", "random_parts": (args.random, RANDOM_SEED)}
        else:
            raise SystemExit(f"--sets: unknown set {name!r} (builtin, random)")
    return sets


def run_dir(work: Path, part_set: str, mode: str, minutes: float) -> Path:
    return work / part_set / "runs" / f"{mode}-{minutes:g}min"


def train_command(run: Path, data: Path, mode: str, minutes: float, args) -> list:
    sets = [*MODES[mode], "val.split=val_synth", f"train.init={args.init}", *args.overrides]
    if args.parallel > 1:
        sets.append("train.threads=1")
    cmd = ["train", args.preset.resolve(), "--out", run, "--dataset", data, "--minutes", minutes,
           *(x for kv in sets for x in ("--set", kv))]
    return cmd + (["--resume"] if (run / "run.json").exists() else [])


def collect(work: Path, grid) -> list[dict]:
    rows = []
    for part_set, n_objects, mode, minutes in grid:
        run = run_dir(work, part_set, mode, minutes)
        if not (run / "run.json").is_file():
            continue
        val = last_validation(run) or {}
        precision = json.loads((run / "run.json").read_text()).get("precision")
        for inp in INPUTS:
            scores = score_fields(work / part_set / "results" / f"{mode}-{minutes:g}min-{inp}")
            if scores is None:
                continue
            rows.append({"objects": n_objects, "set": part_set, "mode": mode, "total_minutes": minutes,
                         "steps": val.get("steps"), "train_minutes": val.get("minutes"),
                         "network_minutes": val.get("network_minutes"), "precision": precision, "input": inp,
                         **{k: scores[k] for k in ("AR", "AR_discrete", "AR_continuous")},
                         "held_out_star_over_const": val.get("star_ratio")})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "bench-many")
    ap.add_argument("--sets", default="builtin,random", help="builtin (the six built-in parts), random (--random N)")
    ap.add_argument("--random", type=int, default=12, help="how many random parts")
    ap.add_argument("--budgets", default="30,60,120", help="total training minutes of a run")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--inputs", default="rgb,rgbd")
    ap.add_argument("--train-images", type=int, default=2000)
    ap.add_argument("--test-images", type=int, default=60)
    ap.add_argument("--init", default="trunk", help="train.init of every run")
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--preset", type=Path, default=ROOT / "configs" / "cpu.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "many.md")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    inputs = [i for i in args.inputs.split(",") if i]
    if set(modes) - set(MODES) or set(inputs) - set(INPUTS):
        ap.error(f"--modes: {', '.join(MODES)}; --inputs: {', '.join(INPUTS)}")
    budgets = [float(b) for b in args.budgets.split(",") if b]
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    log = work / "commands.jsonl"
    sets = part_sets(args)
    grid = []
    for name, how in sets.items():
        n = how["random_parts"][0] if how["random_parts"] else 6
        grid += [(name, n, mode, b) for b in budgets for mode in modes]
    if not args.report_only:
        for name, how in sets.items():
            prepare_data(work / name / "data", log, train_images=args.train_images, test_images=args.test_images,
                         objects=how["objects"], random_parts=how["random_parts"])
        todo = [train_command(run_dir(work, s, m, b), work / s / "data", m, b, args) for s, _, m, b in grid
                if not finished(run_dir(work, s, m, b))]
        cslpose_parallel(todo, log, args.parallel)
        for s, _, m, b in grid:
            for inp in inputs:
                infer_and_score(run_dir(work, s, m, b), work / s / "data", work / s / "results" / f"{m}-{b:g}min-{inp}",
                                f"{m.replace('-', '')}{b:g}min{inp}", inp, log)
    rows = with_earlier_rows(args.out.with_suffix(".json"), collect(work, grid),
                             ("set", "mode", "total_minutes", "input"))
    head = ["parts", "set", "mode", "total minutes", "trained minutes", "one network's", "steps", "precision",
            "input", "AR", "AR discrete", "AR continuous", "held-out star / const"]
    table = [table_row(head), table_row(["---"] * len(head))]
    for r in sorted(rows, key=lambda r: (r["objects"], r["total_minutes"], r["input"], r["mode"])):
        table.append(table_row([r["objects"], r["set"], r["mode"], f"{r['total_minutes']:g}",
                                r.get("train_minutes") or "?",
                                "-".join(f"{m:g}" for m in r["network_minutes"]) if r.get("network_minutes") else "?",
                                r["steps"],
                                r.get("precision") or "?", r["input"],
                                *(f"{r[k]:.3f}" for k in ("AR", "AR_discrete", "AR_continuous")),
                                r["held_out_star_over_const"]]))
    lines = ["# Many objects at a fixed CPU budget: one shared network against one network per part", "",
             f"csl from `train.init={args.init}` with `{args.preset.relative_to(ROOT) if args.preset.is_relative_to(ROOT) else args.preset}`, "
             f"{args.train_images} training images per set, {args.test_images} test images (3-5 parts each, GT "
             "visible boxes with a 5 % jitter). Inputs: `rgb` and `rgbd` as first measured (no refinement, one "
             "hypothesis), `rgb-verified` and `rgbd-icp` with infer's refinement (its defaults). `total minutes` is "
             "the whole run's budget (per-object mode shares it between the networks); `trained minutes` (the "
             "validations' elapsed_s) and `steps` are summed over a run's networks, `one network's` is the least "
             "and most minutes of one of them; "
             f"{args.parallel} trainings side by side. `precision` is the training's (run.json: "
             "bf16 where the CPU has it natively, which trained about 3 times the steps per minute of fp32 in these "
             "rows): compare rows of different machines by steps. Figures also in "
             f"`{args.out.with_suffix('.json').name}`.", "", *table, "", "## Machine and commands", "",
             f"{machine()}. Reproduce: `.venv/bin/python benchmarks/many.py`, which ran:", "", "```",
             *report_commands(args.out, log), "```", ""]
    save_report(args.out, lines, rows)
    print("\n".join(table))
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
