"""Property tests of the csl core (star, dash, destar) on random symmetric meshes and poses.

Objects are built in a canonical frame (symmetry axis z through the origin) and then moved into a
random model frame, so axes x, y, z and oblique, through and off the origin, are all exercised.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cslpose_cli.errors import GeometryError
from cslpose_cli.geometry import SymmetrySpec, dash, destar, project, solve_pnp_ransac, star, star_candidates, undash
from cslpose_cli.geometry.rotations import axis_angle_to_matrix
from cslpose_cli.models.lumps import make_object, random_pose, visible_points

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
ORDERS = [1, 2, 3, 4, 6, 0]
AXES = {"x": (1.0, 0, 0), "y": (0, 1.0, 0), "z": (0, 0, 1.0), "oblique": (0.3, -0.5, 0.8)}


def group(spec: SymmetrySpec, count: int = 12):
    return spec.sample_continuous(count) if spec.order == 0 else spec.transforms()


configs = st.tuples(st.sampled_from(ORDERS), st.sampled_from(sorted(AXES)), st.booleans(),
                    st.integers(0, 10_000), st.integers(0, 10_000))
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(configs)
def test_star_invariant_under_every_symmetry(cfg):
    order, axis, offset, seed, _ = cfg
    mesh, spec = make_object(order, AXES[axis], offset, seed)
    p = np.asarray(mesh.sample(500, seed=seed), dtype=np.float64)
    s = star(p, spec)
    R, t = group(spec)
    for k in range(len(R)):
        assert np.abs(star(p @ R[k].T + t[k], spec) - s).max() < 1e-8
    # Radius and axial coordinate are kept.
    q, qs = (p - spec.center) @ spec.frame, (s - spec.center) @ spec.frame
    assert np.allclose(np.hypot(q[:, 0], q[:, 1]), np.hypot(qs[:, 0], qs[:, 1])) and np.allclose(q[:, 2], qs[:, 2])
    if order == 1:
        assert np.array_equal(s, p)
    else:  # the true point is one of the candidates
        if order >= 2:
            cands = star_candidates(s, spec)
            assert np.abs(cands - p[:, None]).max(-1).min(-1).max() < 1e-8


@SETTINGS
@given(configs)
def test_dash_same_for_symmetric_twin_poses(cfg):
    """dash(T S, S^-1 p) == dash(T, p): twins see one image, so the network sees one target."""
    order, axis, offset, seed, pose_seed = cfg
    mesh, spec = make_object(order, AXES[axis], offset, seed)
    R_m2c, t_m2c = random_pose(pose_seed)
    p = np.asarray(mesh.sample(300, seed=seed), dtype=np.float64)
    uv = project(p @ R_m2c.T + t_m2c, K)
    d = dash(p, R_m2c, uv, K, spec)
    Rs, ts = group(spec)
    for k in range(len(Rs)):
        R_twin = R_m2c @ Rs[k]
        p_twin = (p - ts[k]) @ Rs[k]  # S^-1 p
        assert np.abs(project(p_twin @ R_twin.T + (R_m2c @ ts[k] + t_m2c), K) - uv).max() < 1e-6
        assert np.abs(dash(p_twin, R_twin, uv, K, spec) - d).max() < 1e-8
    assert np.allclose(undash(d, uv, K), (p - spec.center) @ R_m2c.T)


def up_to_symmetry_error(points, truth, spec):
    """max |points - S truth| minimised over the symmetry group (continuous: the best angle)."""
    if spec.order == 0:
        qa, qb = (points - spec.center) @ spec.frame, (truth - spec.center) @ spec.frame
        big = np.hypot(qb[:, 0], qb[:, 1]) > 1.0
        gamma = np.angle(np.mean(np.exp(1j * (np.arctan2(qa[big, 1], qa[big, 0]) - np.arctan2(qb[big, 1], qb[big, 0])))))
        R = axis_angle_to_matrix(spec.axis, gamma)
        return np.abs(points - ((truth - spec.center) @ R.T + spec.center)).max()
    Rs, ts = spec.transforms()
    return min(np.abs(points - (truth @ Rs[k].T + ts[k])).max() for k in range(len(Rs)))


@SETTINGS
@given(configs, st.sampled_from(["axis", "triplet"]))
def test_destar_noiseless_recovers_points_up_to_one_symmetry(cfg, method):
    order, axis, offset, seed, pose_seed = cfg
    mesh, spec = make_object(order, AXES[axis], offset, seed)
    R_m2c, t_m2c = random_pose(pose_seed)
    p = visible_points(mesh, R_m2c, t_m2c, 2000, seed)
    uv = project(p @ R_m2c.T + t_m2c, K)
    res = destar(star(p, spec), dash(p, R_m2c, uv, K, spec), np.ones(len(p), bool), uv, K, spec, method=method)
    assert res.valid.all()
    assert up_to_symmetry_error(res.points, p, spec) <= 1e-6
    # The by-product rotation is a symmetric twin of the true one.
    Rs, ts = group(spec, 3600)
    assert min(np.abs(res.R_m2c - R_m2c @ Rs[k]).max() for k in range(len(Rs))) < 2e-3


def mssd(R_e, t_e, R_g, t_g, pts, spec):
    Rs, ts = group(spec, 315)
    est = pts @ R_e.T + t_e
    return min(np.linalg.norm(est - ((pts @ Rs[k].T + ts[k]) @ R_g.T + t_g), axis=1).max() for k in range(len(Rs)))


def test_destar_with_noise_then_ransac_pnp_recovers_the_pose():
    """1 mm Gaussian noise on star and dash: MSSD < 2 % of the diameter in >= 99 % of cases."""
    rng = np.random.default_rng(1)
    trials, ok, worst = 240, 0, 0.0
    for i in range(trials):
        order = ORDERS[i % len(ORDERS)]
        axis = sorted(AXES)[(i // len(ORDERS)) % len(AXES)]
        mesh, spec = make_object(order, AXES[axis], bool(i % 2), seed=1000 + i, size=120.0)
        R_m2c, t_m2c = random_pose(5000 + i)
        p = visible_points(mesh, R_m2c, t_m2c, 2000, i)
        uv = project(p @ R_m2c.T + t_m2c, K)
        s = star(p, spec) + rng.normal(0, 1.0, p.shape)
        d = dash(p, R_m2c, uv, K, spec) + rng.normal(0, 1.0, p.shape)
        res = destar(s, d, np.ones(len(p), bool), uv, K, spec)
        pnp = solve_pnp_ransac(res.points, uv, K)
        diameter = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
        err = mssd(pnp.R_m2c, pnp.t_m2c, R_m2c, t_m2c, np.asarray(mesh.vertices[::4]), spec) / diameter
        worst = max(worst, err)
        ok += err < 0.02
    assert ok / trials >= 0.99, f"{ok}/{trials} within 2 % of the diameter (worst {worst:.3f})"


def test_destar_map_shapes_and_mask():
    """(H, W, 3) maps with a mask: points come back in map shape, NaN outside the valid pixels."""
    mesh, spec = make_object(4, AXES["z"], False, 3)
    R_m2c, t_m2c = random_pose(3)
    p = visible_points(mesh, R_m2c, t_m2c, 600, 3)
    uv = project(p @ R_m2c.T + t_m2c, K)
    S, D, UV = star(p, spec).reshape(20, 30, 3), dash(p, R_m2c, uv, K, spec).reshape(20, 30, 3), uv.reshape(20, 30, 2)
    mask = np.ones((20, 30), bool)
    mask[:5] = False
    S[7, 7] = np.nan  # a NaN pixel is dropped, not propagated
    res = destar(S, D, mask, UV, K, spec)
    assert res.points.shape == (20, 30, 3) and np.isnan(res.points[:5]).all() and not res.valid[7, 7]
    assert up_to_symmetry_error(res.points[res.valid], p.reshape(20, 30, 3)[res.valid], spec) < 1e-6


@pytest.mark.parametrize("order", [1, 4, 0])
def test_destar_degenerate_input_gives_reasons(order):
    spec = SymmetrySpec(order, np.array([0, 0, 1.0]), np.zeros(3)) if order != 1 else SymmetrySpec()
    uv = np.array([[300.0, 200], [310, 205], [320, 210], [330, 215]])
    pts = np.array([[10.0, 0, 0], [20, 0, 0], [30, 0, 0], [40, 0, 0]])
    good = np.ones(4, bool)
    with pytest.raises(GeometryError, match="only 2 valid pixels"):
        destar(pts, pts, np.array([True, True, False, False]), uv, K, spec)
    nan = pts.copy()
    nan[1:, 0] = np.nan
    with pytest.raises(GeometryError, match="only 1 valid"):
        destar(nan, pts, good, uv, K, spec)
    # Collinear dash vectors (all camera vectors along one line).
    d_line = np.repeat([[0.0, 0.0, 1.0]], 4, 0) * np.arange(1, 5)[:, None]
    uv_center = np.tile([[320.0, 240.0]], (4, 1))
    with pytest.raises(GeometryError, match="collinear"):
        destar(pts, d_line, good, uv_center, K, spec)
    with pytest.raises(GeometryError, match="must both be"):
        destar(pts, pts[:, :2], good, uv, K, spec)


def test_float32_maps_stay_float32():
    spec = SymmetrySpec(2, np.array([0, 1.0, 0]), np.array([3.0, 0, 0]))
    p = np.random.default_rng(0).normal(size=(10, 3)).astype(np.float32) * 50
    assert star(p, spec).dtype == np.float32
    uv = np.full((10, 2), 100.0)
    assert dash(p, np.eye(3), uv, K, spec).dtype == np.float32
