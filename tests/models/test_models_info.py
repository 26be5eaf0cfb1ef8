"""`cslpose models info`: symmetries found from meshes, as groups; near-symmetries; --check; bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from cslpose_cli import bop
from cslpose_cli.errors import GeometryError
from cslpose_cli.geometry.mesh import diameter
from cslpose_cli.geometry.symmetry import symmetry_from_info
from cslpose_cli.models.symmetry import analyse_mesh, check_mesh

X, Y, Z = np.eye(3)
ANY_PERP = None  # expected flip axis: any direction perpendicular to the continuous axis


# ----------------------------------------------------------------------------------------------
# Test meshes (mm)


def _box(size, at=(0, 0, 0)):
    return trimesh.creation.box(size, transform=trimesh.transformations.translation_matrix(at))


def _union(*parts, shift=(0, 0, 0)):
    m = trimesh.util.concatenate(parts)
    m.apply_translation(shift)
    return m


def _extrude(points_2d: np.ndarray, keep, height: float):
    """Prism over the Delaunay triangulation of points_2d, dropping triangles whose centroid fails keep()."""
    from scipy.spatial import Delaunay

    tri = Delaunay(points_2d).simplices
    cen = points_2d[tri].mean(axis=1)
    m = trimesh.creation.extrude_triangulation(points_2d, tri[keep(cen)], height)
    assert m.is_watertight  # the test geometry itself must be right
    return m


def _circle(center, r, n):
    a = 2 * np.pi * np.arange(n) / n
    return np.stack([center[0] + r * np.cos(a), center[1] + r * np.sin(a)], axis=1)


def holed_disk(hole_r=2.0):
    """Disk r 30, 6 thick (z from 0), with a through hole of radius hole_r at (15, 0): continuous z broken
    by the hole (the rotated hole wall lies up to 3 mm inside the material); the 2-fold flip about x
    through (0, 0, 3) stays exact."""
    pts = np.concatenate([_circle((0, 0), 30, 96), _circle((15, 0), hole_r, 24)])
    return _extrude(pts, lambda c: np.linalg.norm(c - [15, 0], axis=1) > hole_r, 6.0)


def chamfered_plate(c=6.0):
    """Square plate 60 x 60 x 20 (z from 0) with its (+x, +y) corner cut by a chamfer of legs c:
    4-fold broken; the 2-fold flip about the diagonal (1, 1, 0) through (0, 0, 10) stays exact."""
    pts = np.array([[-30, -30], [30, -30], [30, 30 - c], [30 - c, 30], [-30, 30]], float)
    return _extrude(pts, lambda cen: np.ones(len(cen), bool), 20.0)


CYLINDER = lambda: trimesh.creation.cylinder(radius=30, height=80, sections=96)  # noqa: E731
SHAPES = {
    # name: (mesh, expected axes [(order, axis, point on axis)])
    "cylinder: continuous z + flips": (CYLINDER, [(0, Z, 0 * Z), (2, ANY_PERP, 0 * Z)]),
    "box: three 2-fold axes": (lambda: _box([100, 60, 40]), [(2, X, 0 * Z), (2, Y, 0 * Z), (2, Z, 0 * Z)]),
    "box with bumps: 2-fold about y": (
        lambda: _union(_box([80, 50, 30]), _box([20, 10, 10], (30, 5, 20)), _box([20, 10, 10], (-30, 5, -20))),
        [(2, Y, 0 * Z)]),
    "square box with a boss: 4-fold z": (
        lambda: _union(_box([60, 60, 40]), trimesh.creation.cylinder(radius=10, height=20, sections=32,
                                                                      transform=trimesh.transformations.translation_matrix([0, 0, 25]))),
        [(4, Z, 0 * Z)]),
    "offset part: 2-fold about z through (20, 10)": (
        lambda: _union(_box([80, 50, 30]), _box([20, 10, 10], (30, 5, 20)), _box([20, 10, 10], (-30, -5, 20)),
                       shift=(20, 10, 5)),
        [(2, Z, np.array([20.0, 10.0, 0.0]))]),
    "asymmetric part": (
        lambda: _union(_box([80, 50, 30]), _box([20, 20, 20], (30, 20, 25)), _box([10, 10, 40], (-30, 10, 0))), []),
}


# ----------------------------------------------------------------------------------------------
# Comparing groups


def _line_point(axis, point):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    p = np.asarray(point, float)
    return p - np.dot(p, a) * a


def assert_same_group(det, expected, ctx=""):
    """Found axes == expected as groups: same orders, axis within 0.5 deg, axis line within 0.1 mm."""
    found = [(a.order, a.axis, a.center) for a in det.axes()]
    desc = [(o, np.round(a, 4).tolist(), np.round(c, 3).tolist()) for o, a, c in found]
    assert len(found) == len(expected), f"{ctx}: found {desc}, expected {len(expected)} axes"
    cont = [a for o, a, _ in expected if o == 0]
    unused = list(range(len(found)))
    for order, axis, point in expected:
        hit = None
        for i in unused:
            o, a, c = found[i]
            if o != order:
                continue
            if axis is ANY_PERP:  # a flip perpendicular to the continuous axis, through its point
                ok_dir = abs(np.dot(a, cont[0])) < math.sin(math.radians(0.5))
            else:
                ok_dir = abs(np.dot(a, axis) / np.linalg.norm(axis)) > math.cos(math.radians(0.5))
            ref_axis = a if axis is ANY_PERP else axis
            if ok_dir and np.linalg.norm(_line_point(ref_axis, point) - _line_point(ref_axis, c)) < 0.1:
                hit = i
                break
        assert hit is not None, f"{ctx}: no {order}-fold axis {axis} through {point} in {desc}"
        unused.remove(hit)


def _random_pose(seed):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    return Rotation.random(random_state=seed).as_matrix(), rng.uniform(-200, 200, 3)


def _moved(expected, R, t):
    return [(o, None if a is None else R @ a, R @ p + t) for o, a, p in expected]


# ----------------------------------------------------------------------------------------------
# Finding symmetries


@pytest.mark.parametrize("name", list(SHAPES))
def test_found_symmetries_equal_known_groups(name):
    make, expected = SHAPES[name]
    mesh = make()
    info, det = analyse_mesh(mesh.vertices, mesh.faces)
    assert_same_group(det, expected, name)
    # The written entry is BOP's: every discrete matrix maps the mesh onto itself, the diameter is exact.
    assert info.diameter == pytest.approx(diameter(mesh.vertices))
    np.testing.assert_allclose(info.min_xyz, mesh.vertices.min(0))
    for M in info.symmetries_discrete:
        assert np.abs(M[3] - [0, 0, 0, 1]).max() == 0
        np.testing.assert_allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-9)


@pytest.mark.parametrize("name,seed", [("square box with a boss: 4-fold z", 1), ("offset part: 2-fold about z through (20, 10)", 2),
                                       ("cylinder: continuous z + flips", 3), ("box with bumps: 2-fold about y", 4)])
def test_found_symmetries_under_random_rigid_transforms(name, seed):
    make, expected = SHAPES[name]
    R, t = _random_pose(seed)
    mesh = make()
    mesh.apply_transform(np.block([[R, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    _, det = analyse_mesh(mesh.vertices, mesh.faces)
    assert_same_group(det, _moved(expected, R, t), f"{name}, moved")


def test_cube_at_a_random_pose_has_the_octahedral_group():
    # Three equal inertia eigenvalues: axes come from the convex hull; the group is closed (24 elements).
    mesh = _box([50, 50, 50])
    R, t = _random_pose(7)
    mesh.apply_transform(np.block([[R, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    info, det = analyse_mesh(mesh.vertices, mesh.faces)
    assert sorted(a.order for a in det.axes()) == [2] * 6 + [3] * 4 + [4] * 3
    assert len(info.symmetries_discrete) == 23
    assert_same_group(det, [(4, R @ ax, t) for ax in (X, Y, Z)] + [(3, R @ d, t) for d in
                            ([1, 1, 1], [1, 1, -1], [1, -1, 1], [-1, 1, 1])] +
                      [(2, R @ d, t) for d in ([1, 1, 0], [1, -1, 0], [1, 0, 1], [1, 0, -1], [0, 1, 1], [0, 1, -1])],
                      "cube")


def test_builtin_objects_and_moved_copies():
    from cslpose_cli.models.builtin import builtin_model_info, builtin_objects

    for obj in builtin_objects():
        s = obj.symmetry
        expected = [] if s.order == 1 else [(s.order, s.axis, s.center)]
        mesh = obj.mesh()
        info, det, problems = check_mesh(mesh.vertices, mesh.faces, builtin_model_info(obj, mesh))
        assert_same_group(det, expected, obj.name)
        assert problems == []  # the built-in annotation agrees with the mesh
        spec = symmetry_from_info(info)  # what csl reads back from the written entry
        assert spec.order == s.order
        if obj.obj_id in (4, 5):  # 4-fold, and the offset axis: also after a random rigid transform
            R, t = _random_pose(10 + obj.obj_id)
            mesh.apply_transform(np.block([[R, t[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
            _, det = analyse_mesh(mesh.vertices, mesh.faces)
            assert_same_group(det, _moved(expected, R, t), f"{obj.name}, moved")


def test_near_symmetries_need_a_tolerance_larger_than_the_feature():
    # A hole off the axis in a 6 mm thick disk (the hole wall rotates up to 3 mm into the material):
    # not continuous at the default tolerance (0.6 mm), continuous (with its flips) at 4 mm.
    disk = holed_disk()
    _, det = analyse_mesh(disk.vertices, disk.faces)
    assert_same_group(det, [(2, X, np.array([0.0, 0.0, 3.0]))], "holed disk, default tolerance")
    _, det = analyse_mesh(disk.vertices, disk.faces, tolerance=4.0)
    assert [a.order for a in det.axes()] == [0, 2]
    assert abs(det.axes()[0].axis @ Z) > math.cos(math.radians(0.5))

    # A 6 mm chamfer on one corner (4.2 mm deep): not 4-fold at the default (0.87 mm), 4-fold at 6 mm.
    plate = chamfered_plate(6.0)
    _, det = analyse_mesh(plate.vertices, plate.faces)
    assert_same_group(det, [(2, np.array([1.0, 1.0, 0.0]), np.array([0.0, 0.0, 10.0]))], "chamfered plate")
    _, det = analyse_mesh(plate.vertices, plate.faces, tolerance=6.0)
    assert sorted(a.order for a in det.axes()) == [2, 2, 2, 2, 4]


def test_surface_distance_equals_brute_force():
    from trimesh.triangles import closest_point

    from cslpose_cli.models.symmetry import Surface

    mesh = SHAPES["square box with a boss: 4-fold z"][0]()
    surf = Surface(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(0)
    pts = surf.fine[:300] + rng.normal(scale=2.0, size=(300, 3))  # near the surface, off it
    tri = mesh.triangles
    brute = np.array([np.linalg.norm(closest_point(tri, np.repeat(p[None], len(tri), 0)) - p, axis=1).min()
                      for p in pts])
    np.testing.assert_allclose(surf.exact_distance(pts), brute, atol=1e-9)
    assert surf.distance(pts, floor=0.0) == pytest.approx(brute.max(), abs=1e-9)
    est = surf.closest(pts, 1)[0]
    assert np.all(est >= brute - 1e-9)  # the cheap estimate is an upper bound


def test_diameter_is_exact_on_smooth_hulls():
    from scipy.spatial.distance import pdist

    rng = np.random.default_rng(1)
    v = rng.normal(size=(3000, 3))
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * [50.0, 40.0, 30.0]  # every point on the hull
    assert diameter(v) == pytest.approx(pdist(v).max(), rel=1e-12)


def test_check_flags_a_continuous_annotation_that_is_not_one():
    mesh = SHAPES["square box with a boss: 4-fold z"][0]()
    info, _ = analyse_mesh(mesh.vertices, mesh.faces)
    listed = _write_entry(info, cont=[(Z, np.zeros(3))])
    _, _, problems = check_mesh(mesh.vertices, mesh.faces, listed)
    kinds = sorted(p.kind for p in problems)
    assert kinds == ["not a symmetry"]  # the true 4-fold rotations are in the listed (too large) group
    assert "symmetries_continuous[0]" in [p for p in problems if p.kind == "not a symmetry"][0].message


def test_metres_and_point_clouds_are_refused():
    mesh = CYLINDER()
    with pytest.raises(GeometryError, match="metres"):
        analyse_mesh(mesh.vertices / 1000.0, mesh.faces)
    with pytest.raises(GeometryError, match="no triangle faces"):
        analyse_mesh(mesh.vertices, np.zeros((0, 3), int))


def test_open_and_degenerate_meshes_are_warned_about():
    mesh = _box([60, 40, 20])
    faces = np.concatenate([mesh.faces[2:], [[0, 0, 1]]])  # two faces missing, one zero-area face
    _, det = analyse_mesh(mesh.vertices, faces)
    text = " ".join(det.warnings)
    assert "not watertight" in text and "degenerate" in text


# ----------------------------------------------------------------------------------------------
# The command


def _write_entry(info: bop.ModelInfo, disc=None, cont=None) -> bop.ModelInfo:
    return bop.ModelInfo(info.diameter, info.min_xyz, info.size_xyz, disc or [], cont or [])


def _rot(axis, deg, center=(0, 0, 0)):
    from cslpose_cli.geometry.rotations import axis_angle_to_matrix

    R = axis_angle_to_matrix(np.asarray(axis, float), math.radians(deg))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, np.asarray(center, float) - R @ np.asarray(center, float)
    return M


def test_cli_writes_models_info_and_check_catches_wrong_annotations(tmp_path, cli):
    from cslpose_cli.models.builtin import write_builtin

    write_builtin(tmp_path, obj_ids=[2, 3, 4, 5])
    models = tmp_path / "models"
    truth = bop.read_models_info(models / "models_info.json")
    (models / "models_info.json").unlink()

    proc = cli("models", "info", models)
    assert proc.returncode == 0, proc.stderr
    found = bop.read_models_info(models / "models_info.json")
    for obj_id, ref in truth.items():
        assert found[obj_id].diameter == pytest.approx(ref.diameter, abs=1e-6)
        assert len(found[obj_id].symmetries_discrete) == len(ref.symmetries_discrete)
        assert symmetry_from_info(found[obj_id]).order == symmetry_from_info(ref).order
    assert "offset" not in json.loads((models / "models_info.json").read_text())["4"]
    proc = cli("models", "info", models)  # no silent overwrite
    assert proc.returncode == 1 and "--overwrite" in proc.stderr

    wrong = dict(found)
    wrong[2] = _write_entry(found[2], [_rot(Z, 90), _rot(Z, 180), _rot(Z, 270)])  # wrong order (is 2-fold)
    wrong[3] = _write_entry(found[3], [_rot(Z, 180)])  # wrong axis (is y)
    wrong[4] = _write_entry(found[4], [_rot(Z, 180)])  # order too low (is 4-fold)
    wrong[5] = _write_entry(found[5], [_rot(Z, 180)])  # missing offset (axis through (-8, 3, 0))
    bop.write_models_info(models / "models_info.json", wrong)
    proc = cli("models", "info", models, "--check")
    out = proc.stdout
    assert proc.returncode == 1, out
    lines = [ln for ln in out.splitlines() if ln.startswith("object ")]
    def problems(obj_id, kind):
        return [ln for ln in lines if ln.startswith(f"object {obj_id}:") and f" {kind}:" in ln]
    assert len(problems(2, "not a symmetry")) == 2  # the 90 and 270 deg entries
    assert problems(3, "not a symmetry") and problems(3, "missing")
    assert not problems(4, "not a symmetry") and len(problems(4, "missing")) == 2  # 90 and 270 deg
    assert problems(5, "not a symmetry") and problems(5, "missing")
    assert "mm" in problems(5, "not a symmetry")[0]  # the residual is given


def test_cli_bad_input(tmp_path, cli):
    proc = cli("models", "info", tmp_path)
    assert proc.returncode == 1 and "no obj_XXXXXX.ply" in proc.stderr and "Traceback" not in proc.stderr
    mesh = CYLINDER()
    mesh.apply_scale(0.001)
    bop.write_model(bop.model_path(tmp_path, 1), mesh)
    proc = cli("models", "info", tmp_path)
    assert proc.returncode == 1 and "metres" in proc.stderr and "obj_000001.ply" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "models_info.json").exists()
