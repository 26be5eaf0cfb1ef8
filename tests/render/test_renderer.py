"""The renderer against exact ray casting (an analytic box), conventions, windows and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from cslpose_cli.errors import GeometryError
from cslpose_cli.render.renderer import Instance, Light, Renderer

W, H = 128, 96
HALF = np.array([30.0, 20.0, 15.0])  # half extents of the test box, mm


def ray_cast_box(K, R, t, width=W, height=H, half=HALF, shift=0.0):
    """Exact z-depth of an axis-aligned box (centred at the model origin) by the slab method.

    Pixel (i, j) is the ray through (j + shift, i + shift) in OpenCV's convention."""
    jj, ii = np.meshgrid(np.arange(width, dtype=float) + shift, np.arange(height, dtype=float) + shift)
    y = (ii - K[1, 2]) / K[1, 1]
    x = (jj - K[0, 2] - K[0, 1] * y) / K[0, 0]
    rays = np.stack([x, y, np.ones_like(x)], -1).reshape(-1, 3)  # z = 1: ray parameter = depth
    o, d = -R.T @ t, rays @ R  # ray origin and directions in the box frame
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - o) / d, (half - o) / d
    tn, tf = np.nanmax(np.minimum(t1, t2), axis=1), np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where(tn <= tf, tn, 0.0).reshape(height, width)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer(W, H)
    r.add_model(1, trimesh.creation.box(extents=2 * HALF))
    yield r
    r.close()


POSES = [((20, 35, -10), (3.0, -2.0, 400.0)), ((-70, 10, 160), (-25.0, 14.0, 300.0)),
         ((5, -80, 45), (20.0, 15.0, 500.0))]
