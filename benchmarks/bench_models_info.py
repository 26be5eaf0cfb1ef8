"""Seconds per model of `cslpose models info` (diameter, extents, symmetry search) at 10k and 100k faces.

    .venv/bin/python benchmarks/bench_models_info.py [--out docs/results/bench_models_info.txt] [--repeats 3]

Meshes: built-in parts (continuous, 4-fold, offset 2-fold, none) refined by midpoint subdivision
(same surface, more faces) to about 10k and 100k faces, and a smooth ellipsoid (three 2-fold axes).
Prints one line per mesh (median over the repeats, after one warm-up run) and writes the table.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from toolbox import machine


def _refined(mesh, target_faces: int):
    """Subdivide edges longer than a length found by bisection so that the mesh has ~target_faces."""
    import numpy as np

    lo, hi = 0.05, float(np.ptp(mesh.vertices, axis=0).max())
    best = mesh
    for _ in range(14):
        mid = (lo * hi) ** 0.5
        m = mesh.subdivide_to_size(mid, max_iter=50)
        if len(m.faces) > target_faces:
            lo = mid
        else:
            hi, best = mid, m
        if abs(len(m.faces) - target_faces) < 0.1 * target_faces:
            return m
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/results/bench_models_info.txt"))
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    import trimesh

    from cslpose_cli.fileio import write_text_atomic
    from cslpose_cli.models.builtin import builtin_object
    from cslpose_cli.models.symmetry import analyse_mesh

    cases = []
    for target in (10_000, 100_000):
        for obj_id in (1, 4, 5, 6):
            obj = builtin_object(obj_id)
            cases.append((f"{obj.name} (builtin {obj_id})", _refined(obj.mesh(), target)))
        ell = trimesh.creation.icosphere(4 if target == 10_000 else 6, radius=1.0)
        ell.apply_scale([60.0, 40.0, 25.0])
        cases.append(("ellipsoid 120 x 80 x 50", _refined(ell, target) if target == 10_000 else ell))

    analyse_mesh(cases[0][1].vertices, cases[0][1].faces)  # warm-up (imports, caches)
    lines = [f"# cslpose models info: seconds per model (median of {args.repeats}), {machine()}, "
             f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
             "# command: .venv/bin/python benchmarks/bench_models_info.py; machine shared with other jobs",
             f"{'mesh':34s} {'faces':>8s} {'group':>6s} {'seconds':>8s}"]
    print("\n".join(lines), flush=True)
    for name, mesh in cases:
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            _, det = analyse_mesh(mesh.vertices, mesh.faces)
            times.append(time.perf_counter() - t0)
        line = f"{name:34s} {len(mesh.faces):8d} {det.group:>6s} {statistics.median(times):8.2f}"
        print(line, flush=True)
        lines.append(line)
    write_text_atomic(args.out, "\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
