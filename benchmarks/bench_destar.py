"""Destar speed and robustness.

Speed: the time of `destar` for a 56 x 56 map with ~2,000 valid pixels, for n = 2, 4, 6 and
continuous symmetry (median of repeated runs after a warm-up), for the default "axis" scheme and
the paper's "triplet" scheme.
Robustness: the fraction of pixels assigned to the wrong symmetric equivalent, and the rotation
error of the implied rotation, with Gaussian noise on star and dash, for both schemes.

    .venv/bin/python benchmarks/bench_destar.py [--repeats 200] [--out docs/results/destar.md]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from cslpose_cli.fileio import write_text_atomic
from cslpose_cli.geometry import dash, destar, project, star
from cslpose_cli.models.lumps import make_object, random_pose, visible_points
from toolbox import machine

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])  # the camera of tests/geometry/test_csl.py


def _map(order: int, seed: int, noise: float, rng):
    mesh, spec = make_object(order, (0.3, -0.5, 0.8), True, seed, size=120.0)
    R, t = random_pose(seed)
    p = visible_points(mesh, R, t, 2000, seed)
    uv = project(p @ R.T + t, K)
    s = star(p, spec) + rng.normal(0, noise, p.shape)
    d = dash(p, R, uv, K, spec) + rng.normal(0, noise, p.shape)
    # Lay the ~2,000 valid pixels into a 56 x 56 map (3,136 pixels) with a mask.
    H = W = 56
    S, D, UV = np.zeros((H * W, 3)), np.zeros((H * W, 3)), np.zeros((H * W, 2))
    mask = np.zeros(H * W, bool)
    S[: len(p)], D[: len(p)], UV[: len(p)], mask[: len(p)] = s, d, uv, True
    return spec, p, R, S.reshape(H, W, 3), D.reshape(H, W, 3), UV.reshape(H, W, 2), mask.reshape(H, W)


def speed(repeats: int) -> list[tuple[str, str, int, float]]:
    rng = np.random.default_rng(0)
    rows = []
    for order in (2, 4, 6, 0):
        spec, p, R, S, D, UV, mask = _map(order, 11, 1.0, rng)
        for method in ("axis", "triplet"):
            if order == 0 and method == "triplet":
                continue  # continuous symmetry always uses the axis scheme
            for _ in range(10):
                destar(S, D, mask, UV, K, spec, method=method)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                destar(S, D, mask, UV, K, spec, method=method)
                times.append(time.perf_counter() - t0)
            name = "continuous" if order == 0 else f"n = {order}"
            rows.append((name, method, int(mask.sum()), 1e3 * statistics.median(times)))
    return rows


def robustness(trials: int) -> list[tuple[int, float, str, float, float]]:
    rng = np.random.default_rng(1)
    rows = []
    for order in (2, 4, 6):
        for noise in (1.0, 3.0, 10.0):
            for method in ("axis", "triplet"):
                wrong, rot = [], []
                for i in range(trials):
                    spec, p, R, S, D, UV, mask = _map(order, 100 + i, noise, rng)
                    res = destar(S, D, mask, UV, K, spec, method=method, seed=i)
                    pts = res.points[mask]
                    Rs, ts = spec.transforms()
                    # The symmetric equivalent most pixels agree with, and how many disagree.
                    err = np.stack([np.linalg.norm(pts - (p @ Rs[k].T + ts[k]), axis=1) for k in range(len(Rs))])
                    k_best = int(np.argmin(np.median(err, axis=1)))
                    wrong.append(float(np.mean(np.argmin(err, axis=0) != k_best)))
                    rot.append(min(np.degrees(Rotation.from_matrix(res.R_m2c.T @ R @ Rs[k]).magnitude())
                                   for k in range(len(Rs))))
                rows.append((order, noise, method, 100 * float(np.mean(wrong)), float(np.median(rot))))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("docs/results/destar.md"))
    args = ap.parse_args()
    lines = ["# destar: speed and robustness", "",
             f"Machine: {machine()}; "
             f"command: `.venv/bin/python benchmarks/bench_destar.py --repeats {args.repeats} --trials {args.trials}`", "",
             "## Speed (56 x 56 map, median after warm-up)", "",
             "| symmetry | method | valid pixels | median ms |", "|---|---|---|---|"]
    for name, method, n, ms in speed(args.repeats):
        lines.append(f"| {name} | {method} | {n} | {ms:.2f} |")
    lines += ["", "## Robustness (Gaussian noise on star and dash, per coordinate)", "",
              "wrong % = pixels not on the equivalent the majority chose; rot = error of the implied rotation "
              "(deg, up to symmetry), median over trials.", "",
              "| n | noise (mm) | method | wrong % | rot (deg) |", "|---|---|---|---|---|"]
    for order, noise, method, wrong, rot in robustness(args.trials):
        lines.append(f"| {order} | {noise:g} | {method} | {wrong:.2f} | {rot:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    write_text_atomic(args.out, text)


if __name__ == "__main__":
    main()
