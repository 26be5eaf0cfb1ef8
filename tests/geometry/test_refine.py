"""Refinement with depth (placement, ICP), verification of pose hypotheses, the depth-noise model.

Observations are rendered by the project's renderer from the built-in parts, so ICP and the
verification are checked against real depth images, clean and with the Primesense-like noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cslpose_cli.crops import crop_grid, crop_uv
from cslpose_cli.errors import ConfigError, GeometryError
from cslpose_cli.geometry.camera import backproject
from cslpose_cli.geometry.refine import agreement, icp, place_by_depth, render_points, surface_cloud
from cslpose_cli.infer.decode import InferConfig, decode_instance
from cslpose_cli.models.builtin import builtin_model_info, builtin_object
from cslpose_cli.render.depth_noise import add_depth_noise, axial_sigma, quantisation_step

W, H = 320, 240
K = np.array([[450.0, 0.0, 159.5], [0.0, 450.0, 119.5], [0.0, 0.0, 1.0]])
R_GT = Rotation.from_euler("xyz", [30, -20, 40], degrees=True).as_matrix()
T_GT = np.array([10.0, -5.0, 600.0])


@pytest.fixture(scope="module")
def part():
    """Built-in object 6 (no symmetry: every pose error shows), its cloud, and its depth at the GT pose."""
    from cslpose_cli.render.renderer import Renderer

    obj = builtin_object(6)
    mesh = obj.mesh()
    cloud = surface_cloud(mesh, builtin_model_info(obj, mesh).diameter)
    r = Renderer(W, H)
    r.add_model(6, mesh)
    depth = r.render_depth(6, K, R_GT, T_GT)
    r.close()
    return cloud, depth


def _observed(depth):
    ii, jj = np.nonzero(depth > 0)
    return backproject(depth[ii, jj], np.stack([jj, ii], -1).astype(float), K)


def _errors(R, t):
    """(rotation error deg, translation error mm) against the GT pose."""
    return np.degrees(Rotation.from_matrix(R @ R_GT.T).magnitude()), float(np.linalg.norm(t - T_GT))


def _offset(deg=5.0, mm=(6.0, -5.0, 6.0)):
    dR = Rotation.from_rotvec(np.radians(deg) * np.array([0.6, 0.0, 0.8])).as_matrix()
    return dR @ R_GT, T_GT + np.array(mm)


@pytest.mark.parametrize("noise", ["none", "primesense"])
def test_icp_recovers_a_known_offset(part, noise):
    cloud, depth = part
    depth = add_depth_noise(depth, K, noise, np.random.default_rng(0))
    R0, t0 = _offset()
    rot0, tr0 = _errors(R0, t0)
    assert rot0 > 4.9 and tr0 > 9.0
    res = icp(cloud, R0, t0, _observed(depth))  # the iterations infer runs
    rot, tr = _errors(res.R, res.t)
    # The largest displacement of a model point (what MSSD measures for a part without symmetry).
    worst = np.linalg.norm((cloud.points @ res.R.T + res.t) - (cloud.points @ R_GT.T + T_GT), axis=1).max()
    # (Measured: 0.07 deg / 0.03 mm / 0.09 mm clean, 0.2-1.0 deg / 0.1-0.5 mm / 0.4-1.2 mm over five
    # noise seeds; a Gauss-Newton step about the camera's origin, damped by the trace of its
    # normal matrix, left 2.2 deg clean.)
    if noise == "none":
        assert rot < 0.3 and tr < 0.3 and worst < 0.5, (rot, tr, worst)
    else:
        assert rot < 1.5 and tr < 1.0 and worst < 0.02 * cloud.diameter, (rot, tr, worst)
    assert res.fit.inlier_fraction > max(0.9, res.fit_before.inlier_fraction + 0.3)
    assert res.fit.rms_mm < (0.2 if noise == "none" else 1.2)


def test_icp_refuses_depth_that_misses_the_model(part):
    cloud, depth = part
    far = _observed(depth) + np.array([0.0, 0.0, 400.0])  # the background behind the part
    with pytest.raises(GeometryError, match="lie near the model"):
        icp(cloud, R_GT, T_GT, far)


def test_a_depth_fit_without_inliers_is_recorded_as_strict_json(part):
    import json

    from cslpose_cli.geometry.refine import depth_fit
    from cslpose_cli.infer.decode import fit_record

    cloud, depth = part
    tol = 0.02 * cloud.diameter
    far = depth_fit(cloud, R_GT, T_GT, _observed(depth) + np.array([0.0, 0.0, 400.0]), tol)
    assert far.inlier_fraction == 0.0 and far.rms_mm == np.inf
    assert fit_record(far) == {"inlier_fraction": 0.0, "rms_mm": None}
    json.dumps(fit_record(far), allow_nan=False)  # poses.json holds no Infinity
    near = fit_record(depth_fit(cloud, R_GT, T_GT, _observed(depth), tol))
    assert near["inlier_fraction"] > 0.9 and 0.0 <= near["rms_mm"] < 0.2, near


def test_placement_moves_the_pose_along_its_ray(part):
    cloud, depth = part
    pts = cloud.points[::50]
    z_true = (pts @ R_GT.T + T_GT)[:, 2]
    t_close = T_GT * 0.5  # points shrunk to half their size put the part at half the distance
    t, moved = place_by_depth(0.5 * pts, z_true, R_GT, t_close)
    np.testing.assert_allclose(t, T_GT, atol=1e-6)
    assert moved == pytest.approx(np.linalg.norm(T_GT) * 0.5)


def _instance_maps(part, n=64):
    """Object coordinates of the GT depth on a crop grid around the part: (coords, mask, uv, depth)."""
    cloud, depth = part
    ii, jj = np.nonzero(depth > 0)
    center = np.array([(jj.min() + jj.max()) / 2, (ii.min() + ii.max()) / 2])
    side = 1.1 * max(jj.max() - jj.min(), ii.max() - ii.min())
    uv = crop_uv(center, side, n)
    i = np.clip(np.rint(uv[..., 1]).astype(int), 0, H - 1)
    j = np.clip(np.rint(uv[..., 0]).astype(int), 0, W - 1)
    d = depth[i, j]
    mask = d > 0
    x = backproject(d, np.stack([j, i], -1).astype(float), K)
    coords = (x - T_GT) @ R_GT  # model frame
    return coords, mask, uv.astype(float), d, (center, side)


def test_depth_corrects_an_rgb_pose_300mm_too_close(part):
    """Object points shrunk to half their size put the RGB pose at half the distance (300 mm too
    close): the gated depth fusion alone keeps it there, placement and ICP bring it back."""
    cloud, _ = part
    coords, mask, uv, d, _ = _instance_maps(part)
    shrunk = 0.5 * coords
    spec = None
    rgb = decode_instance(shrunk, None, mask, uv, K, spec, InferConfig(refine="none"), depth=d)
    assert np.linalg.norm(rgb.t - T_GT) > 250
    icp_ = decode_instance(shrunk, None, mask, uv, K, spec, InferConfig(refine="icp"), depth=d, cloud=cloud)
    assert icp_.refine["placed_mm"] > 250 and icp_.refine["ok"]
    rot, tr = _errors(icp_.R, icp_.t)
    assert tr < 20.0 and rot < 10.0, (rot, tr)


def test_all_holes_keeps_the_pnp_pose_with_a_reason(part):
    cloud, _ = part
    coords, mask, uv, d, _ = _instance_maps(part)
    holes = np.zeros_like(d)
    plain = decode_instance(coords, None, mask, uv, K, None, InferConfig(), depth=holes)
    dec = decode_instance(coords, None, mask, uv, K, None, InferConfig(refine="icp"), depth=holes, cloud=cloud)
    np.testing.assert_allclose(dec.t, plain.t, atol=1e-9)
    np.testing.assert_allclose(dec.R, plain.R, atol=1e-12)
    assert dec.refine["ok"] is False and "depth" in dec.refine["reason"]
    assert "place_skipped" in dec.refine


def test_verification_prefers_the_right_hypothesis(part):
    cloud, _ = part
    coords, mask, uv, d, (center, side) = _instance_maps(part)
    grid = crop_grid(center, side, mask.shape[0])
    flipped = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    wrong = (R_GT @ flipped, T_GT)  # the part turned over: the same place, another silhouette
    tol = 0.05 * cloud.diameter
    for depth in (None, d):
        right_score = agreement(render_points(cloud, R_GT, T_GT, K, grid, mask.shape), mask, depth, tol)
        wrong_score = agreement(render_points(cloud, *wrong, K, grid, mask.shape), mask, depth, tol)
        assert right_score > 0.85 and wrong_score < right_score - 0.3, (right_score, wrong_score)
    # Through the decoder: two hypotheses, the right one wins and its agreement is the record's.
    dec = decode_instance(coords, None, mask, uv, K, None, InferConfig(hypotheses=2), cloud=cloud)
    assert dec.refine["hypotheses"] >= 1 and dec.agreement == pytest.approx(max(dec.refine["agreements"]), abs=1e-4)
    assert dec.agreement > 0.85
    assert _errors(dec.R, dec.t)[1] < 2.0


def test_depth_noise_statistics():
    rng = np.random.default_rng(0)
    Kn = np.array([[580.0, 0.0, 199.5], [0.0, 580.0, 149.5], [0.0, 0.0, 1.0]])
    for z in (500.0, 700.0, 1000.0):
        plane = np.full((300, 400), z, np.float32)
        noisy = add_depth_noise(plane, Kn, "primesense", rng)
        inner = noisy[10:-10, 10:-10]
        valid = inner[inner > 0]
        # Random holes only, 0.5 % (the border next to the image edge has none: no depth jump there).
        assert abs((inner == 0).mean() - 0.005) < 0.002
        step = quantisation_step(z)
        expected = np.sqrt(axial_sigma(z) ** 2 + step**2 / 12)
        assert abs(valid.std() - expected) < 0.05 * expected, (z, valid.std(), expected)
        assert abs(valid.mean() - z) < 0.1
        # Values sit on the disparity lattice: f b / z in 1/8 px steps.
        eighths = 580.0 * 75.0 / valid.astype(np.float64) * 8
        assert np.abs(eighths - np.rint(eighths)).max() < 2e-3
    assert axial_sigma(1000.0) > axial_sigma(600.0) > axial_sigma(400.0) == pytest.approx(1.2)
    # A depth jump of 100 mm: pixels next to it drop out (about 60 %), pixels far from it do not.
    step_img = np.full((300, 400), 600.0, np.float32)
    step_img[:, 200:] = 700.0
    noisy = add_depth_noise(step_img, Kn, "primesense", rng)
    assert 0.5 < (noisy[:, [198, 201]] == 0).mean() < 0.7  # the edge band's 60 %
    assert (noisy[:, 199:201] == 0).mean() > 0.9  # the jump itself also looks grazing
    assert (noisy[:, 100:150] == 0).mean() < 0.01
    # A surface seen at a grazing angle (80 degrees) is mostly missing.
    v, u = np.mgrid[0:300, 0:400].astype(np.float64)
    x = (u - 199.5) / 580.0
    tilt = np.tan(np.radians(80))
    z = 800.0 / (1.0 - tilt * x)  # the plane z = 800 + tilt * X
    graze = np.where((z > 0) & (z < 3000), z, 0).astype(np.float32)
    noisy = add_depth_noise(graze, Kn, "primesense", rng)
    centre = (graze > 0)[:, 190:210]
    assert (noisy[:, 190:210][centre] == 0).mean() > 0.5
    # "none" is the identity, an unknown model a one-line error.
    np.testing.assert_array_equal(add_depth_noise(step_img, Kn, "none", rng), step_img)
    with pytest.raises(ConfigError, match="unknown depth noise model"):
        add_depth_noise(step_img, Kn, "kinect9", rng)
