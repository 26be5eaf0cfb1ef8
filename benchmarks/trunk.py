"""Transfer of the pretrained trunk: csl from the trunk against csl from scratch, same recipe, data
and wall time, on the 6-DoF benchmark's objects (built-in 1, 2, 4, which pretraining never saw).

    .venv/bin/python benchmarks/trunk.py                                # budgets 5,10,20,30 (+ scratch 60)
    .venv/bin/python benchmarks/trunk.py --budgets 5,10 --scratch-extra ""
    .venv/bin/python benchmarks/trunk.py --report-only
    .venv/bin/python benchmarks/trunk.py --random-parts 3:2026 --budgets 10,20 --scratch-extra "" --parallel 1   # a second unseen set

For every budget B a `trunk` and a `scratch` training of `configs/cpu.yaml` (`--minutes B`,
`train.init` set) run side by side with one torch thread each, so both get the same share of the
machine; then `cslpose infer` (RGB and RGB-D, the benchmark's jittered GT boxes) and `cslpose eval`
on its test split (scratch runs are `benchmarks/sixdof.py`'s csl runs: the same command, so
either script reuses the other's). Writes docs/results/trunk.md and docs/results/trunk.json (a list of {"init",
"minutes", "steps", "input", "AR", "AR_discrete", "AR_continuous", "AR_none" (null: no object of
the class), "val_star_ratio", "precision" (the run's train.precision as run.json says: bf16 or fp32; null in rows
of runs from before it was recorded)}). The data
are `benchmarks/sixdof.py`'s (made on first use); a rerun skips finished steps and resumes trainings.
Rows of the report's JSON whose runs are not in the working folder (an earlier machine's) are kept,
so budgets can be added a few at a time. `--random-parts N:SEED` measures on a second object set
instead: N parts of `cslpose models random` with a seed pretraining never used (its own working
folder and report, docs/results/trunk-random.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cslpose_cli.models.random_parts import MANIFEST, class_name
from sixdof import finished, infer_and_score, last_validation, prepare_data
from toolbox import ROOT, cslpose_parallel, machine, report_commands, save_report, table_row

INITS = ("trunk", "scratch")
CLASSES = ("discrete", "continuous", "none")  # the symmetry classes of `cslpose eval`


def run_dir(work: Path, init: str, minutes: float) -> Path:
    """Scratch runs are benchmarks/sixdof.py's csl runs (the same command), shared with its report."""
    return work / (("runs/csl" if init == "scratch" else "trunk-runs/trunk") + f"-{minutes:g}min")


def results_dir(work: Path, init: str, minutes: float, inp: str) -> tuple[Path, str]:
    """(folder, results name) of a run's infer + eval: sixdof.py's for scratch."""
    if init == "scratch":
        return work / "results" / f"csl-{minutes:g}min-{inp}", f"csl{minutes:g}min{'-rgbd' if inp == 'rgbd' else ''}"
    return work / "trunk-results" / f"trunk-{minutes:g}min-{inp}", f"trunk{minutes:g}min{'-rgbd' if inp == 'rgbd' else ''}"


def train_command(args, init: str, minutes: float, run: Path, data: Path) -> list:
    sets = ["train.method=csl", "val.split=val_synth", "train.init=" + init, "train.threads=1", *args.overrides]
    if args.objects:
        sets.append(f"data.objects=[{args.objects}]")
    cmd = ["train", (ROOT / "configs" / "cpu.yaml").resolve(), "--out", run, "--dataset", data, "--minutes", minutes,
           *(x for kv in sets for x in ("--set", kv))]
    return cmd + (["--resume"] if (run / "run.json").exists() else [])


def trainings_at_once(log: list[dict], run: Path) -> int | None:
    """How many trainings ran at the same time as the last `cslpose train` of ``run`` in the command log."""
    out = f"--out {str(run).replace(str(ROOT) + '/', '')} "
    found = None
    for entry in log:
        if entry["cmd"].startswith("cslpose train ") and out in entry["cmd"] + " ":
            found = entry.get("at_once", found)
    return found


