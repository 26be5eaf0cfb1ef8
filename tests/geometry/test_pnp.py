"""PnP: RANSAC on outliers, the uncertainty-weighted refinement, depth fusion and the covariance."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_csl import K

from cslpose_cli.errors import GeometryError
from cslpose_cli.geometry import project, solve_pnp_ransac
from cslpose_cli.geometry.pnp import refine_pose
from cslpose_cli.models.lumps import make_object, random_pose, visible_points


def _scene(i, count=800):
    mesh, _ = make_object(1, (0, 0, 1.0), False, 40 + i % 5, size=120.0)
    R, t = random_pose(i)
    p = visible_points(mesh, R, t, count, i)
    return p, R, t, project(p @ R.T + t, K)


def _xi(R_est, t_est, R, t):
    """Left-perturbation error (omega, v) of an estimate, the parametrisation of the covariance."""
    dR = R_est @ R.T
    return np.r_[Rotation.from_matrix(dR).as_rotvec(), t_est - dR @ t]


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(0)
    p, R, t, uv = _scene(0)
    bad = rng.random(len(p)) < 0.3
    uv_out = uv.copy()
    uv_out[bad] += rng.uniform(-80, 80, (bad.sum(), 2))
    res = solve_pnp_ransac(p, uv_out, K)
    assert np.abs(res.t_m2c - t).max() < 0.5 and np.abs(res.R_m2c - R).max() < 1e-3
    assert res.inliers[~bad].mean() > 0.98 and res.inliers[bad].mean() < 0.05


def test_weighted_refinement_beats_ransac_alone():
    """Heteroscedastic pixel noise: knowing Omega per pixel gives a better pose than plain RANSAC + LM."""
    rng = np.random.default_rng(1)
    err_ransac, err_refined = [], []
    for i in range(30):
        p, R, t, uv = _scene(i)
        sigma = np.where(rng.random(len(p)) < 0.5, 0.3, 4.0)
        uvn = uv + rng.normal(0, 1, uv.shape) * sigma[:, None]
        init = solve_pnp_ransac(p, uvn, K, reproj_px=12.0)
        info = np.eye(2)[None] / sigma[:, None, None] ** 2
        ref = refine_pose(p, uvn, K, init.R_m2c, init.t_m2c, info=info)
        err_ransac.append(np.linalg.norm(_xi(init.R_m2c, init.t_m2c, R, t)[3:]))
        err_refined.append(np.linalg.norm(_xi(ref.R_m2c, ref.t_m2c, R, t)[3:]))
    assert np.median(err_refined) < 0.7 * np.median(err_ransac)


def test_depth_fusion_reduces_error_along_the_ray():
    rng = np.random.default_rng(2)
    along_rgb, along_rgbd = [], []
    for i in range(30):
        p, R, t, uv = _scene(i)
        uvn = uv + rng.normal(0, 1.0, uv.shape)
        init = solve_pnp_ransac(p, uvn, K)
        z = (p @ R.T + t)[:, 2] + rng.normal(0, 2.0, len(p))
        z[rng.random(len(p)) < 0.1] = 0  # missing depth
        rgb = refine_pose(p, uvn, K, init.R_m2c, init.t_m2c)
        rgbd = refine_pose(p, uvn, K, init.R_m2c, init.t_m2c, depth=z, depth_info=1 / 4.0)
        ray = t / np.linalg.norm(t)
        along_rgb.append(abs(np.dot(rgb.t_m2c - t, ray)))
        along_rgbd.append(abs(np.dot(rgbd.t_m2c - t, ray)))
    assert np.mean(along_rgbd) < 0.3 * np.mean(along_rgb)


@pytest.mark.parametrize("with_depth", [False, True])
def test_covariance_is_consistent_with_the_observed_error(with_depth):
    """Over repeated noisy trials e^T Sigma^-1 e follows chi^2 with 6 degrees of freedom (mean 6)."""
    rng = np.random.default_rng(3)
    chi2 = []
    for i in range(150):
        p, R, t, uv = _scene(i, count=300)
        uvn = uv + rng.normal(0, 1.5, uv.shape)
        depth = (p @ R.T + t)[:, 2] + rng.normal(0, 3.0, len(p)) if with_depth else None
        init = solve_pnp_ransac(p, uvn, K, reproj_px=8.0)
        ref = refine_pose(p, uvn, K, init.R_m2c, init.t_m2c, info=np.eye(2)[None] / 1.5**2,
                          depth=depth, depth_info=1 / 9.0)
        e = _xi(ref.R_m2c, ref.t_m2c, R, t)
        chi2.append(e @ np.linalg.solve(ref.cov, e))
    # The mean of 150 chi^2(6) draws has a standard deviation of sqrt(12 / 150) ~ 0.28.
    assert 5.0 < np.mean(chi2) < 7.0, np.mean(chi2)


def test_refinement_errors():
    p, R, t, uv = _scene(0)
    with pytest.raises(GeometryError, match="need >= 3"):
        refine_pose(p[:2], uv[:2], K, R, t)
    with pytest.raises(GeometryError, match="behind the camera"):
        refine_pose(p, uv, K, R, -t)
    with pytest.raises(GeometryError, match="need >= 6"):
        solve_pnp_ransac(p[:5], uv[:5], K)
