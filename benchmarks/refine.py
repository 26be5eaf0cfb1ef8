"""What the depth refinement and the verified hypotheses of `cslpose infer` add, on clean and on
sensor-like depth.

    .venv/bin/python benchmarks/refine.py [--model RUN] [--data DIR] [--images 60]

Renders (if missing) the built-in parts' 60-image test split of docs/results/demo.md (400 x 300,
seed 3000) twice: split `test` with exact depth and split `test_primesense` with `render-gt
--depth-noise primesense` (the same scenes), makes GT-box detections with a 5 % jitter, then runs
`cslpose infer` with each setting of --refine / --hypotheses and scores it with `cslpose eval
--errors-csv`. Prints the table and writes docs/results/refine.json (a list of rows: refine,
hypotheses, depth_noise, input, AR, AR_VSD, AR_MSSD, AR_MSPD, ms_per_detection, by_visib) and the
table of docs/results/refine.md (the hand-written text after its analysis mark is kept).

by_visib: per visible-fraction bin of the GT instances, how many have their best estimate within 0.1
of the diameter (MSSD), between 0.1 and 0.5, and beyond 0.5 (or none).
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from pathlib import Path

from toolbox import RESULTS, cslpose, machine, save_report

BINS = ((0.0, 0.3), (0.3, 0.5), (0.5, 0.8), (0.8, 1.01))

#: (input, depth noise, --refine, --hypotheses) of each row.
ROWS = [("RGB", "none", "none", 1), ("RGB", "none", "none", 5),
        *[("RGB-D", noise, refine, k) for noise in ("none", "primesense")
          for refine, k in (("none", 1), ("place", 1), ("icp", 1), ("icp", 5))]]


def by_visib(errors_csv: Path) -> dict:
    """{bin: [within 0.1, 0.1-0.5, beyond 0.5 or none]} over the GT instances scored in errors_csv."""
    best: dict = {}
    with open(errors_csv, newline="") as f:
        for r in csv.DictReader(f):
            key = (r["scene_id"], r["im_id"], r["obj_id"], r["gt_id"])
            e = float(r["mssd_norm"]) if r["mssd_norm"] not in ("", "inf") else float("inf")
            best[key] = (min(e, best.get(key, (float("inf"),))[0]), float(r["visib_fract"]))
    out = {f"{lo:.1f}-{min(hi, 1.0):.1f}": [0, 0, 0] for lo, hi in BINS}
    for e, v in best.values():
        name = next(f"{lo:.1f}-{min(hi, 1.0):.1f}" for lo, hi in BINS if lo <= v < hi)
        out[name][0 if e < 0.1 else 1 if e < 0.5 else 2] += 1
    return out


def ms_per_detection(poses_json: Path) -> float:
    """Mean over the estimates of the summed per-stage times (crop .. verify), ms."""
    ests = json.loads(poses_json.read_text())["estimates"]
    return round(sum(sum(e["timings_ms"].values()) for e in ests) / max(len(ests), 1), 1)


def report(rows: list[dict], machine: str, command: str, images: int) -> list[str]:
    instances = sum(sum(b) for b in rows[0]["by_visib"].values())
    lines = ["# Refinement with depth and verified hypotheses (`cslpose infer --refine --hypotheses`)", "",
             f"Command: `{command}` ({machine}). The shipped demo networks on the built-in parts' {images}-image "
             f"test split (seed 3000, 400 x 300, {instances} instances), GT visible boxes with a 5 % jitter; "
             "`primesense` is the same split rendered with `render-gt --depth-noise primesense`. "
             "ms / detection: the per-detection stages of `infer` (crop, network, destar, PnP, refine, "
             "verify), mean over the estimates.", "",
             "| input | depth | --refine | --hypotheses | AR | AR_VSD | AR_MSSD | AR_MSPD | ms / detection | "
             "MSSD < 0.1 / 0.1-0.5 / worse, by visible fraction 0-0.3, 0.3-0.5, 0.5-0.8, 0.8-1 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        bins = ", ".join("/".join(str(v) for v in r["by_visib"][b]) for b in r["by_visib"])
        lines.append(f"| {r['input']} | {r['depth_noise'] if r['input'] == 'RGB-D' else '-'} | {r['refine']} | "
                     f"{r['hypotheses']} | {r['AR']:.3f} | {r['AR_VSD']:.3f} | {r['AR_MSSD']:.3f} | "
                     f"{r['AR_MSPD']:.3f} | {r['ms_per_detection']:.0f} | {bins} |")
    return lines


def main() -> None:
    from cslpose_cli.demo import DISTANCE, IMAGE_SIZE, SHIPPED_RUN

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=SHIPPED_RUN)
    ap.add_argument("--data", type=Path, default=Path(tempfile.gettempdir()) / "cslpose-bench-refine")
    ap.add_argument("--images", type=int, default=60)
    ap.add_argument("--no-write", action="store_true", help="print only (docs/results untouched)")
    args = ap.parse_args()
    data, work = args.data / "data", args.data / "runs"
    if not (data / "models" / "models_info.json").exists():
        cslpose("models", "builtin", data)
    for split, noise in (("test", "none"), ("test_primesense", "primesense")):
        cslpose("render-gt", data / "models", "--out", data, "--split", split, "-n", args.images, "--size", IMAGE_SIZE,
                "--distance", DISTANCE, "--objects-per-image", "3-5", "--seed", 3000, "--depth-noise", noise)
        cslpose("gt-detections", data, "--split", split, "--jitter", 0.05, "--out", data / f"{split}_dets.json")
    rows = []
    for inp, noise, refine, k in ROWS:
        split = "test" if noise == "none" else "test_primesense"
        name = f"{inp.lower().replace('-', '')}-{noise}-{refine}-{k}"
        out = work / name
        cslpose("infer", "--dataset", data, "--split", split, "--detections", data / f"{split}_dets.json",
                "--model", args.model, "--refine", refine, "--hypotheses", k, "--name", name, "--out", out,
                *(["--use-depth"] if inp == "RGB-D" else []))
        csv_path = out / f"{name}_data-test.csv"
        cslpose("eval", csv_path, "--dataset", data, "--split", split, "--out", out, "--errors-csv")
        s = json.loads((out / f"{name}_data-test_scores_bop19.json").read_text())
        row = {"refine": refine, "hypotheses": k, "depth_noise": noise, "input": inp,
               "AR": round(s["bop19_average_recall"], 4), "AR_VSD": round(s["bop19_average_recall_vsd"], 4),
               "AR_MSSD": round(s["bop19_average_recall_mssd"], 4),
               "AR_MSPD": round(s["bop19_average_recall_mspd"], 4),
               "ms_per_detection": ms_per_detection(out / f"{name}_data-test.poses.json"),
               "by_visib": by_visib(out / f"{name}_data-test_errors.csv")}
        rows.append(row)
        print(json.dumps(row), flush=True)
    lines = report(rows, machine(), "python benchmarks/refine.py", args.images)
    print("\n".join(lines) + "\n")
    if not args.no_write:
        save_report(RESULTS / "refine.md", [*lines, ""], rows)


if __name__ == "__main__":
    main()
