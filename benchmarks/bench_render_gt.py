"""Benchmark ``render-gt``: images/s and peak RSS per worker, both modes, 720 x 540, 5 objects/image.

    .venv/bin/python benchmarks/bench_render_gt.py [--images 120] [--workers 2] [--out docs/results/bench_render_gt.md]

Synthesis: the built-in set, 5 objects + 1-4 clutter shapes per image, everything written (rgb,
depth, masks, object-coordinate NPZs, JSON). Dataset mode: the same split with its masks,
scene_gt_info and object coordinates deleted, recomputed from the depth images. Each phase runs in
its own process so that the peak RSS of its workers (RUSAGE_CHILDREN) is its own. A warm-up run of
a few images precedes each timed run (the first renders compile shaders). Timings are never
asserted anywhere; note the machine's load when you quote them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from toolbox import machine


def _cpu() -> float:
    """CPU seconds (user + system) of this process and its finished workers (incl. llvmpipe threads)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _phase_synth(root: Path, images: int, workers: int) -> dict:
    from cslpose_cli.models.builtin import write_builtin
    from cslpose_cli.render.synth import SynthConfig, plan_synthesis, run_synthesis

    write_builtin(root)
    cfg = dict(width=720, height=540, objects_per_image=(5, 5), images_per_scene=max(1, images // 4))
    warm = plan_synthesis(root / "models", root / "warm", SynthConfig(n_images=4, **cfg))
    list(run_synthesis(warm, workers=1))
    plan = plan_synthesis(root / "models", root, SynthConfig(n_images=images, **cfg))
    c0, t0 = _cpu(), time.perf_counter()
    list(run_synthesis(plan, workers=workers))
    dt = time.perf_counter() - t0
    return {"images": len(plan.jobs), "seconds": dt, "cpu_seconds": _cpu() - c0}


def _phase_dataset(root: Path, workers: int) -> dict:
    from cslpose_cli import bop
    from cslpose_cli.render.dataset_gt import plan_dataset, run_dataset

    for ds in (root / "warm", root):
        for s in bop.scene_ids(ds, "train_synth"):
            d = bop.scene_dir(ds, "train_synth", s)
            for sub in ("mask", "mask_visib", "obj_coords", ".cslpose_records"):
                shutil.rmtree(d / sub, ignore_errors=True)
            (d / "scene_gt_info.json").unlink()
    list(run_dataset(plan_dataset(root / "warm", "train_synth"), workers=1))  # warm-up
    plan = plan_dataset(root, "train_synth")
    c0, t0 = _cpu(), time.perf_counter()
    list(run_dataset(plan, workers=workers))
    dt = time.perf_counter() - t0
    return {"images": len(plan.jobs), "seconds": dt, "cpu_seconds": _cpu() - c0}


def _run_phase(args: argparse.Namespace) -> None:
    root = Path(args.root)
    res = _phase_synth(root, args.images, args.workers) if args.phase == "synth" else _phase_dataset(root, args.workers)
    res["peak_rss_worker_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    res["peak_rss_main_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("RESULT " + json.dumps(res))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=120)
    ap.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)))
    ap.add_argument("--out", type=Path, default=None, help="Also write the figures to this Markdown file.")
    ap.add_argument("--phase", choices=["synth", "dataset"], help=argparse.SUPPRESS)
    ap.add_argument("--root", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.phase:
        _run_phase(args)
        return
    root = Path(tempfile.mkdtemp(prefix="bench-render-gt-"))
    results = {}
    try:
        for phase in ("synth", "dataset"):
            cmd = [sys.executable, __file__, "--phase", phase, "--root", str(root), "--images", str(args.images),
                   "--workers", str(args.workers)]
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            results[phase] = json.loads(next(line for line in out.splitlines() if line.startswith("RESULT "))[7:])
    finally:
        shutil.rmtree(root, ignore_errors=True)
    load = os.getloadavg()
    lines = [
        "# render-gt benchmark",
        "",
        f"Command: `.venv/bin/python benchmarks/bench_render_gt.py --images {args.images} --workers {args.workers}`",
        f"Machine: {machine()}, no GPU (Mesa llvmpipe over EGL); load average at the end "
        f"{load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min; the machine was shared).",
        "Images 720 x 540, 5 objects each (built-in set), 1-4 clutter shapes; all outputs written.",
        "",
        "images/s is wall-clock on the shared machine; CPU s/image counts only this job's processes, so",
        "`cores / (CPU s/image)` estimates the rate on otherwise idle cores.",
        "",
        "| mode | images | workers | images/s (wall) | CPU s / image | est. images/s on idle cores | peak RSS per worker (MB) |",
        "|---|---|---|---|---|---|---|",
    ]
    for phase, name in (("synth", "synthesis (rgb, depth, masks, obj_coords, JSON)"),
                        ("dataset", "--dataset (masks, scene_gt_info, obj_coords from depth/)")):
        r = results[phase]
        rss = r["peak_rss_worker_mb"] if args.workers > 1 else r["peak_rss_main_mb"]
        cpu = r["cpu_seconds"] / r["images"]
        lines.append(f"| {name} | {r['images']} | {args.workers} | {r['images'] / r['seconds']:.2f} | {cpu:.3f} | "
                     f"{args.workers / cpu:.1f} | {rss:.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        from cslpose_cli.fileio import write_text_atomic

        write_text_atomic(args.out, text)


if __name__ == "__main__":
    main()
