"""Speed, memory and agreement of ``cslpose eval`` with the BOP toolkit, on one synthetic file.

Makes a synthetic BOP dataset (named "lm" so that the toolkit's hard-coded dataset tables accept
it: 15 objects, 640 x 480 images; or, with ``--as tless``, 30 objects, 720 x 540 images in split
test_primesense, which exercises MSPD's 640 / width), a results CSV of >= 1,000 estimates, scores it with
``cslpose eval`` and, with ``--toolkit DIR --toolkit-python PY``, with the toolkit's
``scripts/eval_bop19_pose.py`` (a checkout kept outside this repository, in its own venv). Prints
wall time and peak memory (summed RSS of the process tree, sampled at 10 Hz) of both, the speed-up,
and the differences of every AR figure and every per-threshold recall. Writes the figures as JSON
to ``--report`` (default docs/results/eval_benchmark.json).

    .venv/bin/python benchmarks/bench_eval.py --images 150 \
        --toolkit /tmp/eval_bop_toolkit --toolkit-python /tmp/boptk_venv/bin/python
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from toolbox import RESULTS, cslpose_argv, machine


def _tree_rss_mib(root: int) -> float:
    """Summed resident memory (MiB) of process ``root`` and all its descendants, from /proc."""
    parent, rss = {}, {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/status") as f:
                fields = dict(line.split(":", 1) for line in f if ":" in line)
            parent[int(d)] = int(fields["PPid"])
            rss[int(d)] = int(fields.get("VmRSS", "0 kB").split()[0]) / 1024.0
        except (OSError, KeyError, ValueError):
            continue
    total = 0.0
    for pid in rss:
        p = pid
        while p > 1 and p != root:
            p = parent.get(p, 0)
        if p == root:
            total += rss[pid]
    return total


def _run(cmd: list[str], env: dict | None = None, log: Path | None = None) -> tuple[float, float]:
    """Run ``cmd``; return (wall seconds, peak summed RSS MiB of its process tree, sampled at 10 Hz)."""
    t0 = time.perf_counter()
    out = open(log, "w") if log else subprocess.DEVNULL
    peak = 0.0
    try:
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)
        while proc.poll() is None:
            peak = max(peak, _tree_rss_mib(proc.pid))
            time.sleep(0.1)
    finally:
        if log:
            out.close()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = log.read_text()[-3000:] if log else ""
        raise SystemExit(f"command failed ({' '.join(cmd[:3])} ...):\n{tail}")
    return wall, peak


def toolkit_scores(eval_dir: Path) -> dict:
    """The toolkit's final scores and per-threshold recalls (from its scores_*.json files)."""
    final = json.loads((eval_dir / "scores_bop19.json").read_text())
    per: dict[str, dict] = {"vsd": {}, "mssd": {}, "mspd": {}}
    for f in glob.glob(str(eval_dir / "error=*" / "scores_th=*.json")):
        err_dir = Path(f).parent.name
        kind = err_dir.split("_")[0].split("=")[1]
        th = float(re.search(r"scores_th=([0-9.]+)_", Path(f).name).group(1))
        rec = json.loads(Path(f).read_text())["recall"]
        if kind == "vsd":
            tau = float(re.search(r"tau=([0-9.]+)", err_dir).group(1))
            per["vsd"][(round(tau, 3), round(th, 3))] = rec
        else:
            per[kind][round(th, 3)] = rec
    return {"final": final, "per": per}


def compare(ours: dict, tk: dict) -> dict:
    keys = ["bop19_average_recall", "bop19_average_recall_vsd", "bop19_average_recall_mssd",
            "bop19_average_recall_mspd", "bop19_average_time_per_image"]
    diffs = {k: abs(float(ours[k]) - float(tk["final"][k])) for k in keys}
    per = ours["recall_per_threshold"]
    worst = {}
    for kind in ("mssd", "mspd"):
        d = [abs(r - tk["per"][kind][round(th, 3)]) for th, r in zip(per[kind]["thresholds"], per[kind]["recall"])]
        worst[kind] = max(d)
    d = []
    for i, tau in enumerate(per["vsd"]["taus"]):
        for j, th in enumerate(per["vsd"]["thresholds"]):
            d.append(abs(per["vsd"]["recall"][i][j] - tk["per"]["vsd"][(round(tau, 3), round(th, 3))]))
    worst["vsd"] = max(d)
    return {"ar_abs_diff": diffs, "max_per_threshold_recall_diff": worst}