K0 = np.array([[150.0, 0.0, 63.7], [0.0, 151.0, 47.2], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("euler,t", POSES)
def test_depth_and_silhouette_match_ray_casting(renderer, euler, t):
    R = Rotation.from_euler("xyz", euler, degrees=True).as_matrix()
    t = np.array(t)
    depth = renderer.render_depth(1, K0, R, t)
    assert depth.shape == (H, W) and depth.dtype == np.float32
    exact = ray_cast_box(K0, R, t)
    a, b = depth > 0, exact > 0
    iou = (a & b).sum() / (a | b).sum()
    assert b.sum() > 120 and iou > 0.999
    assert np.abs(depth - exact)[a & b].max() < 0.01


def test_skew_is_supported(renderer):
    K = K0.copy()
    K[0, 1] = 12.0
    R = Rotation.from_euler("xyz", (10, 20, 30), degrees=True).as_matrix()
    t = np.array([0.0, 0.0, 420.0])
    depth, exact = renderer.render_depth(1, K, R, t), ray_cast_box(K, R, t)
    a, b = depth > 0, exact > 0
    assert (a & b).sum() / (a | b).sum() > 0.999
    assert np.abs(depth - exact)[a & b].max() < 0.01


def test_bop_convention_is_half_a_pixel_up_left():
    r = Renderer(W, H, pixel_convention="bop")
    r.add_model(1, trimesh.creation.box(extents=2 * HALF))
    R = Rotation.from_euler("xyz", POSES[0][0], degrees=True).as_matrix()
    t = np.array(POSES[0][1])
    depth = r.render_depth(1, K0, R, t)
    r.close()
    # The toolkit's pixel (i, j) samples the OpenCV point (j + 0.5, i + 0.5).
    exact = ray_cast_box(K0, R, t, shift=0.5)
    a, b = depth > 0, exact > 0
    assert (a & b).sum() / (a | b).sum() > 0.999
    opencv = ray_cast_box(K0, R, t) > 0
    assert (a & opencv).sum() / (a | opencv).sum() < 0.99  # the offset is real


def test_window_equals_crop_and_extends_outside(renderer):
    R = Rotation.from_euler("xyz", (30, 10, 5), degrees=True).as_matrix()
    t = np.array([-140.0, 10.0, 380.0])  # leaves the image on the left
    full = renderer.render_depth(1, K0, R, t)
    win = renderer.render_depth(1, K0, R, t, window=(-W, -H, 3 * W, 3 * H))
    crop = win[H:2 * H, W:2 * W]
    assert np.array_equal(crop > 0, full > 0) and np.allclose(crop, full, atol=1e-3)
    exact = ray_cast_box(K0 - np.array([[0, 0, -W], [0, 0, -H], [0, 0, 0]]), R, t, 3 * W, 3 * H)
    assert ((win > 0) & (exact > 0)).sum() / ((win > 0) | (exact > 0)).sum() > 0.999
    assert (win[:, :W] > 0).sum() > 50 and (full > 0).sum() > 50  # partly beyond the image
    inst = renderer.render_instance(1, K0, R, t, region=(-W, -H, 3 * W, 3 * H))
    x, y, w, h = inst.window
    assert (win > 0).sum() == (inst.depth > 0).sum()
    assert np.allclose(inst.depth, win[y + H:y + H + h, x + W:x + W + w], atol=1e-3)
    assert np.array_equal(inst.in_image(W, H) > 0, full > 0)


def test_scene_index_depth_and_shading(renderer):
    renderer.add_model("cyl", trimesh.creation.cylinder(radius=12, height=80, sections=48))
    R1 = Rotation.from_euler("xyz", (15, 25, 0), degrees=True).as_matrix()
    insts = [Instance(1, R1, np.array([0.0, 0.0, 450.0])), Instance(1, np.eye(3), np.array([35.0, 5.0, 350.0]))]
    clutter = [Instance("cyl", np.eye(3), np.array([-20.0, 0.0, 250.0]))]
    out = renderer.render_scene(K0, insts, clutter=clutter, shade=True, light=Light(np.array([0.2, 0.3, 1.0])))
    d0, d1 = (ir.in_image(W, H) for ir in out.instances)
    nearest = np.where(d0 > 0, d0, np.inf)
    nearest = np.minimum(nearest, np.where(d1 > 0, d1, np.inf))
    assert np.all(out.depth <= np.where(np.isfinite(nearest), nearest, np.inf) + 1e-3)
    assert set(np.unique(out.index)) == {-1, 0, 1}
    # Instance 1 is in front of instance 0 where both cover a pixel (unless the clutter is).
    both = (d0 > 0) & (d1 > 0) & (out.index >= 0)
    assert both.any() and np.all(out.index[both] == 1)
    # Clutter pixels in front of an object belong to nobody.
    cyl = renderer.render_depth("cyl", K0, np.eye(3), clutter[0].t_m2c) > 0
    assert np.all(out.index[cyl] == -1)
    assert out.gray is not None and out.gray.dtype == np.uint8
    assert np.all(out.gray[out.depth == 0] == 0) and out.gray[out.depth > 0].mean() > 30
    # Without clutter or shading the scene depth is the nearest instance.
    plain = renderer.render_scene(K0, insts)
    assert plain.gray is None and np.allclose(plain.depth, np.where(np.isfinite(nearest), nearest, 0))


def test_two_renderers_and_close(renderer):
    other = Renderer(64, 48)
    other.add_model(7, trimesh.creation.box(extents=(20, 20, 20)))
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    assert (other.render_depth(7, K, np.eye(3), np.array([0, 0, 200.0])) > 0).sum() > 50
    other.close()
    # The module's renderer still works after another one was closed.
    assert (renderer.render_depth(1, K0, np.eye(3), np.array([0, 0, 400.0])) > 0).sum() > 100


@pytest.mark.parametrize("R,t,msg", [
    (np.diag([1.0, 1.0, -1.0]), np.array([0, 0, 400.0]), "not a rotation"),
    (np.eye(3) * 2, np.array([0, 0, 400.0]), "not a rotation"),
    (np.eye(3), np.array([0, np.nan, 400.0]), "NaN"),
    (np.eye(2), np.array([0, 0, 400.0]), "pose must be"),
])
def test_bad_poses_are_errors(renderer, R, t, msg):
    with pytest.raises(GeometryError, match=msg):
        renderer.render_depth(1, K0, R, t)


def test_bad_K_and_unknown_model(renderer):
    with pytest.raises(GeometryError, match="3x3"):
        renderer.render_depth(1, np.eye(4), np.eye(3), np.array([0, 0, 400.0]))
    with pytest.raises(GeometryError, match="no model 99"):
        renderer.render_depth(99, K0, np.eye(3), np.array([0, 0, 400.0]))


def test_osmesa_backend_renders_the_same(renderer, tmp_path):
    """The fallback backend (OSMesa, chosen by PYOPENGL_PLATFORM) gives the same depth as EGL; the
    shading's shader folder is the one this process uses (shared, not one left behind per process)."""
    import os
    import subprocess
    import sys

    from cslpose_cli.render.renderer import _normal_shader_dir

    R = Rotation.from_euler("xyz", POSES[1][0], degrees=True).as_matrix()
    t = np.array(POSES[1][1])
    out = tmp_path / "osmesa.npz"
    code = ("import numpy as np, trimesh, sys\n"
            "from cslpose_cli.render.renderer import Renderer, Instance, _SHADER_DIR\n"
            f"r = Renderer({W}, {H}); r.add_model(1, trimesh.creation.box(extents={list(2 * HALF)}))\n"
            f"K, R, t = np.array({K0.tolist()}), np.array({R.tolist()}), np.array({t.tolist()})\n"
            "w = r.render_depth(1, K, R, t, window=(20, 25, 70, 50))\n"  # resizes the viewport
            "s = r.render_scene(K, [Instance(1, R, t)], shade=True)\n"
            "d = r.render_depth(1, K, R, t)\n"
            f"np.savez({str(out)!r}, d=d, w=w, g=s.gray); print(r.backend); print(_SHADER_DIR[0])\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYOPENGL_PLATFORM", "EGL_PLATFORM")}
    env["PYOPENGL_PLATFORM"] = "osmesa"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    backend, shaders = proc.stdout.split()
    assert backend == "osmesa" and shaders == _normal_shader_dir()
    z = np.load(out)
    d_egl = renderer.render_depth(1, K0, R, t)
    w_egl = renderer.render_depth(1, K0, R, t, window=(20, 25, 70, 50))
    g_egl = renderer.render_scene(K0, [Instance(1, R, t)], shade=True).gray
    for a, b in ((z["d"], d_egl), (z["w"], w_egl)):
        assert np.array_equal(a > 0, b > 0) and (a > 0).sum() > 100
        assert np.abs(a - b).max() < 0.01
    assert np.abs(z["g"].astype(int) - g_egl.astype(int)).max() <= 2


def test_a_forked_child_gets_a_clear_error_not_a_hang(renderer):
    """OpenGL cannot be used after fork() (Mesa deadlocks): a child of a process with a context
    gets a RendererError telling it to use spawn; the parent keeps working."""
    import multiprocessing as mp

    from cslpose_cli.render.renderer import RendererError, gl_context_exists

    assert gl_context_exists()
    with mp.get_context("fork").Pool(1) as pool:
        with pytest.raises(RendererError, match="spawn"):
            pool.apply(_render_in_child, (K0,))
    assert (renderer.render_depth(1, K0, np.eye(3), np.array([0.0, 0.0, 400.0])) > 0).sum() > 100


def _render_in_child(K):
    Renderer(W, H)
