"""The CPU training recipe, one choice at a time: held-out quality at equal wall time.

Every variant is the base recipe (`configs/cpu.yaml` with `BASE` applied) with one change (`--set`
overrides), trained for the same `--minutes` on the 6-DoF benchmark's data (objects 1, 2, 4; `benchmarks/sixdof.py`
builds them) and validated on its `val_synth` split every `val.every` steps. The figures are the
last validation's: star error as a fraction of the best constant output's (`star_ratio`, below 1 =
better than a constant), dash ratio, segmentation IoU, and AR_MSSD/AR_MSPD of poses from GT boxes
(`ar_pose`, RGB). `before` is the recipe this project trained with before (the committed 6-DoF
benchmark's settings); `final` is `configs/cpu.yaml`, the base with the changes that helped. Writes docs/results/recipe.md, docs/results/recipe.json and
docs/images/recipe-curves.png.

    .venv/bin/python benchmarks/recipe.py                      # every variant (~105 min on 2 cores)
    .venv/bin/python benchmarks/recipe.py --only recipe,before --minutes 3
    .venv/bin/python benchmarks/recipe.py --report-only

Two runs go side by side (`--parallel 2`), each with one torch thread, so both get the same share of
the machine; a rerun skips finished runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from sixdof import finished, last_validation, prepare_data
from toolbox import ROOT, cslpose_parallel, machine, report_commands, save_report, table_row

#: The base recipe of the one-at-a-time comparisons: configs/cpu.yaml with the four changes that the
#: comparisons singled out (one network per object, a 2x wider network, l1, global context) taken back.
BASE = ["train.share_objects=true", "model.widths=[16,32,48,64]", "model.growth=[8,8,16,16]",
        "model.decoder_widths=[48,32,16]", "model.decoder_growth=[16,8,8]", "loss.coord=l2", "model.context=none"]
NARROW = BASE[1:5]
#: name -> (what changes, --set overrides of the base recipe); "final" is configs/cpu.yaml itself, and
#: the other "final-..." variants change it (not the base).
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "final": ("configs/cpu.yaml as committed: the base with one network per object, 2x wider, l1 and context", []),
    "final-narrow": ("final with the base network's widths (as configs/demo.yaml)", NARROW),
    "final-shared": ("final-narrow with one network for all objects", [*NARROW, "train.share_objects=true"]),
    "final-coords": ("final-narrow with CoordConv (model.coords)", [*NARROW, "model.coords=true"]),
    "final-batch-32": ("final with batch 32 instead of 16", ["train.batch_size=32"]),
    "final-batch-64": ("final with batch 64 instead of 16", ["train.batch_size=64"]),
    "final-batch-64-lr": ("final with batch 64 and lr 6e-3 instead of 3e-3",
                          ["train.batch_size=64", "train.lr=0.006"]),
    "recipe": ("the base recipe (BatchNorm + ReLU, output init x 0.01, visible box, visib > 0.3, lr 3e-3 with "
               "warm-up, hold and cosine decay, bf16, 8 cached crop variants)", []),
    "before": ("the earlier recipe: SELU without normalisation, full-scale output init, amodal box, visib > 0.1, "
               "lr 1e-3 cosine from step 0 to 1e-5, fp32, a fresh crop per sample read from the images",
               ["model.norm=none", "model.activation=selu", "model.output_init=1.0", "crop.box=obj",
                "data.min_visib_fract=0.1", "train.lr=0.001", "train.warmup_steps=0", "train.decay_start=0.0",
                "train.lr_final=0.00001", "train.precision=fp32", "data.cache=false", "data.crop_variants=0"]),
    "no-norm": ("no normalisation (ReLU alone)", ["model.norm=none"]),
    "selu-no-norm": ("SELU + LeCun init, no normalisation (the authors' network)",
                     ["model.norm=none", "model.activation=selu"]),
    "groupnorm": ("GroupNorm instead of BatchNorm", ["model.norm=group"]),
    "output-init-1": ("output layers at full scale (no x 0.01)", ["model.output_init=1.0"]),
    "amodal-box": ("crops around the amodal box (bbox_obj) instead of the visible one", ["crop.box=obj"]),
    "visib-0.1": ("instances with visib_fract > 0.1 instead of 0.3", ["data.min_visib_fract=0.1"]),
    "lr-1e-3": ("lr 1e-3 instead of 3e-3", ["train.lr=0.001"]),
    "lr-1e-2": ("lr 1e-2 instead of 3e-3", ["train.lr=0.01"]),
    "decay-from-start": ("cosine decay from the end of the warm-up (no hold)", ["train.decay_start=0.0"]),
    "fp32": ("fp32 instead of bf16 autocast", ["train.precision=fp32"]),
    "fresh-crops": ("a fresh crop per sample, read from the images (no cache, no fixed variants)",
                    ["data.cache=false", "data.crop_variants=0"]),
    "variants-2": ("2 crop variants per instance instead of 8", ["data.crop_variants=2"]),
    "per-object": ("one network per object (the budget split between them)", ["train.share_objects=false"]),
    "wider": ("a 2x wider network", ["model.widths=[32,64,96,128]", "model.growth=[16,16,32,32]",
                                     "model.decoder_widths=[96,64,32]", "model.decoder_growth=[32,16,16]"]),
    "l1": ("l1 coordinate loss instead of l2", ["loss.coord=l1"]),
    "batch-32": ("batch 32 instead of 16", ["train.batch_size=32"]),
    "no-augment": ("no photometric augmentation", ["augment.enabled=false"]),
    "context": ("a global-context vector (pooled deepest features, 1 x 1 convs) added at the bottleneck",
                ["model.context=add"]),
    "film": ("global context as a per-channel gain and offset of the decoder output (FiLM)", ["model.context=film"]),
    "coords": ("each pixel's crop position as two extra channels at the input and before the outputs (CoordConv)",
               ["model.coords=true"]),
    "seed-1": ("the base recipe with another seed (the run-to-run spread)", ["train.seed=1"]),
    "late-phase-2": ("phase 2 (the uncertainty NLLs) in the last 20 % of the steps instead of 60 %",
                     ["train.pretrain=8000", "train.finetune=2000"]),
}
KEYS = ("star_ratio", "dash_ratio", "seg_iou", "ar_mssd", "ar_mspd", "ar_pose")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=ROOT / "bench-sixdof")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--only", default="", help="comma-separated variant names (default: all)")
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--val-every", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "recipe.md")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    names = [n for n in args.only.split(",") if n] or list(VARIANTS)
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    work, data = args.work.resolve(), args.work.resolve() / "data"
    log = work / "recipe-commands.jsonl"
    work.mkdir(parents=True, exist_ok=True)
    if not args.report_only:
        prepare_data(data, log)
        todo = []
        for name in names:
            run = run_dir(work, name, args.minutes)
            if finished(run):
                continue
            sets = ["data.objects=[1,2,4]", "val.split=val_synth", f"val.every={args.val_every}", "train.init=scratch",
                    *(["train.threads=1"] if args.parallel > 1 else []), *([] if name.startswith("final") else BASE),
                    *VARIANTS[name][1]]
            todo.append(["train", ROOT / "configs" / "cpu.yaml", "--out", run, "--dataset", data, "--minutes",
                         args.minutes, *(x for kv in sets for x in ("--set", kv)),
                         *(["--resume"] if (run / "run.json").exists() else [])])
        cslpose_parallel(todo, log, args.parallel)
    write_report(args, work, log, names)


def run_dir(work: Path, name: str, minutes: float) -> Path:
    return work / "recipe" / f"{name}-{minutes:g}min"


def curves(run: Path) -> list[list[dict]]:
    """The validation lines of every network of a run (several for per-object networks)."""
    if not (run / "run.json").is_file():
        return []
    info = json.loads((run / "run.json").read_text())
    out = []
    for net in info["networks"]:
        path = run / net["name"] / "metrics.jsonl"
        if path.is_file():
            lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
            out.append([dict(x["val"], step=x["step"]) for x in lines if "val" in x])
    return out


def summarise(run: Path) -> dict | None:
    """The last validation's figures of KEYS, the steps and the minutes (see sixdof.last_validation)."""
    v = last_validation(run)
    return None if v is None else {"steps": v["steps"], "minutes": v["minutes"], **{k: v[k] for k in KEYS if k in v}}


