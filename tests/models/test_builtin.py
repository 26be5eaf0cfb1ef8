"""The built-in object set: sizes, files, and symmetries that hold (and non-symmetries that do not)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cslpose_cli import bop
from cslpose_cli.geometry.rotations import axis_angle_to_matrix
from cslpose_cli.geometry.symmetry import eval_symmetry_transforms, symmetry_from_info
from cslpose_cli.models.builtin import builtin_objects, write_builtin

OBJECTS = builtin_objects()


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    out = write_builtin(tmp_path_factory.mktemp("builtin"))
    return out, bop.read_models_info(out / "models_eval" / "models_info.json")


@pytest.fixture(scope="module")
def surfaces():
    """Per object: a dense reference sample (KD-tree) and a probe sample of its surface."""
    out = {}
    for o in OBJECTS:
        m = o.mesh()
        out[o.obj_id] = (m, cKDTree(np.asarray(m.sample(80000, seed=1))), np.asarray(m.sample(6000, seed=2)))
    return out


def far_fraction(surface, R, t, thr=1.5) -> float:
    """Fraction of probe points that p -> R p + t moves farther than thr mm from the surface."""
    _, ref, probe = surface
    d, _ = ref.query(probe @ np.asarray(R).T + np.asarray(t))
    return float((d > thr).mean())


def test_the_set_spans_tless_symmetry_classes():
    classes = {(o.symmetry.order, tuple(np.round(o.symmetry.axis, 6)), bool(np.any(o.symmetry.center != 0)))
               for o in OBJECTS}
    z, y = (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)
    assert {(0, z, False), (2, z, False), (2, y, False), (4, z, False), (2, z, True)} <= classes
    assert any(o.symmetry.order == 1 for o in OBJECTS)
    assert len({o.obj_id for o in OBJECTS}) == len(OBJECTS)


def test_files_sizes_and_info(written):
    out, infos = written
    assert sorted(infos) == [o.obj_id for o in OBJECTS]
    assert (out / "models" / "models_info.json").read_text() == (out / "models_eval" / "models_info.json").read_text()
    for o in OBJECTS:
        mesh = bop.read_model(bop.model_path(out / "models", o.obj_id))
        assert 300 < len(mesh.faces) < 5000
        v = np.asarray(mesh.vertices)
        info = infos[o.obj_id]
        assert 60 < info.diameter < 180  # T-LESS-like, mm (not metres)
        assert np.allclose(info.min_xyz, v.min(axis=0), atol=1e-4)
        assert np.allclose(info.size_xyz, v.max(axis=0) - v.min(axis=0), atol=1e-4)
        # The annotation in the file is the object's symmetry.
        spec = symmetry_from_info(info, obj_id=o.obj_id)
        assert spec.order == o.symmetry.order
        assert np.allclose(spec.axis, o.symmetry.axis, atol=1e-9)
        assert np.allclose(spec.center, o.symmetry.center, atol=1e-6)


@pytest.mark.parametrize("obj", OBJECTS, ids=lambda o: o.name)
def test_listed_symmetries_map_the_surface_onto_itself(written, surfaces, obj):
    _, infos = written
    info = infos[obj.obj_id]
    mesh = surfaces[obj.obj_id][0]
    v = np.asarray(mesh.vertices)
    vt = cKDTree(v)
    for M in info.symmetries_discrete:
        R, t = M[:3, :3], M[:3, 3]
        assert vt.query(v @ R.T + t)[0].max() < 1e-6  # exactly: vertices onto vertices
        assert far_fraction(surfaces[obj.obj_id], R, t) < 0.002
    if info.symmetries_continuous:
        R, t = eval_symmetry_transforms(info, max_sym_disc_step=0.01)
        assert len(R) == 315
        for k in np.random.default_rng(0).choice(len(R), 12, replace=False):
            assert far_fraction(surfaces[obj.obj_id], R[k], t[k]) < 0.002


NON_SYMMETRIES = {
    "x 180": (np.array([1.0, 0, 0]), np.pi), "y 180": (np.array([0, 1.0, 0]), np.pi),
    "z 180": (np.array([0, 0, 1.0]), np.pi), "z 90": (np.array([0, 0, 1.0]), np.pi / 2),
    "z 120": (np.array([0, 0, 1.0]), 2 * np.pi / 3), "diagonal 180": (np.array([1.0, 1.0, 0]) / np.sqrt(2), np.pi),
}


@pytest.mark.parametrize("obj", OBJECTS, ids=lambda o: o.name)
def test_other_rotations_are_not_symmetries(surfaces, obj):
    spec = obj.symmetry
    R_group, _ = spec.transforms()
    tested = 0
    for name, (axis, angle) in NON_SYMMETRIES.items():
        R = axis_angle_to_matrix(axis, angle)
        c = spec.center
        in_group = spec.order == 0 and abs(abs(np.dot(axis, spec.axis)) - 1) < 1e-9
        in_group |= any(np.allclose(R, Rg, atol=1e-9) for Rg in R_group)
        if in_group:
            continue
        tested += 1
        assert far_fraction(surfaces[obj.obj_id], R, c - R @ c) > 0.1, name
    assert tested >= 3
    if np.any(spec.center != 0):  # the right rotation about the wrong axis (through the origin) fails
        assert far_fraction(surfaces[obj.obj_id], R_group[1], np.zeros(3)) > 0.1
