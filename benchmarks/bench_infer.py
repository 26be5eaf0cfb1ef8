"""Inference speed: per-detection time split into crop, network, destar and PnP, and peak memory.

Renders a small test split of the built-in objects (or uses --dataset), makes GT detections, and
runs `infer_image` with the given run (default: the demo's shipped network, the CPU preset) in
batches of 8 detections per forward pass. Prints medians after a warm-up image and writes
docs/results/infer.md.

    .venv/bin/python benchmarks/bench_infer.py [--model RUN_DIR] [--images 12] [--depth]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import tempfile
import time
from pathlib import Path

from toolbox import ROOT, cslpose, machine


def _rel(path: Path) -> str:
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def main() -> None:
    from cslpose_cli.demo import SHIPPED_RUN
    from cslpose_cli.detections import gt_detections
    from cslpose_cli.fileio import write_text_atomic
    from cslpose_cli.infer.decode import InferConfig
    from cslpose_cli.infer.predictor import NetworkPredictor
    from cslpose_cli.infer.pipeline import infer_image
    from cslpose_cli.infer.jobs import split_jobs

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=SHIPPED_RUN)
    ap.add_argument("--dataset", type=Path, default=None, help="an existing dataset with a test split")
    ap.add_argument("--images", type=int, default=12)
    ap.add_argument("--depth", action="store_true", help="with depth fusion")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "infer.md")
    args = ap.parse_args()
    tmp = None
    ds = args.dataset
    if ds is None:
        tmp = tempfile.TemporaryDirectory()
        ds = Path(tmp.name) / "ds"
        cslpose("models", "builtin", ds, capture=True)
        cslpose("render-gt", ds / "models", "--out", ds, "--split", "test", "-n", args.images, "--size", "400x300",
                "--objects-per-image", "8", "--seed", 7, capture=True)
    dets = gt_detections(ds, "test", jitter=0.05)
    predictor = NetworkPredictor(args.model, device="cpu")
    jobs = split_jobs(ds, "test", dets, use_depth=args.depth)
    cfg = InferConfig(batch_size=8)
    per_det: dict[str, list[float]] = {"crop": [], "network": [], "destar": [], "pnp": []}
    totals, n_dets = [], 0
    for i, job in enumerate(jobs):
        t0 = time.perf_counter()
        ests, _ = infer_image(job, predictor, cfg)
        dt = time.perf_counter() - t0
        if i == 0:
            continue  # warm-up
        totals.append(dt / max(len(job.detections), 1))
        n_dets += len(job.detections)
        for e in ests:
            for k in per_det:
                per_det[k].append(e.timings.get(k, 0.0))
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    med = {k: 1e3 * statistics.median(v) for k, v in per_det.items() if v}
    lines = ["# Inference speed", "",
             f"Machine: {machine()}; run `{_rel(args.model)}` "
             f"(input {predictor.input_size} px); {len(jobs) - 1} images after a warm-up, {n_dets} detections, "
             f"batches of 8; {'RGB-D' if args.depth else 'RGB'}.", "",
             "Command: `.venv/bin/python benchmarks/bench_infer.py" + (" --depth" if args.depth else "") + "`", "",
             "| step | median ms per detection |", "|---|---|",
             *(f"| {k} | {v:.2f} |" for k, v in med.items()),
             f"| end to end (image time / detections, median) | {1e3 * statistics.median(totals):.2f} |", "",
             f"Peak memory (max RSS of this process): {peak_mb:.0f} MB.", ""]
    text = "\n".join(lines)
    print(text)
    write_text_atomic(args.out, text)


if __name__ == "__main__":
    main()