def write_report(args, work: Path, log: Path, names: list[str]) -> None:
    json_path = args.out.with_suffix(".json")
    # A variant whose run folder is not here (another machine, a lost work folder) keeps its row of
    # the previous report.
    earlier = {r["variant"]: r for r in json.loads(json_path.read_text())} if json_path.is_file() else {}
    rows = []
    for name in VARIANTS:
        s = summarise(run_dir(work, name, args.minutes))
        if s is not None:
            rows.append({"variant": name, "change": VARIANTS[name][0], "overrides": VARIANTS[name][1], **s})
        elif name in earlier:
            rows.append(earlier[name])
    head = ["variant", "change", "steps", "star / const", "dash / const", "seg IoU", "AR_MSSD", "AR_MSPD"]
    table = [table_row(head), table_row(["---"] * len(head))]
    for r in rows:
        table.append(table_row([f"`{r['variant']}`", r["change"], r["steps"], *(r.get(k, "") for k in KEYS[:5])]))
    picture = ROOT / "docs" / "images" / f"{args.out.stem}-curves.png"
    if all(curves(run_dir(work, n, args.minutes)) for n in ("before", "recipe")):
        _plot(work, args.minutes, rows, picture)
    else:
        print(f"the runs 'before' and 'recipe' are not here: {picture} is left as it is")
    figure = ([f"![held-out star error against training minutes, and every variant after the budget]"
               f"(../images/{picture.name})", ""] if picture.is_file() else [])
    lines = ["# The CPU training recipe: one change at a time, at equal wall time", "",
             f"Each variant is the base recipe (`configs/cpu.yaml` with `BASE` of `benchmarks/recipe.py`: one network "
             "shared by the objects, the narrow widths, l2, no context) with one change, or (`final...`) "
             f"`configs/cpu.yaml` itself with one change, trained for {args.minutes:g} minutes "
             f"(`cslpose train --minutes {args.minutes:g}`) on the 6-DoF benchmark's data (built-in objects 1, 2, 4; "
             "2,000 training images), two runs side by side with one torch thread each. Per-object runs: "
             "steps summed over the networks, figures weighted by their validation instances. Figures of "
             "the last held-out validation (300 instances of `val_synth`, GT boxes with a "
             "5 % jitter): star and dash error as a fraction of the best constant output's (below 1 = better than "
             "a constant), segmentation IoU, AR_MSSD and AR_MSPD of RGB poses. Steps differ at equal time because "
             f"the variants differ in speed. Figures also in `{os.path.relpath(json_path, ROOT)}`.", "", *table, "",
             *figure, "## Machine and commands", "",
             f"{machine()}. Reproduce: `.venv/bin/python benchmarks/recipe.py "
             f"{' '.join(a for a in sys.argv[1:] if a != '--report-only')}`, which ran:", "", "```",
             *report_commands(args.out, log), "```", ""]
    save_report(args.out, lines, rows)
    print("\n".join(table))
    print(f"-> {args.out}, {json_path}" + (f", {picture}" if figure else ""))