def compare_pairs(csv_path: Path, ours_errors: Path, tk_dir: Path) -> dict:
    """Largest per-pair differences of the raw errors (ours vs the toolkit's errors_*.json)."""
    import csv as csvmod

    from cslpose_cli import bop

    est_id, seen = {}, {}
    for est in bop.read_results(csv_path):
        key = (est.scene_id, est.im_id, est.obj_id)
        est_id[est.line] = seen.get(key, 0)
        seen[key] = seen.get(key, 0) + 1
    ours = {}
    with open(ours_errors) as f:
        for row in csvmod.DictReader(f):
            key = (int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]), est_id[int(row["line"])],
                   int(row["gt_id"]))
            ours[key] = row
    out = {}
    for kind, col in (("mssd", "mssd_mm"), ("mspd", "mspd_px")):
        diffs, inf_mismatch, n = [], 0, 0
        for f in glob.glob(str(tk_dir / f"error={kind}_ntop=-1" / "errors_*.json")):
            for e in json.loads(Path(f).read_text()):
                for gt_id, (val,) in e["errors"].items():
                    key = (e["scene_id"], e["im_id"], e["obj_id"], e["est_id"], int(gt_id))
                    if key not in ours:
                        continue
                    mine = float(ours[key][col])
                    n += 1
                    if np.isinf(val) or np.isinf(mine):
                        inf_mismatch += int(np.isinf(val) != np.isinf(mine))
                    else:
                        diffs.append(abs(mine - val))
        out[kind] = {"pairs": n, "max_abs_diff": max(diffs) if diffs else 0.0, "inf_mismatches": inf_mismatch}
    diffs, n, differ = [], 0, 0
    for d in glob.glob(str(tk_dir / "error=vsd_ntop=-1_*")):
        tau = float(re.search(r"tau=([0-9.]+)", d).group(1))
        col = f"vsd_tau{tau:.2f}"
        for f in glob.glob(str(Path(d) / "errors_*.json")):
            for e in json.loads(Path(f).read_text()):
                for gt_id, (val,) in e["errors"].items():
                    key = (e["scene_id"], e["im_id"], e["obj_id"], e["est_id"], int(gt_id))
                    if key in ours:
                        n += 1
                        diff = abs(float(ours[key][col]) - val)
                        diffs.append(diff)
                        differ += int(diff > 1e-5)
    out["vsd"] = {"pair_taus": n, "max_abs_diff": max(diffs) if diffs else 0.0,
                  "mean_abs_diff": float(np.mean(diffs)) if diffs else 0.0, "differing_over_1e-5": differ}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/cslpose_bench_eval"))
    ap.add_argument("--images", type=int, default=150)
    ap.add_argument("--instances", type=int, default=8)
    ap.add_argument("--vertices", type=int, default=2000, help="subdivide each model to >= this many vertices")
    ap.add_argument("--workers", type=int, default=2, help="VSD workers (ours and the toolkit's)")
    ap.add_argument("--toolkit", type=Path, help="BOP toolkit checkout (outside this repository)")
    ap.add_argument("--toolkit-python", type=Path, help="python of the toolkit's venv")
    ap.add_argument("--toolkit-workers", type=int, default=None, help="the toolkit's num_workers (default --workers)")
    ap.add_argument("--report", type=Path, default=RESULTS / "eval_benchmark.json")
    ap.add_argument("--as", dest="as_dataset", choices=("lm", "tless"), default="lm",
                    help="which of the toolkit's dataset tables the synthetic set poses as")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", action="store_true", help="reuse an existing dataset in --work")
    ap.add_argument("--reuse-toolkit", action="store_true", help="reuse the toolkit's outputs of an earlier run "
                    "(agreement only; its timing is taken from the earlier report)")
    args = ap.parse_args()

    from cslpose_cli import bop
    from cslpose_cli.evaluation.synthetic import SyntheticSpec, make_dataset, make_results
    from cslpose_cli.fileio import write_text_atomic

    work = args.work
    name = args.as_dataset
    obj_count, (width, height), split, focal = {"lm": (15, (640, 480), "test", 572.0),
                                                 "tless": (30, (720, 540), "test_primesense", 1076.0)}[name]
    root = work / "datasets" / name
    res_dir = work / "results"
    csv = res_dir / f"csl_{name}-test.csv"
    if not (args.keep and csv.exists()):
        shutil.rmtree(work, ignore_errors=True)
        t0 = time.perf_counter()
        make_dataset(root, SyntheticSpec(scenes=1, images=args.images, instances=args.instances, width=width,
                                         height=height, focal=focal, subdivide_to=args.vertices, objects=obj_count,
                                         seed=args.seed), split=split)
        ests = make_results(root, csv, split=split, seed=args.seed + 1)
        print(f"dataset: {args.images} images x {args.instances} instances, {len(ests)} estimates "
              f"({time.perf_counter() - t0:.1f} s to make)")
    n_est = len(bop.read_results(csv))
    verts = len(bop.read_model(bop.model_path(root / "models_eval", 1)).vertices)

    ours_out = work / "ours"
    cmd = cslpose_argv(["eval", csv, "--dataset", root, "--split", split, "--out", ours_out, "-j", args.workers,
                        "--errors-csv"])
    wall, rss = _run(cmd, log=work / "ours.log")
    ours = json.loads((ours_out / f"{csv.stem}_scores_bop19.json").read_text())
    load = os.getloadavg()
    report = {"machine": f"{machine()}; load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min)",
              "as_dataset": name,
              "image_size": [width, height], "estimates": n_est,
              "images": args.images, "model_vertices": verts, "workers": args.workers,
              "ours": {"wall_s": round(wall, 2), "peak_rss_mib": round(rss, 1),
                       "AR": ours["bop19_average_recall"], "AR_VSD": ours["bop19_average_recall_vsd"],
                       "AR_MSSD": ours["bop19_average_recall_mssd"], "AR_MSPD": ours["bop19_average_recall_mspd"]},
              "command": " ".join(sys.argv)}
    print(f"cslpose eval: {wall:.1f} s, peak RSS {rss:.0f} MiB, AR {ours['bop19_average_recall']:.4f} "
          f"(VSD {ours['bop19_average_recall_vsd']:.4f}, MSSD {ours['bop19_average_recall_mssd']:.4f}, "
          f"MSPD {ours['bop19_average_recall_mspd']:.4f})")

    if args.toolkit and args.toolkit_python:
        tk_workers = args.toolkit_workers or args.workers
        tk_eval = work / "tk_eval"
        env = {**os.environ, "BOP_PATH": str(work / "datasets"), "BOP_RESULTS_PATH": str(res_dir),
               "BOP_EVAL_PATH": str(tk_eval), "BOP_NUM_WORKERS": str(tk_workers),
               "PATH": f"{args.toolkit_python.parent}:{os.environ['PATH']}",
               "PYOPENGL_PLATFORM": "egl", "EGL_PLATFORM": "surfaceless", "PYTHONPATH": str(args.toolkit)}
        cmd = [str(args.toolkit_python), str(args.toolkit / "scripts" / "eval_bop19_pose.py"),
               "--renderer_type=vispy", f"--result_filenames={csv.name}", f"--num_workers={tk_workers}",
               f"--results_path={res_dir}", f"--eval_path={tk_eval}"]
        if args.reuse_toolkit and (work / "toolkit_timing.json").exists():
            twall, trss = json.loads((work / "toolkit_timing.json").read_text())
        else:
            shutil.rmtree(tk_eval, ignore_errors=True)
            twall, trss = _run(cmd, env=env, log=work / "toolkit.log")
            (work / "toolkit_timing.json").write_text(json.dumps([twall, trss]))
        tk = toolkit_scores(tk_eval / csv.stem)
        cmp = compare(ours, tk)
        report["toolkit"] = {"wall_s": round(twall, 2), "peak_rss_mib": round(trss, 1), "num_workers": tk_workers,
                             **{k: tk["final"][k] for k in tk["final"]}}
        report["speedup"] = round(twall / wall, 1)
        cmp["per_pair_errors"] = compare_pairs(csv, ours_out / f"{csv.stem}_errors.csv", tk_eval / csv.stem)
        report["agreement"] = cmp
        print(f"BOP toolkit:  {twall:.1f} s, peak RSS {trss:.0f} MiB, AR {tk['final']['bop19_average_recall']:.4f}")
        print(f"speed-up {twall / wall:.1f}x")
        for k, v in cmp["ar_abs_diff"].items():
            print(f"  |diff| {k}: {v:.2e}")
        for k, v in cmp["max_per_threshold_recall_diff"].items():
            print(f"  max |diff| of the per-threshold recalls, {k}: {v:.2e}")
        for k, v in cmp["per_pair_errors"].items():
            print(f"  per-pair {k}: {v}")
    write_text_atomic(args.report, json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.report}")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
