"""MSSD, MSPD and VSD: the fast paths against brute force, and known answers."""

from __future__ import annotations

import numpy as np
import pytest

from cslpose_cli import bop
from cslpose_cli.evaluation.errors import (depth_to_distance, mspd, mspd_bruteforce, mssd, mssd_bruteforce,
                                           object_geometry, sphere_projections_overlap, vsd)
from cslpose_cli.evaluation.synthetic import make_models, random_rotation
from cslpose_cli.geometry.rotations import axis_angle_to_matrix

K = np.array([[572.0, 0.0, 319.5], [0.0, 573.0, 239.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def geoms():
    models = make_models()
    return {obj_id: object_geometry(np.asarray(mesh.vertices), info) for obj_id, (mesh, info) in models.items()}


def _gt(rng):
    return random_rotation(rng), np.array([30.0, -20.0, 600.0]) + rng.normal(size=3) * 40


@pytest.mark.parametrize("obj_id", [1, 2, 3, 4, 5])
def test_fast_errors_equal_bruteforce(geoms, obj_id):
    g = geoms[obj_id]
    rng = np.random.default_rng(obj_id)
    for k in range(12):
        R_g, t_g = _gt(rng)
        scale = [0.02, 0.2, 1.0][k % 3]  # near, medium and far estimates
        R_e = axis_angle_to_matrix(rng.normal(size=3), rng.uniform(0, np.pi * scale)) @ R_g
        t_e = t_g + rng.normal(size=3) * 30 * scale
        ref = mssd_bruteforce(g.pts, g.sym_R, g.sym_t, R_e, t_e, R_g, t_g)
        fast = mssd(g, R_e, t_e, R_g, t_g)
        if np.linalg.norm(t_e - t_g) >= g.diameter:
            assert fast == np.inf  # the toolkit's shortcut
        else:
            assert fast == pytest.approx(ref, abs=1e-9)
        assert mspd(g, K, R_e, t_e, R_g, t_g) == pytest.approx(
            mspd_bruteforce(g.pts, g.sym_R, g.sym_t, K, R_e, t_e, R_g, t_g), abs=1e-9)


def test_symmetry_counts(geoms):
    # identity + 3 (box), 315 x 2 (cylinder with flip), 4 (offset prism), 315 (offset cylinder), 1
    assert [geoms[o].n_sym for o in range(1, 6)] == [4, 630, 4, 315, 1]


@pytest.mark.parametrize("obj_id", [1, 2, 3, 4, 5])
def test_gt_composed_with_any_symmetry_scores_zero(geoms, obj_id):
    g = geoms[obj_id]
    rng = np.random.default_rng(10 + obj_id)
    R_g, t_g = _gt(rng)
    for s in rng.choice(g.n_sym, size=min(g.n_sym, 6), replace=False):
        R_e, t_e = R_g @ g.sym_R[s], R_g @ g.sym_t[s] + t_g
        assert mssd(g, R_e, t_e, R_g, t_g) < 1e-9
        assert mspd(g, K, R_e, t_e, R_g, t_g) < 1e-9


def test_continuous_symmetry_off_grid_angle_is_small(geoms):
    # A rotation about the cylinder's axis by an angle between two of the 315 samples: the error
    # is the chord of at most half a sampling step at the rim (radius 25 mm).
    g = geoms[2]
    R_g, t_g = _gt(np.random.default_rng(3))
    step = 2 * np.pi / 315
    R_e = R_g @ axis_angle_to_matrix(np.array([0, 0, 1.0]), 17.5 * step)
    err = mssd(g, R_e, t_g, R_g, t_g)
    assert 0 < err <= 2 * 25.0 * np.sin(step / 4) + 1e-9


@pytest.mark.parametrize("obj_id", [1, 2, 3, 4, 5])
def test_translation_gives_mssd_equal_to_the_shift(geoms, obj_id):
    # The model's vertices are mapped onto themselves by every symmetry and their centroid lies
    # on every axis, so a pure shift d of the estimate has MSSD = |d| exactly.
    g = geoms[obj_id]
    rng = np.random.default_rng(20 + obj_id)
    R_g, t_g = _gt(rng)
    d = rng.normal(size=3)
    d *= 0.23 * g.diameter / np.linalg.norm(d)
    assert mssd(g, R_g, t_g + d, R_g, t_g) == pytest.approx(0.23 * g.diameter, rel=1e-9)
    assert mssd(g, R_g, t_g + d * 5, R_g, t_g) == np.inf  # centres more than a diameter apart


def test_mspd_of_a_lateral_shift_at_constant_depth():
    # A flat model (all points at one depth after the pose) shifted in x by dx mm: every point
    # moves by fx * dx / Z pixels.
    pts = np.array([[x, y, 0.0] for x in (-10, 0, 10) for y in (-10, 10)], float)
    info = bop.ModelInfo(diameter=float(np.sqrt(800)), min_xyz=pts.min(0), size_xyz=np.ptp(pts, 0))
    g = object_geometry(pts, info)
    R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
    assert mspd(g, K, R, t + [2.0, 0, 0], R, t) == pytest.approx(572.0 * 2.0 / 500.0)


def test_sphere_projection_overlap():
    assert sphere_projections_overlap(50.0, np.array([0, 0, 500.0]), np.array([60.0, 0, 500.0]))
    assert not sphere_projections_overlap(50.0, np.array([0, 0, 500.0]), np.array([120.0, 0, 500.0]))
    assert not sphere_projections_overlap(50.0, np.array([0, 0, 0.0]), np.array([0, 0, 500.0]))


def test_depth_to_distance_crop_equals_full():
    rng = np.random.default_rng(0)
    depth = rng.uniform(400, 800, size=(48, 64)).astype(np.float32)
    full = depth_to_distance(depth, K)
    assert np.allclose(depth_to_distance(depth[10:20, 30:50], K, 30, 10), full[10:20, 30:50], rtol=0, atol=0)
    u, v = 5, 7  # one pixel by hand
    ray = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    assert full[v, u] == pytest.approx(depth[v, u] * np.linalg.norm(ray))


def test_vsd_known_counts():
    taus = np.array([0.05, 0.2])
    diameter = 100.0
    d_test = np.zeros((10, 10))  # no test depth: everything rendered counts as visible
    d_gt = np.zeros((10, 10))
    d_gt[2:6, 2:6] = 500.0  # 16 pixels
    d_est = np.zeros((10, 10))
    d_est[2:6, 4:8] = 510.0  # 16 pixels, 8 shared, 10 mm = 0.1 d deeper
    e = vsd(d_est, d_gt, d_test, 15.0, taus, diameter)
    # union 24, intersection 8: tau 0.05 -> all 8 shared pixels cost 1 -> (8 + 16) / 24;
    # tau 0.2 -> shared pixels match -> 16 / 24.
    assert e == pytest.approx([1.0, 16 / 24])
    assert vsd(d_gt, d_gt, d_test, 15.0, taus, diameter) == pytest.approx([0.0, 0.0])
    assert vsd(np.zeros((10, 10)), np.zeros((10, 10)), d_test, 15.0, taus, diameter) == pytest.approx([1.0, 1.0])


def test_vsd_occlusion_by_the_scene():
    # The test depth has an occluder 100 mm in front of the right half of the GT silhouette: only
    # the visible (left) half is compared; the estimate at the GT pose is perfect there.
    taus = np.array([0.05])
    d_gt = np.zeros((8, 8))
    d_gt[2:6, 2:6] = 500.0
    d_test = d_gt.copy()
    d_test[:, 4:] = np.where(d_gt[:, 4:] > 0, 400.0, 0.0)
    assert vsd(d_gt, d_gt, d_test, 15.0, taus, 100.0) == pytest.approx([0.0])
    d_est = np.zeros((8, 8))
    d_est[2:6, 4:8] = 500.0  # moved right, behind the occluder where it overlaps the GT
    e = vsd(d_est, d_gt, d_test, 15.0, taus, 100.0)
    # V_gt: 8 left pixels; V_est: cols 6-7 (test depth 0 there, visible) + cols 4-5 are occluded
    # (500 - 400 > 15) and not in V_gt -> V_est = 8 pixels at cols 6-7; union 16, inter 0 -> 1.
    assert e == pytest.approx([1.0])