def _plot(work: Path, minutes: float, rows: list[dict], path: Path) -> None:
    """Left: held-out star error / constant against minutes for before, recipe (the base) and final.
    Right: every variant's last star ratio and pose AR as bars, best star ratio first."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 0.28 * len(rows) + 2.2), gridspec_kw={"width_ratios": [1, 1.3]})
    for name, colour in (("before", "tab:gray"), ("recipe", "tab:blue"), ("final", "k")):
        nets = curves(run_dir(work, name, minutes))
        for k, c in enumerate(nets):  # per-object runs: one curve per network, over its share of the time
            ax.plot([v.get("elapsed_s", 0) / 60 for v in c], [v["star_ratio"] for v in c], marker=".", color=colour,
                    label=name if k == 0 else None, lw=1.5 if len(nets) == 1 else 0.8)
    ax.axhline(1.0, color="k", ls=":", lw=0.8)
    ax.set_ylim(0, 1.4)
    ax.set_xlabel("training minutes (one core each)")
    ax.set_title("held-out star error / best constant's")
    ax.legend()
    ax.grid(alpha=0.3)
    rows = sorted(rows, key=lambda r: -r.get("star_ratio", 9))
    y = range(len(rows))
    bx.barh([k - 0.2 for k in y], [r.get("star_ratio", 0) for r in rows], height=0.4, color="tab:blue",
            label="star / constant (lower is better)")
    bx.barh([k + 0.2 for k in y], [r.get("ar_pose", 0) for r in rows], height=0.4, color="tab:orange",
            label="(AR_MSSD + AR_MSPD) / 2 (higher is better)")
    bx.set_yticks(list(y), [r["variant"] for r in rows], fontsize=8)
    bx.axvline(1.0, color="k", ls=":", lw=0.8)
    bx.set_title(f"after {minutes:g} minutes, held-out")
    bx.legend(fontsize=7, loc="lower right")
    bx.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