def collect(work: Path, log: Path, runs) -> list[dict]:
    entries = [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []
    out = []
    for init, b in runs:
        run = run_dir(work, init, b)
        if not (run / "run.json").is_file():
            continue
        val = last_validation(run) or {}
        info = json.loads((run / "run.json").read_text())
        start = info.get("init", {})
        at_once = trainings_at_once(entries, run)
        for inp in ("rgb", "rgbd"):
            files = sorted(results_dir(work, init, b, inp)[0].glob("*_scores_bop19.json"))
            if not files:
                continue
            s = json.loads(files[0].read_text())
            cls = s.get("recall_per_symmetry_class", {})
            out.append({"init": init, "minutes": b, "steps": val.get("steps"), "input": inp,
                        "at_once": at_once, "precision": info.get("precision"),
                        "AR": round(s["bop19_average_recall"], 4),
                        **{f"AR_{c}": round(cls[c]["ar"], 4) if c in cls else None for c in CLASSES},
                        "val_star_ratio": val.get("star_ratio"), "val_seg_iou": val.get("seg_iou"),
                        "trunk_fingerprint": start.get("fingerprint", "")[:12] or None})
    return out


def merged(new: list[dict], old_json: Path) -> list[dict]:
    """``new`` rows plus the rows of ``old_json`` (an earlier report) that ``new`` does not replace (a row of
    another trunk, by its fingerprint, is kept beside the new one)."""
    key = lambda r: (r["init"], r["minutes"], r["input"], r.get("trunk_fingerprint"))  # noqa: E731
    done = {key(r) for r in new}
    old = json.loads(old_json.read_text()) if old_json.is_file() else []
    return new + [r for r in old if key(r) not in done]


def write_report(args, work: Path, log: Path, runs) -> None:
    out = Path(args.out)
    rows = merged(collect(work, log, runs), out.with_suffix(".json"))
    classes = [c for c in CLASSES if any(r.get(f"AR_{c}") is not None for r in rows)]
    head = ["init", "trunk", "input", "minutes", "steps", "precision", "at once", "AR", *(f"AR {c}" for c in classes),
            "held-out star / const", "held-out seg IoU"]
    table = [table_row(head), table_row(["---"] * len(head))]
    for r in sorted(rows, key=lambda r: (r["minutes"], INITS.index(r["init"]), r.get("trunk_fingerprint") or "",
                                         r["input"])):
        table.append(table_row([
            r["init"], r.get("trunk_fingerprint") or "-", "RGB-D" if r["input"] == "rgbd" else "RGB",
            f"{r['minutes']:g}", r["steps"], r.get("precision") or "-", r.get("at_once") or "-",
            *("-" if r.get(k) is None else f"{r[k]:.3f}" for k in ["AR", *(f"AR_{c}" for c in classes)]),
            r["val_star_ratio"], r["val_seg_iou"]]))
    trunk = json.loads((ROOT / "cslpose_cli" / "data" / "trunk" / "trunk.json").read_text())
    src = trunk["source"]
    if args.random_parts:
        n, seed = args.random_parts
        parts = json.loads((work / "data" / "models" / MANIFEST).read_text())["parts"]
        kinds = ", ".join(f"obj {k}: {e['family']}, {class_name(e['order'])}"
                          for k, e in sorted(parts.items(), key=lambda kv: int(kv[0])))
        objects = (f"{n} random parts (`cslpose models random {n} --seed {seed}`, a seed pretraining never used; "
                   f"{kinds}), data made as the")
    else:
        objects = f"the built-in objects {args.objects} (never in pretraining), the"
    lines = ["# Pretrained trunk: transfer to unseen objects", "",
             f"csl with `configs/cpu.yaml` on {objects} "
             "6-DoF benchmark's data (`benchmarks/sixdof.py`: 2,000 training images, `val_synth`, 60 test images, GT "
             "visible boxes with a 5 % jitter), one network per object; `train.init: trunk` (the shipped trunk) "
             "against `train.init: scratch` at equal wall time, each training with one torch thread, side by side "
             "with another or one after the other (column `at once`: the trainings that ran at the same time, 2 "
             "or 1; column `precision`: `train.precision: auto` gave bf16 on the AMX CPU of some sessions, fp32 on "
             "others, and the bf16 rows made about twice the steps per minute: compare rows by steps as well as "
             "by minutes). The trunk: `configs/pretrain-cpu.yaml`, one network shared by "
             f"{src.get('objects')} random parts (`{src.get('dataset')}`, split `{src.get('split')}`), step "
             f"{src.get('step')}" + (f", {src['cpu_hours']:g} CPU hours" if src.get("cpu_hours") is not None else "")
             + f", fingerprint `{trunk['fingerprint'][:12]}` (column `trunk`: the trunk a row started from). "
             "`held-out star / const` is the last validation's star "
             f"error as a fraction of the best constant output's. Figures also in `{out.with_suffix('.json').name}`; "
             "rows whose runs were not in this working folder are kept from it.", "",
             *table, "", "## Machine and commands", "",
             f"{machine()}. Reproduce: "
             f"`.venv/bin/python benchmarks/trunk.py{' --random-parts %d:%d' % args.random_parts if args.random_parts else ''}`, which ran (wall time of each; a rerun skips finished steps):",
             "", "```", *report_commands(out, log), "```", ""]
    save_report(out, lines, rows)
    print("\n".join(table))
    print(f"-> {out}, {out.with_suffix('.json')}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, help="working folder (default bench-sixdof, bench-trunk-random)")
    ap.add_argument("--budgets", default="5,10,20,30")
    ap.add_argument("--scratch-extra", default="60", help="budgets for scratch only")
    ap.add_argument("--objects", default="1,2,4", help="built-in obj_ids")
    ap.add_argument("--random-parts", metavar="N:SEED", type=lambda t: tuple(int(x) for x in t.split(":")),
                    help="a second object set: N parts of `cslpose models random --seed SEED` (instead of --objects)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, help="report (default docs/results/trunk.md, trunk-random.md)")
    ap.add_argument("--parallel", type=int, default=2, help="trainings side by side (1: one after the other, "
                    "e.g. beside another job; each has one torch thread either way)")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if args.random_parts:
        args.objects = ""
    args.work = args.work or ROOT / ("bench-trunk-random" if args.random_parts else "bench-sixdof")
    args.out = args.out or ROOT / "docs" / "results" / ("trunk-random.md" if args.random_parts else "trunk.md")
    budgets = [float(b) for b in args.budgets.split(",") if b]
    extra = [float(b) for b in args.scratch_extra.split(",") if b]
    work, data = args.work.resolve(), args.work.resolve() / "data"
    log = work / "trunk-commands.jsonl"
    runs = [(i, b) for b in budgets for i in INITS] + [("scratch", b) for b in extra if b not in budgets]
    if not args.report_only:
        prepare_data(data, log, objects=args.objects, random_parts=args.random_parts)
        todo = [train_command(args, i, b, run_dir(work, i, b), data) for i, b in runs
                if not finished(run_dir(work, i, b))]
        cslpose_parallel(todo, log, args.parallel)
        for init, b in runs:
            for inp in ("rgb", "rgbd"):
                infer_and_score(run_dir(work, init, b), data, *results_dir(work, init, b, inp), inp, log)
    write_report(args, work, log, runs)


if __name__ == "__main__":
    main()
