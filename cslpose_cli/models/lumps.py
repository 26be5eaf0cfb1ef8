"""Random bodies with an exactly known symmetry, random poses and their visible points.

Fixtures for checking the geometry (star, dash, destar, PnP) on many shapes: the property tests
(``tests/geometry``) and ``benchmarks/bench_destar.py`` draw the same bodies from the same seeds,
so the committed figures and the tests speak of the same objects. Units: mm; frames: model (the
body) and camera (``R, t`` map model to camera). For parts a user would recognise, see
:mod:`cslpose_cli.models.random_parts`.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from ..geometry import SymmetrySpec
from ..geometry.rotations import canonical_axis, frame_about_axis


def make_object(order: int, axis, offset: bool, seed: int, size: float = 100.0):
    """A random mesh with exactly the given symmetry: returns (mesh, SymmetrySpec).

    Discrete: a random convex lump off the axis, replicated n times about the axis (plus a second,
    different lump for n = 1). Continuous: a random profile revolved about the axis. Sizes are
    T-LESS-like (diameters ~ 100-200 mm for size 120) and the bodies fill their bounding boxes, as
    real parts do: PnP on noisy 3D points has an errors-in-variables depth bias of about
    z * sigma^2 / spread^2, which makes thin slivers look worse than the method is.
    """
    rng = np.random.default_rng(seed)
    if order == 0:
        r = rng.uniform(0.15, 0.5, 6) * size
        z = np.sort(rng.uniform(-0.5, 0.5, 6)) * size
        mesh = trimesh.creation.revolve(np.column_stack([np.r_[0, r, 0], np.r_[z[0], z, z[-1]]]), sections=96)
    else:
        lump = trimesh.convex.convex_hull(rng.normal(size=(12, 3)) * size * [0.15, 0.12, 0.3] + [0.3 * size, 0, 0])
        parts = [lump.copy().apply_transform(trimesh.transformations.rotation_matrix(2 * np.pi * k / order, [0, 0, 1]))
                 for k in range(order)]
        if order == 1:  # clearly asymmetric: a second, different lump
            parts.append(trimesh.convex.convex_hull(rng.normal(size=(10, 3)) * size * 0.2 + [-0.2 * size, 0.1 * size, 0.1 * size]))
        mesh = trimesh.util.concatenate(parts)
    a = canonical_axis(np.asarray(axis, float))
    R_frame = frame_about_axis(a)  # canonical z -> a
    c = rng.uniform(-20, 20, 3) if offset else np.zeros(3)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R_frame, c
    mesh.apply_transform(M)
    c_closest = c - np.dot(c, a) * a
    spec = SymmetrySpec(order, a, c_closest) if order != 1 else SymmetrySpec()
    return mesh, spec


def random_pose(seed: int):
    """A random rotation and a translation 500-900 mm in front of the camera: ``(R (3, 3), t (3,) mm)``."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = np.array([rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(500, 900)])
    return R, t


def visible_points(mesh, R, t, count: int, seed: int):
    """Surface samples whose normals face the camera (the part a camera sees, ignoring self-occlusion)."""
    pts, face = trimesh.sample.sample_surface(mesh, count * 3, seed=seed)
    normals = mesh.face_normals[face]
    cam = pts @ R.T + t
    facing = np.einsum("ij,ij->i", normals @ R.T, -cam) > 0
    return np.asarray(pts[facing][:count], dtype=np.float64)
