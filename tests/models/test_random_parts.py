"""`cslpose models random`: every symmetry class holds on the mesh (and nothing more), the stated
mix, determinism, resume, and the folder passing `models info --check`."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from cslpose_cli import bop
from cslpose_cli.cli import app
from cslpose_cli.geometry.rotations import axis_angle_to_matrix
from cslpose_cli.geometry.symmetry import symmetry_from_info
from cslpose_cli.models.random_parts import CLASS_MIX, MANIFEST, draw_part, verified_part

runner = CliRunner()


def _moved(mesh, R, t, probe):
    """Distances (mm) from the rotated probe points to the surface (exact, libigl's AABB tree)."""
    import igl

    V, F = np.ascontiguousarray(mesh.vertices, float), np.ascontiguousarray(mesh.faces, np.int64)
    tree = igl.AABB()
    tree.init(V, F)
    d2 = tree.squared_distance(V, F, np.ascontiguousarray(probe @ np.asarray(R).T + t))[0]
    return np.sqrt(d2)


def _rotation_about(axis, center, angle):
    R = axis_angle_to_matrix(np.asarray(axis), angle)
    return R, center - R @ center


@pytest.mark.parametrize("order", [0, 2, 3, 4, 6, 1])
def test_each_class_has_its_symmetry_and_no_other(order):
    """Rotations of the stated group map the vertices onto vertices (discrete) or the surface onto
    itself (continuous); the next finer rotation, and a flip across the axis, do not."""
    for index in range(2):
        part = verified_part(11, index, order)
        spec, mesh = part.symmetry, part.mesh
        assert spec.order == order
        v = np.asarray(mesh.vertices)
        probe = np.asarray(mesh.sample(4000, seed=2))
        diameter = part.model_info().diameter
        if order == 1:
            # no symmetry: neither a half turn about the box axes nor about the principal axes holds
            for axis in np.eye(3):
                R, t = _rotation_about(axis, v.mean(0), math.pi)
                assert (_moved(mesh, R, t, probe) > 0.02 * diameter).mean() > 0.02
            continue
        if order >= 2:
            R, t = _rotation_about(spec.axis, spec.center, 2 * math.pi / order)
            assert cKDTree(v).query(v @ R.T + t)[0].max() < 1e-6
            finer = 2 * math.pi / (2 * order)  # half the step: not a symmetry
            R, t = _rotation_about(spec.axis, spec.center, finer)
            assert (_moved(mesh, R, t, probe) > 0.01 * diameter).mean() > 0.01
        else:
            for angle in (0.3, 1.1, 2.5):
                R, t = _rotation_about(spec.axis, spec.center, angle)
                assert _moved(mesh, R, t, probe).max() < 0.01 * diameter
        perp = np.cross(spec.axis, [0.3, 0.5, 0.7])
        R, t = _rotation_about(perp / np.linalg.norm(perp), spec.center, math.pi)  # a flip: features on one face
        assert (_moved(mesh, R, t, probe) > 0.01 * diameter).mean() > 0.02
        # the models_info entry says the same
        back = symmetry_from_info(part.model_info(), obj_id=part.obj_id)
        assert back.order == order and np.allclose(back.axis, spec.axis) and np.allclose(back.center, spec.center,
                                                                                             atol=1e-5)


def test_the_stated_mix_of_classes_axes_and_offsets():
    draws = [draw_part(5, i) for i in range(300)]
    counts = Counter(p.symmetry.order for p in draws)
    for order, share in CLASS_MIX.items():
        assert abs(counts[order] / len(draws) - share) < 0.06, (order, counts)
    sym = [p for p in draws if p.symmetry.order != 1]
    along = sum(np.isclose(np.abs(p.symmetry.axis).max(), 1.0) for p in sym) / len(sym)
    off = sum(np.linalg.norm(p.symmetry.center) > 1.0 for p in sym) / len(sym)
    assert 0.6 < along < 0.8 and 0.17 < off < 0.33
    diam = [p.model_info().diameter for p in draws]
    assert 40 < min(diam) and max(diam) < 400
    assert len({p.family for p in draws}) == 6


def test_cli_deterministic_resumable_and_checked(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    res = runner.invoke(app, ["models", "random", "4", "--out", str(a), "--seed", "4", "-j", "1"])
    assert res.exit_code == 0, res.output
    assert (a / "models" / "overview.png").is_file()
    res = runner.invoke(app, ["models", "info", str(a / "models"), "--check"])
    assert res.exit_code == 0 and "agrees with the meshes" in res.output, res.output
    # the same seed again, interrupted (one part and the JSON files missing) then resumed: same bytes
    runner.invoke(app, ["models", "random", "4", "--out", str(b), "--seed", "4", "-j", "1", "--overview", "0"])
    bop.model_path(b / "models", 3).unlink()
    (b / "models" / "models_info.json").unlink()
    res = runner.invoke(app, ["models", "random", "4", "--out", str(b), "--seed", "4", "-j", "2", "--overview", "0"])
    assert res.exit_code == 0, res.output
    for name in ["models_info.json", MANIFEST] + [f"obj_{i:06d}.ply" for i in range(1, 5)]:
        assert (a / "models" / name).read_bytes() == (b / "models" / name).read_bytes(), name
    res = runner.invoke(app, ["models", "random", "4", "--out", str(a), "--seed", "5", "-j", "1"])
    assert res.exit_code == 1 and "holds parts of seed 4" in res.output and "Traceback" not in res.output
    manifest = json.loads((a / "models" / MANIFEST).read_text())
    assert manifest["seed"] == 4 and sorted(manifest["parts"]) == [str(i) for i in range(1, 5)]
    other = draw_part(5, 0).mesh
    assert not np.array_equal(np.asarray(other.vertices), np.asarray(bop.read_model(bop.model_path(a / "models", 1)).vertices))
