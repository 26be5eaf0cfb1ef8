"""Memory and time per image of `infer --from-maps` and `eval` as a split grows (does either hold the
whole split in memory?).

    .venv/bin/python benchmarks/bench_scale.py [--sizes 1000,10000] [--root bench-scale]

A few images of the built-in parts are rendered (200 x 150) and encoded once; splits of N images
are made from them by hard links (images, depth, masks, maps) and repeated scene JSON entries, in
scenes of 1,000 images. For each N it runs the suite's commands in a subprocess, as a user would:
`cslpose infer --dataset D --split test --from-maps D` (decoding the encoded maps: no network)
and `cslpose eval` of its results with one worker, and reports each one's peak resident memory
(getrusage of the finished child: the largest RSS it reached) and wall time per image. Prints the
figures and writes docs/results/bench_scale.json. Targets (issue "batch jobs"): infer <= 1.5 GB and
eval <= 2 GB at 10,000 images, time per image about constant.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from cslpose_cli.fileio import write_text_atomic
from toolbox import RESULTS, ROOT, cslpose, cslpose_argv

BASE_IMAGES = 10
PER_SCENE = 1000


def measured(*args) -> tuple[float, float]:
    """(wall s, peak RSS GB) of one `cslpose ARGS` run in a fresh child."""
    code = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
            "subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
            "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, *cslpose_argv(args)],
                         check=True, capture_output=True, text=True).stdout.split()
    return float(out[0]), int(out[1]) / 2**20  # ru_maxrss is in KiB on Linux


def base(root: Path) -> Path:
    ds = root / "base"
    if not (ds / "test" / "000000" / "csl").is_dir():
        cslpose("models", "builtin", ds)
        cslpose("render-gt", ds / "models", "--out", ds, "--split", "test", "-n", BASE_IMAGES, "--size", "200x150",
                "--distance", "300-400", "--objects-per-image", "3-4", "-j", "1")
        cslpose("encode", ds, "--split", "test", "-j", "1")
    return ds


def grown(src: Path, root: Path, n: int) -> Path:
    """A split of n images made of the base split's images (hard links, repeated JSON entries)."""
    ds = root / f"n{n}"
    if (ds / "done").exists():
        return ds
    from cslpose_cli import bop

    sd = bop.scene_dir(src, "test", 0)
    gts, cams = bop.read_scene_gt(sd / "scene_gt.json"), bop.read_scene_camera(sd / "scene_camera.json")
    infos = bop.read_scene_gt_info(sd / "scene_gt_info.json")
    for name in ("camera.json",):
        (ds / name).parent.mkdir(parents=True, exist_ok=True)
        (ds / name).write_bytes((src / name).read_bytes())
    for sub in ("models", "models_eval"):
        if (src / sub).is_dir() and not (ds / sub).exists():
            os.symlink((src / sub).resolve(), ds / sub)
    for scene_id in range((n + PER_SCENE - 1) // PER_SCENE):
        out = bop.scene_dir(ds, "test", scene_id)
        ids = range(scene_id * PER_SCENE, min(n, (scene_id + 1) * PER_SCENE))
        g2, c2, i2 = {}, {}, {}
        for im_id in ids:
            k = im_id % BASE_IMAGES
            g2[im_id], c2[im_id], i2[im_id] = gts[k], cams[k], infos[k]
            for folder in ("rgb", "depth", "mask_visib", "csl"):
                for f in (sd / folder).glob(f"{k:06d}*"):
                    dest = out / folder / (f"{im_id:06d}" + f.name[6:])
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    if not dest.exists():
                        os.link(f, dest)
        bop.write_scene_gt(out / "scene_gt.json", g2)
        bop.write_scene_camera(out / "scene_camera.json", c2)
        bop.write_scene_gt_info(out / "scene_gt_info.json", i2)
    (ds / "done").write_text("")
    return ds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1000,10000")
    ap.add_argument("--root", type=Path, default=ROOT / "bench-scale")
    ap.add_argument("--stages", default="infer,eval", help="which commands to measure (the other's figures are kept)")
    a = ap.parse_args()
    stages = set(a.stages.split(","))
    src = base(a.root)
    path = RESULTS / "bench_scale.json"
    rows = {r["images"]: r for r in (json.loads(path.read_text()) if path.is_file() else [])}
    for n in (int(v) for v in a.sizes.split(",")):
        ds = grown(src, a.root, n)
        out = a.root / f"out{n}"
        row = rows.setdefault(n, {"images": n})
        if "infer" in stages:
            t_inf, rss_inf = measured("infer", "--dataset", ds, "--split", "test", "--from-maps", ds, "--out", out)
            row.update(infer_s_per_image=round(t_inf / n, 4), infer_peak_gb=round(rss_inf, 3))
        if "eval" in stages:
            (csv,) = out.glob("*.csv")
            t_ev, rss_ev = measured("eval", csv, "--dataset", ds, "--split", "test", "-j", "1", "--out", out)
            row.update(eval_s_per_image=round(t_ev / n, 4), eval_peak_gb=round(rss_ev, 3))
        print(json.dumps(row), flush=True)
        write_text_atomic(path, json.dumps([rows[k] for k in sorted(rows)], indent=1) + "\n")


if __name__ == "__main__":
    main()
