"""The demo's core: what the README's first command runs.

At this stage of the project it is the csl geometry round trip on the built-in parts (one per
T-LESS symmetry class): sample the visible surface at a random pose, encode star and dash, add noise,
destar, solve RANSAC PnP, and measure the pose error up to symmetry (MSSD / diameter).
It grows into the full pipeline (render -> infer -> eval) as the stages land.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import SymmetrySpec, dash, destar, project, solve_pnp_ransac, star


@dataclass
class RoundTrip:
    name: str
    kind: str
    order: int
    trials: int
    mssd_rel_median: float
    success_rate: float  # MSSD < 0.02 diameter


def _parts():
    from .render.builtin import builtin_objects

    return [(o.name, o.mesh(), o.symmetry) for o in builtin_objects()]


def _mssd(p: np.ndarray, R_e, t_e, R_g, t_g, spec: SymmetrySpec) -> float:
    Rs, ts = spec.sample_continuous(360) if spec.order == 0 else spec.transforms()
    est = p @ R_e.T + t_e
    errs = [np.linalg.norm(est - ((p @ Rs[k].T + ts[k]) @ R_g.T + t_g), axis=1).max() for k in range(len(Rs))]
    return float(min(errs))


def geometry_roundtrip(trials: int = 20, noise_mm: float = 1.0, seed: int = 0) -> list[RoundTrip]:
    """Run the round trip ``trials`` times per part; returns one summary per part."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
    out = []
    for name, mesh, spec in _parts():
        pts = np.asarray(mesh.sample(4000, seed=int(rng.integers(1 << 31))), dtype=np.float64)
        diameter = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
        errs = []
        for _ in range(trials):
            R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
            t = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(400, 800)])
            # Visible half: points whose normal-free proxy (towards the camera) is in front.
            cam = pts @ R.T + t
            front = (cam - t) @ (-t / np.linalg.norm(t)) > -0.2 * diameter
            p = pts[front]
            uv = project(p @ R.T + t, K)
            s = star(p, spec) + rng.normal(0, noise_mm, p.shape)
            d = dash(p, R, uv, K, spec) + rng.normal(0, noise_mm, p.shape)
            res = destar(s, d, np.ones(len(p), bool), uv, K, spec)
            pnp = solve_pnp_ransac(res.points, uv, K)
            errs.append(_mssd(pts[::8], pnp.R_m2c, pnp.t_m2c, R, t, spec) / diameter)
        errs_a = np.array(errs)
        out.append(RoundTrip(name, spec.kind, spec.order, trials, float(np.median(errs_a)), float(np.mean(errs_a < 0.02))))
    return out


__all__ = ["RoundTrip", "geometry_roundtrip"]
